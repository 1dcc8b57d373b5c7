"""How the suite is split between pytest-xdist workers (the README's ``pytest -n 2``).

With ``--dist loadgroup`` every test file is one group, so a file's module-scoped stack of
services starts once, on one worker; the files that share the ui's seeded session stack are
one group, so it is seeded once. A test that names its own ``xdist_group`` keeps it. The
workers hand the groups out heaviest first (e2e, then slow ones, then the rest).

``with_datasets`` copies one boundary data set, built once per run, into a stack's data
directory.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

SHARED_SESSION_STACKS = ("ui_stack",)
"""Session fixtures that start processes: their users run on one worker."""


def _weight(item: pytest.Item) -> int:
    """0: every service as a process; 1: slow or on a shared stack; 2: the rest."""
    if item.get_closest_marker("e2e") is not None:
        return 0
    shared = any(f in getattr(item, "fixturenames", ()) for f in SHARED_SESSION_STACKS)
    return 1 if shared or item.get_closest_marker("slow") is not None else 2


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    groups: dict[str, list[pytest.Item]] = {}
    for item in items:
        marks = [m.args[0] for m in item.iter_markers("xdist_group") if m.args]
        if not marks:
            shared = [f for f in SHARED_SESSION_STACKS if f in getattr(item, "fixturenames", ())]
            marks = [shared[0] if shared else item.nodeid.split("::", 1)[0]]
            item.add_marker(pytest.mark.xdist_group(marks[0]))
        groups.setdefault("_".join(sorted(marks)), []).append(item)
    if os.environ.get("PYTEST_XDIST_WORKER"):
        # workers hand out groups in this order (--no-loadscope-reorder): the heaviest first,
        # so the light files fill in at the end instead of a long one running alone
        ordered = sorted(groups.values(), key=lambda g: min(_weight(i) for i in g))
        items[:] = [i for g in ordered for i in g]


SHARED_DATASET = "synthetic-seed42"
SHARED_YEARS = (2022, 2023)
"""The boundary data set the stacks' runs use, built once per test run and copied into each
stack's data directory (a twin process would otherwise build it again for every stack)."""


def _run_dir(factory: pytest.TempPathFactory) -> Path:
    """This test run's base temp dir, the one all xdist workers share."""
    base = factory.getbasetemp()
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@pytest.fixture(scope="session")
def shared_datasets(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """``<run dir>/shared-datasets/datasets``: the shared years, built by the first worker
    that asks (``load_year`` holds a file lock while it builds; the others read it)."""
    from shared.boundary.store import load_year
    from shared.building import load_building

    cache = _run_dir(tmp_path_factory) / "shared-datasets"
    cache.mkdir(exist_ok=True)
    building = load_building()
    for year in SHARED_YEARS:
        load_year(SHARED_DATASET, year, cache, building=building)
    return cache / "datasets"


@pytest.fixture(scope="session")
def with_datasets(shared_datasets: Path) -> Callable[[Path], Path]:
    """``with_datasets(data_dir)``: ``data_dir`` with the shared data set copied in."""

    def seed(data_dir: Path) -> Path:
        shutil.copytree(shared_datasets, Path(data_dir) / "datasets", dirs_exist_ok=True,
                        ignore=shutil.ignore_patterns("*.lock"))
        return data_dir

    return seed
