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
EXIT_NOTHING = 3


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


# The service's file: its unit sets XDG_STATE_HOME=/var/lib (configs/fcpd.service).
SERVICE_PATH = Path("/var/lib/fcpd/interlock.json")


def _path(args: argparse.Namespace) -> tuple[Path, bool]:
    """The file, and whether it came from this user's environment (no path given)."""
    if args.path:
        return Path(args.path), False
    if args.config:
        cfg = load_config(args.config)
        if cfg.run.interlock_path:
            return Path(cfg.run.interlock_path), False
    return default_interlock_path(), True


def _service_hint(path: Path, from_env: bool) -> str:
    if not from_env or path == SERVICE_PATH:
        return ""
    return (f"\n(this is your own state directory; the service's file is {SERVICE_PATH}:"
            f" fcpd interlock --path {SERVICE_PATH} ...)")


def run_interlock(args: argparse.Namespace) -> int:
    """0 done; 1 a daemon runs on the file (clear); 2 a bad config or file; 3 no file to
    clear."""
    try:
        path, from_env = _path(args)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    hint = _service_hint(path, from_env)
    return _show(path, hint) if args.interlock_command == "show" else _clear(path, hint)


def _show(path: Path, hint: str) -> int:
    try:
        state = read_state(path)
    except InterlockError as exc:
        print(f"fcpd: {exc}", file=sys.stderr)
        return 2
    if state is None:
        print(f"{path}: no interlock file: an fcpd run on it starts as configured{hint}")
    else:
        print(f"{path}:")
        sys.stdout.write(state.as_json())
    return 0


def _clear(path: Path, hint: str) -> int:
    try:
        existed, cleared = clear(path)
    except InterlockBusyError as exc:
        print(f"fcpd: {exc}; while it runs, `fcpd rearm` re-arms it (after checking the"
              " printer)", file=sys.stderr)
        return EXIT_BUSY
    except InterlockError as exc:
        print(f"fcpd: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"fcpd: {path}: cannot clear: {exc}", file=sys.stderr)
        return 2
    if not existed:
        # Not 0: an operator who meant the service's file must not think it cleared.
        print(f"fcpd: {path}: no interlock file here, nothing cleared{hint}", file=sys.stderr)
        return EXIT_NOTHING
    if cleared is None:
        print(f"{path}: cleared an unreadable file (kept as {path.name}.bad); the next"
              " fcpd run starts as configured")
        return 0
    what = (f"the fault {cleared.fault.get('kind')}" if cleared.fault is not None else
            "no clean stop" if not cleared.clean_exit else "a clean stop")
    print(f"{path}: cleared ({what}; pid {cleared.pid}, started {cleared.started_at});"
          " the next fcpd run starts as configured")
    return 0
