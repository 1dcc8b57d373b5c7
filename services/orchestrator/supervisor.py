"""The supervisor of a stack (``ems up``): one small detached process that keeps the services up.

``processes.start_services`` starts it (``python -m services.orchestrator.supervisor``) and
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
* on SIGTERM or a ``shutdown`` request stops the services (SIGTERM to each group, SIGKILL
  after ``stop_timeout_s``), removes the state file and exits. Started for one command
  (``ems run`` without ``ems up``) it also gets SIGTERM when that command dies.
"""

from __future__ import annotations

import contextlib
import hmac
import json
import logging
import os
import signal
import socket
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

from services.orchestrator import processes as proc
from services.orchestrator.supervised_app import FACTORY, die_with_parent
from shared.errors import EmsError, ErrorCode, NotFound, Unavailable, error_from_code

log = logging.getLogger("resems.supervisor")

POLL_S = 0.2
"""How often the supervisor looks at its services [s]."""
READY_PROBE_S = 0.5
"""Timeout of one ``/ready`` probe of a restarting service [s]."""
PORT_WAIT_S = 0.2
"""Retry interval while a dead service's port is still held [s]."""
REQUEST_MAX_BYTES = 64 * 1024

ENV_SUPERVISED_APP = "EMS_SUPERVISED_APP"
ENV_STACK_ID = "EMS_STACK_ID"


def _now_iso() -> str:
    return datetime.now(UTC).isoformat()


def signal_name(returncode: int | None) -> str | None:
    """``SIGKILL`` for a return code of -9 (Popen's convention), else None."""
    if returncode is None or returncode >= 0:
        return None
    try:
        return signal.Signals(-returncode).name
    except ValueError:
        return f"signal {-returncode}"


# --- process groups --------------------------------------------------------------------------


def _marked(p: psutil.Process, stack_id: str) -> bool:
    try:
        return p.environ().get(ENV_STACK_ID) == stack_id
    except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess, OSError):
        return False


def group_members(pgid: int, stack_id: str) -> list[psutil.Process]:
    """Live (non-zombie) processes of process group ``pgid`` that belong to the stack.

    The marker check keeps a reused group id of some other program out of reach.
    """
    out = []
    for p in psutil.process_iter(["status"]):
        if p.pid == os.getpid() or p.info["status"] == psutil.STATUS_ZOMBIE:
            continue
        try:
            if os.getpgid(p.pid) != pgid:
                continue
        except (ProcessLookupError, PermissionError):
            continue
        if _marked(p, stack_id):
            out.append(p)
    return out


def stack_processes(stack_id: str) -> list[psutil.Process]:
    """Every live process whose environment marks it as part of the stack ``stack_id``."""
    out = []
    for p in psutil.process_iter(["status"]):
        if p.pid == os.getpid() or p.info["status"] == psutil.STATUS_ZOMBIE:
            continue
        if _marked(p, stack_id):
            out.append(p)
    return out


def _signal(procs: list[psutil.Process], sig: int) -> None:
    for p in procs:
        with contextlib.suppress(psutil.NoSuchProcess, psutil.AccessDenied):
            p.send_signal(sig)


def stop_processes(find: Any, timeout_s: float, reap: Any = None) -> str:
    """SIGTERM what ``find()`` returns, SIGKILL what is left after ``timeout_s``.

    Returns ``"not running"``, ``"terminated"`` or ``"killed"``.
    """
    members = find()
    if not members:
        return "not running"
    _signal(members, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if reap is not None:
            reap()
        if not find():
            return "terminated"
        time.sleep(0.05)
    kill_deadline = time.monotonic() + timeout_s
    while (left := find()) and time.monotonic() < kill_deadline:
        _signal(left, signal.SIGKILL)
        if reap is not None:
            reap()
        time.sleep(0.05)
    return "killed"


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
        self.token: str = plan["api_token"]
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

    # ---------------------------------------------------------------- state file

    def state(self) -> dict[str, Any]:
        me = psutil.Process()
        return {
            "version": proc.STATE_VERSION, "started_utc": self.started_utc, "host": self.host,
            "data_dir": self.stack_dir, "database_url": self.plan["database_url"],
            "api_token": self.token, "phase": self.phase, "error": self.error,
            "tls_client": self.tls_client,
            "supervisor": {"pid": me.pid, "create_time": me.create_time(),
                           "socket": "@" + self.socket_address[1:],
                           "log_file": str(self.data_dir / proc.LOG_DIR_NAME /
                                           proc.SUPERVISOR_LOG_NAME)},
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
        spec = proc.ServiceSpec(c.name, FACTORY, c.port)
        cmd = proc.uvicorn_command(spec, c.host, log_level=self.log_level,
                                   access_log=self.access_log, workers=c.workers,
                                   tls_args=self.tls_args)
        if self.plan.get("exit_with_parent"):
            # a one-command stack: the service dies with this supervisor (supervised_app.main)
            assert cmd[1:3] == ["-m", "uvicorn"]
            cmd = [cmd[0], "-m", "services.orchestrator.supervised_app", str(os.getpid()),
                   *cmd[3:]]
        env = {**c.env, ENV_SUPERVISED_APP: c.app, ENV_STACK_ID: self.stack_id}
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

    def _members(self, c: Child) -> list[psutil.Process]:
        return group_members(c.pid, self.stack_id) if c.pid else []

    def _reap(self, c: Child) -> int | None:
        return c.popen.poll() if c.popen is not None else None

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
        master_alive = c.popen is not None and c.popen.poll() is None
        outcome = stop_processes(lambda: self._members(c), timeout_s, reap=lambda: self._reap(c))
        if c.popen is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                c.popen.wait(timeout=timeout_s)
            if master_alive:
                self._record_exit(c, c.popen.returncode)
        return outcome

    def _wait_port(self, c: Child, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while not proc._port_free(c.host, c.port):
            if time.monotonic() > deadline:
                return False
            time.sleep(PORT_WAIT_S)
        return True

    def _probe(self, c: Child) -> tuple[bool, str]:
        return proc.ready_at(c.url, READY_PROBE_S, tls=self.client_tls)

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
                                              tls=self.client_tls)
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
            code = self._reap(c)
            if code is not None:
                self._record_exit(c, code)
                self._clear_group(c)
                if not self.auto_restart:
                    c.state = "stopped"
                    log.warning("%s: exited (%s); auto-restart is off", c.name,
                                signal_name(code) or f"exit code {code}")
                    return True
                c.state, c.next_start = "backoff", now + c.backoff_s
                log.warning("%s: exited (%s) after %s; restart #%d in %.2f s", c.name,
                            signal_name(code) or f"exit code {code}",
                            "start" if c.up_since is None else f"{now - c.up_since:.0f} s up",
                            c.restarts + 1, c.backoff_s)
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
                                        tls=self.client_tls)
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
        """Stop every service (reverse start order), once; the main loop then exits."""
        self.stopping.set()
        with self.shutdown_lock:
            if self.outcome is not None:
                return self.outcome
            self.phase = "stopping"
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
        if not hmac.compare_digest(str(req.get("token", "")), self.token):
            return {"ok": False, "code": ErrorCode.UNAUTHORIZED.value,
                    "detail": "wrong or missing token"}
        op = req.get("op")
        try:
            if op == "status":
                body: Any = {k: v for k, v in self.state().items() if k != "api_token"}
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
        self.serve_requests()
        self.write_state()
        if not self.start_all():
            log.error("start failed: %s", (self.error or {}).get("detail"))
            self.shutdown()
            self.phase = "failed"
            self.write_state()  # the starter reads the error, then removes the file
            self._close_server()
            return 1
        self.phase = "running"
        self.write_state()
        log.info("all services ready: %s", {n: c.pid for n, c in self.children.items()})
        while not self.stopping.wait(POLL_S):
            self.watch_once()
        self.shutdown()  # waits for one a request started
        self.state_file.unlink(missing_ok=True)
        self._close_server()
        return 0

    def _close_server(self) -> None:
        if self.server is not None:
            self.server.shutdown()
            self.server.server_close()


def socket_address(state_file: Path) -> str:
    """The supervisor's abstract Unix socket address for a stack's state file (Linux)."""
    import hashlib

    digest = hashlib.sha256(str(state_file.resolve()).encode()).hexdigest()[:32]
    return f"\0resems-supervisor-{digest}"


def request(address: str, body: dict[str, Any], timeout_s: float) -> dict[str, Any]:
    """One request to a supervisor; the reply's ``result``, or the error it answered."""
    addr = "\0" + address[1:] if address.startswith("@") else address
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as sock:
        sock.settimeout(timeout_s)
        try:
            sock.connect(addr)
        except OSError as exc:
            raise Unavailable(f"the supervisor does not answer ({exc})") from exc
        sock.sendall(json.dumps(body).encode() + b"\n")
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            buf += chunk
    try:
        reply = json.loads(buf)
    except ValueError as exc:
        raise Unavailable(f"the supervisor's answer is not JSON: {buf[:200]!r}") from exc
    if not reply.get("ok"):
        raise error_from_code(str(reply.get("code")), str(reply.get("detail")))
    result: dict[str, Any] = reply["result"]
    return result


def main() -> int:
    plan = json.load(sys.stdin)
    data_dir = Path(plan["data_dir"])
    logging.basicConfig(level=logging.INFO, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(message)s")
    logging.getLogger("httpx").setLevel(logging.WARNING)  # not one line per /ready probe
    log.info("supervisor %d for %s", os.getpid(), data_dir)
    return Supervisor(plan).run()


if __name__ == "__main__":
    sys.exit(main())
