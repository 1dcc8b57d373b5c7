"""Which code produced a result (issue 18): the package version and, in a git checkout, the
commit with a dirty flag — ``0.1.0+g1a2b3c4d5e6f`` or ``0.1.0+g1a2b3c4d5e6f.dirty``.

Runs and model versions record it; the report lists it for every run. Outside a checkout (an
installed wheel, a container image) it is the package version alone, or the commit that the
``EMS_CODE_COMMIT`` setting names (a build argument of the image).
"""

from __future__ import annotations

import functools
import subprocess
from importlib import metadata
from pathlib import Path

from pydantic_settings import BaseSettings, SettingsConfigDict

DISTRIBUTION = "resems"
REPO_ROOT = Path(__file__).resolve().parent.parent
COMMIT_DIGITS = 12
GIT_TIMEOUT_S = 5.0


class _VersionSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="EMS_", extra="ignore")
    code_commit: str | None = None


def package_version() -> str:
    try:
        return metadata.version(DISTRIBUTION)
    except metadata.PackageNotFoundError:
        return "0+unknown"


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(REPO_ROOT), *args], capture_output=True,
                             text=True, timeout=GIT_TIMEOUT_S, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout if out.returncode == 0 else None


def git_commit() -> tuple[str, bool] | None:
    """(commit, dirty) of the checkout this code runs from, None outside one. Dirty: a tracked
    file differs from the commit (untracked files do not count)."""
    if not (REPO_ROOT / ".git").exists():
        return None
    head = _git("rev-parse", "HEAD")
    if head is None:
        return None
    status = _git("status", "--porcelain", "--untracked-files=no")
    return head.strip(), bool(status and status.strip())


@functools.cache
def code_version() -> str:
    """The package version with the commit (and ``.dirty``) as a local version label."""
    base = package_version()
    found = git_commit()
    if found is not None:
        commit, dirty = found
        return f"{base}+g{commit[:COMMIT_DIGITS]}" + (".dirty" if dirty else "")
    configured = _VersionSettings().code_commit
    if configured:
        return f"{base}+g{configured[:COMMIT_DIGITS]}"
    return base
