"""systemd notifications (sd_notify protocol) without a dependency: READY=1, WATCHDOG=1, STOPPING=1.

Each call is a no-op returning False when the process was not started by systemd with
Type=notify (no $NOTIFY_SOCKET). The app calls notify_ready() once the vehicle link and camera are up,
and notify_watchdog() only from the healthy control loop, so a hung loop gets the service restarted.
"""

from __future__ import annotations

import os
import socket


def notify(state: str) -> bool:
    """Send one notification line ("READY=1", "STATUS=...") to $NOTIFY_SOCKET; False if there is none."""
    addr = os.environ.get("NOTIFY_SOCKET", "")
    if not addr:
        return False
    if addr[0] == "@":  # abstract socket namespace
        addr = "\0" + addr[1:]
    elif addr[0] != "/":
        return False
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
        try:
            sock.connect(addr)
            sock.sendall(state.encode("utf-8"))
        except OSError:
            return False
    return True


def notify_ready(status: str = "") -> bool:
    """The service is up (systemd's start job completes)."""
    return notify("READY=1" + (f"\nSTATUS={status}" if status else ""))


def notify_watchdog() -> bool:
    """Feed the watchdog (WatchdogSec); call at least twice per watchdog_interval_s()."""
    return notify("WATCHDOG=1")


def notify_stopping() -> bool:
    """The service is shutting down on purpose."""
    return notify("STOPPING=1")


def notify_status(text: str) -> bool:
    """Free-form status shown by `systemctl status`."""
    return notify(f"STATUS={text}")


def watchdog_interval_s() -> float | None:
    """The watchdog period systemd expects for this process ($WATCHDOG_USEC), or None if disabled."""
    usec = os.environ.get("WATCHDOG_USEC", "")
    pid = os.environ.get("WATCHDOG_PID", "")
    if not usec.isdigit() or int(usec) == 0:
        return None
    if pid and pid.isdigit() and int(pid) != os.getpid():
        return None
    return int(usec) / 1e6
