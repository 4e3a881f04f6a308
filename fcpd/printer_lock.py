"""One ``fcpd run`` per printer on a machine: a lock on the printer's links.

The restart interlock's file refuses a second daemon that shares it, but a daemon started
from a shell keeps its interlock in its own state directory, and so reached the links of a
printer the service was driving: its connections to the sensor and the stepper agent
knocked the running print's links down (``link_lost``) before it found the status port
taken (a review, 2026-12-21). So before any link is opened the daemon binds an abstract
Unix socket named after the printer's sensor and stepper links. The kernel holds such a
name for the process that bound it and frees it when that process ends, kill -9 included:
nothing stale is left to clean up, and no file permissions come into it (the service's
user and a person's shell see the same names). Linux only; elsewhere nothing is locked.

It catches a second daemon on this machine naming the same links the same way; the same
peer spelt otherwise (``localhost`` for ``127.0.0.1``) or a daemon on another machine is
not caught.
"""

from __future__ import annotations

import hashlib
import socket
import sys

from fcpd.config import FcpdConfig


class PrinterBusyError(Exception):
    """Another fcpd on this machine drives the printer these links reach."""


def printer_links(cfg: FcpdConfig) -> list[str]:
    """The links that make a printer this daemon's: its sensor's and its stepper's."""
    links = cfg.links
    return [f"{name}={link.url}" for name, link in (("sensor", links.sensor),
                                                    ("stepper", links.stepper))
            if link is not None]


def hold_printer(cfg: FcpdConfig) -> socket.socket | None:
    """Take the printer's lock for as long as the returned socket stays open (close it at
    the end; the process's end frees it too). None when there is nothing to lock (the
    simulated printer, no links) or the platform has no abstract sockets. Raises
    :class:`PrinterBusyError` naming the links when another process holds it."""
    links = printer_links(cfg)
    if cfg.run.hal != "links" or not links or not sys.platform.startswith("linux"):
        return None
    digest = hashlib.sha256("\n".join(links).encode("utf-8")).hexdigest()[:24]
    lock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        lock.bind(f"\0fcpd-printer-{digest}")
    except OSError as exc:
        lock.close()
        raise PrinterBusyError(
            f"another fcpd on this machine drives this printer ({', '.join(links)}): stop"
            " it first (systemctl stop fcpd, or its shell); a second daemon's connections"
            f" would knock the running print's links down ({exc.strerror or exc})") from exc
    return lock
