"""A command's check of a data-set year: here, not in :mod:`shared.cli_input`, so that the
command helpers import nothing of the boundary package (whose ``ems data`` commands use them)."""

from __future__ import annotations

from shared.boundary.store import DATASET_YEARS
from shared.cli_input import usage_error


def dataset_year_checked(year: int, hint: str = "--year") -> int:
    """``year`` if a synthetic data set can be built for it (:data:`DATASET_YEARS`)."""
    if year not in DATASET_YEARS:
        raise usage_error(f"{year} is outside the data sets' years {DATASET_YEARS[0]}–"
                          f"{DATASET_YEARS[-1]}", hint)
    return year
