"""fcpd's state directory: where its run folders, trial store, interlock file and re-arm
cookie live unless the config names other paths."""

from __future__ import annotations

import os
from pathlib import Path


def state_dir() -> Path:
    """``$XDG_STATE_HOME/fcpd``: ``~/.local/state/fcpd`` for a user, ``/var/lib/fcpd``
    for the service (its unit sets ``XDG_STATE_HOME=/var/lib``). Read at each call, so a
    changed environment (tests, a service's) is followed."""
    state = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(state) / "fcpd"


def fsync_dir(folder: Path) -> None:
    """Make a rename or a new file in ``folder`` durable: fsync the folder itself (a
    crash after ``os.replace`` may otherwise leave the old name on disk)."""
    dir_fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
