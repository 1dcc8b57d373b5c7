"""The marks of a stack's processes and the way to the supervisor: ``EMS_STACK_ID`` and
``EMS_STACK_ROLE`` in each process's environment, finding the stack's processes by them (a
process group, a role, the services' masters), stopping them, and one request on the
supervisor's Unix socket.

What both sides use — the supervisor (:mod:`services.orchestrator.stack.supervisor`), which
starts and marks the processes, and the commands' side (:mod:`services.orchestrator.stack.
processes`: ``ems up``, ``status``, ``down``), which finds and asks them — so neither imports
the other's module for it.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import time
from pathlib import Path
from typing import Any

import psutil

from shared.errors import Unavailable, error_from_code

EXIT_SUPERSEDED = 3
"""A supervisor's exit code when another one holds the stack's supervisor lock."""
ENV_STACK_ID = "EMS_STACK_ID"
ENV_STACK_ROLE = "EMS_STACK_ROLE"
ROLE_SUPERVISOR = "supervisor"
ROLE_KEEPER = "keeper"
SERVICE_ROLE_PREFIX = "service:"
"""``EMS_STACK_ROLE`` of a service's processes: ``service:twin``."""


# --- process groups --------------------------------------------------------------------------


def _environ(p: psutil.Process) -> dict[str, str]:
    try:
        return p.environ()
    except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess, OSError):
        return {}


def _marked(p: psutil.Process, stack_id: str, role: str | None = None) -> bool:
    env = _environ(p)
    return env.get(ENV_STACK_ID) == stack_id and (role is None or env.get(ENV_STACK_ROLE) == role)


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


def stack_processes(stack_id: str, role: str | None = None) -> list[psutil.Process]:
    """Every live process whose environment marks it as part of the stack ``stack_id`` (in
    ``role`` only, when given: ``keeper``, ``supervisor``, ``service:twin``)."""
    out = []
    for p in psutil.process_iter(["status"]):
        if p.pid == os.getpid() or p.info["status"] == psutil.STATUS_ZOMBIE:
            continue
        if _marked(p, stack_id, role):
            out.append(p)
    return out


def service_masters(stack_id: str) -> dict[str, list[psutil.Process]]:
    """The live masters of the stack's services by name: the processes marked
    ``service:<name>`` that lead their process group (a worker is in its master's group)."""
    out: dict[str, list[psutil.Process]] = {}
    for p in stack_processes(stack_id):
        role = _environ(p).get(ENV_STACK_ROLE, "")
        if not role.startswith(SERVICE_ROLE_PREFIX):
            continue
        try:
            if os.getpgid(p.pid) != p.pid:
                continue
        except (ProcessLookupError, PermissionError):
            continue
        out.setdefault(role[len(SERVICE_ROLE_PREFIX):], []).append(p)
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


# --- the supervisor's socket ---------------------------------------------------------------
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
