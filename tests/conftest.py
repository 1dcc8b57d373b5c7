"""How the suite is split between pytest-xdist workers (the README's ``pytest -n 2``).

With ``--dist loadgroup`` every test file is one group, so a file's module-scoped stack of
services starts once, on one worker; the files that share the ui's seeded session stack are
one group, so it is seeded once. A test that names its own ``xdist_group`` keeps it.
"""

from __future__ import annotations

import pytest

SHARED_SESSION_STACKS = ("ui_stack",)
"""Session fixtures that start processes: their users run on one worker."""


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if any(item.iter_markers("xdist_group")):
            continue
        shared = [f for f in SHARED_SESSION_STACKS if f in getattr(item, "fixturenames", ())]
        group = shared[0] if shared else item.nodeid.split("::", 1)[0]
        item.add_marker(pytest.mark.xdist_group(group))
