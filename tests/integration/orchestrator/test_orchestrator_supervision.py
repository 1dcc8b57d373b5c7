"""Supervision under `ems up`: restarts with backoff, no orphans, `ems restart`, `ems down`.

Tiny real uvicorn services (``orch_fake_app``); the controller runs two workers, as under
`ems up`, so a SIGKILL of its master is the case that used to leave both workers serving.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import psutil
import pytest
import typer
from typer.testing import CliRunner

from services.orchestrator.cli.main import register
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack import processes as proc
from services.orchestrator.stack.supervisor import group_members

HERE = Path(__file__).parent
ENV = {"PYTHONPATH": str(HERE)}
pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]


def _specs(names: tuple[str, ...] = proc.SERVICE_ORDER) -> list[proc.ServiceSpec]:
    return [proc.ServiceSpec(n, f"orch_fake_app:create_{n}", p)
            for n, p in zip(names, proc.free_ports(len(names)), strict=True)]


def _settings(tmp_path: Path, **kw: object) -> OrchestratorSettings:
    return OrchestratorSettings(data_dir=tmp_path / "var", ready_timeout_s=30, stop_timeout_s=5,
                                **kw)


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[proc.ServiceHandles]:
    """One stack for the tests that leave it whole (each counts restarts from its own start)."""
    handles = proc.start_services(_settings(tmp_path_factory.mktemp("sup")), specs=_specs(),
                                  extra_env=ENV)
    try:
        yield handles
    finally:
        proc.stop_services(handles, timeout_s=5)
        assert proc.stack_orphans(handles.data_dir) == []


def _wait(predicate, timeout_s: float = 30.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def _serving_pid(url: str) -> int | None:
    try:
        return int(httpx.get(f"{url}/health", timeout=1).headers.get("x-pid", "0")) or None
    except httpx.HTTPError:
        return None


def _ready(url: str) -> bool:
    try:
        return httpx.get(f"{url}/ready", timeout=1).status_code == 200
    except httpx.HTTPError:
        return False


def _workers(handles: proc.ServiceHandles, name: str) -> list[psutil.Process]:
    master = handles.services[name].process()
    assert master is not None
    return [c for c in master.children() if "spawn_main" in " ".join(c.cmdline())]


def _restarted(handles: proc.ServiceHandles, name: str, old_pid: int) -> bool:
    s = handles.refresh().services[name]
    return s.pid != old_pid and s.state == "running" and _ready(s.url)


def test_a_killed_master_with_two_workers_is_restarted_and_leaves_nothing(
        stack: proc.ServiceHandles) -> None:
    ctl = stack.refresh().services["controller"]
    before = {n: s.restarts for n, s in stack.services.items()}
    assert ctl.workers == 2
    workers = _workers(stack, "controller")
    assert len(workers) == 2
    os.kill(ctl.pid, signal.SIGKILL)
    _, alive = psutil.wait_procs(workers, timeout=10)
    assert alive == []  # the workers died with their master
    _wait(lambda: _restarted(stack, "controller", ctl.pid), what="the controller's restart")
    new = stack.services["controller"]
    assert new.restarts == before["controller"] + 1 and new.last_exit is not None
    assert new.last_exit["signal"] == "SIGKILL"
    assert group_members(ctl.pid, str(stack.state_file)) == []  # nothing of the old group left
    assert len(_workers(stack, "controller")) == 2
    # the others were not touched
    assert all(stack.services[n].restarts == before[n] for n in ("datastore", "estimator", "twin"))
    # `ems status` from another shell shows the restart
    app = typer.Typer()
    register(app)
    res = CliRunner().invoke(app, ["status", "--data-dir", str(stack.data_dir)],
                             env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    row = next(line for line in res.output.splitlines() if "controller" in line)
    assert re.search(rf"\b{new.restarts}\b.*SIGKILL at", row), row
    assert "supervisor: pid" in res.output and "running" in res.output
    log = (stack.data_dir / "logs" / proc.SUPERVISOR_LOG_NAME).read_text()
    assert "controller: exited (SIGKILL)" in log and f"restart #{new.restarts}" in log


def test_workers_die_with_their_master_even_while_the_supervisor_is_stopped(
        stack: proc.ServiceHandles) -> None:
    assert stack.supervisor is not None
    sup = psutil.Process(stack.supervisor.pid)
    stack.refresh()
    workers = _workers(stack, "controller")
    old = stack.services["controller"].pid
    sup.suspend()  # no group kill by the supervisor: the workers' own PDEATHSIG must act
    try:
        os.kill(old, signal.SIGKILL)
        _, alive = psutil.wait_procs(workers, timeout=10)
        assert alive == []
        port = stack.services["controller"].port
        assert proc._port_free("127.0.0.1", port)
    finally:
        sup.resume()
    _wait(lambda: _restarted(stack, "controller", old), what="the controller's restart")


def test_repeated_crashes_back_off(tmp_path: Path) -> None:
    settings = _settings(tmp_path, restart_backoff_s=0.25, restart_backoff_max_s=0.5,
                         restart_stable_s=600)
    handles = proc.start_services(settings, specs=_specs(("datastore",)), extra_env=ENV)
    try:
        starts = []
        for _ in range(3):
            old = handles.refresh().services["datastore"].pid
            t0 = time.monotonic()
            os.kill(old, signal.SIGKILL)
            _wait(lambda o=old: handles.refresh().services["datastore"].pid != o,
                  what="a restart")
            starts.append(time.monotonic() - t0)
            _wait(lambda: _ready(handles.url("datastore")), what="ready")
        assert handles.services["datastore"].restarts == 3
        log = (handles.data_dir / "logs" / proc.SUPERVISOR_LOG_NAME).read_text()
        delays = [float(d) for d in re.findall(r"restart #\d+ in ([\d.]+) s", log)]
        assert delays == [0.25, 0.5, 0.5]  # doubling, capped
        # never sooner than the backoff (a lower bound: a loaded machine only adds to it)
        assert all(t >= d for t, d in zip(starts, delays, strict=True)), (starts, delays)
    finally:
        proc.stop_services(handles, timeout_s=5)


def test_ems_restart_one_service(stack: proc.ServiceHandles) -> None:
    app = typer.Typer()
    register(app)
    twin = stack.refresh().services["twin"]
    old, restarts = twin.pid, twin.restarts
    res = CliRunner().invoke(app, ["restart", "twin", "--data-dir", str(stack.data_dir)])
    assert res.exit_code == 0, res.output
    stack.refresh()
    assert stack.services["twin"].pid != old and stack.services["twin"].restarts == restarts + 1
    assert not psutil.pid_exists(old) or psutil.Process(old).status() == psutil.STATUS_ZOMBIE
    assert _ready(stack.url("twin"))
    res = CliRunner().invoke(app, ["restart", "nope", "--data-dir", str(stack.data_dir)])
    assert res.exit_code == 2 and "nope" in res.output


def _kill_supervisor_and_keeper(handles: proc.ServiceHandles) -> None:
    """Both at once (each would restart the other): stopped first, then killed."""
    _wait(lambda: handles.refresh().keeper is not None and handles.keeper.alive(),
          what="the keeper")
    assert handles.supervisor is not None and handles.keeper is not None
    both = [psutil.Process(handles.supervisor.pid), psutil.Process(handles.keeper.pid)]
    for p in both:
        p.suspend()
    for p in both:
        p.kill()
    psutil.wait_procs(both, timeout=10)


def test_down_stops_orphans_of_a_killed_supervisor(tmp_path: Path) -> None:
    handles = proc.start_services(_settings(tmp_path), specs=_specs(), extra_env=ENV)
    assert handles.supervisor is not None
    # issue 26: a killed supervisor alone is restarted by its keeper; this is both gone
    _kill_supervisor_and_keeper(handles)
    # a stray process of the stack that no group record knows, holding a port
    port = proc.free_ports(1)[0]
    stray = subprocess.Popen(
        [sys.executable, "-c", "import socket, time; s = socket.socket(); "
         f"s.bind(('127.0.0.1', {port})); s.listen(); time.sleep(600)"],
        env={**os.environ, proc.ENV_STACK_ID: str(handles.state_file)},
        start_new_session=True)
    _wait(lambda: not proc._port_free("127.0.0.1", port), what="the stray's port")
    # `ems up` refuses and says why
    specs = [proc.ServiceSpec("datastore", "orch_fake_app:create_datastore", port)]
    proc.load_handles(handles.data_dir).state_file.unlink()
    with pytest.raises(proc.AlreadyRunning, match=r"leftover process.*ems down"):
        proc.start_services(_settings(tmp_path), specs=specs, extra_env=ENV)
    app = typer.Typer()
    register(app)
    res = CliRunner().invoke(app, ["down", "--data-dir", str(handles.data_dir)])
    assert res.exit_code == 0, res.output
    assert "stopped leftover processes" in res.output and str(stray.pid) in res.output
    assert stray.wait(timeout=10) != 0
    assert proc.stack_orphans(handles.data_dir) == []
    for s in handles.services.values():
        assert proc._port_free("127.0.0.1", s.port)


def test_a_stack_started_for_one_command_dies_with_it(tmp_path: Path) -> None:
    data = tmp_path / "var"
    specs = [(s.name, s.app, s.port) for s in _specs()]
    code = (
        "import json, sys, time\n"
        "from pathlib import Path\n"
        "from services.orchestrator.stack import processes as proc\n"
        "from services.orchestrator.settings import OrchestratorSettings\n"
        f"specs = [proc.ServiceSpec(*s) for s in {specs!r}]\n"
        f"h = proc.start_services(OrchestratorSettings(data_dir=Path({str(data)!r}), "
        "ready_timeout_s=30), specs=specs, extra_env={'PYTHONPATH': "
        f"{str(HERE)!r}}}, exit_with_parent=True)\n"
        "print(json.dumps({n: p.port for n, p in h.services.items()}), flush=True)\n"
        "time.sleep(600)\n"
    )
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                             env={**os.environ, **ENV})
    assert child.stdout is not None
    ports = json.loads(child.stdout.readline())
    assert len(proc.stack_orphans(data)) >= 6  # supervisor, 4 masters, 2 workers
    child.kill()  # SIGKILL: no handler of the command runs
    child.wait()
    _wait(lambda: proc.stack_orphans(data) == [], timeout_s=30, what="the stack to stop")
    assert all(proc._port_free("127.0.0.1", p) for p in ports.values())
    assert not proc.state_file_path(data.resolve()).exists()


def test_a_one_command_stack_dies_with_its_killed_supervisor(tmp_path: Path) -> None:
    """A SIGKILL of the supervisor itself (a Ray node going down kills its workers' processes)
    leaves no service of a one-command stack running (issue 15: the killed node's run stack
    had kept serving as orphans)."""
    settings = OrchestratorSettings(data_dir=tmp_path, ready_timeout_s=30, stop_timeout_s=5)
    handles = proc.start_services(settings, specs=_specs(), extra_env=ENV, write_state=False)
    try:
        assert handles.supervisor is not None
        services = [p for p in proc.stack_orphans(tmp_path, handles.state_file)
                    if p.pid != handles.supervisor.pid]
        assert len(services) >= 5                 # 4 masters, the controller's 2 workers
        os.kill(handles.supervisor.pid, signal.SIGKILL)
        _wait(lambda: not any(p.is_running() and p.status() != psutil.STATUS_ZOMBIE
                              for p in services), timeout_s=30, what="the services to exit")
        assert all(proc._port_free("127.0.0.1", s.port) for s in handles.services.values())
    finally:
        proc.stop_services(handles, timeout_s=5)


def test_a_private_stack_beside_the_data_dirs_own(stack: proc.ServiceHandles) -> None:
    """`ems compare`'s kind: a datastore for one read beside `ems up`'s, neither touching the
    other's state, processes or `ems status`."""
    settings = OrchestratorSettings(data_dir=stack.data_dir, ready_timeout_s=30, stop_timeout_s=5)
    main_state = stack.state_file.read_text()
    private = proc.start_services(settings, specs=_specs(("datastore",)), extra_env=ENV,
                                  write_state=False)
    try:
        assert private.state_file != stack.state_file and private.state_file.exists()
        assert _ready(private.url("datastore"))
        assert proc.load_handles(stack.data_dir).services["datastore"].pid == \
            stack.services["datastore"].pid
        mine = {p.pid for p in proc.stack_orphans(stack.data_dir, private.state_file)}
        theirs = {p.pid for p in proc.stack_orphans(stack.data_dir)}
        assert mine and theirs and not mine & theirs
        # its own token, in its own file: the data directory's is not touched
        assert private.token_file != stack.token_file and private.api_token != stack.api_token
    finally:
        proc.stop_services(private, timeout_s=5)
    assert not private.state_file.exists()
    assert private.token_file is not None and not private.token_file.exists()
    assert proc.stack_orphans(stack.data_dir, private.state_file) == []
    assert all(p.alive() for p in stack.refresh().services.values())
    assert json.loads(stack.state_file.read_text())["services"].keys() == \
        json.loads(main_state)["services"].keys()
