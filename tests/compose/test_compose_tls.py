"""The compose stack with TLS and file secrets (issue 28): deploy/compose-tls-smoke.sh under
pytest.

The script makes the certificates (``ems certs init``) and a ``read``-scoped token (``ems token
create``) with the image, brings up PostgreSQL, the four services and the page with
docker-compose.tls.yml and docker-compose.tokens.yml on top of docker-compose.yml, and checks
that every service is healthy over HTTPS, that a client without the CA and a plain-HTTP client
get no answer, that /ready answers the read token (and 401 without one) while a write with it
is 403, that no token or password is in any container's environment, and that a short
``ems run`` through the orchestrator container finishes in the stack's own services. It needs the images and a few
minutes, so it runs only when asked for:

    EMS_COMPOSE_TESTS=1 .venv/bin/python -m pytest -q -m compose tests/compose/test_compose_tls.py

``EMS_COMPOSE_BUILD=1`` builds the images first; host ports EMS_COMPOSE_TLS_PORTS (default
18801).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "deploy" / "compose-tls-smoke.sh"
SERVICES = ("datastore", "estimator", "twin", "controller", "ui")

pytestmark = [pytest.mark.compose, pytest.mark.slow, pytest.mark.timeout(3600)]


def _engine() -> str | None:
    if shutil.which("podman") and shutil.which("podman-compose"):
        return "podman"
    if shutil.which("docker") and subprocess.run(
            ["docker", "compose", "version"], capture_output=True).returncode == 0:
        return "docker"
    return None


def test_compose_tls_file_secrets() -> None:
    if os.environ.get("EMS_COMPOSE_TESTS") != "1":
        pytest.skip("runs containers for several minutes: "
                    "EMS_COMPOSE_TESTS=1 pytest -m compose tests/compose")
    if _engine() is None:
        pytest.skip("no podman-compose and no docker compose: "
                    "apt-get install -y podman podman-compose runc debootstrap")
    cmd = [str(SCRIPT), "--ports", os.environ.get("EMS_COMPOSE_TLS_PORTS", "18801"),
           "--project", "resems-pytest-tls"]
    if os.environ.get("EMS_COMPOSE_BUILD") == "1":
        cmd.append("--build")
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=3500)
    out = proc.stdout
    print(out[-6000:])
    assert proc.returncode == 0, out[-4000:] + proc.stderr[-2000:]
    assert "all healthy" in out
    for name in SERVICES:
        # HTTPS with the CA; refused without it; no plain HTTP; /ready by the read token
        line = next(x for x in out.splitlines() if x.strip().startswith(f"{name}: /health"))
        assert f"{name}: /health 200" in line
        assert "without the CA: refused (certificate verify failed" in line
        assert "plain HTTP: no answer" in line
        assert "/ready read token 200, no token 401" in line
        environ = next(x for x in out.splitlines() if f"{name} /proc/1/environ" in x)
        assert "EMS_API_TOKEN_FILE=/run/secrets/" in environ
    assert re.search(r"POST /runs with the read token -> 403", out)
    assert "is in its environment" not in out
    # the run went through the stack's services (none started in the orchestrator container)
    assert re.search(r"stack datastore: run S0-\S+ status finished", out)
    assert out.rstrip().endswith("PASS")
