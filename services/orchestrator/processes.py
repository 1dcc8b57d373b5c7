"""Running the services as local processes (DESIGN §8): ``ems up``, ``ems status``, ``ems down``.

Each service runs as its own uvicorn process (``services.<name>.app:create_app``, a factory)
on loopback, in its own session so it outlives the shell command that started it. Settings
reach it only through the ``EMS_*`` variables of ``shared.settings``; the token is generated
per start. A state file ``<data_dir>/ems-up.json`` (mode 0600: it holds the token) records
pids, ports, URLs and log files, so another shell can ask for the status or stop them.

Python API for tests and ``ems study``::

    handles = start_services(OrchestratorSettings(data_dir=tmp))
    try:
        ...  # handles.url("twin"), handles.api_token, handles.client_urls()
    finally:
        stop_services(handles)
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import secrets
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import psutil

from services.orchestrator.settings import OrchestratorSettings
from shared.clients.base import ServiceClient
from shared.errors import Conflict, EmsError, InvalidInput, NotFound, Unavailable
from shared.settings import DEFAULT_PORTS, ClientUrls

SERVICE_ORDER = ("datastore", "estimator", "twin", "controller")
"""The services ``ems up`` starts, in dependency order (each one's dependencies come first)."""

STATE_FILE_NAME = "ems-up.json"
LOCK_FILE_NAME = "ems-up.lock"
LOG_DIR_NAME = "logs"
SQLITE_FILE_NAME = "resems.db"  # the datastore's own default (services.datastore.settings)
STATE_VERSION = 1
READY_POLL_S = 0.2
LOG_TAIL_LINES = 20
TOKEN_BYTES = 32

# The EMS_* variable of each setting ems up hands to the services (names of shared.settings).
ENV_API_TOKEN = "EMS_API_TOKEN"
ENV_DATA_DIR = "EMS_DATA_DIR"
ENV_BUILDING_FILE = "EMS_BUILDING_FILE"
ENV_DATABASE_URL = "EMS_DATABASE_URL"
ENV_PREFIX = "EMS_"


def url_env_name(service: str) -> str:
    """``EMS_TWIN_URL`` for ``twin``: the ClientUrls field naming where a service is."""
    return f"{ENV_PREFIX}{service.upper()}_URL"


@dataclass(frozen=True)
class ServiceSpec:
    """One service to run: its name, the app factory (``module:function``) and its port."""

    name: str
    app: str
    port: int

    @classmethod
    def default(cls, name: str, port: int | None = None) -> ServiceSpec:
        if name not in DEFAULT_PORTS:
            raise InvalidInput(f"unknown service {name!r}; known: {', '.join(SERVICE_ORDER)}")
        return cls(name, app_factory(name), DEFAULT_PORTS[name] if port is None else port)


def app_factory(name: str) -> str:
    """The uvicorn factory import string of a service."""
    return f"services.{name}.app:create_app"


def default_specs() -> list[ServiceSpec]:
    return [ServiceSpec.default(name) for name in SERVICE_ORDER]


@dataclass
class ServiceProcess:
    """A started service: where it listens, its process and its log."""

    name: str
    app: str
    port: int
    url: str
    pid: int
    create_time: float
    log_file: Path
    popen: subprocess.Popen[bytes] | None = field(default=None, repr=False, compare=False)

    def process(self) -> psutil.Process | None:
        """The live process, or None when it is gone (or its pid now belongs to another)."""
        try:
            proc = psutil.Process(self.pid)
            if abs(proc.create_time() - self.create_time) > 1.0:
                return None
            if proc.status() == psutil.STATUS_ZOMBIE:
                return None
            return proc
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            return None

    def alive(self) -> bool:
        return self.process() is not None

    def to_json(self) -> dict[str, Any]:
        return {"app": self.app, "port": self.port, "url": self.url, "pid": self.pid,
                "create_time": self.create_time, "log_file": str(self.log_file)}


@dataclass
class ServiceHandles:
    """The running stack: one :class:`ServiceProcess` per service, the token, the store."""

    services: dict[str, ServiceProcess]
    api_token: str
    data_dir: Path
    database_url: str
    host: str
    state_file: Path | None
    started_utc: str

    def url(self, name: str) -> str:
        try:
            return self.services[name].url
        except KeyError:
            raise NotFound(f"service {name!r} is not part of this stack") from None

    def client_urls(self) -> ClientUrls:
        """Where each service is, as the settings object clients are built from."""
        known = {f"{n}_url": p.url for n, p in self.services.items()
                 if f"{n}_url" in ClientUrls.model_fields}
        return ClientUrls(**known)

    def environment(self) -> dict[str, str]:
        """The ``EMS_*`` variables a client of this stack (``ems study``) needs."""
        return client_environment(api_token=self.api_token, data_dir=self.data_dir,
                                  urls={n: p.url for n, p in self.services.items()})

    def to_json(self) -> dict[str, Any]:
        return {
            "version": STATE_VERSION, "started_utc": self.started_utc, "host": self.host,
            "data_dir": str(self.data_dir), "database_url": self.database_url,
            "api_token": self.api_token,
            "services": {n: p.to_json() for n, p in self.services.items()},
        }

    @classmethod
    def from_json(cls, body: Mapping[str, Any], state_file: Path | None) -> ServiceHandles:
        if body.get("version") != STATE_VERSION:
            raise InvalidInput(f"state file {state_file} has version {body.get('version')!r}, "
                               f"expected {STATE_VERSION}")
        services = {
            name: ServiceProcess(name=name, app=s["app"], port=int(s["port"]), url=s["url"],
                                 pid=int(s["pid"]), create_time=float(s["create_time"]),
                                 log_file=Path(s["log_file"]))
            for name, s in body["services"].items()
        }
        return cls(services=services, api_token=body["api_token"],
                   data_dir=Path(body["data_dir"]), database_url=body["database_url"],
                   host=body["host"], state_file=state_file, started_utc=body["started_utc"])

    def __enter__(self) -> ServiceHandles:
        return self

    def __exit__(self, *exc: object) -> None:
        stop_services(self)


class ServiceStartError(Unavailable):
    """A service did not come up; ``log_file`` says where to look."""


class AlreadyRunning(Conflict):
    """``ems up`` found a running stack for the same data directory."""


# --- configuration → environment --------------------------------------------------------


def default_database_url(data_dir: Path) -> str:
    return f"sqlite:///{(data_dir / SQLITE_FILE_NAME).resolve()}"


def client_environment(
    *, api_token: str, data_dir: Path | str, urls: Mapping[str, str]
) -> dict[str, str]:
    """The ``EMS_*`` variables of a client of the stack (the orchestrator in compose)."""
    env = {ENV_API_TOKEN: api_token, ENV_DATA_DIR: str(data_dir)}
    env.update({url_env_name(n): u for n, u in urls.items()})
    return env


def service_environment(
    name: str,
    *,
    api_token: str,
    data_dir: Path | str,
    urls: Mapping[str, str],
    database_url: str,
    building_file: Path | str | None = None,
) -> dict[str, str]:
    """The ``EMS_*`` variables service ``name`` is started with (``ems up`` and compose agree).

    Every service gets the token, the data directory and the URLs of all services; only the
    datastore gets the database URL (nobody else needs its credentials).
    """
    env = client_environment(api_token=api_token, data_dir=data_dir, urls=urls)
    if name == "datastore":
        env[ENV_DATABASE_URL] = database_url
    if building_file is not None:
        env[ENV_BUILDING_FILE] = str(building_file)
    return env


def _child_environment(settings_env: Mapping[str, str], extra: Mapping[str, str]) -> dict[str, str]:
    # A child inherits the shell's environment (PATH, the virtualenv, and any EMS_* setting a
    # user exported to configure a service, e.g. a solver choice); the stack's own settings
    # (token, URLs, data dir, database) always win over stale values of the same names.
    return {**os.environ, "PYTHONUNBUFFERED": "1", **extra, **settings_env}


def uvicorn_command(
    spec: ServiceSpec, host: str, *, log_level: str = "info", access_log: bool = False,
    workers: int = 1,
) -> list[str]:
    """The command line that serves one app factory with uvicorn (what ``ems serve`` runs)."""
    cmd = [sys.executable, "-m", "uvicorn", spec.app, "--factory", "--host", host,
           "--port", str(spec.port), "--log-level", log_level]
    if workers > 1:
        cmd += ["--workers", str(workers)]
    if not access_log:
        cmd.append("--no-access-log")
    return cmd


# --- start ------------------------------------------------------------------------------


def state_file_path(data_dir: Path) -> Path:
    return data_dir / STATE_FILE_NAME


def load_handles(data_dir: Path | str) -> ServiceHandles | None:
    """The stack recorded in ``<data_dir>/ems-up.json``, or None when there is none."""
    path = state_file_path(Path(data_dir).resolve())
    try:
        body = json.loads(path.read_text())
    except FileNotFoundError:
        return None
    except (OSError, ValueError) as exc:
        raise InvalidInput(f"cannot read the state file {path}: {exc}") from exc
    return ServiceHandles.from_json(body, path)


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        # uvicorn binds with SO_REUSEADDR, so a socket in TIME_WAIT does not block it.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def free_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """``n`` distinct ports the OS says are free on ``host`` now (for stacks beside ``ems up``)."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind((host, 0))
        return [int(s.getsockname()[1]) for s in socks]
    finally:
        for s in socks:
            s.close()


@contextlib.contextmanager
def _start_lock(data_dir: Path) -> Iterator[None]:
    with open(data_dir / LOCK_FILE_NAME, "a+") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise AlreadyRunning(f"another `ems up` is starting services in {data_dir}") from None
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _write_state(handles: ServiceHandles) -> None:
    assert handles.state_file is not None
    tmp = handles.state_file.with_suffix(".json.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        json.dump(handles.to_json(), fh, indent=2)
    os.replace(tmp, handles.state_file)


def _spawn(
    spec: ServiceSpec, host: str, env: dict[str, str], log_file: Path, settings: OrchestratorSettings
) -> ServiceProcess:
    # Only the controller is stateless enough for several processes (the twin holds its
    # simulations in memory) and busy enough to need them: its solves are the SiL bottleneck.
    workers = settings.controller_workers if spec.name == "controller" else 1
    cmd = uvicorn_command(spec, host, log_level=settings.service_log_level,
                          access_log=settings.access_log, workers=workers)
    with open(log_file, "ab") as log:
        log.write(f"\n--- {datetime.now(UTC).isoformat()} {' '.join(cmd)}\n".encode())
        log.flush()
        popen = subprocess.Popen(
            cmd, env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True, close_fds=True,
        )
    try:
        create_time = psutil.Process(popen.pid).create_time()
    except psutil.NoSuchProcess:
        create_time = time.time()
    return ServiceProcess(name=spec.name, app=spec.app, port=spec.port,
                          url=f"http://{_url_host(host)}:{spec.port}", pid=popen.pid,
                          create_time=create_time, log_file=log_file, popen=popen)


def _url_host(host: str) -> str:
    return "127.0.0.1" if host in ("0.0.0.0", "") else host


def start_services(
    settings: OrchestratorSettings | None = None,
    *,
    specs: Sequence[ServiceSpec] | None = None,
    extra_env: Mapping[str, str] | None = None,
    write_state: bool = True,
) -> ServiceHandles:
    """Start every service, wait until each answers ``/ready``, and return the handles.

    ``specs`` replaces the default services (tests pass tiny apps); ``extra_env`` is added to
    each child's environment (e.g. ``PYTHONPATH`` for such a test app). Refuses to start when
    the data directory's state file names a live stack, or a port is taken. On any failure the
    services already started are stopped again and :class:`ServiceStartError` names the log.
    """
    settings = settings or OrchestratorSettings()
    specs = list(specs) if specs is not None else default_specs()
    data_dir = settings.data_dir.resolve()
    log_dir = data_dir / LOG_DIR_NAME
    log_dir.mkdir(parents=True, exist_ok=True)
    with _start_lock(data_dir):
        existing = load_handles(data_dir)
        if existing is not None:
            live = [n for n, p in existing.services.items() if p.alive()]
            if live:
                raise AlreadyRunning(
                    f"services already running from {existing.state_file} ({', '.join(live)}); "
                    "`ems status` shows them, `ems down` stops them"
                )
            assert existing.state_file is not None
            existing.state_file.unlink(missing_ok=True)  # stale: nothing of it runs
        taken = [f"{s.name} ({settings.host}:{s.port})" for s in specs
                 if not _port_free(settings.host, s.port)]
        if taken:
            raise AlreadyRunning(f"ports in use: {', '.join(taken)}; another process listens there")
        token = settings.api_token or secrets.token_urlsafe(TOKEN_BYTES)
        database_url = settings.database_url or default_database_url(data_dir)
        urls = {s.name: f"http://{_url_host(settings.host)}:{s.port}" for s in specs}
        handles = ServiceHandles(
            services={}, api_token=token, data_dir=data_dir, database_url=database_url,
            host=settings.host, state_file=state_file_path(data_dir) if write_state else None,
            started_utc=datetime.now(UTC).isoformat(),
        )
        try:
            for spec in specs:
                env = service_environment(
                    spec.name, api_token=token, data_dir=data_dir, urls=urls,
                    database_url=database_url, building_file=settings.building_file,
                )
                handles.services[spec.name] = _spawn(
                    spec, settings.host, _child_environment(env, extra_env or {}),
                    log_dir / f"{spec.name}.log", settings,
                )
                if write_state:
                    _write_state(handles)
            wait_ready(handles, timeout_s=settings.ready_timeout_s)
        except BaseException:
            # KeyboardInterrupt included: never leave half a stack behind.
            stop_services(handles, timeout_s=settings.stop_timeout_s)
            raise
    return handles


def _ready(proc: ServiceProcess, timeout_s: float) -> tuple[bool, str]:
    """(ready?, why not) from GET /ready."""
    with ServiceClient(proc.url, timeout_s=timeout_s) as client:
        try:
            client.request("GET", "/ready")
            return True, ""
        except EmsError as exc:
            checks = exc.extra.get("checks")
            failing = [k for k, ok in (checks or {}).items() if not ok]
            return False, f"not ready: {', '.join(failing)}" if failing else str(exc.detail)


def tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    """The last lines of a log file ('' when there is none)."""
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - 64 * 1024))
            text = fh.read().decode(errors="replace")
    except OSError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


def wait_ready(handles: ServiceHandles, *, timeout_s: float, names: Sequence[str] | None = None
               ) -> None:
    """Poll each service's ``/ready`` until all answer ready; a dead process fails at once."""
    pending = {n: handles.services[n] for n in (names or handles.services)}
    deadline = time.monotonic() + timeout_s
    why: dict[str, str] = {}
    while pending:
        for name, proc in list(pending.items()):
            if not proc.alive():
                code = proc.popen.poll() if proc.popen is not None else None
                raise ServiceStartError(
                    f"{name} exited during start (exit code {code}); see {proc.log_file}:\n"
                    f"{tail(proc.log_file)}",
                    service=name, log_file=str(proc.log_file),
                )
            ok, why[name] = _ready(proc, timeout_s=min(2.0, timeout_s))
            if ok:
                del pending[name]
        if not pending:
            return
        if time.monotonic() > deadline:
            name, proc = next(iter(pending.items()))
            raise ServiceStartError(
                f"{name} was not ready after {timeout_s:.0f} s ({why.get(name) or 'no answer'}); "
                f"see its log {proc.log_file}:\n{tail(proc.log_file)}",
                service=name, log_file=str(proc.log_file),
                not_ready=sorted(pending),
            )
        time.sleep(READY_POLL_S)


# --- stop, status, faults ------------------------------------------------------------------


def _processes(proc: ServiceProcess) -> list[psutil.Process]:
    main = proc.process()
    if main is None:
        return []
    try:
        return [main, *main.children(recursive=True)]
    except psutil.NoSuchProcess:
        return [main]


def _signal_all(procs: Sequence[psutil.Process], kill: bool) -> None:
    for p in procs:
        with contextlib.suppress(psutil.NoSuchProcess):
            p.kill() if kill else p.terminate()


def _reap(proc: ServiceProcess) -> None:
    if proc.popen is not None:
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.popen.wait(timeout=1.0)


def stop_services(
    handles: ServiceHandles, *, timeout_s: float = 10.0, names: Sequence[str] | None = None
) -> dict[str, str]:
    """SIGTERM each service (and its children), SIGKILL what still runs after ``timeout_s``.

    Returns ``{name: "terminated" | "killed" | "not running"}``. Stopping the whole stack
    removes the state file; stopping some (``names``) keeps it.
    """
    chosen = [n for n in reversed(list(handles.services)) if names is None or n in names]
    outcome: dict[str, str] = {}
    procs = {n: _processes(handles.services[n]) for n in chosen}
    for n in chosen:
        outcome[n] = "terminated" if procs[n] else "not running"
        _signal_all(procs[n], kill=False)
    everything = [p for ps in procs.values() for p in ps]
    _, alive = psutil.wait_procs(everything, timeout=timeout_s)
    if alive:
        _signal_all(alive, kill=True)
        psutil.wait_procs(alive, timeout=timeout_s)
        pids = {p.pid for p in alive}
        for n in chosen:
            if any(p.pid in pids for p in procs[n]):
                outcome[n] = "killed"
    for n in chosen:
        _reap(handles.services[n])
    if names is None and handles.state_file is not None:
        handles.state_file.unlink(missing_ok=True)
    return outcome


def kill_service(handles: ServiceHandles, name: str) -> None:
    """SIGKILL one service at once (fault-injection for the e2e tests)."""
    proc = handles.services[name]
    _signal_all(_processes(proc), kill=True)
    psutil.wait_procs([p for p in [proc.process()] if p is not None], timeout=5.0)
    _reap(proc)


def restart_service(
    handles: ServiceHandles,
    name: str,
    settings: OrchestratorSettings | None = None,
    *,
    extra_env: Mapping[str, str] | None = None,
) -> ServiceProcess:
    """Start one service again (after a stop or a kill) with the stack's settings; wait ready."""
    settings = settings or OrchestratorSettings()
    old = handles.services[name]
    if old.alive():
        stop_services(handles, names=[name], timeout_s=settings.stop_timeout_s)
    urls = {n: p.url for n, p in handles.services.items()}
    env = service_environment(
        name, api_token=handles.api_token, data_dir=handles.data_dir, urls=urls,
        database_url=handles.database_url, building_file=settings.building_file,
    )
    spec = ServiceSpec(name, old.app, old.port)
    deadline = time.monotonic() + settings.ready_timeout_s
    while not _port_free(handles.host, spec.port) and time.monotonic() < deadline:
        time.sleep(READY_POLL_S)
    handles.services[name] = _spawn(spec, handles.host, _child_environment(env, extra_env or {}),
                                    old.log_file, settings)
    if handles.state_file is not None:
        _write_state(handles)
    wait_ready(handles, timeout_s=settings.ready_timeout_s, names=[name])
    return handles.services[name]


@dataclass(frozen=True)
class ServiceStatus:
    name: str
    url: str
    pid: int
    alive: bool
    healthy: bool
    ready: bool
    version: str | None
    detail: str
    log_file: Path


def service_status(handles: ServiceHandles, *, timeout_s: float = 2.0) -> list[ServiceStatus]:
    """Process, ``/health`` and ``/ready`` of every service of the stack."""
    out = []
    for name, proc in handles.services.items():
        alive = proc.alive()
        healthy, ready, version, detail = False, False, None, ""
        if alive:
            with ServiceClient(proc.url, timeout_s=timeout_s) as client:
                try:
                    version = str(client.health().get("version"))
                    healthy = True
                except EmsError as exc:
                    detail = str(exc.detail)
            if healthy:
                ready, detail = _ready(proc, timeout_s)
        else:
            detail = "process not running"
        out.append(ServiceStatus(name=name, url=proc.url, pid=proc.pid, alive=alive,
                                 healthy=healthy, ready=ready, version=version, detail=detail,
                                 log_file=proc.log_file))
    return out



# --- for `ems study`: use a running stack, or start one ------------------------------------


@dataclass
class Stack:
    """Where the services are for a client, and whether this process started them."""

    urls: ClientUrls
    api_token: str | None
    handles: ServiceHandles | None
    started: bool

    def close(self) -> None:
        """Stop the services if this process started them (else leave them running)."""
        if self.started and self.handles is not None:
            stop_services(self.handles)


def _all_ready(urls: Mapping[str, str], timeout_s: float) -> bool:
    for url in urls.values():
        with ServiceClient(url, timeout_s=timeout_s) as client:
            if not client.is_ready():
                return False
    return True


def connect_or_start(
    settings: OrchestratorSettings | None = None, *, start: bool = True, probe_timeout_s: float = 2.0
) -> Stack:
    """The stack a client should talk to, in this order:

    1. the one ``ems up`` recorded in ``<data_dir>/ems-up.json``, if all of it is ready;
    2. the services at the ``EMS_*_URL`` settings (docker-compose, another host), if all
       answer ready — with ``EMS_API_TOKEN`` as the token;
    3. otherwise (``start=True``) a new stack started here; :meth:`Stack.close` stops it.
    """
    settings = settings or OrchestratorSettings()
    handles = load_handles(settings.data_dir)
    if handles is not None and all(p.alive() for p in handles.services.values()) and _all_ready(
        {n: p.url for n, p in handles.services.items()}, probe_timeout_s
    ):
        return Stack(handles.client_urls(), handles.api_token, handles, started=False)
    configured = {n: getattr(settings, f"{n}_url") for n in SERVICE_ORDER}
    if _all_ready(configured, probe_timeout_s):
        return Stack(ClientUrls(**{f"{n}_url": u for n, u in configured.items()}),
                     settings.api_token, None, started=False)
    if not start:
        raise Unavailable("no running services found (`ems up` starts them)")
    handles = start_services(settings)
    return Stack(handles.client_urls(), handles.api_token, handles, started=True)
