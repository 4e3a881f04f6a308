"""systemd's notify protocol (sd_notify), without a dependency.

Under ``Type=notify`` systemd passes ``NOTIFY_SOCKET`` (a Unix datagram socket, possibly in
the abstract namespace when it starts with ``@``) and, with ``WatchdogSec=``,
``WATCHDOG_USEC`` (and ``WATCHDOG_PID``, the process it is meant for). Outside systemd
they are absent and every call is a cheap no-op.
Sends never block: a full or missing socket loses the message, never the control loop.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """Sends READY / STATUS / WATCHDOG / STOPPING to the service manager, if there is one."""

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        path = env.get("NOTIFY_SOCKET", "")
        self.address: str | None = None
        if path:
            self.address = "\0" + path[1:] if path.startswith("@") else path
        usec = env.get("WATCHDOG_USEC", "")
        self.watchdog_s: float | None = int(usec) / 1e6 if usec.isdigit() and int(usec) else None
        # As sd_watchdog_enabled(3): a WATCHDOG_PID that is not this process (a wrapper
        # script's, inherited) means the watchdog is someone else's, and so are its pings.
        pid = env.get("WATCHDOG_PID", "")
        self._watchdog_ours = not pid or (pid.isdigit() and int(pid) == os.getpid())
        if not self._watchdog_ours:
            self.watchdog_s = None
        self._sock: socket.socket | None = None

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, message: str) -> bool:
        """Send one notification; True if it went out."""
        if self.address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._sock.setblocking(False)
            self._sock.sendto(message.encode(), self.address)
        except OSError:
            return False
        return True

    def ready(self, status: str = "") -> bool:
        return self.send("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def status(self, text: str) -> bool:
        return self.send(f"STATUS={text}")

    def watchdog(self) -> bool:
        """Ping the watchdog; nothing when ``WATCHDOG_PID`` names another process."""
        return self._watchdog_ours and self.send("WATCHDOG=1")

    def stopping(self) -> bool:
        return self.send("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
