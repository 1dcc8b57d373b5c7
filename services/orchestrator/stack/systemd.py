"""``ems up`` under systemd (issue 26): the unit ``ems install-service`` writes, and sd_notify.

The unit runs ``ems up --foreground``: the supervisor in the unit's main process (it replaces
the ``ems`` process by ``exec``), reporting ``READY=1`` once every service is ready
(``Type=notify``) and pinging the watchdog, so systemd restarts it when it dies *or hangs*
(``Restart=always``, ``WatchdogSec=``). ``KillMode=process``: when the supervisor dies systemd
leaves the services running, and the restarted supervisor adopts them — a run in progress
keeps its twin simulation, which lives in the twin's memory. On ``systemctl stop`` the
supervisor itself (SIGTERM) stops the services, then exits; ``TimeoutStopSec=`` leaves it
time for every one's grace period. ``ems down`` on such a stack calls ``systemctl stop``
(with ``Restart=always`` a supervisor that just exits would be started again).

The settings go into an environment file beside the state (mode 0600: a database URL may
hold a password; a unit file is world-readable and ``systemctl show`` prints its
``Environment=`` to anyone); the API token stays in the token file, out of both.
"""

from __future__ import annotations

import hashlib
import logging
import math
import os
import re
import socket
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from shared.errors import InvalidInput

log = logging.getLogger("resems.systemd")

UNIT_PREFIX = "resems-"
ENV_FILE_NAME = "ems-service.env"
RESTART_SEC_S = 2
"""Pause before systemd starts a dead supervisor again [s] (no tight loop on a crash)."""
WATCHDOG_SEC_S = 60
"""A supervisor that has not pinged for this long is killed and restarted [s]: far longer
than one watch round (a few probes of 0.5 s), so a slow machine is no hang."""
START_MARGIN_S = 30
"""Added to the stack's ready timeout for ``TimeoutStartSec`` [s] (interpreter start-up)."""
ENV_PASSED = ("PYTHONPATH",)
"""Variables beside the ``EMS_*`` ones the unit's environment file keeps from the shell
(a source checkout runs with its ``PYTHONPATH``)."""
ENV_KEPT_OUT = ("EMS_API_TOKEN", "EMS_API_TOKEN_FILE", "EMS_DATA_DIR", "EMS_STACK_ID",
                "EMS_STACK_ROLE", "EMS_SUPERVISED_APP")
"""Never in the environment file: the token is the token file's (``ems install-service``
writes a given one there), the data directory is on the command line, and the markers of a
stack's processes are the supervisor's to set."""
NOTIFY_VARIABLES = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")
"""What systemd tells its main process only; a service inherits none of them."""
_BARE = re.compile(r"[A-Za-z0-9_./:=@+,-]+")


def default_unit_name(data_dir: Path) -> str:
    """``resems-<8 hex of the data directory's path>.service``: one unit per data directory."""
    digest = hashlib.sha256(str(data_dir.resolve()).encode()).hexdigest()[:8]
    return f"{UNIT_PREFIX}{digest}.service"


def unit_directory(user: bool, environ: Mapping[str, str] | None = None) -> Path:
    """Where systemd looks for a user's units (``$XDG_CONFIG_HOME/systemd/user``) or the
    administrator's (``/etc/systemd/system``)."""
    environ = os.environ if environ is None else environ
    if not user:
        return Path("/etc/systemd/system")
    base = environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "systemd" / "user"


def _no_newline(value: str, what: str) -> str:
    if "\n" in value or "\r" in value:
        raise InvalidInput(f"{what} holds a line break: {value!r}")
    return value


def unit_word(arg: str) -> str:
    """One argument of an ``Exec*=`` line: ``%`` and ``$`` literal, quoted when it must be."""
    text = _no_newline(arg, "an argument").replace("%", "%%").replace("$", "$$")
    if _BARE.fullmatch(text):
        return text
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def unit_path(path: Path) -> str:
    """A path setting's value (``WorkingDirectory=``): literal, ``%`` doubled."""
    return _no_newline(str(path), "a path").replace("%", "%%")


def env_file_value(value: str) -> str:
    """A value of an environment file, read literally by systemd (single quotes; double
    quotes with backslash escapes when it holds a single quote)."""
    _no_newline(value, "a setting")
    if _BARE.fullmatch(value):
        return value
    if "'" not in value:
        return f"'{value}'"
    return '"' + re.sub(r'(["\\$`])', r"\\\1", value) + '"'


def environment_file(environ: Mapping[str, str]) -> str:
    """The environment file of a unit: the shell's ``EMS_*`` settings (minus the token and the
    data directory) and ``PYTHONPATH``, sorted."""
    keep = {k: v for k, v in environ.items()
            if (k.startswith("EMS_") or k in ENV_PASSED) and k not in ENV_KEPT_OUT}
    lines = ["# resEMS settings for its systemd unit, written by `ems install-service`"]
    lines += [f"{k}={env_file_value(v)}" for k, v in sorted(keep.items())]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class UnitSpec:
    """What a unit needs to know: where, with which interpreter, as whom, how long."""

    unit: str
    data_dir: Path
    python: str
    working_dir: Path
    env_file: Path
    user: bool = True
    run_as: str | None = None
    ready_timeout_s: float = 120.0
    stop_timeout_s: float = 10.0
    n_services: int = 5
    extra_args: tuple[str, ...] = field(default=())

    def exec_start(self) -> list[str]:
        cmd = [self.python, "-m", "services.cli", "up", "--foreground",
               "--data-dir", str(self.data_dir), "--systemd-unit", self.unit]
        if self.user:
            cmd.append("--systemd-user")
        return [*cmd, *self.extra_args]


def render_unit(spec: UnitSpec) -> str:
    """The unit file's text (``systemd.service(5)``); comments say why each choice."""
    if not spec.unit.endswith(".service") or "/" in spec.unit:
        raise InvalidInput(f"a unit name ends in .service and has no '/': {spec.unit!r}")
    for p in (spec.data_dir, spec.working_dir, spec.env_file, Path(spec.python)):
        if not p.is_absolute():
            raise InvalidInput(f"the unit needs absolute paths, not {p}")
    start_s = math.ceil(spec.ready_timeout_s + START_MARGIN_S)
    # every service's grace period one after the other, the leftovers' sweep, a margin
    stop_s = math.ceil(spec.stop_timeout_s * (spec.n_services + 2) + START_MARGIN_S)
    lines = [
        f"# resEMS services of {unit_path(spec.data_dir)}, written by `ems install-service`.",
        "[Unit]",
        f"Description=resEMS services ({unit_path(spec.data_dir)})",
        "Wants=network-online.target",
        "After=network-online.target" + ("" if spec.user else " postgresql.service"),
        "# never give up restarting (the building's EMS): RestartSec paces the attempts",
        "StartLimitIntervalSec=0",
        "",
        "[Service]",
        "# the supervisor reports READY=1 once every service answers /ready",
        "Type=notify",
        "NotifyAccess=main",
        "ExecStart=" + " ".join(unit_word(a) for a in spec.exec_start()),
        "Restart=always",
        f"RestartSec={RESTART_SEC_S}",
        f"WatchdogSec={WATCHDOG_SEC_S}",
        "# a dead supervisor's services keep running; the restarted one adopts them",
        "KillMode=process",
        f"TimeoutStartSec={start_s}",
        f"TimeoutStopSec={stop_s}",
        f"EnvironmentFile={unit_path(spec.env_file)}",
        "Environment=PYTHONUNBUFFERED=1",
        f"WorkingDirectory={unit_path(spec.working_dir)}",
        "UMask=0077",
        "NoNewPrivileges=yes",
    ]
    if not spec.user:
        if not spec.run_as:
            raise InvalidInput("a system unit needs the user it runs as (--run-as)")
        lines.append(f"User={_no_newline(spec.run_as, 'a user name')}")
    lines += ["", "[Install]",
              f"WantedBy={'default.target' if spec.user else 'multi-user.target'}", ""]
    return "\n".join(lines)


def enable_hint(unit: str, user: bool, unit_file: Path) -> list[str]:
    """The commands that load, enable and start the unit."""
    ctl = "systemctl --user" if user else "sudo systemctl"
    out = [f"{ctl} daemon-reload", f"{ctl} enable --now {unit}", f"{ctl} status {unit}"]
    if user:
        out.append("loginctl enable-linger \"$USER\"   # start at boot, without a login")
    out.append(f"# remove: {ctl} disable --now {unit} && rm {unit_file}")
    return out


def stop_command(unit: str, user: bool) -> list[str]:
    """What ``ems down`` runs for a stack under systemd."""
    return ["systemctl", *(["--user"] if user else []), "stop", unit]


# --- sd_notify -----------------------------------------------------------------------------


@dataclass
class SystemdNotifier:
    """``sd_notify(3)``: one datagram per state to ``$NOTIFY_SOCKET``; nothing without it.

    Written here, not taken from a library: the protocol is a single ``sendto`` on a Unix
    datagram socket, and the Python bindings (``systemd-python``) build against libsystemd's
    headers, which a plain ``pip install`` does not have.
    """

    address: str | None
    watchdog_interval_s: float | None = None
    _last_ping: float = 0.0

    @classmethod
    def from_environment(cls, environ: Mapping[str, str] | None = None) -> SystemdNotifier:
        environ = os.environ if environ is None else environ
        usec = environ.get("WATCHDOG_USEC", "")
        pid = environ.get("WATCHDOG_PID")
        interval = None
        if usec.isdigit() and int(usec) > 0 and pid in (None, "", str(os.getpid())):
            interval = int(usec) / 1e6 / 2   # ping twice per period, as sd_watchdog_enabled says
        return cls(environ.get("NOTIFY_SOCKET") or None, interval)

    def notify(self, message: str) -> bool:
        if not self.address:
            return False
        addr = "\0" + self.address[1:] if self.address.startswith("@") else self.address
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
            try:
                sock.sendto(message.encode(), addr)
            except OSError as exc:
                log.warning("sd_notify to %s failed: %s", self.address, exc)
                return False
        return True

    def watchdog(self) -> None:
        """``WATCHDOG=1`` when half the watchdog period has passed since the last one."""
        if self.watchdog_interval_s is None:
            return
        now = time.monotonic()
        if now - self._last_ping >= self.watchdog_interval_s:
            self.notify("WATCHDOG=1")
            self._last_ping = now
