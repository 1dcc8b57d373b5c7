"""The supervisor supervised (issue 26): a keeper restarts a killed supervisor, which adopts
the running services; `ems up` takes over a stack whose supervisor and keeper died; the API
token survives all of it and is rotated only by `ems token rotate`, with a grace period.

Tiny real uvicorn services (``orch_fake_app``); the controller runs two workers, as under
`ems up`. Every wait polls with a generous timeout; nothing asserts how fast a recovery is.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path

import httpx
import psutil
import pytest
import typer
from typer.testing import CliRunner

from services.orchestrator.cli.main import register
from services.orchestrator.settings import OrchestratorSettings
from services.orchestrator.stack import processes as proc
from services.orchestrator.stack.supervisor import ROLE_KEEPER, service_masters, stack_processes
from shared.errors import Conflict
from shared.tokens import read_token_file

HERE = Path(__file__).parent
ENV = {"PYTHONPATH": os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])}
WAIT_S = 90.0
"""The longest a recovery step may take on a loaded machine before the test fails [s]."""
pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def _specs(names: tuple[str, ...] = proc.SERVICE_ORDER) -> list[proc.ServiceSpec]:
    return [proc.ServiceSpec(n, f"orch_fake_app:create_{n}", p)
            for n, p in zip(names, proc.free_ports(len(names)), strict=True)]


def _settings(data: Path, **kw: object) -> OrchestratorSettings:
    return OrchestratorSettings(data_dir=data, ready_timeout_s=60, stop_timeout_s=5, **kw)


def _wait(predicate: Callable[[], bool], what: str, timeout_s: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.1)


def _ready(url: str) -> bool:
    try:
        return httpx.get(f"{url}/ready", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def _write(url: str, token: str) -> int:
    return httpx.post(f"{url}/write", headers={"Authorization": f"Bearer {token}"},
                      timeout=10).status_code


def _cli() -> tuple[CliRunner, typer.Typer]:
    app = typer.Typer()
    register(app)
    return CliRunner(), app


def _new_supervisor(h: proc.ServiceHandles, old_pid: int) -> bool:
    h.refresh()
    return h.supervisor is not None and h.supervisor.pid != old_pid and \
        h.supervisor.alive() and h.phase == "running"


def _keeper_alive(h: proc.ServiceHandles) -> bool:
    return h.refresh().keeper is not None and h.keeper.alive()


def _restarted(h: proc.ServiceHandles, name: str, old_pid: int) -> bool:
    s = h.refresh().services[name]
    return s.pid != old_pid and s.state == "running" and _ready(s.url)


def _one_master_each(h: proc.ServiceHandles) -> dict[str, int]:
    masters = service_masters(str(h.state_file))
    assert {n: len(ps) for n, ps in masters.items()} == {n: 1 for n in h.services}, masters
    return {n: ps[0].pid for n, ps in masters.items()}


@pytest.fixture
def stack(tmp_path: Path) -> Iterator[proc.ServiceHandles]:
    handles = proc.start_services(_settings(tmp_path / "var"), specs=_specs(), extra_env=ENV)
    try:
        _wait(lambda: _keeper_alive(handles), "the keeper")
        yield handles
    finally:
        proc.stop_services(handles, timeout_s=5)
        # `ems down` stops everything: the keeper and any supervisor it started included
        assert proc.stack_orphans(handles.data_dir) == []


def test_a_killed_supervisor_is_restarted_adopts_and_restarts_a_killed_service(
        stack: proc.ServiceHandles) -> None:
    token = stack.api_token
    token_file = stack.token_file
    assert token_file is not None
    token_bytes = token_file.read_bytes()
    pids = {n: s.pid for n, s in stack.services.items()}
    assert _one_master_each(stack) == pids
    sup = stack.supervisor
    assert sup is not None
    os.kill(sup.pid, signal.SIGKILL)
    _wait(lambda: _new_supervisor(stack, sup.pid), "the keeper's new supervisor")
    # the running services were adopted, not started again: same pids, no duplicates
    assert sorted(stack.adopted) == sorted(proc.SERVICE_ORDER)
    assert _one_master_each(stack) == pids
    _wait(lambda: all(s.state == "running" for s in stack.refresh().services.values()),
          "the adopted services probed ready")
    assert {n: s.restarts for n, s in stack.services.items()} == dict.fromkeys(pids, 0)
    # the token is the same, in the same file, and still opens every service
    assert token_file.read_bytes() == token_bytes and stack.api_token == token
    assert all(_write(s.url, token) == 200 for s in stack.services.values())

    # a service killed after the recovery is restarted by the adopting supervisor
    os.kill(pids["twin"], signal.SIGKILL)
    _wait(lambda: _restarted(stack, "twin", pids["twin"]), "the twin's restart")
    twin = stack.services["twin"]
    assert twin.restarts == 1 and twin.last_exit is not None
    assert proc.describe_exit(twin.last_exit).startswith("gone")   # not its child: no code
    # so is the adopted two-worker controller, and its workers die with their master
    ctl = psutil.Process(pids["controller"])
    workers = [c for c in ctl.children() if "spawn_main" in " ".join(c.cmdline())]
    assert len(workers) == 2
    os.kill(pids["controller"], signal.SIGKILL)
    _, alive = psutil.wait_procs(workers, timeout=30)
    assert alive == []
    _wait(lambda: _restarted(stack, "controller", pids["controller"]), "the controller's restart")
    masters = _one_master_each(stack)
    assert masters["datastore"] == pids["datastore"] and masters["twin"] != pids["twin"]
    assert all(_write(s.url, token) == 200 for s in stack.services.values())
    assert token_file.read_bytes() == token_bytes

    runner, app = _cli()
    res = runner.invoke(app, ["status", "--data-dir", str(stack.data_dir)],
                        env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "supervisor: pid" in res.output and "keeper: pid" in res.output
    log = (stack.data_dir / "logs" / proc.SUPERVISOR_LOG_NAME).read_text()
    assert "took the stack over: adopted" in log and "twin: exited" in log
    keeper_log = (stack.data_dir / "logs" / "keeper.log").read_text()
    assert "the supervisor is gone" in keeper_log


def test_the_keeper_is_restarted_and_the_new_one_keeps_the_supervisor(
        stack: proc.ServiceHandles) -> None:
    keeper = stack.refresh().keeper
    assert keeper is not None
    os.kill(keeper.pid, signal.SIGKILL)
    _wait(lambda: _keeper_alive(stack) and stack.keeper.pid != keeper.pid, "a new keeper")
    new_keeper = stack.keeper
    assert new_keeper is not None and new_keeper.restarts == 1
    assert [p.pid for p in stack_processes(str(stack.state_file), ROLE_KEEPER)] == \
        [new_keeper.pid]
    # the new keeper does its job: the supervisor killed now comes back too
    assert stack.supervisor is not None
    old = stack.supervisor.pid
    pids = {n: s.pid for n, s in stack.services.items()}
    os.kill(old, signal.SIGKILL)
    _wait(lambda: _new_supervisor(stack, old), "the new keeper's supervisor")
    assert _one_master_each(stack) == pids
    # the keeper started it, and it watches that keeper rather than starting another
    _wait(lambda: _keeper_alive(stack), "the keeper in the new state")
    assert stack.keeper is not None and stack.keeper.pid == new_keeper.pid


def _kill_supervisor_and_keeper(h: proc.ServiceHandles) -> None:
    """Both at once (each would restart the other): stopped first, then killed."""
    assert h.refresh().supervisor is not None and h.keeper is not None
    both = [psutil.Process(h.supervisor.pid), psutil.Process(h.keeper.pid)]
    for p in both:
        p.suspend()
    for p in both:
        p.kill()
    psutil.wait_procs(both, timeout=10)


def test_ems_up_takes_over_a_stack_whose_supervisor_and_keeper_died(
        stack: proc.ServiceHandles) -> None:
    specs = [proc.ServiceSpec(n, s.app, s.port) for n, s in stack.services.items()]
    pids = {n: s.pid for n, s in stack.services.items()}
    token = stack.api_token
    _kill_supervisor_and_keeper(stack)
    os.kill(pids["estimator"], signal.SIGKILL)   # and one service with them
    _wait(lambda: not psutil.pid_exists(pids["estimator"])
          or psutil.Process(pids["estimator"]).status() == psutil.STATUS_ZOMBIE, "its death")
    time.sleep(1.0)   # nothing restarts it: no supervisor, no keeper
    assert not stack.refresh().supervisor_running()
    assert "estimator" not in service_masters(str(stack.state_file))
    # `ems up` does not refuse "already running": it adopts three and starts the fourth
    again = proc.start_services(_settings(stack.data_dir), specs=specs, extra_env=ENV)
    assert sorted(again.adopted) == ["controller", "datastore", "twin"]
    masters = _one_master_each(again)
    assert {n: masters[n] for n in again.adopted} == {n: pids[n] for n in again.adopted}
    assert masters["estimator"] != pids["estimator"] and again.services["estimator"].restarts == 1
    assert again.api_token == token
    assert all(_ready(s.url) and _write(s.url, token) == 200 for s in again.services.values())
    _wait(lambda: _keeper_alive(again), "a keeper for the stack taken over")
    # a second `ems up` now finds it supervised
    with pytest.raises(proc.AlreadyRunning, match="already running"):
        proc.start_services(_settings(stack.data_dir), specs=specs, extra_env=ENV)


def test_token_rotation_with_a_grace_period(stack: proc.ServiceHandles) -> None:
    runner, app = _cli()
    data = str(stack.data_dir)
    old = stack.api_token
    res = runner.invoke(app, ["token", "show", "--data-dir", data])
    assert res.exit_code == 0 and res.output.strip() == old
    grace_s = 10
    res = runner.invoke(app, ["token", "rotate", "--grace-s", str(grace_s), "--data-dir", data],
                        env={"EMS_API_TOKEN": None})
    assert res.exit_code == 0, res.output
    assert "accepted until" in res.output and old not in res.output
    new = runner.invoke(app, ["token", "show", "--data-dir", data]).output.strip()
    assert new != old and len(new) >= 32
    body = read_token_file(stack.token_file)
    (until,) = [p.valid_until_utc for p in body.previous]
    urls = [s.url for s in stack.services.values()]
    # within the grace period every service takes both (read at its next request)
    assert datetime.now(UTC) < until, "the machine took the whole grace period to get here"
    assert all(_write(u, new) == 200 and _write(u, old) == 200 for u in urls)
    assert proc.supervisor_request(stack, "status", timeout_s=30)["phase"] == "running"
    # after it, the old one is refused everywhere, and never before `until`
    for u in urls:
        _wait(lambda u=u: _write(u, old) == 401, "the old token refused", timeout_s=grace_s + 60)
        assert datetime.now(UTC) >= until
        assert _write(u, new) == 200
    # the stack's clients follow: its handles and a restart of a service use the new token
    assert stack.refresh().api_token == new
    proc.restart_service(stack, "twin", _settings(stack.data_dir))
    assert _write(stack.url("twin"), new) == 200 and _write(stack.url("twin"), old) == 401


def test_a_retired_token_given_as_ems_api_token_is_refused(tmp_path: Path) -> None:
    data = tmp_path / "var"
    spec = _specs(("datastore",))
    first = proc.start_services(_settings(data), specs=spec, extra_env=ENV)
    old = first.api_token
    proc.stop_services(first, timeout_s=5)
    runner, app = _cli()
    assert runner.invoke(app, ["token", "rotate", "--grace-s", "0", "--data-dir", str(data)],
                         env={"EMS_API_TOKEN": None}).exit_code == 0
    with pytest.raises(Conflict, match="retired"):
        proc.start_services(_settings(data, api_token=old), specs=spec, extra_env=ENV)
    assert not proc.state_file_path(data.resolve()).exists()
    # a new token of the user's own is taken, the file's is then accepted for the grace
    mine = "m" * 40
    with proc.start_services(_settings(data, api_token=mine), specs=spec, extra_env=ENV) as h:
        assert h.api_token == mine and _write(h.url("datastore"), mine) == 200


# --- under an init system: `ems up --foreground` (what the systemd unit runs) ---------------


FOREGROUND = textwrap.dedent("""
    import json, sys
    from pathlib import Path
    from services.orchestrator.stack import processes as proc
    from services.orchestrator.settings import OrchestratorSettings
    specs = [proc.ServiceSpec(*s) for s in json.loads(sys.argv[2])]
    proc.start_services(OrchestratorSettings(data_dir=Path(sys.argv[1]), ready_timeout_s=60,
                                             stop_timeout_s=5),
                        specs=specs, extra_env=json.loads(sys.argv[3]),
                        foreground={"kind": "systemd", "unit": "resems-test.service",
                                    "user": True})
""")


def _notify_socket(tmp_path: Path) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(tmp_path / "notify.sock"))
    sock.settimeout(WAIT_S)
    return sock


def _foreground(data: Path, specs: list[proc.ServiceSpec], notify: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", FOREGROUND, str(data),
         json.dumps([(s.name, s.app, s.port) for s in specs]), json.dumps(ENV)],
        env={**os.environ, **ENV, "NOTIFY_SOCKET": str(notify), "WATCHDOG_USEC": "2000000"},
        start_new_session=True)


def _messages_until(sock: socket.socket, wanted: str) -> list[str]:
    got: list[str] = []
    while not any(wanted in m for m in got):
        got.append(sock.recv(4096).decode())
    return got


def test_foreground_under_systemd_notifies_adopts_after_a_crash_and_stops_on_sigterm(
        tmp_path: Path) -> None:
    """What systemd would do with the unit, without systemd: start `ems up --foreground` with
    $NOTIFY_SOCKET, SIGKILL it (Restart=always starts it again), then `ems down` — which
    runs `systemctl stop`, here a stand-in that sends SIGTERM to the main process."""
    data = tmp_path / "var"
    specs = _specs()
    sock = _notify_socket(tmp_path)
    first = _foreground(data, specs, tmp_path / "notify.sock")
    second: subprocess.Popen | None = None
    try:
        got = _messages_until(sock, "READY=1")
        handles = proc.load_handles(data)
        assert handles is not None and handles.supervisor is not None
        assert handles.supervisor.pid == first.pid          # exec: the unit's main process
        assert handles.init == {"kind": "systemd", "unit": "resems-test.service", "user": True}
        assert handles.keeper is None and not stack_processes(str(handles.state_file),
                                                              ROLE_KEEPER)
        assert "WATCHDOG=1" in "".join(_messages_until(sock, "WATCHDOG=1") + got)
        # no service inherited what systemd tells the main process alone
        for p in service_masters(str(handles.state_file)).values():
            assert "NOTIFY_SOCKET" not in p[0].environ()
        pids = {n: s.pid for n, s in handles.services.items()}
        token = handles.api_token

        first.kill()                                        # the supervisor crashes
        first.wait()
        assert _one_master_each(handles) == pids            # KillMode=process: they live on
        second = _foreground(data, specs, tmp_path / "notify.sock")   # systemd's restart
        _messages_until(sock, "READY=1")
        again = proc.load_handles(data)
        assert again is not None and again.supervisor is not None
        assert again.supervisor.pid == second.pid
        assert sorted(again.adopted) == sorted(proc.SERVICE_ORDER) and again.api_token == token
        assert _one_master_each(again) == pids
        # a detached `ems up` leaves a systemd stack to systemctl
        with pytest.raises(proc.AlreadyRunning, match=r"systemd unit resems-test\.service"):
            proc.start_services(_settings(data), specs=specs, extra_env=ENV)

        # `ems down` -> `systemctl --user stop resems-test.service`, faked on PATH
        bin_dir = tmp_path / "bin"
        bin_dir.mkdir()
        fake = bin_dir / "systemctl"
        # systemctl stop returns once the main process has exited (here: a zombie of pytest)
        proc_dir = f"/proc/{second.pid}"
        fake.write_text(f"#!/bin/sh\necho \"$@\" > {tmp_path / 'systemctl.args'}\n"
                        f"kill -TERM {second.pid}\n"
                        f"while [ -e {proc_dir} ] && ! grep -q '^State:.Z' {proc_dir}/status;"
                        " do sleep 0.1; done\n")
        fake.chmod(0o755)
        runner, app = _cli()
        res = runner.invoke(app, ["down", "--data-dir", str(data)],
                            env={"PATH": f"{bin_dir}{os.pathsep}{os.environ['PATH']}"})
        assert res.exit_code == 0, res.output
        assert (tmp_path / "systemctl.args").read_text().split() == \
            ["--user", "stop", "resems-test.service"]
        assert second.wait(timeout=WAIT_S) == 0
        assert "datastore: terminated" in res.output
        assert proc.stack_orphans(data) == [] and proc.load_handles(data) is None
    finally:
        for popen in (first, second):
            if popen is not None and popen.poll() is None:
                popen.kill()
        for left in proc.stack_orphans(data):
            left.kill()
        sock.close()
