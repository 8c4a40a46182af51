"""systemd's notify protocol (sd_notify(3)) without libsystemd: datagrams to $NOTIFY_SOCKET."""

from __future__ import annotations

import os
import socket


class Notifier:
    """Sends READY=1, STATUS=…, WATCHDOG=1, STOPPING=1; a no-op when not under systemd."""

    def __init__(self) -> None:
        addr = os.environ.get("NOTIFY_SOCKET")
        self.address = ""  # the socket's address (only used when ``sock`` is not None)
        self.sock: socket.socket | None = None
        if addr:
            self.address = "\0" + addr[1:] if addr.startswith("@") else addr
            self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        usec = os.environ.get("WATCHDOG_USEC")
        pid = os.environ.get("WATCHDOG_PID")
        self.watchdog_s: float | None = None
        if usec and (not pid or int(pid) == os.getpid()):
            self.watchdog_s = int(usec) / 1e6

    def send(self, *lines: str) -> None:
        """Never blocks: a full receive queue (nobody reading) drops the datagram."""
        if self.sock is not None:
            try:
                self.sock.sendto("\n".join(lines).encode(), socket.MSG_DONTWAIT, self.address)
            except OSError:
                pass

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
