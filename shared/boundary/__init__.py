"""Boundary data sets (DESIGN §4): build, import, store and load by name.

Public API: :func:`build_year`, :func:`dataset_name`, :func:`load_year`, :func:`load_span`,
:class:`DatasetMeta`, :func:`import_csv`. Submodules are pure (weather, load, pv, latent,
calendar) except ``store`` (files) and ``cli``.
"""

from shared.boundary.build import GENERATOR_VERSION, build_year, column_units
from shared.boundary.importer import import_csv, read_measurements
from shared.boundary.store import DatasetMeta, dataset_name, load_span, load_year, write_year

__all__ = ["GENERATOR_VERSION", "DatasetMeta", "build_year", "column_units", "dataset_name",
           "import_csv", "load_span", "load_year", "read_measurements", "write_year"]
