"""The app factory ``ems up``'s supervisor serves: the service's own factory, plus one guarantee.

uvicorn with ``--workers N`` forks N worker processes that share the master's listening
socket. If the master is killed with SIGKILL it cannot stop them: they keep serving, hold the
port and block any restart. Each worker therefore asks the kernel to kill it when its parent
(the master) dies (``prctl(PR_SET_PDEATHSIG, SIGKILL)``). In a single-process uvicorn the
factory runs in the master itself, and nothing is set: the master is the supervisor's child,
and the supervisor cleans its whole process group after it exits.

A stack started for one command (``ems run`` without ``ems up``, a Ray task's stack) must
not outlive its supervisor either, even when the supervisor is killed with SIGKILL (a Ray
node going down kills every process of its workers): its supervisor starts each service
through ``python -m services.orchestrator.stack.supervised_app SUPERVISOR_PID uvicorn-args…``,
which asks for SIGTERM at the supervisor's death and then runs uvicorn. (``ems up``'s
services keep running when their supervisor dies, as the building's EMS should; ``ems down``
finds and stops them by their stack id.)

Settings (pydantic-settings, ``EMS_`` prefix), both set by the supervisor only:

* ``EMS_SUPERVISED_APP`` — the service's factory, ``module:function``;
* ``EMS_STACK_ID`` — the stack's identity (the path of its state file); every process of a
  stack carries it in its environment, so ``ems down`` finds orphans by it.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
from typing import Any

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
FACTORY = "services.orchestrator.stack.supervised_app:create_app"
"""The import string uvicorn is given for every supervised service."""


class SupervisedAppSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="EMS_", extra="ignore")

    supervised_app: str = Field(description="the service's app factory, module:function")
    stack_id: str | None = Field(default=None,
                                 description="the stack's state file path (orphan marker)")


def die_with_parent(parent_pid: int, sig: int = signal.SIGKILL) -> None:
    """Have the kernel send ``sig`` to this process when its parent exits (Linux).

    If the parent is already gone (it died before the request took effect), exit now.
    """
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) != 0:
        raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
    if os.getppid() != parent_pid:
        os.kill(os.getpid(), sig)


def create_app() -> Any:
    """The supervised service's app; in a uvicorn worker, first tie the worker to its master."""
    from uvicorn.importer import import_from_string

    settings = SupervisedAppSettings()  # type: ignore[call-arg]  # from the environment
    parent = multiprocessing.parent_process()
    if parent is not None and parent.pid is not None:  # a uvicorn worker (spawned)
        die_with_parent(parent.pid)
    factory = import_from_string(settings.supervised_app)
    return factory()


def main(argv: list[str]) -> None:
    """``SUPERVISOR_PID UVICORN_ARG…``: uvicorn, sent SIGTERM when the supervisor dies."""
    import sys

    from uvicorn.main import main as uvicorn_main

    die_with_parent(int(argv[0]), signal.SIGTERM)
    sys.argv = ["uvicorn", *argv[1:]]
    uvicorn_main()


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
