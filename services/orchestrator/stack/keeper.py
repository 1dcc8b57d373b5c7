"""The keeper of a stack (issue 26): a second small process that restarts a dead supervisor.

Where no init system restarts ``ems up``'s supervisor, the supervisor starts a keeper
(``python -m services.orchestrator.stack.keeper``, its own session, the supervisor's plan on stdin)
and the two watch each other through their role locks (``locks``): the keeper starts a new
supervisor when the supervisor lock falls free — which adopts the services still running
(``Supervisor.adopt``) — and the supervisor starts a new keeper when the keeper lock does.
The keeper exits when the stack is stopping or gone (its state file says ``stopping``, or
there is none), on SIGTERM (``ems down`` stops it before anything else), and at once when
another keeper holds the role. A supervisor that keeps dying is started again after a
backoff (the stack's restart backoff, doubling up to its maximum); one that exits because
another holds the stack (``EXIT_SUPERSEDED``) is no failure.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import psutil

from services.orchestrator.stack import locks
from services.orchestrator.stack import processes as proc
from services.orchestrator.stack.supervisor import (
    ENV_STACK_ID,
    ENV_STACK_ROLE,
    EXIT_SUPERSEDED,
    KEEPER_LOG_NAME,
    LOCK_WAIT_S,
    ROLE_KEEPER,
    ROLE_SUPERVISOR,
    SUPERVISOR_MODULE,
    configure_logging,
    describe_code,
    send_plan,
)

log = logging.getLogger("resems.keeper")

POLL_S = 0.5
"""How often the keeper looks at the supervisor lock and the state [s]."""
ENDED_PHASES = frozenset({"stopping", "failed"})


class Keeper:
    """Starts a supervisor whenever the stack has none (see the module doc)."""

    def __init__(self, plan: dict[str, Any]) -> None:
        self.plan = plan
        self.state_file = Path(plan["state_file"])
        self.stack_id = str(self.state_file)
        self.lock = locks.RoleLock(locks.role_lock_path(self.state_file, ROLE_KEEPER))
        self.supervisor_lock = locks.role_lock_path(self.state_file, ROLE_SUPERVISOR)
        s = plan["settings"]
        self.backoff_first_s = float(s["restart_backoff_s"])
        self.backoff_max_s = float(s["restart_backoff_max_s"])
        self.stable_s = float(s["restart_stable_s"])
        self.backoff_s = self.backoff_first_s
        self.next_start = 0.0
        self.child: subprocess.Popen[bytes] | None = None
        self.child_since = 0.0
        self.stopping = threading.Event()

    def stack_ended(self) -> str | None:
        """Why the keeper has nothing left to keep (None: the stack is still there)."""
        try:
            body = json.loads(self.state_file.read_text())
        except FileNotFoundError:
            return "the state file is gone (the stack was stopped)"
        except (OSError, ValueError):
            return None   # replaced atomically, so this is no half-written file: look again
        phase = body.get("phase") if isinstance(body, dict) else None
        return f"the stack is {phase}" if phase in ENDED_PHASES else None

    def watch_once(self, now: float) -> None:
        if self.child is not None:
            code = self.child.poll()
            if code is None:
                if now - self.child_since >= self.stable_s:
                    self.backoff_s = self.backoff_first_s
                return   # ours, supervising or still starting
            self.child = None
            if code == EXIT_SUPERSEDED:
                log.info("the supervisor started here left the stack to another one")
            else:
                log.warning("the supervisor started here exited (%s); the next in %.2f s",
                            describe_code(code), self.backoff_s)
                self.next_start = now + self.backoff_s
                self.backoff_s = min(self.backoff_s * 2, self.backoff_max_s)
            return
        if locks.held(self.supervisor_lock) or now < self.next_start:
            return
        ended = self.stack_ended()
        if ended:
            log.info("%s: nothing to keep", ended)
            self.stopping.set()
            return
        log.warning("the supervisor is gone: starting one that adopts the running services")
        self.child = self.spawn_supervisor()
        self.child_since = now

    def spawn_supervisor(self) -> subprocess.Popen[bytes]:
        me = psutil.Process()
        plan = {**self.plan, "adopt": True, "recovery": True,
                "keeper_process": {"pid": me.pid, "create_time": me.create_time(),
                                   "log_file": str(self.log_file())}}
        env = {**os.environ, ENV_STACK_ID: self.stack_id, ENV_STACK_ROLE: ROLE_SUPERVISOR}
        sup_log = Path(plan["data_dir"]) / proc.LOG_DIR_NAME / proc.SUPERVISOR_LOG_NAME
        with open(sup_log, "ab") as fh:
            popen = subprocess.Popen(
                [sys.executable, "-m", SUPERVISOR_MODULE], env=env, stdin=subprocess.PIPE,
                stdout=fh, stderr=subprocess.STDOUT, start_new_session=True, close_fds=True)
        send_plan(popen, plan)
        log.info("started supervisor pid %d", popen.pid)
        return popen

    def log_file(self) -> Path:
        return Path(self.plan["data_dir"]) / proc.LOG_DIR_NAME / KEEPER_LOG_NAME

    def run(self) -> int:
        def on_term(signum: int, _frame: object) -> None:
            log.info("signal %s: exiting", signal.Signals(signum).name)
            self.stopping.set()

        signal.signal(signal.SIGTERM, on_term)
        signal.signal(signal.SIGINT, on_term)
        if not self.lock.acquire(LOCK_WAIT_S):
            log.info("another keeper holds %s: exiting", self.lock.path)
            return 0
        log.info("keeper %d for %s", os.getpid(), self.plan["data_dir"])
        while not self.stopping.wait(POLL_S):
            self.watch_once(time.monotonic())
        return 0


def main() -> int:
    plan = json.load(sys.stdin)
    configure_logging({})
    return Keeper(plan).run()


if __name__ == "__main__":
    sys.exit(main())
