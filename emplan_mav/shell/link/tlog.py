"""MAVLink telemetry logs (``.tlog``), the format of MAVProxy and pymavlink's tools.

Each entry is an 8-byte big-endian count of microseconds since the Unix epoch (wall
clock, when the frame was received or sent) followed by one raw MAVLink frame. Both
directions go into the same file; readers tell them apart by system/component id.
"""

from __future__ import annotations

import logging
import os
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import TracebackType

from emplan_mav.shell.link.codec import Codec, frame_length
from emplan_mav.shell.link.decode import Decoder, Item

log = logging.getLogger(__name__)

_TS = struct.Struct(">Q")


class TlogWriter:
    """Append frames to a .tlog. Buffered; flushed every ``flush_interval_s`` (wall)."""

    def __init__(self, path: str | os.PathLike[str], *, flush_interval_s: float = 1.0,
                 wall_clock: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self._f = self.path.open("ab")
        self._wall = wall_clock
        self._flush_interval_s = flush_interval_s
        self._last_flush = wall_clock()
        self.frames = 0

    def write(self, frame: bytes, t_unix_s: float | None = None) -> None:
        """Log one raw frame (received or sent)."""
        now = self._wall() if t_unix_s is None else t_unix_s
        self._f.write(_TS.pack(max(0, int(now * 1e6))) + frame)
        self.frames += 1
        if now - self._last_flush >= self._flush_interval_s:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        self._f.flush()

    def close(self) -> None:
        if not self._f.closed:
            self._f.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def iter_frames(path: str | os.PathLike[str]) -> Iterator[tuple[float, bytes]]:
    """(Unix time s, raw frame) for each entry. A damaged entry is skipped by hunting
    byte by byte for the next plausible timestamp + start-of-frame."""
    data = Path(path).read_bytes()
    i, n, skipped = 0, len(data), 0
    while i + 8 < n:
        flen = frame_length(data, i + 8)
        if flen is None or i + 8 + flen > n:
            i += 1
            skipped += 1
            continue
        (us,) = _TS.unpack_from(data, i)
        yield us * 1e-6, data[i + 8:i + 8 + flen]
        i += 8 + flen
    if skipped or i < n:
        log.info("tlog damaged entries skipped", extra={"path": str(path),
                                                         "skipped_bytes": skipped + n - i})


def iter_records(path: str | os.PathLike[str], *, codec: Codec | None = None,
                 decoder: Decoder | None = None) -> Iterator[Item]:
    """Records and link events (e.g. VehicleRebooted) decoded from a .tlog, in order.

    Each entry is fed to the codec as one datagram, so a damaged frame cannot swallow its
    neighbours. Signed frames are accepted unverified unless ``codec`` has a key.
    """
    for _, item in iter_timed_records(path, codec=codec, decoder=decoder):
        yield item


def iter_timed_records(path: str | os.PathLike[str], *, codec: Codec | None = None,
                       decoder: Decoder | None = None) -> Iterator[tuple[float, Item]]:
    """Like :func:`iter_records`, with each item's log (wall clock, Unix s) timestamp."""
    codec = codec or Codec(datagram=True)
    decoder = decoder or Decoder()
    for t_unix_s, frame in iter_frames(path):
        for msg in codec.feed(frame):
            for item in decoder.decode(msg):
                yield t_unix_s, item


__all__ = ["TlogWriter", "iter_frames", "iter_records", "iter_timed_records"]
