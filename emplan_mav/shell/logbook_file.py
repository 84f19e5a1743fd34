"""The pack logbook's file: ``state_dir/packs.json`` (the model is
``emplan_mav.core.energy.pack_logbook``).

* JSON, indented (one field a line, so a parse error's line points at the damage),
  ``format`` and ``version`` first.
* Writes are atomic: the whole logbook goes to a temporary file beside it, fsync'd, renamed
  over the old one, and the directory fsync'd. A SIGKILL at any point leaves either the old
  logbook or the new one, never a mix; a stale temporary file is ignored (and overwritten by
  the next write of the same process id).
* Read-modify-write under an exclusive ``flock`` of ``packs.json.lock``, so the daemon's
  end-of-flight update and an operator's ``emplan-mav packs charged`` do not lose each
  other's record.
* A damaged file is refused (:class:`LogbookFileError`: the file, and the line of a JSON
  error or the field that does not fit); it is never overwritten, so the operator can
  repair or remove it. The daemon then flies on the label's prior and says so.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path

from emplan_mav.core.energy.pack_logbook import LogbookError, PackRecord, from_json, to_json
from emplan_mav.shell.atomicfile import atomic_write

__all__ = ["LOGBOOK_NAME", "LogbookFileError", "load", "logbook_path", "save", "update"]

LOGBOOK_NAME = "packs.json"
#: a logbook larger than this is refused (20 flights × a few packs is a few tens of kB)
MAX_LOGBOOK_BYTES = 4 * 1024 * 1024


class LogbookFileError(Exception):
    """The logbook file cannot be used: ``path`` and ``reason`` (a line or a field)."""

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason


def logbook_path(state_dir: Path) -> Path:
    return state_dir / LOGBOOK_NAME


def load(path: Path) -> dict[str, PackRecord]:
    """The records of ``path`` (none when it does not exist); :class:`LogbookFileError`
    when it cannot be read or does not fit the format."""
    try:
        with path.open("rb") as f:
            data = f.read(MAX_LOGBOOK_BYTES + 1)
    except FileNotFoundError:
        return {}
    except OSError as exc:
        raise LogbookFileError(path, f"cannot read: {exc.strerror or exc}") from None
    if len(data) > MAX_LOGBOOK_BYTES:
        raise LogbookFileError(path, f"larger than {MAX_LOGBOOK_BYTES} bytes")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise LogbookFileError(path, f"not UTF-8 text (byte {exc.start})") from None
    try:
        body = json.loads(text)
    except json.JSONDecodeError as exc:
        raise LogbookFileError(path, f"line {exc.lineno}, column {exc.colno}: {exc.msg}"
                               ) from None
    except RecursionError:
        raise LogbookFileError(path, "nested too deeply") from None
    try:
        return from_json(body)
    except LogbookError as exc:
        raise LogbookFileError(path, f"field {exc.field}: {exc.reason}" if exc.field
                               else exc.reason) from None


def _dump(records: dict[str, PackRecord]) -> bytes:
    return (json.dumps(to_json(records), indent=1, allow_nan=False) + "\n").encode("utf-8")


def save(path: Path, records: dict[str, PackRecord]) -> None:
    """Replace ``path`` atomically by ``records`` (temporary file, fsync, rename, fsync of
    the directory)."""
    atomic_write(path, _dump(records), mode=0o644)


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    fd = os.open(path.with_name(path.name + ".lock"), os.O_RDWR | os.O_CREAT | os.O_CLOEXEC,
                 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def update(path: Path,
           change: Callable[[dict[str, PackRecord]], dict[str, PackRecord]]
           ) -> dict[str, PackRecord]:
    """Read, change and write the logbook under its lock; the records written. A damaged
    logbook is not overwritten (:class:`LogbookFileError`)."""
    with _locked(path):
        records = change(dict(load(path)))
        save(path, records)
        return records
