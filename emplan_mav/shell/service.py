"""systemd service notification (``sd_notify``) without a dependency.

The protocol: newline-separated ``KEY=VALUE`` assignments in one datagram to the
AF_UNIX socket named by ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract
namespace). With the variable unset every call is a no-op, so the daemon runs the same
outside systemd. ``$WATCHDOG_USEC`` (set by ``WatchdogSec=``) tells how often to ping;
systemd also sets ``$WATCHDOG_PID``, and a ping is meant only if it names this process.
"""

from __future__ import annotations

import logging
import os
import socket
from collections.abc import Mapping

log = logging.getLogger(__name__)


class Notifier:
    """Send READY / STATUS / WATCHDOG / RELOADING / STOPPING to systemd."""

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self._address: str | bytes | None = None
        addr = env.get("NOTIFY_SOCKET", "")
        if addr.startswith("@"):
            self._address = b"\0" + addr[1:].encode()
        elif addr.startswith("/"):
            self._address = addr
        elif addr:
            log.warning("NOTIFY_SOCKET is neither a path nor @abstract: ignored",
                        extra={"notify_socket": addr})
        self.watchdog_interval_s: float | None = None
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        if usec.isdigit() and int(usec) > 0 and (not pid or pid == str(os.getpid())):
            self.watchdog_interval_s = int(usec) / 1e6
        self._sock: socket.socket | None = None
        self.sent = 0
        self.failed = 0

    @property
    def enabled(self) -> bool:
        return self._address is not None

    def notify(self, **assignments: str | int) -> bool:
        """Send ``KEY=VALUE`` lines (keys upper-cased); False when disabled or failed."""
        if self._address is None:
            return False
        lines = []
        for k, v in assignments.items():
            text = str(v).replace("\n", " ")
            lines.append(f"{k.upper()}={text}")
        data = "\n".join(lines).encode("utf-8", errors="replace")
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            self._sock.sendto(data, self._address)
        except OSError as exc:
            self.failed += 1
            log.warning("systemd notify failed", extra={"error": str(exc)})
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        if status is None:
            return self.notify(READY=1)
        return self.notify(READY=1, STATUS=status)

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text)

    def watchdog(self) -> bool:
        return self.notify(WATCHDOG=1)

    def reloading(self) -> bool:
        return self.notify(RELOADING=1)

    def stopping(self) -> bool:
        return self.notify(STOPPING=1)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


__all__ = ["Notifier"]
