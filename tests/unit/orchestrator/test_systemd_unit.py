"""`ems install-service` (issue 26): the systemd unit's content, its environment file, and
sd_notify. systemd does not run here; `systemd-analyze verify` checks the unit when the
machine has it (Debian's `systemd` package), else that test skips."""

from __future__ import annotations

import shlex
import shutil
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from services.orchestrator.cli.main import register
from services.orchestrator.stack.systemd import (
    ENV_FILE_NAME,
    SystemdNotifier,
    UnitSpec,
    default_unit_name,
    environment_file,
    render_unit,
    stop_command,
    unit_directory,
    unit_word,
)
from shared.errors import InvalidInput
from shared.tokens import read_token_file

SECRET = "s3cret-token-that-must-not-leak-0123456789"


def _spec(tmp_path: Path, **kw: object) -> UnitSpec:
    data = tmp_path / "var"
    base = {"unit": default_unit_name(data), "data_dir": data, "python": sys.executable,
            "working_dir": tmp_path, "env_file": data / ENV_FILE_NAME}
    return UnitSpec(**{**base, **kw})  # type: ignore[arg-type]


def _settings_of(text: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in text.splitlines():
        if line and not line.startswith(("#", "[")):
            key, _, value = line.partition("=")
            out.setdefault(key, []).append(value)
    return out


def test_the_user_unit_restarts_always_and_runs_the_foreground_supervisor(
        tmp_path: Path) -> None:
    spec = _spec(tmp_path, ready_timeout_s=120, stop_timeout_s=10, n_services=5)
    text = render_unit(spec)
    s = _settings_of(text)
    assert s["Type"] == ["notify"] and s["NotifyAccess"] == ["main"]
    assert s["Restart"] == ["always"] and s["StartLimitIntervalSec"] == ["0"]
    assert s["KillMode"] == ["process"]          # a restarted supervisor adopts the services
    assert s["WatchdogSec"] == ["60"] and s["RestartSec"] == ["2"]
    assert s["TimeoutStartSec"] == ["150"]       # 120 s ready timeout + 30 s start margin
    assert s["TimeoutStopSec"] == ["100"]        # 10 s each, 5 services + 2, + 30 s
    assert s["EnvironmentFile"] == [str(tmp_path / "var" / ENV_FILE_NAME)]
    assert s["WantedBy"] == ["default.target"] and "User" not in s
    assert s["UMask"] == ["0077"] and s["NoNewPrivileges"] == ["yes"]
    assert shlex.split(s["ExecStart"][0]) == [
        sys.executable, "-m", "services.cli", "up", "--foreground",
        "--data-dir", str(tmp_path / "var"), "--systemd-unit", spec.unit, "--systemd-user"]
    assert spec.unit.startswith("resems-") and spec.unit.endswith(".service")
    assert default_unit_name(tmp_path / "var") == default_unit_name(tmp_path / "x" / ".." / "var")


def test_a_system_unit_runs_as_a_user(tmp_path: Path) -> None:
    s = _settings_of(render_unit(_spec(tmp_path, user=False, run_as="ems")))
    assert s["User"] == ["ems"] and s["WantedBy"] == ["multi-user.target"]
    assert "--systemd-user" not in s["ExecStart"][0]
    with pytest.raises(InvalidInput, match="run-as"):
        render_unit(_spec(tmp_path, user=False))


def test_paths_are_quoted_and_specifiers_escaped(tmp_path: Path) -> None:
    data = tmp_path / "my data %h $HOME"
    text = render_unit(_spec(tmp_path, data_dir=data, env_file=data / ENV_FILE_NAME))
    s = _settings_of(text)
    # systemd reads %% as % and $$ as $: the words are the path itself
    exec_words = shlex.split(s["ExecStart"][0].replace("%%", "%").replace("$$", "$"))
    assert exec_words[exec_words.index("--data-dir") + 1] == str(data)
    assert "%%h" in s["EnvironmentFile"][0]
    assert unit_word("plain/path-1.x") == "plain/path-1.x"
    assert unit_word('a "b"\\c') == '"a \\"b\\"\\\\c"'
    with pytest.raises(InvalidInput, match="line break"):
        unit_word("two\nlines")
    with pytest.raises(InvalidInput, match="absolute"):
        render_unit(_spec(tmp_path, data_dir=Path("var")))
    with pytest.raises(InvalidInput, match=r"\.service"):
        render_unit(_spec(tmp_path, unit="resems"))


def test_the_environment_file_keeps_settings_and_never_the_token() -> None:
    text = environment_file({
        "EMS_API_TOKEN": SECRET, "EMS_DATA_DIR": "/x", "EMS_STACK_ID": "/x/ems-up.json",
        "EMS_DATABASE_URL": "postgresql+psycopg://ems:p'w$x@db/resems",
        "EMS_SOLVER": "PIQP", "EMS_PORT_OFFSET": "100", "PYTHONPATH": "/src",
        "HOME": "/root", "AWS_SECRET_ACCESS_KEY": "nope"})
    assert SECRET not in text and "nope" not in text and "EMS_DATA_DIR" not in text
    assert "EMS_STACK_ID" not in text
    lines = [ln for ln in text.splitlines() if not ln.startswith("#")]
    assert lines == [
        "EMS_DATABASE_URL=\"postgresql+psycopg://ems:p'w\\$x@db/resems\"",
        "EMS_PORT_OFFSET=100", "EMS_SOLVER=PIQP", "PYTHONPATH=/src"]
    assert environment_file({"EMS_X": "a b"}).splitlines()[1] == "EMS_X='a b'"


def test_the_unit_directories_and_the_stop_command(tmp_path: Path) -> None:
    assert unit_directory(True, {"XDG_CONFIG_HOME": str(tmp_path)}) == \
        tmp_path / "systemd" / "user"
    assert unit_directory(False, {}) == Path("/etc/systemd/system")
    assert stop_command("resems-1.service", True) == \
        ["systemctl", "--user", "stop", "resems-1.service"]
    assert stop_command("resems-1.service", False) == ["systemctl", "stop", "resems-1.service"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None,
                    reason="systemd-analyze is not installed (Debian package systemd)")
@pytest.mark.parametrize("user", [True, False])
def test_systemd_analyze_verifies_the_unit(tmp_path: Path, user: bool) -> None:
    data = tmp_path / "my var"
    data.mkdir()
    spec = _spec(tmp_path, data_dir=data, env_file=data / ENV_FILE_NAME, user=user,
                 run_as=None if user else "root", unit="resems-verify.service")
    (data / ENV_FILE_NAME).write_text(environment_file({"EMS_SOLVER": "PIQP"}))
    unit = tmp_path / spec.unit
    unit.write_text(render_unit(spec))
    res = subprocess.run(["systemd-analyze", "verify", "--man=no", str(unit)],
                         capture_output=True, text=True, timeout=120, check=False)
    # it warns (and still exits 0) about settings it cannot parse: no output is the pass
    assert res.returncode == 0 and res.stderr.strip() == "", res.stderr


def test_ems_install_service_writes_the_unit_and_a_private_environment(
        tmp_path: Path) -> None:
    app = typer.Typer()
    register(app)
    runner = CliRunner()
    data, units = tmp_path / "var", tmp_path / "units"
    env = {"EMS_API_TOKEN": SECRET, "EMS_SOLVER": "PIQP", "EMS_TOKEN_GRACE_S": "60"}
    printed = runner.invoke(app, ["install-service", "--print", "--data-dir", str(data)],
                            env=env)
    assert printed.exit_code == 0, printed.output
    assert "Restart=always" in printed.output and SECRET not in printed.output
    assert not data.exists()                          # --print writes nothing
    res = runner.invoke(app, ["install-service", "--data-dir", str(data), "--unit-dir",
                              str(units)], env=env)
    assert res.exit_code == 0, res.output
    (unit,) = units.iterdir()
    assert unit.name == default_unit_name(data) and unit.read_text() == printed.stdout
    assert "would hold: EMS_SOLVER, EMS_TOKEN_GRACE_S" in printed.stderr
    env_file = data / ENV_FILE_NAME
    assert stat.S_IMODE(env_file.stat().st_mode) == 0o600
    assert "EMS_SOLVER=PIQP" in env_file.read_text()
    assert SECRET not in env_file.read_text() and SECRET not in unit.read_text()
    assert read_token_file(data / "ems-token.json").current == SECRET   # the token's home
    assert f"systemctl --user enable --now {unit.name}" in res.output
    again = runner.invoke(app, ["install-service", "--data-dir", str(data), "--unit-dir",
                                str(units)], env=env)
    assert again.exit_code == 2 and "--force" in again.output


def test_sd_notify_sends_datagrams(tmp_path: Path) -> None:
    path = tmp_path / "n.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(str(path))
        sock.settimeout(10)
        n = SystemdNotifier.from_environment({"NOTIFY_SOCKET": str(path),
                                              "WATCHDOG_USEC": "4000000"})
        assert n.watchdog_interval_s == 2.0
        assert n.notify("READY=1\nSTATUS=x")
        assert sock.recv(100) == b"READY=1\nSTATUS=x"
        n.watchdog()
        assert sock.recv(100) == b"WATCHDOG=1"
    abstract = "@resems-test-" + tmp_path.name
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind("\0" + abstract[1:])
        sock.settimeout(10)
        assert SystemdNotifier.from_environment({"NOTIFY_SOCKET": abstract}).notify("STOPPING=1")
        assert sock.recv(100) == b"STOPPING=1"
    off = SystemdNotifier.from_environment({})
    assert not off.notify("READY=1") and off.watchdog_interval_s is None
    other = SystemdNotifier.from_environment({"WATCHDOG_USEC": "1000", "WATCHDOG_PID": "1"})
    assert other.watchdog_interval_s is None          # the watchdog is another process's
