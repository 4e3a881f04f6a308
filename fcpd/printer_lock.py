"""One ``fcpd run`` per printer on a machine: a lock on the printer's links.

The restart interlock's file refuses a second daemon that shares it, but a daemon started
from a shell keeps its interlock in its own state directory, and so reached the links of a
printer the service was driving: its connections to the sensor and the stepper agent
knocked the running print's links down (``link_lost``) before it found the status port
taken (a review, 2026-12-21). So before any link is opened the daemon binds an abstract
Unix socket named after each of the printer's links, the sensor's and the stepper's. The
kernel holds such a name for the process that bound it and frees it when that process
ends, kill -9 included: nothing stale is left to clean up, and no file permissions come
into it (the service's user and a person's shell see the same names). Linux only;
elsewhere nothing is locked.

It catches a second daemon on this machine naming one of the same links the same way;
the same peer spelt otherwise (``localhost`` for ``127.0.0.1``) or a daemon on another
machine is not caught.
"""

from __future__ import annotations

import hashlib
import socket
import sys

from fcpd.config import FcpdConfig


class PrinterBusyError(Exception):
    """Another fcpd on this machine drives a link of the printer these links reach."""


class PrinterLock:
    """The locks of one printer's links, held until :meth:`close` (or the process's end)."""

    def __init__(self, sockets: list[socket.socket]) -> None:
        self._sockets = sockets

    def close(self) -> None:
        for s in self._sockets:
            s.close()
        self._sockets = []


def printer_links(cfg: FcpdConfig) -> list[tuple[str, str]]:
    """The links that make a printer this daemon's, as (name, URL): its sensor's and its
    stepper's. (The PLC may serve several printers' daemons: ADS takes several clients.)"""
    links = cfg.links
    return [(name, link.url) for name, link in (("sensor", links.sensor),
                                                ("stepper", links.stepper))
            if link is not None]


def hold_printer(cfg: FcpdConfig) -> PrinterLock | None:
    """Take a lock on each of the printer's links, for as long as the returned lock is not
    closed (the process's end frees them too). One lock a link, by its URL alone: a daemon
    sharing only the sensor knocked it down as surely (a first version locked the pair as
    one name; a review). None when there is nothing to lock (the simulated printer, no
    links) or the platform has no abstract sockets. Raises :class:`PrinterBusyError`
    naming the link another process holds."""
    links = printer_links(cfg)
    if cfg.run.hal != "links" or not links or not sys.platform.startswith("linux"):
        return None
    held: list[socket.socket] = []
    seen: set[str] = set()
    for name, url in links:
        if url in seen:  # one config naming one URL twice locks it once (a test does)
            continue
        seen.add(url)
        digest = hashlib.sha256(url.encode("utf-8")).hexdigest()[:24]
        lock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            lock.bind(f"\0fcpd-link-{digest}")
        except OSError as exc:
            lock.close()
            for s in held:
                s.close()
            raise PrinterBusyError(
                f"another fcpd on this machine drives this printer's {name} link ({url}):"
                " stop it first (systemctl stop fcpd, or its shell); a second daemon's"
                " connections would knock the running print's links down"
                f" ({exc.strerror or exc})") from exc
        held.append(lock)
    return PrinterLock(held)
