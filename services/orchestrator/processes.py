"""Running the services as local processes (DESIGN §8): ``ems up``, ``status``, ``restart``, ``down``.

``ems up`` starts one small detached process, the supervisor (``services.orchestrator.
supervisor``), and returns once it reports every service ready. The supervisor runs each
service as its own uvicorn process (``services.<name>.app:create_app``, a factory) on
loopback, in its own session and process group, restarts one that exits or is killed (with
backoff), and records pids, ports, URLs, log files, restart counts and last exits in the
state file ``<data_dir>/ems-up.json`` (mode 0600: it holds the token), so another shell can
ask for the status, restart one service or stop them all. Settings reach a service only
through the ``EMS_*`` variables of ``shared.settings``; the token is generated per start.
Secrets do not go into a service's environment (readable in ``/proc/PID/environ``): the
token and the database URL are written to files of mode 0600 under ``<data_dir>/secrets/``
and the services read them from there (``EMS_API_TOKEN_FILE``, ``EMS_DATABASE_URL_FILE``).

TLS (``EMS_TLS_CERT_FILE`` + ``EMS_TLS_KEY_FILE``): every service serves HTTPS with that
certificate, the URLs handed out are ``https://``, and every client (the services', the
supervisor's probes, ``ems status``) verifies with ``EMS_TLS_CA_FILE``. A service bound
beyond loopback (``EMS_HOST``, ``EMS_<SERVICE>_HOST``) without TLS is refused before anything
starts (``shared.tls.check_bind``).

No process outlives its stack: a multi-worker uvicorn's workers die with their master
(``supervised_app``), the supervisor kills a dead master's whole group before it restarts
it, and ``ems down`` stops the supervisor, every service group and then any process still
marked as the stack's (``EMS_STACK_ID``: its state file's path), orphans of a killed supervisor
included. A stack started for one command (``ems run`` without ``ems up``) dies with it.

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
from shared.settings import DEFAULT_PORTS, FILE_SUFFIX, ClientUrls, ServiceHosts
from shared.tls import ClientTls, ServerTls, TlsConfigError, check_bind

SERVICE_ORDER = ("datastore", "estimator", "twin", "controller")
"""The services ``ems up`` starts, in dependency order (each one's dependencies come first)."""
UI_SERVICE = "ui"
"""The operator's page (``services/ui``), a client of all the others: ``ems up`` starts it
last; a stack started for one command (``ems study``, ``ems compare``) does without it."""

STATE_FILE_NAME = "ems-up.json"
LOCK_FILE_NAME = "ems-up.lock"
LOG_DIR_NAME = "logs"
SUPERVISOR_LOG_NAME = "supervisor.log"
SQLITE_FILE_NAME = "resems.db"  # the datastore's own default (services.datastore.settings)
STATE_VERSION = 2
READY_POLL_S = 0.2
LOG_TAIL_LINES = 20
TOKEN_BYTES = 32
SUPERVISOR_REQUEST_MARGIN_S = 30.0
"""Added to the stack's own timeouts when waiting for the supervisor's answer [s]."""

# The EMS_* variable of each setting ems up hands to the services (names of shared.settings).
ENV_API_TOKEN = "EMS_API_TOKEN"
ENV_DATA_DIR = "EMS_DATA_DIR"
ENV_BUILDING_FILE = "EMS_BUILDING_FILE"
ENV_DATABASE_URL = "EMS_DATABASE_URL"
ENV_API_TOKEN_FILE = ENV_API_TOKEN + FILE_SUFFIX
ENV_DATABASE_URL_FILE = ENV_DATABASE_URL + FILE_SUFFIX
SECRETS_DIR_NAME = "secrets"
ENV_PREFIX = "EMS_"
ENV_STACK_ID = "EMS_STACK_ID"  # the marker of a stack's processes (supervised_app)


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


def default_specs(*, ui: bool = False, port_offset: int = 0) -> list[ServiceSpec]:
    """The stack's services on their default ports (8701–8704, the page 8707) plus
    ``port_offset`` (``EMS_PORT_OFFSET``: a second stack beside the first)."""
    names = (*SERVICE_ORDER, UI_SERVICE) if ui else SERVICE_ORDER
    return [ServiceSpec.default(name, DEFAULT_PORTS[name] + port_offset) for name in names]


def _live(pid: int, create_time: float) -> psutil.Process | None:
    """The process ``pid`` if it is the one started at ``create_time`` and not a zombie."""
    try:
        p = psutil.Process(pid)
        if abs(p.create_time() - create_time) > 1.0 or p.status() == psutil.STATUS_ZOMBIE:
            return None
        return p
    except (psutil.NoSuchProcess, psutil.AccessDenied):
        return None


@dataclass
class ServiceProcess:
    """A supervised service: where it listens, its master process, its log and history.

    ``state``: starting | running | backoff (dead, restart due) | held (stopped or killed on
    request, not restarted until ``ems restart``) | stopped. ``last_exit``: ``{"code",
    "signal", "at_utc"}`` of the master's last exit, None if it never exited.
    """

    name: str
    app: str
    port: int
    url: str
    pid: int
    create_time: float
    log_file: Path
    pgid: int = 0
    workers: int = 1
    state: str = "running"
    restarts: int = 0
    last_exit: dict[str, Any] | None = None
    started_utc: str | None = None

    def process(self) -> psutil.Process | None:
        """The live master, or None when it is gone (or its pid now belongs to another)."""
        return _live(self.pid, self.create_time) if self.pid else None

    def alive(self) -> bool:
        return self.process() is not None

    @classmethod
    def from_json(cls, name: str, s: Mapping[str, Any]) -> ServiceProcess:
        return cls(name=name, app=s["app"], port=int(s["port"]), url=s["url"],
                   pid=int(s["pid"]), create_time=float(s["create_time"]),
                   log_file=Path(s["log_file"]), pgid=int(s.get("pgid") or s["pid"]),
                   workers=int(s.get("workers", 1)), state=str(s.get("state", "running")),
                   restarts=int(s.get("restarts", 0)), last_exit=s.get("last_exit"),
                   started_utc=s.get("started_utc"))


@dataclass
class SupervisorInfo:
    """The supervisor process of a stack and where it takes requests."""

    pid: int
    create_time: float
    socket: str
    log_file: Path

    def alive(self) -> bool:
        return _live(self.pid, self.create_time) is not None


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
    supervisor: SupervisorInfo | None = None
    phase: str = "running"
    error: dict[str, Any] | None = field(default=None, repr=False)
    client_tls: ClientTls | None = None
    """What the stack's HTTPS services are verified with (None: plain HTTP)."""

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
        env = client_environment(api_token=self.api_token, data_dir=self.data_dir,
                                 urls={n: p.url for n, p in self.services.items()})
        if self.client_tls is not None:
            env.update(self.client_tls.environment())
        return env

    @classmethod
    def from_json(cls, body: Mapping[str, Any], state_file: Path | None) -> ServiceHandles:
        if body.get("version") != STATE_VERSION:
            raise InvalidInput(f"state file {state_file} has version {body.get('version')!r}, "
                               f"expected {STATE_VERSION}")
        sup = body.get("supervisor")
        return cls(
            services={n: ServiceProcess.from_json(n, s) for n, s in body["services"].items()},
            api_token=body["api_token"], data_dir=Path(body["data_dir"]),
            database_url=body["database_url"], host=body["host"], state_file=state_file,
            started_utc=body["started_utc"], phase=str(body.get("phase", "running")),
            error=body.get("error"), client_tls=client_tls_from_json(body.get("tls_client")),
            supervisor=None if not sup else SupervisorInfo(
                pid=int(sup["pid"]), create_time=float(sup["create_time"]),
                socket=str(sup["socket"]), log_file=Path(sup["log_file"])),
        )

    def refresh(self) -> ServiceHandles:
        """Re-read the state file (the supervisor's pids, restarts, exits); self when gone."""
        if self.state_file is None:
            return self
        fresh = load_state(self.state_file)
        if fresh is not None:
            self.services, self.supervisor = fresh.services, fresh.supervisor
            self.phase, self.error = fresh.phase, fresh.error
        return self

    def __enter__(self) -> ServiceHandles:
        return self

    def __exit__(self, *exc: object) -> None:
        stop_services(self)


class ServiceStartError(Unavailable):
    """A service did not come up; ``log_file`` says where to look."""


class AlreadyRunning(Conflict):
    """``ems up`` found a running stack for the same data directory."""


# --- configuration → environment --------------------------------------------------------


def client_tls_from_json(body: Mapping[str, str] | None) -> ClientTls | None:
    """The ``tls_client`` of a plan or state file (None: the stack serves plain HTTP)."""
    if body is None:
        return None
    return ClientTls(**{k: None if v is None else Path(v) for k, v in body.items()})


def _client_tls_json(tls: ClientTls) -> dict[str, str | None]:
    return {k: None if v is None else str(v) for k, v in vars(tls).items()}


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
    api_token_file: Path | str,
    data_dir: Path | str,
    urls: Mapping[str, str],
    database_url_file: Path | str | None,
    building_file: Path | str | None = None,
    tls: Mapping[str, str] | None = None,
) -> dict[str, str]:
    """The ``EMS_*`` variables service ``name`` is started with (``ems up`` and compose agree).

    Every service gets the token's file, the data directory, the URLs of all services and the
    ``EMS_TLS_*`` settings; only the datastore gets the database URL's file (nobody else needs
    its credentials). Secrets travel as files, never as values in the environment.
    """
    env = {ENV_API_TOKEN_FILE: str(api_token_file), ENV_DATA_DIR: str(data_dir)}
    env.update({url_env_name(n): u for n, u in urls.items()})
    if name == "datastore" and database_url_file is not None:
        env[ENV_DATABASE_URL_FILE] = str(database_url_file)
    if building_file is not None:
        env[ENV_BUILDING_FILE] = str(building_file)
    env.update(tls or {})
    return env


_STACK_SECRETS = (ENV_API_TOKEN, ENV_API_TOKEN_FILE, ENV_DATABASE_URL, ENV_DATABASE_URL_FILE)
"""Secrets the stack hands its services itself (as files): never inherited from the shell."""


def _child_environment(settings_env: Mapping[str, str], extra: Mapping[str, str]) -> dict[str, str]:
    # A child inherits the shell's environment (PATH, the virtualenv, and any EMS_* setting a
    # user exported to configure a service, e.g. a solver choice); the stack's own settings
    # (token, URLs, data dir, database) always win over stale values of the same names, and a
    # token or database URL of the shell is not passed on beside the stack's files (both
    # given is an error; the value would show in /proc/PID/environ).
    inherited = {k: v for k, v in os.environ.items() if k.upper() not in _STACK_SECRETS}
    return {**inherited, "PYTHONUNBUFFERED": "1", **extra, **settings_env}


def write_secret(path: Path, value: str) -> Path:
    """Write ``value`` to ``path`` readable by this user only (0600, its folder 0700)."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(value)
    os.replace(tmp, path)
    return path


def secret_files(state_file: Path) -> dict[str, Path]:
    """The token's and the database URL's files of the stack of ``state_file``."""
    base = state_file.parent / SECRETS_DIR_NAME / state_file.stem.lstrip(".")
    return {"api_token": base.with_suffix(".api_token"),
            "database_url": base.with_suffix(".database_url")}


def uvicorn_command(
    spec: ServiceSpec, host: str, *, log_level: str = "info", access_log: bool = False,
    workers: int = 1, tls_args: Sequence[str] = (),
) -> list[str]:
    """The command line that serves one app factory with uvicorn (what ``ems serve`` runs);
    ``tls_args``: :meth:`shared.tls.ServerTls.uvicorn_args` for HTTPS."""
    cmd = [sys.executable, "-m", "uvicorn", spec.app, "--factory", "--host", host,
           "--port", str(spec.port), "--log-level", log_level, *tls_args]
    if workers > 1:
        cmd += ["--workers", str(workers)]
    if not access_log:
        cmd.append("--no-access-log")
    return cmd


def stack_tls(settings: OrchestratorSettings) -> tuple[ServerTls | None, ClientTls]:
    """The stack's TLS as server and client, checked (:class:`InvalidInput` names the
    variable)."""
    try:
        return settings.server_tls(), settings.client_tls()
    except TlsConfigError as exc:
        raise InvalidInput(str(exc)) from None


def service_hosts(settings: OrchestratorSettings, specs: Sequence[ServiceSpec],
                  server_tls: ServerTls | None) -> dict[str, str]:
    """Each service's interface (``EMS_<SERVICE>_HOST``, else ``EMS_HOST``), checked: a bind
    beyond loopback without TLS is :class:`InvalidInput` (one line) unless
    ``EMS_ALLOW_PLAINTEXT=true``."""
    configured = ServiceHosts()
    hosts = {s.name: configured.host_of(s.name) or settings.host for s in specs}
    for name, host in hosts.items():
        try:
            check_bind(name, host, server_tls, allow_plaintext=settings.allow_plaintext)
        except TlsConfigError as exc:
            raise InvalidInput(str(exc)) from None
    return hosts


# --- start ------------------------------------------------------------------------------




# --- start ------------------------------------------------------------------------------


def state_file_path(data_dir: Path) -> Path:
    return data_dir / STATE_FILE_NAME


def load_handles(data_dir: Path | str) -> ServiceHandles | None:
    """The stack recorded in ``<data_dir>/ems-up.json``, or None when there is none."""
    return load_state(state_file_path(Path(data_dir).resolve()))


def load_state(path: Path) -> ServiceHandles | None:
    """The stack recorded in the state file ``path``, or None when there is none."""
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


def _url_host(host: str) -> str:
    return "127.0.0.1" if host in ("0.0.0.0", "") else host


def stack_orphans(data_dir: Path | str, state_file: Path | None = None) -> list[psutil.Process]:
    """Processes still marked as part of ``data_dir``'s stack (``EMS_STACK_ID``); of the
    private stack of ``state_file`` when given."""
    from services.orchestrator.supervisor import stack_processes

    return stack_processes(str(state_file or state_file_path(Path(data_dir).resolve())))


def _check_existing(data_dir: Path, settings: OrchestratorSettings) -> None:
    """Refuse when a stack of this data directory runs; clear a stale record of one."""
    existing = load_handles(data_dir)
    if existing is None:
        return
    live = [n for n, p in existing.services.items() if p.alive()]
    if live:
        raise AlreadyRunning(
            f"services already running from {existing.state_file} ({', '.join(live)}); "
            "`ems status` shows them, `ems down` stops them"
        )
    # Nothing of it serves (dead, or killed and held): stale — its supervisor goes too.
    stop_services(existing, timeout_s=settings.stop_timeout_s)


def start_services(
    settings: OrchestratorSettings | None = None,
    *,
    specs: Sequence[ServiceSpec] | None = None,
    extra_env: Mapping[str, str] | None = None,
    write_state: bool = True,
    exit_with_parent: bool = False,
) -> ServiceHandles:
    """Start the supervisor, which starts every service; return once each answers ``/ready``.

    ``specs`` replaces the default services (tests pass tiny apps); ``extra_env`` is added to
    each child's environment (e.g. ``PYTHONPATH`` for such a test app). ``exit_with_parent``:
    the stack dies with this process (a stack started for one command). Refuses to start when
    the data directory's state file names a live stack, or a port is taken. On any failure
    nothing stays running and :class:`ServiceStartError` names the log.

    ``write_state=False``: a private stack beside whatever else runs on the data directory
    (``ems compare`` reading a store): its state goes to a hidden file of its own that
    ``ems status`` does not read, and it dies with this process.
    """
    settings = settings or OrchestratorSettings()
    specs = list(specs) if specs is not None else default_specs(
        ui=write_state and not exit_with_parent, port_offset=settings.port_offset)
    data_dir = settings.data_dir.resolve()
    log_dir = data_dir / LOG_DIR_NAME
    log_dir.mkdir(parents=True, exist_ok=True)
    state_path = state_file_path(data_dir) if write_state else \
        data_dir / f".ems-private-{secrets.token_hex(8)}.json"
    exit_with_parent = exit_with_parent or not write_state
    server_tls, client_tls = stack_tls(settings)
    hosts = service_hosts(settings, specs, server_tls)
    with _start_lock(data_dir):
        if write_state:
            _check_existing(data_dir, settings)
        taken = [f"{s.name} ({hosts[s.name]}:{s.port})" for s in specs
                 if not _port_free(hosts[s.name], s.port)]
        if taken:
            orphans = stack_orphans(data_dir)
            hint = (f"; {len(orphans)} leftover process(es) of this data directory "
                    f"(pids {[p.pid for p in orphans]}): `ems down` stops them" if orphans
                    else "; another process listens there")
            raise AlreadyRunning(f"ports in use: {', '.join(taken)}{hint}")
        state_path.unlink(missing_ok=True)
        token = settings.api_token or secrets.token_urlsafe(TOKEN_BYTES)
        database_url = settings.database_url or default_database_url(data_dir)
        files = secret_files(state_path)
        write_secret(files["api_token"], token)
        write_secret(files["database_url"], database_url)
        scheme = "http" if server_tls is None else "https"
        urls = {s.name: f"{scheme}://{_url_host(hosts[s.name])}:{s.port}" for s in specs}
        tls_env = {**({} if server_tls is None else server_tls.environment()),
                   **client_tls.environment()}
        plan = {
            "data_dir": str(data_dir), "state_file": str(state_path), "api_token": token,
            "host": settings.host,
            "tls_server_args": [] if server_tls is None else server_tls.uvicorn_args(),
            "tls_client": None if server_tls is None else _client_tls_json(client_tls),
            "database_url": database_url, "started_utc": datetime.now(UTC).isoformat(),
            "exit_with_parent": os.getpid() if exit_with_parent else None,
            "settings": {
                "ready_timeout_s": settings.ready_timeout_s,
                "stop_timeout_s": settings.stop_timeout_s,
                "restart_backoff_s": settings.restart_backoff_s,
                "restart_backoff_max_s": settings.restart_backoff_max_s,
                "restart_stable_s": settings.restart_stable_s,
                "auto_restart": settings.auto_restart,
                "service_log_level": settings.service_log_level,
                "access_log": settings.access_log,
            },
            "services": [
                {"name": s.name, "app": s.app, "port": s.port, "url": urls[s.name],
                 "host": hosts[s.name],
                 # Only the controller is stateless enough for several processes (the twin
                 # holds its simulations in memory) and busy enough to need them.
                 "workers": settings.controller_workers if s.name == "controller" else 1,
                 "log_file": str(log_dir / f"{s.name}.log"),
                 "env": _child_environment(service_environment(
                     s.name, api_token_file=files["api_token"], data_dir=data_dir, urls=urls,
                     database_url_file=files["database_url"],
                     building_file=settings.building_file, tls=tls_env,
                 ), extra_env or {})}
                for s in specs
            ],
        }
        sup_log = log_dir / SUPERVISOR_LOG_NAME
        with open(sup_log, "ab") as fh:
            popen = subprocess.Popen(
                [sys.executable, "-m", "services.orchestrator.supervisor"],
                env={**os.environ, "PYTHONUNBUFFERED": "1", **(extra_env or {}),
                     ENV_STACK_ID: str(state_path)},
                stdin=subprocess.PIPE, stdout=fh, stderr=subprocess.STDOUT,
                start_new_session=True, close_fds=True,
            )
        try:
            assert popen.stdin is not None
            popen.stdin.write(json.dumps(plan).encode())
            popen.stdin.close()
            return _wait_started(popen, state_path, settings, sup_log)
        except BaseException:
            # KeyboardInterrupt included: never leave half a stack behind.
            popen.terminate()
            with contextlib.suppress(subprocess.TimeoutExpired):
                popen.wait(timeout=settings.stop_timeout_s + SUPERVISOR_REQUEST_MARGIN_S)
            _sweep(state_path, settings.stop_timeout_s)
            state_path.unlink(missing_ok=True)
            _remove_secrets(state_path)
            raise


def _wait_started(popen: subprocess.Popen[bytes], state_path: Path,
                  settings: OrchestratorSettings, sup_log: Path) -> ServiceHandles:
    """Wait until the supervisor reports the stack running (or failed, or dies)."""
    deadline = time.monotonic() + settings.ready_timeout_s + SUPERVISOR_REQUEST_MARGIN_S
    while True:
        code = popen.poll()
        handles = None
        with contextlib.suppress(InvalidInput):  # half-written: read again
            handles = load_state(state_path)
        if handles is not None and handles.phase == "running":
            return handles
        if (handles is not None and handles.phase == "failed") or code is not None:
            with contextlib.suppress(subprocess.TimeoutExpired):
                popen.wait(timeout=settings.stop_timeout_s + SUPERVISOR_REQUEST_MARGIN_S)
            err = (handles.error if handles is not None else None) or {
                "detail": f"the supervisor exited (code {popen.returncode}); see {sup_log}:\n"
                          f"{tail(sup_log)}", "log_file": str(sup_log)}
            state_path.unlink(missing_ok=True)
            detail = str(err.pop("detail"))
            raise ServiceStartError(detail, **err)
        if time.monotonic() > deadline:
            raise ServiceStartError(f"the supervisor did not report the stack ready; see "
                                    f"{sup_log}:\n{tail(sup_log)}", log_file=str(sup_log))
        time.sleep(READY_POLL_S)


def _remove_secrets(state_file: Path) -> None:
    for path in secret_files(state_file).values():
        path.unlink(missing_ok=True)


def ready_at(url: str, timeout_s: float, tls: ClientTls | None = None) -> tuple[bool, str]:
    """(ready?, why not) from ``GET {url}/ready`` (``tls``: what an https URL is verified
    with)."""
    with ServiceClient(url, timeout_s=timeout_s, tls=tls) as client:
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
    """Poll each service's ``/ready`` until all answer ready (the supervisor restarts the dead)."""
    pending = {n: handles.services[n] for n in (names or handles.services)}
    deadline = time.monotonic() + timeout_s
    why: dict[str, str] = {}
    while pending:
        for name, proc in list(pending.items()):
            ok, why[name] = ready_at(proc.url, timeout_s=min(2.0, timeout_s),
                                     tls=handles.client_tls)
            if ok:
                del pending[name]
        if not pending:
            handles.refresh()
            return
        if time.monotonic() > deadline:
            name, proc = next(iter(pending.items()))
            raise ServiceStartError(
                f"{name} was not ready after {timeout_s:.0f} s ({why.get(name) or 'no answer'}); "
                f"see its log {proc.log_file}:\n{tail(proc.log_file)}",
                service=name, log_file=str(proc.log_file), not_ready=sorted(pending),
            )
        time.sleep(READY_POLL_S)


# --- requests to the supervisor: stop, restart, faults -------------------------------------


def supervisor_request(handles: ServiceHandles, op: str, *, timeout_s: float,
                       **args: Any) -> Any:
    """Ask the stack's supervisor (``op``: status, restart, kill, stop, shutdown)."""
    from services.orchestrator.supervisor import request

    if handles.supervisor is None or not handles.supervisor.alive():
        raise Unavailable(f"the supervisor of {handles.data_dir} is not running")
    return request(handles.supervisor.socket,
                   {"op": op, "token": handles.api_token, **args}, timeout_s)


def _sweep(state_file: Path, timeout_s: float) -> list[int]:
    """Stop every process still marked as the stack of ``state_file``; their pids."""
    from services.orchestrator.supervisor import stop_processes

    left = stack_orphans(state_file.parent, state_file)
    if left:
        stop_processes(lambda: stack_orphans(state_file.parent, state_file), timeout_s)
    return [p.pid for p in left]


def stop_services(
    handles: ServiceHandles, *, timeout_s: float = 10.0, names: Sequence[str] | None = None
) -> dict[str, str]:
    """Stop services: SIGTERM to each one's process group, SIGKILL after ``timeout_s``.

    Returns ``{name: "terminated" | "killed" | "not running"}``. Stopping the whole stack
    stops the supervisor too, then any process still marked as the stack's (orphans of a
    killed master or supervisor: ``"orphans"`` lists their pids when there were any), and
    removes the state file. Stopping some (``names``) holds them down until a restart.
    """
    from services.orchestrator.supervisor import group_members, stop_processes

    state_file = handles.state_file or state_file_path(handles.data_dir)
    stack_id = str(state_file)
    sup_alive = handles.supervisor is not None and handles.supervisor.alive()
    wait_s = timeout_s * (len(handles.services) + 1) + SUPERVISOR_REQUEST_MARGIN_S
    if names is not None:
        out = {}
        for n in names:
            if sup_alive:
                out[n] = supervisor_request(handles, "stop", service=n, timeout_s=wait_s)["outcome"]
            else:
                pgid = handles.services[n].pgid
                out[n] = stop_processes(lambda g=pgid: group_members(g, stack_id), timeout_s)
        handles.refresh()
        return out
    outcome: dict[str, str] | None = None
    if sup_alive:
        with contextlib.suppress(Unavailable):
            outcome = supervisor_request(handles, "shutdown", timeout_s=wait_s)
        assert handles.supervisor is not None
        sup = psutil.Process(handles.supervisor.pid) if handles.supervisor.alive() else None
        if sup is not None:
            with contextlib.suppress(psutil.NoSuchProcess):
                sup.wait(timeout=wait_s)
    if outcome is None:  # no supervisor: stop the recorded groups ourselves
        outcome = {}
        for n in reversed(list(handles.services)):
            pgid = handles.services[n].pgid
            outcome[n] = stop_processes(lambda g=pgid: group_members(g, stack_id), timeout_s)
    if handles.state_file is not None:
        handles.state_file.unlink(missing_ok=True)
    _remove_secrets(state_file)
    orphans = _sweep(state_file, timeout_s)
    if orphans:
        outcome["orphans"] = " ".join(map(str, orphans))
    return outcome


def kill_service(handles: ServiceHandles, name: str, *, hold: bool = True) -> None:
    """SIGKILL one service's whole process group at once (fault injection for the tests).

    ``hold``: it stays down until :func:`restart_service`; otherwise supervision restarts it
    after its backoff, as after any crash.
    """
    supervisor_request(handles, "kill", service=name, hold=hold, timeout_s=30.0)
    handles.refresh()


def restart_service(
    handles: ServiceHandles,
    name: str,
    settings: OrchestratorSettings | None = None,
) -> ServiceProcess:
    """Stop one service if it runs, start it again with its start environment; wait ready."""
    settings = settings or OrchestratorSettings()
    if name not in handles.services:
        raise NotFound(f"service {name!r} is not part of this stack")
    supervisor_request(handles, "restart", service=name,
                       timeout_s=settings.ready_timeout_s + settings.stop_timeout_s
                       + SUPERVISOR_REQUEST_MARGIN_S)
    handles.refresh()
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
    state: str = "running"
    restarts: int = 0
    last_exit: dict[str, Any] | None = None


def describe_exit(last_exit: Mapping[str, Any] | None) -> str:
    """``SIGKILL at 12:03:04`` / ``exit 1 at …`` / ``""`` for a service's last exit."""
    if not last_exit:
        return ""
    at = str(last_exit.get("at_utc", ""))[11:19]
    what = last_exit.get("signal") or f"exit {last_exit.get('code')}"
    return f"{what} at {at} UTC" if at else str(what)


def service_status(handles: ServiceHandles, *, timeout_s: float = 2.0) -> list[ServiceStatus]:
    """Process, ``/health`` and ``/ready`` of every service, with its restarts and last exit."""
    out = []
    for name, proc in handles.services.items():
        alive = proc.alive()
        healthy, ready, version, detail = False, False, None, ""
        if alive:
            with ServiceClient(proc.url, timeout_s=timeout_s, tls=handles.client_tls) as client:
                try:
                    version = str(client.health().get("version"))
                    healthy = True
                except EmsError as exc:
                    detail = str(exc.detail)
            if healthy:
                ready, detail = ready_at(proc.url, timeout_s, handles.client_tls)
        else:
            detail = {"held": "process not running (held down: `ems restart` starts it)",
                      "backoff": "process not running (restart pending)"}.get(
                          proc.state, "process not running")
        out.append(ServiceStatus(name=name, url=proc.url, pid=proc.pid, alive=alive,
                                 healthy=healthy, ready=ready, version=version, detail=detail,
                                 log_file=proc.log_file, state=proc.state,
                                 restarts=proc.restarts, last_exit=proc.last_exit))
    return out


# --- for `ems study`: use a running stack, or start one ------------------------------------


@dataclass
class Stack:
    """Where the services are for a client, and whether this process started them."""

    urls: ClientUrls
    api_token: str | None
    handles: ServiceHandles | None
    started: bool

    def settings_update(self) -> dict[str, Any]:
        """What a client's settings take from the stack: token, URLs, the CA of its TLS."""
        update: dict[str, Any] = {"api_token": self.api_token, **self.urls.model_dump()}
        tls = self.handles.client_tls if self.handles is not None else None
        if tls is not None:
            update.update(tls_ca_file=tls.ca_file, tls_client_cert_file=tls.cert_file,
                          tls_client_key_file=tls.key_file)
        return update

    def close(self) -> None:
        """Stop the services if this process started them (else leave them running)."""
        if self.started and self.handles is not None:
            stop_services(self.handles)


def _all_ready(urls: Mapping[str, str], timeout_s: float, tls: ClientTls | None = None) -> bool:
    for url in urls.values():
        with ServiceClient(url, timeout_s=timeout_s, tls=tls) as client:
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
    3. otherwise (``start=True``) a new stack started here, which dies with this process
       (even with a SIGKILL of it); :meth:`Stack.close` stops it.
    """
    settings = settings or OrchestratorSettings()
    handles = load_handles(settings.data_dir)
    if handles is not None and handles.supervisor is not None and handles.supervisor.alive() \
            and handles.phase == "running":
        # A supervised stack: a service it is restarting right now is waited for.
        held = [n for n, p in handles.services.items() if p.state in ("held", "stopped")]
        if held:
            raise Unavailable(f"{', '.join(held)} of the stack in {handles.data_dir} stopped "
                              f"and not restarted: `ems restart {held[0]}` starts it")
        wait_ready(handles, timeout_s=settings.ready_timeout_s)
        return Stack(handles.client_urls(), handles.api_token, handles, started=False)
    if handles is not None and all(p.alive() for p in handles.services.values()) and _all_ready(
        {n: p.url for n, p in handles.services.items()}, probe_timeout_s, handles.client_tls
    ):
        return Stack(handles.client_urls(), handles.api_token, handles, started=False)
    configured = {n: getattr(settings, f"{n}_url") for n in SERVICE_ORDER}
    if _all_ready(configured, probe_timeout_s, settings.client_tls()):
        return Stack(ClientUrls(**{f"{n}_url": u for n, u in configured.items()}),
                     settings.api_token, None, started=False)
    if not start:
        raise Unavailable("no running services found (`ems up` starts them)")
    handles = start_services(settings, exit_with_parent=True)
    return Stack(handles.client_urls(), handles.api_token, handles, started=True)
