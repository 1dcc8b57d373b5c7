"""The wheel carries the page and the vendored charting library (no CDN at run time)."""

from __future__ import annotations

import fnmatch
import tomllib
from pathlib import Path

from services.ui import UPLOT_VERSION

REPO = Path(__file__).resolve().parents[2]
STATIC = REPO / "services" / "ui" / "static"


def test_every_static_file_is_package_data() -> None:
    config = tomllib.loads((REPO / "pyproject.toml").read_text())
    globs = config["tool"]["setuptools"]["package-data"]["services.ui"]
    files = [p.relative_to(STATIC.parent).as_posix() for p in STATIC.rglob("*") if p.is_file()]
    assert {"static/index.html", "static/app.js", "static/vendor/uPlot.iife.min.js",
            "static/vendor/LICENSE-uPlot.txt"} <= set(files)
    missing = [f for f in files if not any(fnmatch.fnmatchcase(f, g) for g in globs)]
    assert missing == []


def test_the_page_loads_only_what_the_package_serves() -> None:
    html = (STATIC / "index.html").read_text()
    assert "http://" not in html and "https://" not in html   # no CDN
    assert f"| {UPLOT_VERSION} |" in (STATIC / "vendor" / "README.md").read_text()
    assert "MIT License" in (STATIC / "vendor" / "LICENSE-uPlot.txt").read_text()


def test_ems_up_starts_the_ui_last_and_one_command_stacks_do_not() -> None:
    from services.orchestrator.stack.processes import SERVICE_ORDER, UI_SERVICE, default_specs
    from shared.settings import DEFAULT_PORTS

    assert [s.name for s in default_specs(ui=True)] == [*SERVICE_ORDER, UI_SERVICE]
    assert UI_SERVICE not in [s.name for s in default_specs()]
    assert default_specs(ui=True)[-1].port == DEFAULT_PORTS[UI_SERVICE] == 8707
    assert default_specs(ui=True)[-1].app == "services.ui.app:create_app"
