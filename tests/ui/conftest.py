"""One seeded stack (every service and the ui as processes) for the ui's API and browser tests."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from ui_stack import UiStack, seeded_stack  # isort: skip


@pytest.fixture(scope="session")
def ui_stack(tmp_path_factory: pytest.TempPathFactory, with_datasets) -> Iterator[UiStack]:
    with seeded_stack(with_datasets(tmp_path_factory.mktemp("ui-stack"))) as stack:
        yield stack
