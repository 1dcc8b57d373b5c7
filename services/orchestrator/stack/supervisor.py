"""The supervisor of a stack (``ems up``): one small detached process that keeps the services up.

``processes.start_services`` starts it (``python -m services.orchestrator.stack.supervisor``) and
hands it a plan on stdin: the services, each one's environment, the stack's settings. The
supervisor then

* starts every service, each as a uvicorn process in its own session and process group, and
  waits until all answer ``/ready`` (a service that exits or stays unready fails the start);
* watches them: a service whose master exits (crash, ``kill -9``) has its whole process
  group killed — a multi-worker uvicorn's workers too, whatever they were doing — and is
  started again after a backoff (doubling from ``restart_backoff_s`` up to
  ``restart_backoff_max_s``, back to the start once it has run ``restart_stable_s``); each
  exit and restart is logged (``logs/supervisor.log``) and counted in the state file;
* records everything in ``<data_dir>/ems-up.json`` (mode 0600), which ``ems status`` reads;
* answers requests on a Unix socket (the abstract address in the state file; every request
  carries the stack's API token): ``status``, ``restart`` one service, ``kill`` one (fault
  injection, optionally held down), ``stop`` one, and ``shutdown`` of the whole stack;
* on SIGTERM or a ``shutdown`` request stops the keeper and the services (SIGTERM to each
  group, SIGKILL after ``stop_timeout_s``), removes the state file and exits. Started for one
  command (``ems run`` without ``ems up``) it also gets SIGTERM when that command dies.

A stack of ``ems up`` survives the supervisor's death (issue 26). The supervisor holds the
stack's supervisor lock (``locks``) while it lives; beside it runs a keeper
(``services.orchestrator.stack.keeper``) that starts a new supervisor when that lock falls free, and
the supervisor starts a new keeper when the keeper's lock does: they watch each other. A
supervisor started on a stack whose services still run (by the keeper, by ``ems up`` after
both died, by systemd after a restart) **adopts** them instead of starting duplicates: it finds
each service's master by its environment (``EMS_STACK_ID`` the stack, ``EMS_STACK_ROLE``
``service:<name>``; the master leads its process group), checks that it runs the command the
plan would start, keeps the restart counts of the state file, starts whatever is missing, and
from then on restarts an adopted service that dies like one it started itself (not being its
parent, it sees the death by the pid, without the exit code). Under systemd (``ems up
--foreground`` in a unit) there is no keeper: systemd restarts the supervisor, which reports
``READY=1`` and watchdog pings on ``$NOTIFY_SOCKET``.

Requests on the socket are checked against the stack's token file (``shared.tokens``): after
``ems token rotate`` the old token is accepted for its grace period, as by every service.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import socketserver
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import psutil

from services.orchestrator.stack import locks
from services.orchestrator.stack import processes as proc
from services.orchestrator.stack.marks import (
    ENV_STACK_ID,
    ENV_STACK_ROLE,
    EXIT_SUPERSEDED,
    ROLE_KEEPER,
    ROLE_SUPERVISOR,
    SERVICE_ROLE_PREFIX,
    _environ,
    _signal,
    group_members,
    service_masters,
    socket_address,
    stack_processes,
    stop_processes,
)
from services.orchestrator.stack.supervised_app import FACTORY, die_with_parent
from services.orchestrator.stack.systemd import SystemdNotifier
from shared.errors import EmsError, ErrorCode, NotFound, Unavailable
from shared.tokens import TokenFile

log = logging.getLogger("resems.supervisor")

POLL_S = 0.2
"""How often the supervisor looks at its services [s]."""
READY_PROBE_S = 0.5
"""Timeout of one ``/ready`` probe of a restarting service [s]."""
PORT_WAIT_S = 0.2
"""Retry interval while a dead service's port is still held [s]."""
REQUEST_MAX_BYTES = 64 * 1024
LOCK_WAIT_S = 5.0
"""How long a new supervisor or keeper waits for its role's lock before it gives up [s]:
longer than another's probe of the lock holds it, short of queueing behind a live holder."""
KEEPER_MODULE = "services.orchestrator.stack.keeper"
SUPERVISOR_MODULE = "services.orchestrator.stack.supervisor"
KEEPER_LOG_NAME = "keeper.log"

ENV_SUPERVISED_APP = "EMS_SUPERVISED_APP"


def _now_iso() -> str:
    return datetime.now(UTC).isoformat()


def describe_code(returncode: int | None) -> str:
    """``SIGKILL``, ``exit code 1``, or ``unseen`` (an adopted master: no exit code to read)."""
    if returncode is None:
        return "exit unseen: not this supervisor's child"
    return signal_name(returncode) or f"exit code {returncode}"



def signal_name(returncode: int | None) -> str | None:
    """``SIGKILL`` for a return code of -9 (Popen's convention), else None."""
    if returncode is None or returncode >= 0:
        return None
    try:
        return signal.Signals(-returncode).name
    except ValueError:
        return f"signal {-returncode}"


# --- the supervised services -----------------------------------------------------------------


@dataclass
class Child:
    """One supervised service: its spec, environment, process and history."""

    name: str
    app: str
    port: int
    url: str
    workers: int
    env: dict[str, str]
    log_file: Path
    host: str = "127.0.0.1"        # EMS_<SERVICE>_HOST, else the stack's host
    popen: subprocess.Popen[bytes] | None = None
    pid: int = 0
    create_time: float = 0.0
    state: str = "stopped"  # starting | running | backoff | held | stopped
    restarts: int = 0
    last_exit: dict[str, Any] | None = None
    started_utc: str | None = None
    up_since: float | None = None   # monotonic time it became ready
    backoff_s: float = 0.0
    next_start: float = 0.0        # monotonic time of the next start attempt
    next_probe: float = 0.0
    busy: bool = False             # a request is handling it; the watcher keeps off
    port_wait_logged: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def to_json(self) -> dict[str, Any]:
        return {"app": self.app, "port": self.port, "url": self.url, "pid": self.pid,
                "pgid": self.pid, "create_time": self.create_time,
                "log_file": str(self.log_file), "workers": self.workers, "state": self.state,
                "restarts": self.restarts, "last_exit": self.last_exit,
                "started_utc": self.started_utc}


class Supervisor:
    """Starts, watches, restarts and stops the services of one stack (see the module doc)."""

    def __init__(self, plan: dict[str, Any]) -> None:
        self.plan = plan
        self.data_dir = Path(plan["data_dir"])
        self.stack_dir = str(self.data_dir)
        self.state_file = Path(plan["state_file"])
        self.stack_id = str(self.state_file)
        self.token_file = Path(plan["token_file"])
        self.tokens = TokenFile(self.token_file)
        self.host: str = plan["host"]
        # TLS: the servers' uvicorn options, and what the probes verify them with
        self.tls_args: list[str] = list(plan.get("tls_server_args") or [])
        self.tls_client: dict[str, str] | None = plan.get("tls_client")
        self.client_tls = proc.client_tls_from_json(self.tls_client)
        s = plan["settings"]
        self.ready_timeout_s = float(s["ready_timeout_s"])
        self.stop_timeout_s = float(s["stop_timeout_s"])
        self.backoff_s = float(s["restart_backoff_s"])
        self.backoff_max_s = float(s["restart_backoff_max_s"])
        self.stable_s = float(s["restart_stable_s"])
        self.auto_restart = bool(s["auto_restart"])
        self.log_level: str = s["service_log_level"]
        self.access_log = bool(s["access_log"])
        self.children: dict[str, Child] = {
            c["name"]: Child(name=c["name"], app=c["app"], port=int(c["port"]), url=c["url"],
                             workers=int(c["workers"]), env=dict(c["env"]),
                             log_file=Path(c["log_file"]), backoff_s=self.backoff_s,
                             host=c.get("host", self.host))
            for c in plan["services"]
        }
        self.phase = "starting"
        self.error: dict[str, Any] | None = None
        self.stopping = threading.Event()
        self.shutdown_lock = threading.Lock()
        self.outcome: dict[str, str] | None = None
        self.state_lock = threading.RLock()
        self.started_utc: str = plan["started_utc"]
        self.socket_address = socket_address(self.state_file)
        self.server: socketserver.BaseServer | None = None
        self.lock = locks.RoleLock(locks.role_lock_path(self.state_file, ROLE_SUPERVISOR))
        self.keeper_lock_path = locks.role_lock_path(self.state_file, ROLE_KEEPER)
        self.keeper_enabled = bool(plan.get("keeper"))
        # the keeper that started this supervisor (not its child), else the one it starts
        self.keeper_info: dict[str, Any] | None = plan.get("keeper_process")
        self.keeper_popen: subprocess.Popen[bytes] | None = None
        self.keeper_backoff_s = self.backoff_s
        self.keeper_next_start = 0.0
        self.keeper_up_since: float | None = None
        self.keeper_restarts = 0
        self.adopted: list[str] = []
        self.notifier = SystemdNotifier.from_environment()

    # ---------------------------------------------------------------- state file

    def state(self) -> dict[str, Any]:
        me = psutil.Process()
        return {
            "version": proc.STATE_VERSION, "started_utc": self.started_utc, "host": self.host,
            "data_dir": self.stack_dir, "database_url": self.plan["database_url"],
            "token_file": str(self.token_file), "private": bool(self.plan.get("private")),
            "init": self.plan.get("init"), "phase": self.phase, "error": self.error,
            "tls_client": self.tls_client,
            "supervisor": {"pid": me.pid, "create_time": me.create_time(),
                           "socket": "@" + self.socket_address[1:],
                           "log_file": str(self.data_dir / proc.LOG_DIR_NAME /
                                           proc.SUPERVISOR_LOG_NAME),
                           "adopted": self.adopted},
            "keeper": self.keeper_info if self.keeper_enabled else None,
            "services": {n: c.to_json() for n, c in self.children.items()},
        }

    def write_state(self) -> None:
        with self.state_lock:
            body = self.state()
            tmp = self.state_file.with_suffix(".json.tmp")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "w") as fh:
                json.dump(body, fh, indent=2)
            os.replace(tmp, self.state_file)

    # ---------------------------------------------------------------- one service

    def _spawn(self, c: Child) -> None:
        cmd = self._command(c)
        env = {**c.env, ENV_SUPERVISED_APP: c.app, ENV_STACK_ID: self.stack_id,
               ENV_STACK_ROLE: SERVICE_ROLE_PREFIX + c.name}
        with open(c.log_file, "ab") as fh:
            fh.write(f"\n--- {_now_iso()} {c.app} :{c.port} ({c.workers} worker(s))\n".encode())
            fh.flush()
            c.popen = subprocess.Popen(
                cmd, env=env, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                start_new_session=True, close_fds=True,
            )
        c.pid = c.popen.pid
        try:
            c.create_time = psutil.Process(c.pid).create_time()
        except psutil.NoSuchProcess:
            c.create_time = time.time()
        c.state, c.started_utc, c.up_since = "starting", _now_iso(), None
        c.next_probe = 0.0
        log.info("%s: started pid %d on :%d", c.name, c.pid, c.port)

    def _command(self, c: Child) -> list[str]:
        """The command line that serves ``c`` (what :meth:`_spawn` runs)."""
        spec = proc.ServiceSpec(c.name, FACTORY, c.port)
        cmd = proc.uvicorn_command(spec, c.host, log_level=self.log_level,
                                   access_log=self.access_log, workers=c.workers,
                                   tls_args=self.tls_args)
        if self.plan.get("exit_with_parent"):
            # a one-command stack: the service dies with this supervisor (supervised_app.main)
            assert cmd[1:3] == ["-m", "uvicorn"]
            cmd = [cmd[0], "-m", "services.orchestrator.stack.supervised_app", str(os.getpid()),
                   *cmd[3:]]
        return cmd

    def _members(self, c: Child) -> list[psutil.Process]:
        return group_members(c.pid, self.stack_id) if c.pid else []

    def _reap(self, c: Child) -> int | None:
        return c.popen.poll() if c.popen is not None else None

    def _exit_status(self, c: Child) -> tuple[bool, int | None]:
        """(has the master exited?, its exit code when known). A master this supervisor
        started is its child (``waitpid``); an adopted one is not, and is gone when its pid
        no longer names a live process started at its start time."""
        if c.popen is not None:
            code = c.popen.poll()
            return code is not None, code
        return bool(c.pid) and proc._live(c.pid, c.create_time) is None, None

    def _alive(self, c: Child) -> bool:
        exited, _ = self._exit_status(c)
        return bool(c.pid) and not exited

    def _record_exit(self, c: Child, returncode: int | None) -> None:
        c.last_exit = {"code": returncode, "signal": signal_name(returncode),
                       "at_utc": _now_iso()}

    def _clear_group(self, c: Child) -> None:
        """Kill whatever is left of a service whose master exited (its workers)."""
        left = self._members(c)
        if left:
            log.info("%s: killing %d leftover process(es) of group %d: %s", c.name, len(left),
                     c.pid, [p.pid for p in left])
            _signal(left, signal.SIGKILL)
            psutil.wait_procs(left, timeout=5.0)

    def _stop_child(self, c: Child, timeout_s: float) -> str:
        """Stop a service's group: ``not running``, ``terminated`` or ``killed``."""
        master_alive = self._alive(c)
        outcome = stop_processes(lambda: self._members(c), timeout_s, reap=lambda: self._reap(c))
        code = None
        if c.popen is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                code = c.popen.wait(timeout=timeout_s)
        if master_alive:
            self._record_exit(c, code)
        return outcome

    def _wait_port(self, c: Child, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not proc._port_free(c.host, c.port):
            if time.monotonic() > deadline:
                return False
            time.sleep(PORT_WAIT_S)
        return True

    def _probe(self, c: Child) -> tuple[bool, str]:
        return proc.ready_at(c.url, READY_PROBE_S, tls=self.client_tls, token=self.tokens)

    # ---------------------------------------------------------------- start

    def start_all(self) -> bool:
        """Start every service; True when all are ready, else the error is in the state."""
        for c in self.children.values():
            self._spawn(c)
            self.write_state()
        pending = dict(self.children)
        why: dict[str, str] = {}
        deadline = time.monotonic() + self.ready_timeout_s
        while pending:
            if self.stopping.is_set():
                self.error = {"detail": "stopped while starting"}
                return False
            for name, c in list(pending.items()):
                code = self._reap(c)
                if code is not None:
                    self._record_exit(c, code)
                    c.state = "stopped"
                    self.error = {
                        "detail": f"{name} exited during start (exit code {code}); see "
                                  f"{c.log_file}:\n{proc.tail(c.log_file)}",
                        "service": name, "log_file": str(c.log_file)}
                    return False
                ok, why[name] = proc.ready_at(c.url, min(2.0, self.ready_timeout_s),
                                              tls=self.client_tls, token=self.tokens)
                if ok:
                    c.state, c.up_since = "running", time.monotonic()
                    del pending[name]
                    self.write_state()
            if not pending:
                break
            if time.monotonic() > deadline:
                name, c = next(iter(pending.items()))
                self.error = {
                    "detail": f"{name} was not ready after {self.ready_timeout_s:.0f} s "
                              f"({why.get(name) or 'no answer'}); see its log {c.log_file}:\n"
                              f"{proc.tail(c.log_file)}",
                    "service": name, "log_file": str(c.log_file), "not_ready": sorted(pending)}
                return False
            time.sleep(proc.READY_POLL_S)
        return True

    # ---------------------------------------------------------------- adopt

    def _old_state(self) -> dict[str, Any]:
        """The state file the dead supervisor left (restart counts, exits, holds), or {}."""
        try:
            body = json.loads(self.state_file.read_text())
        except (OSError, ValueError):
            return {}
        return body if isinstance(body, dict) else {}

    def _runs_the_plan(self, c: Child, p: psutil.Process) -> bool:
        """Whether the running master ``p`` serves what the plan asks for ``c``."""
        try:
            cmdline = p.cmdline()
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            return False
        return cmdline[1:] == self._command(c)[1:] and \
            _environ(p).get(ENV_SUPERVISED_APP) == c.app

    def adopt(self) -> bool:
        """Take over the stack's services still running; False when none runs (then the
        stack starts afresh and fails fast). What is missing is started by the watcher as
        after a crash; a master that serves something else than the plan is stopped. In a
        ``recovery`` (a keeper's restart of the supervisor) nothing is a fresh start, even when
        no service runs, and a service held down stays held: no one asked for it to start.
        """
        masters = service_masters(self.stack_id)
        if not masters and not self.plan.get("recovery"):
            return False
        old = self._old_state()
        old_services: dict[str, Any] = old["services"] if isinstance(
            old.get("services"), dict) else {}
        self.started_utc = str(old.get("started_utc") or self.started_utc)
        self.keeper_restarts = int((old.get("keeper") or {}).get("restarts", 0))
        if self.keeper_info is not None:
            self.keeper_info["restarts"] = self.keeper_restarts
        now = time.monotonic()
        for name, found in masters.items():
            if name not in self.children:
                for p in found:
                    log.warning("%s: pid %d is no service of this plan: stopping it", name, p.pid)
                    self._stop_group(p.pid)
        for name, c in self.children.items():
            before = old_services.get(name) or {}
            c.restarts = int(before.get("restarts", 0))
            c.last_exit, c.started_utc = before.get("last_exit"), before.get("started_utc")
            found = masters.get(name, [])
            # the one the state file names first, should there ever be two
            found.sort(key=lambda p: p.pid != before.get("pid"))
            for extra in found[1:]:
                log.warning("%s: a second master, pid %d: stopping it", name, extra.pid)
                self._stop_group(extra.pid)
            if found and self._runs_the_plan(c, found[0]):
                p = found[0]
                c.pid, c.create_time, c.popen = p.pid, p.create_time(), None
                c.state, c.next_probe, c.up_since = "starting", 0.0, None
                self.adopted.append(name)
                log.info("%s: adopted pid %d on :%d", name, c.pid, c.port)
                continue
            if found:
                log.warning("%s: pid %d runs another command than the plan's: replacing it",
                            name, found[0].pid)
                self._stop_group(found[0].pid)
            if self.plan.get("recovery") and before.get("state") == "held":
                c.state = "held"
                log.info("%s: held down before, stays held", name)
                continue
            c.last_exit = {"code": None, "signal": None, "at_utc": _now_iso(),
                           "detail": "not running when a supervisor took the stack over"}
            c.state, c.next_start = "backoff", now
            log.warning("%s: not running; starting it", name)
        return True

    def _stop_group(self, pgid: int) -> None:
        stop_processes(lambda: group_members(pgid, self.stack_id), self.stop_timeout_s)

    # ---------------------------------------------------------------- the keeper

    def _watch_keeper(self, now: float) -> bool:
        """Start a keeper when none runs; True when the state changed."""
        if not self.keeper_enabled or self.stopping.is_set():
            return False
        if self.keeper_popen is not None:
            code = self.keeper_popen.poll()
            if code is None:
                if self.keeper_up_since is not None and now - self.keeper_up_since >= \
                        self.stable_s:
                    self.keeper_backoff_s = self.backoff_s
                return False
            self.keeper_popen, self.keeper_up_since = None, None
            self.keeper_next_start = now + self.keeper_backoff_s
            log.warning("keeper: exited (%s); a new one in %.2f s", describe_code(code),
                        self.keeper_backoff_s)
            self.keeper_backoff_s = min(self.keeper_backoff_s * 2, self.backoff_max_s)
            return False
        if locks.held(self.keeper_lock_path):
            return False  # a keeper of its own (the one that started this supervisor)
        if now < self.keeper_next_start:
            return False
        if self.keeper_info is not None:
            log.warning("keeper: pid %s is gone; starting a new one", self.keeper_info["pid"])
        self._spawn_keeper()
        return True

    def keeper_plan(self) -> dict[str, Any]:
        """The plan a keeper starts a supervisor with: this one's, adopting what runs."""
        return {**self.plan, "adopt": True, "recovery": True, "keeper_process": None}

    def _spawn_keeper(self) -> None:
        log_file = self.data_dir / proc.LOG_DIR_NAME / KEEPER_LOG_NAME
        env = {**os.environ, ENV_STACK_ID: self.stack_id, ENV_STACK_ROLE: ROLE_KEEPER}
        with open(log_file, "ab") as fh:
            popen = subprocess.Popen(
                [sys.executable, "-m", KEEPER_MODULE], env=env, stdin=subprocess.PIPE,
                stdout=fh, stderr=subprocess.STDOUT, start_new_session=True, close_fds=True)
        send_plan(popen, self.keeper_plan())
        self.keeper_popen, self.keeper_up_since = popen, time.monotonic()
        self.keeper_restarts += self.keeper_info is not None
        self.keeper_info = {"pid": popen.pid, "create_time": _create_time(popen.pid),
                            "log_file": str(log_file), "restarts": self.keeper_restarts}
        log.info("keeper: started pid %d", popen.pid)

    def _stop_keeper(self) -> None:
        """Stop every keeper of the stack first, so none starts a supervisor again."""
        popen = self.keeper_popen
        reap = popen.poll if popen is not None else None
        outcome = stop_processes(lambda: stack_processes(self.stack_id, ROLE_KEEPER),
                                 self.stop_timeout_s, reap=reap)
        if outcome != "not running":
            log.info("keeper: %s", outcome)

    # ---------------------------------------------------------------- watch

    def watch_once(self) -> None:
        """One look at every service: notice exits, restart due ones, see restarts ready."""
        changed = False
        now = time.monotonic()
        for c in self.children.values():
            if self.stopping.is_set() or not c.lock.acquire(blocking=False):
                continue
            try:
                if c.busy:
                    continue
                changed |= self._watch_child(c, now)
            finally:
                c.lock.release()
        if changed:
            self.write_state()

    def _watch_child(self, c: Child, now: float) -> bool:
        if c.state in ("starting", "running"):
            exited, code = self._exit_status(c)
            if exited:
                self._record_exit(c, code)
                self._clear_group(c)
                if not self.auto_restart:
                    c.state = "stopped"
                    log.warning("%s: exited (%s); auto-restart is off", c.name,
                                describe_code(code))
                    return True
                c.state, c.next_start = "backoff", now + c.backoff_s
                up = "start" if c.up_since is None else f"{now - c.up_since:.0f} s up" + (
                    " since it was adopted" if c.popen is None else "")
                log.warning("%s: exited (%s) after %s; restart #%d in %.2f s", c.name,
                            describe_code(code), up, c.restarts + 1, c.backoff_s)
                c.backoff_s = min(max(c.backoff_s, self.backoff_s) * 2, self.backoff_max_s)
                return True
            if c.state == "starting" and now >= c.next_probe:
                c.next_probe = now + READY_PROBE_S
                ok, _ = self._probe(c)
                if ok:
                    c.state, c.up_since = "running", now
                    log.info("%s: ready (pid %d)", c.name, c.pid)
                    return True
            if c.state == "running" and c.up_since is not None and \
                    now - c.up_since >= self.stable_s and c.backoff_s != self.backoff_s:
                c.backoff_s = self.backoff_s  # it ran long enough: the next crash is a new one
            return False
        if c.state == "backoff" and now >= c.next_start:
            if not proc._port_free(c.host, c.port):
                self._clear_group(c)
                if not c.port_wait_logged:
                    log.warning("%s: port %d still in use; waiting", c.name, c.port)
                    c.port_wait_logged = True
                c.next_start = now + PORT_WAIT_S
                return False
            c.port_wait_logged = False
            c.restarts += 1
            self._spawn(c)
            return True
        return False

    # ---------------------------------------------------------------- requests

    def restart(self, name: str) -> dict[str, Any]:
        c = self._child(name)
        if self.stopping.is_set():
            raise Unavailable("the stack is stopping")
        with c.lock:
            c.busy = True
        try:
            outcome = self._stop_child(c, self.stop_timeout_s)
            if not self._wait_port(c, self.ready_timeout_s):
                raise proc.ServiceStartError(f"{name}: port {c.port} stays in use", service=name)
            c.restarts += 1
            c.backoff_s = self.backoff_s
            log.info("%s: restart requested (old: %s)", name, outcome)
            self._spawn(c)
            self.write_state()
            deadline = time.monotonic() + self.ready_timeout_s
            while True:
                code = self._reap(c)
                if code is not None:
                    self._record_exit(c, code)
                    c.state = "backoff" if self.auto_restart else "stopped"
                    c.next_start = time.monotonic() + c.backoff_s
                    raise proc.ServiceStartError(
                        f"{name} exited during restart (exit code {code}); see {c.log_file}:\n"
                        f"{proc.tail(c.log_file)}", service=name, log_file=str(c.log_file))
                ok, why = proc.ready_at(c.url, min(2.0, self.ready_timeout_s),
                                        tls=self.client_tls, token=self.tokens)
                if ok:
                    c.state, c.up_since = "running", time.monotonic()
                    break
                if time.monotonic() > deadline:
                    raise proc.ServiceStartError(
                        f"{name} was not ready after {self.ready_timeout_s:.0f} s ({why}); see "
                        f"{c.log_file}", service=name, log_file=str(c.log_file))
                time.sleep(proc.READY_POLL_S)
            return {"service": name, "pid": c.pid, "previous": outcome}
        finally:
            with c.lock:
                c.busy = False
            self.write_state()

    def kill(self, name: str, hold: bool) -> dict[str, Any]:
        """SIGKILL a service's whole group at once (fault injection)."""
        c = self._child(name)
        with c.lock:
            members = self._members(c)
            _signal(members, signal.SIGKILL)
            psutil.wait_procs(members, timeout=5.0)
            code = None
            if c.popen is not None:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    code = c.popen.wait(timeout=5.0)
            elif members:
                code = -signal.SIGKILL   # not its child, but it knows how it died: it killed it
            if members:
                self._record_exit(c, code)

            if hold:
                c.state = "held"
                log.warning("%s: killed on request, held down until a restart", name)
            else:
                c.state, c.next_start = "backoff", time.monotonic() + c.backoff_s
                log.warning("%s: killed on request; restart in %.1f s", name, c.backoff_s)
        self.write_state()
        return {"service": name, "killed": [p.pid for p in members]}

    def stop(self, name: str) -> dict[str, Any]:
        c = self._child(name)
        with c.lock:
            c.busy = True
        try:
            outcome = self._stop_child(c, self.stop_timeout_s)
            c.state = "held"
            log.info("%s: stopped on request (%s), held down until a restart", name, outcome)
            return {"service": name, "outcome": outcome}
        finally:
            with c.lock:
                c.busy = False
            self.write_state()

    def shutdown(self) -> dict[str, str]:
        """Stop the keeper, then every service (reverse start order), once; the main loop
        then exits."""
        self.stopping.set()
        with self.shutdown_lock:
            if self.outcome is not None:
                return self.outcome
            self.phase = "stopping"
            self.notifier.notify("STOPPING=1")
            self.write_state()   # a keeper reads it too: the stack is going, start nothing
            self._stop_keeper()
            outcome: dict[str, str] = {}
            for c in reversed(list(self.children.values())):
                with c.lock:
                    outcome[c.name] = self._stop_child(c, self.stop_timeout_s)
                    c.state = "stopped"
            for p in stack_processes(self.stack_id):  # anything a service left behind
                log.warning("stopping leftover process %d (%s)", p.pid, p.name())
            stop_processes(lambda: stack_processes(self.stack_id), self.stop_timeout_s)
            log.info("stopped: %s", outcome)
            self.outcome = outcome
            return outcome

    def _child(self, name: str) -> Child:
        try:
            return self.children[name]
        except KeyError:
            raise NotFound(f"service {name!r} is not part of this stack") from None

    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        if not self.tokens.accepts(str(req.get("token", ""))):
            return {"ok": False, "code": ErrorCode.UNAUTHORIZED.value,
                    "detail": "wrong or missing token"}
        op = req.get("op")
        try:
            if op == "status":
                body: Any = self.state()

            elif op == "restart":
                body = self.restart(str(req.get("service")))
            elif op == "kill":
                body = self.kill(str(req.get("service")), bool(req.get("hold", False)))
            elif op == "stop":
                body = self.stop(str(req.get("service")))
            elif op == "shutdown":
                body = self.shutdown()
            else:
                return {"ok": False, "code": ErrorCode.INVALID_INPUT.value,
                        "detail": f"unknown op {op!r}"}
        except EmsError as exc:
            return {"ok": False, "code": exc.code.value, "detail": str(exc.detail)}
        return {"ok": True, "result": body}

    # ---------------------------------------------------------------- main

    def serve_requests(self) -> None:
        sup = self

        class Handler(socketserver.StreamRequestHandler):
            def handle(self) -> None:
                line = self.rfile.readline(REQUEST_MAX_BYTES)
                try:
                    req = json.loads(line)
                    if not isinstance(req, dict):
                        raise ValueError("a request is a JSON object")
                    reply = sup.handle(req)
                except ValueError as exc:
                    reply = {"ok": False, "code": ErrorCode.INVALID_INPUT.value,
                             "detail": f"bad request: {exc}"}
                except Exception as exc:  # a request must never kill the supervisor
                    log.exception("request failed")
                    reply = {"ok": False, "code": ErrorCode.INTERNAL.value, "detail": repr(exc)}
                self.wfile.write(json.dumps(reply).encode() + b"\n")

        class Server(socketserver.ThreadingMixIn, socketserver.UnixStreamServer):
            daemon_threads = False  # server_close() waits until every reply is sent
            block_on_close = True

        self.server = Server(self.socket_address, Handler)
        threading.Thread(target=self.server.serve_forever, name="requests", daemon=True).start()

    def run(self) -> int:
        def on_term(signum: int, _frame: object) -> None:
            log.info("signal %s: stopping the stack", signal.Signals(signum).name)
            self.stopping.set()

        signal.signal(signal.SIGTERM, on_term)
        signal.signal(signal.SIGINT, on_term)
        parent = self.plan.get("exit_with_parent")
        if parent:
            die_with_parent(int(parent), signal.SIGTERM)
        if self.plan.get("lock", True) and not self.lock.acquire(LOCK_WAIT_S):
            log.info("another supervisor holds %s: the stack is its", self.lock.path)
            return EXIT_SUPERSEDED
        self.serve_requests()
        if self.plan.get("adopt") and self.adopt():
            # the watcher probes the adopted ones and starts the missing ones from here on
            self.phase = "running"
            log.info("took the stack over: adopted %s", ", ".join(self.adopted) or "none")
        else:
            self.write_state()
            if not self.start_all():
                log.error("start failed: %s", (self.error or {}).get("detail"))
                self.shutdown()
                self.phase = "failed"
                self.write_state()  # the starter reads the error, then removes the file
                self._close_server()
                return 1
            self.phase = "running"
            log.info("all services ready: %s", {n: c.pid for n, c in self.children.items()})
        self.write_state()
        self.notifier.notify(f"READY=1\nSTATUS=supervising {len(self.children)} services")
        while not self.stopping.wait(POLL_S):
            self.watch_once()
            if self._watch_keeper(time.monotonic()):
                self.write_state()
            self.notifier.watchdog()
        self.shutdown()  # waits for one a request started
        self.state_file.unlink(missing_ok=True)
        if self.plan.get("private"):   # a private stack's token goes with it; a data dir's stays
            self.token_file.unlink(missing_ok=True)
        self._close_server()
        return 0

    def _close_server(self) -> None:
        if self.server is not None:
            self.server.shutdown()
            self.server.server_close()


def _create_time(pid: int) -> float:
    try:
        return psutil.Process(pid).create_time()
    except psutil.NoSuchProcess:
        return time.time()


def send_plan(popen: subprocess.Popen[bytes], plan: dict[str, Any]) -> None:
    """Hand a plan to a starting supervisor or keeper on its stdin, from a thread: a plan
    larger than the pipe's buffer must not stall the caller's watch loop."""
    data = json.dumps(plan).encode()
    stdin = popen.stdin
    assert stdin is not None

    def write() -> None:
        try:
            stdin.write(data)
            stdin.close()
        except OSError as exc:  # it died before reading: its exit is seen like any other
            log.warning("pid %d did not take its plan: %s", popen.pid, exc)

    threading.Thread(target=write, name=f"plan-{popen.pid}", daemon=True).start()


def configure_logging(plan: dict[str, Any]) -> None:
    """Log lines to stderr (the log file a detached process was started with, or the
    journal), and to ``plan["log_file"]`` too when set (``ems up --foreground``)."""
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if plan.get("log_file"):
        handlers.append(logging.FileHandler(plan["log_file"]))
    logging.basicConfig(level=logging.INFO, handlers=handlers,
                        format="%(asctime)s %(levelname)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # not one line per /ready probe


def main() -> int:
    plan = json.load(sys.stdin)
    configure_logging(plan)
    log.info("supervisor %d for %s", os.getpid(), plan["data_dir"])
    return Supervisor(plan).run()



if __name__ == "__main__":
    sys.exit(main())
