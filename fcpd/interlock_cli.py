"""``fcpd interlock show|clear``: the restart interlock's file, while no daemon needs it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from fcpd.config import ConfigError, load_config
from fcpd.interlock import (
    InterlockBusyError,
    InterlockError,
    clear,
    default_interlock_path,
    read_state,
)

EXIT_BUSY = 1


def add_interlock_command(sub: Any) -> None:
    """Register ``fcpd interlock`` on the top-level subparsers."""
    p = sub.add_parser(
        "interlock", help="the restart interlock: show it, or clear it offline",
        description="After a fault nobody re-armed, or an exit without a clean stop, "
        "`fcpd run` starts faulted and waits for `fcpd rearm`. `clear` acknowledges it "
        "offline (no daemon running on the file): the next start arms as configured.")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--path", metavar="FILE",
                       help="the interlock file (default: $XDG_STATE_HOME/fcpd/interlock.json)")
    where.add_argument("--config", metavar="FILE",
                       help="the file a daemon's config names ([run] interlock_path)")
    acts = p.add_subparsers(dest="interlock_command", metavar="ACTION", required=True)
    acts.add_parser("show", help="what the last fcpd run left: its pid, clean stop, fault")
    acts.add_parser("clear", help="acknowledge: the next fcpd run starts as configured")


def _path(args: argparse.Namespace) -> Path:
    if args.path:
        return Path(args.path)
    if args.config:
        cfg = load_config(args.config)
        if cfg.run.interlock_path:
            return Path(cfg.run.interlock_path)
    return default_interlock_path()


def run_interlock(args: argparse.Namespace) -> int:
    """0 done; 1 a daemon runs on the file (clear); 2 a bad config or file."""
    try:
        path = _path(args)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    return _show(path) if args.interlock_command == "show" else _clear(path)


def _show(path: Path) -> int:
    try:
        state = read_state(path)
    except InterlockError as exc:
        print(f"fcpd: {exc}", file=sys.stderr)
        return 2
    if state is None:
        print(f"{path}: no interlock file: the next fcpd run starts as configured")
    else:
        sys.stdout.write(state.as_json())
    return 0


def _clear(path: Path) -> int:
    try:
        existed, cleared = clear(path)
    except InterlockBusyError as exc:
        print(f"fcpd: {exc}; while it runs, `fcpd rearm` re-arms it (after checking the"
              " printer)", file=sys.stderr)
        return EXIT_BUSY
    except OSError as exc:
        print(f"fcpd: {path}: cannot clear: {exc}", file=sys.stderr)
        return 2
    if not existed:
        print(f"{path}: nothing to clear")
        return 0
    if cleared is None:
        print(f"{path}: cleared an unreadable file (kept as {path.name}.bad); the next"
              " fcpd run starts as configured")
        return 0
    what = (f"the fault {cleared.fault.get('kind')}" if cleared.fault is not None else
            "no clean stop" if not cleared.clean_exit else "a clean stop")
    print(f"{path}: cleared ({what}; pid {cleared.pid}, started {cleared.started_at});"
          " the next fcpd run starts as configured")
    return 0
