"""systemd's notification protocol (sd_notify), without libsystemd.

A unit with ``Type=notify`` and ``WatchdogSec=`` gives the service ``NOTIFY_SOCKET`` (a Unix
datagram socket, ``@`` for the abstract namespace) and ``WATCHDOG_USEC``; the service sends
``READY=1`` once it serves, ``WATCHDOG=1`` at least every half ``WATCHDOG_USEC`` while it is
healthy, and ``STOPPING=1``. Without ``NOTIFY_SOCKET`` every call is a no-op.
"""

from __future__ import annotations

import os
import socket

__all__ = ["notify", "watchdog_interval_s"]


def notify(message: str, environ=None) -> bool:
    """Send one notification; False when there is no socket or it cannot be reached."""
    env = os.environ if environ is None else environ
    path = env.get("NOTIFY_SOCKET")
    if not path:
        return False
    if path.startswith("@"):
        path = "\0" + path[1:]
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.connect(path)
            s.sendall(message.encode())
    except OSError:
        return False
    return True


def watchdog_interval_s(environ=None) -> float | None:
    """Half the watchdog period systemd set for this process, or None without a watchdog."""
    env = os.environ if environ is None else environ
    usec, pid = env.get("WATCHDOG_USEC"), env.get("WATCHDOG_PID")
    try:
        if not usec or (pid and int(pid) != os.getpid()):
            return None
        return int(usec) / 2e6
    except ValueError:
        return None
