"""The compose stack built and run for real (issue 14): deploy/compose-smoke.sh under pytest.

The script brings up PostgreSQL and the four services with podman-compose (or docker
compose), waits for their health checks, runs ``ems study --quick`` in the stack, kills one
service container with SIGKILL mid-run and checks that its restart policy brings it back, that
every run has every step once, and that the tables equal docs/study-quick to every printed
digit. It takes 10-20 minutes, so it runs only when asked for:

    EMS_COMPOSE_TESTS=1 .venv/bin/python -m pytest -q -m compose tests/compose

It uses the images that exist (deploy/base-images.sh, deploy/build-image.sh); with
``EMS_COMPOSE_BUILD=1`` it builds them first. Host ports: EMS_COMPOSE_PORTS (default 18701);
EMS_COMPOSE_REFERENCE: another report directory to equal (default docs/study-quick).
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "deploy" / "compose-smoke.sh"

pytestmark = [pytest.mark.compose, pytest.mark.slow, pytest.mark.timeout(3600)]


def _engine() -> str | None:
    if shutil.which("podman") and shutil.which("podman-compose"):
        return "podman"
    if shutil.which("docker") and subprocess.run(
            ["docker", "compose", "version"], capture_output=True).returncode == 0:
        return "docker"
    return None


def test_compose_smoke(tmp_path: Path) -> None:
    if os.environ.get("EMS_COMPOSE_TESTS") != "1":
        pytest.skip("builds and runs containers for 10-20 minutes: "
                    "EMS_COMPOSE_TESTS=1 pytest -m compose tests/compose")
    if _engine() is None:
        pytest.skip("no podman-compose and no docker compose: "
                    "apt-get install -y podman podman-compose runc debootstrap")
    cmd = [str(SCRIPT), "--out", str(tmp_path / "report"),
           "--ports", os.environ.get("EMS_COMPOSE_PORTS", "18701"),
           "--project", "resems-pytest"]
    if os.environ.get("EMS_COMPOSE_REFERENCE"):
        cmd += ["--reference", os.environ["EMS_COMPOSE_REFERENCE"]]
    if os.environ.get("EMS_COMPOSE_BUILD") == "1":
        cmd.append("--build")
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=3500)
    print(proc.stdout[-6000:])
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
    # the script's own checks, visible in its output
    assert "all healthy" in proc.stdout
    assert "restart policy" in proc.stdout and "healthy again" in proc.stdout
    assert '"ok": false' not in proc.stdout and '"ok": true' in proc.stdout
    assert "tables identical to the reference" in proc.stdout
    assert proc.stdout.rstrip().endswith("PASS")
    assert (tmp_path / "report" / "summary.csv").is_file()
