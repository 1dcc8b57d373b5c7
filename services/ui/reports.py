"""The study reports the page may show: an index built by listing ``<data dir>/reports``.

No path is ever built from a request (issue 28): a request's study and file names are looked
up in :func:`report_index`, a mapping made by listing the reports directory, and only a name
from that listing is opened — relative to a directory descriptor, with ``O_NOFOLLOW``, so
that a folder or file swapped for a symbolic link between the listing and the opening is not
followed either. A report is a real directory (not a symbolic link) directly under the
reports directory holding a regular ``report.md``; its files are the regular files (not
symbolic links, FIFOs or devices) directly in it whose names :data:`REPORT_FILE` accepts.
Anything else — ``..``, an absolute path, a link out of the reports directory — is simply not
in the index: :class:`NotFound`, whose message names no server path.
"""

from __future__ import annotations

import os
import re
import stat
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import BinaryIO

from shared.errors import NotFound

REPORT_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$")
"""A report folder's name: no leading dot (no ``.``, ``..`` or hidden folders), ≤ 64 chars."""
REPORT_FILE = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}\.(png|svg|csv|md|json)$")
"""A servable file of a report: a figure, a table, the markdown or a JSON summary."""
REPORT_MARKER = "report.md"
"""A folder is a study report when it holds this file (``ems study`` writes it last)."""
READ_CHUNK_BYTES = 64 * 1024
"""How much of a report file one read of the streamed answer takes [B]."""

_DIR_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW | os.O_CLOEXEC
# O_NONBLOCK: a FIFO swapped in after the listing must not hang the worker in open();
# it is refused by the S_ISREG check right after.
_FILE_FLAGS = os.O_RDONLY | os.O_NOFOLLOW | os.O_CLOEXEC | os.O_NONBLOCK


@dataclass(frozen=True)
class Report:
    """One study report as listed: its folder's name, its files, when it was written."""

    name: str
    files: frozenset[str]
    modified_utc: datetime
    """``report.md``'s modification time."""

    @property
    def figures(self) -> list[str]:
        return sorted(f for f in self.files if f.endswith((".png", ".svg")))


def _regular_files(folder: os.DirEntry[str]) -> dict[str, os.stat_result]:
    """The regular files directly in a folder (no links, no subfolders), by name."""
    out: dict[str, os.stat_result] = {}
    with os.scandir(folder.path) as it:
        for entry in it:
            if entry.is_file(follow_symlinks=False):
                out[entry.name] = entry.stat(follow_symlinks=False)
    return out


def report_index(reports_dir: Path) -> dict[str, Report]:
    """Every study report under ``reports_dir`` by name (empty when there is no such dir).

    The reports directory itself is configuration (``EMS_DATA_DIR``) and may be a link; what
    lies in it may not.
    """
    try:
        entries = list(os.scandir(reports_dir))
    except (FileNotFoundError, NotADirectoryError):
        return {}
    index: dict[str, Report] = {}
    for entry in entries:
        if not (REPORT_NAME.match(entry.name) and entry.is_dir(follow_symlinks=False)):
            continue
        files = _regular_files(entry)
        marker = files.get(REPORT_MARKER)
        if marker is None:
            continue
        index[entry.name] = Report(
            name=entry.name,
            files=frozenset(f for f in files if REPORT_FILE.match(f)),
            modified_utc=datetime.fromtimestamp(marker.st_mtime, UTC))
    return index


def find_report(reports_dir: Path, study: str) -> Report:
    """The listed report named ``study``; NotFound for any name the listing does not hold."""
    report = report_index(reports_dir).get(study)
    if report is None:
        raise NotFound("no such study report in the data directory", study=study)
    return report


def listed_file(report: Report, name: str) -> str:
    """The listed file of ``report`` named ``name``; NotFound for anything else."""
    for listed in report.files:
        if listed == name:
            return listed
    raise NotFound("the study report has no such file", study=report.name, file=name)


@contextmanager
def open_report_file(reports_dir: Path, report: Report, name: str) -> Iterator[BinaryIO]:
    """Open a listed file of a listed report for reading, following no link on the way.

    ``report`` and ``name`` come from :func:`report_index` (:func:`listed_file`), never from a
    request. Something replaced since the listing (a link, a FIFO, a removed file) is
    NotFound.
    """
    fd = _open_listed(reports_dir, report.name, name)
    with os.fdopen(fd, "rb") as fh:
        yield fh


def _open_listed(reports_dir: Path, folder: str, name: str) -> int:
    root = os.open(reports_dir, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        try:
            d = os.open(folder, _DIR_FLAGS, dir_fd=root)
        except OSError:
            raise NotFound("no such study report in the data directory",
                           study=folder) from None
        try:
            fd = os.open(name, _FILE_FLAGS, dir_fd=d)
        except OSError:
            raise NotFound("the study report has no such file", study=folder,
                           file=name) from None
        finally:
            os.close(d)
    finally:
        os.close(root)
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode):
        os.close(fd)
        raise NotFound("the study report has no such file", study=folder, file=name)
    os.set_blocking(fd, True)
    return fd


@dataclass
class OpenedFile:
    """A listed report file, open: its size and its bytes in chunks, for a streamed answer.

    Opened before the answer starts (so a vanished file is a 404, not a cut-off 200);
    :meth:`close` is idempotent, for the answer's background task in case the client left
    before the first chunk was read.
    """

    fh: BinaryIO
    size_bytes: int

    def chunks(self) -> Iterator[bytes]:
        """At most ``size_bytes`` (the answer's Content-Length), even if the file grows."""
        left = self.size_bytes
        try:
            while left > 0 and (block := self.fh.read(min(READ_CHUNK_BYTES, left))):
                left -= len(block)
                yield block
        finally:
            self.fh.close()

    def close(self) -> None:
        self.fh.close()


def open_for_answer(reports_dir: Path, report: Report, name: str) -> OpenedFile:
    """:func:`open_report_file` for a streamed answer (see :class:`OpenedFile`)."""
    fh = os.fdopen(_open_listed(reports_dir, report.name, name), "rb")
    return OpenedFile(fh, os.fstat(fh.fileno()).st_size)
