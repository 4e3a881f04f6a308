"""``fcpd trials``: list, export and import the trial store (SQLite file or PostgreSQL)."""

from __future__ import annotations

import argparse
import contextlib
import os
import stat
import sys
from pathlib import Path

from fcpd.fileio import stdout_gone
from fcpd.statedir import fsync_dir
from fcpd.tuner.store import (
    SqliteTrialStore,
    StoreError,
    Trial,
    TrialStore,
    default_store_path,
    is_postgres_url,
    open_trial_store,
    parse_trials,
)


def _shown(text: str) -> str:
    """``text`` on one line: a line break or other control character (an imported
    material may hold one) is shown escaped, so each trial stays one line."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _line(t: Trial) -> str:
    rmse = "   —   " if t.rmse_n is None else f"{t.rmse_n:.4f}"
    return (f"{t.id:>6}  {_shown(t.print_id):<36} w{t.window_index:<4}"
            f" {_shown(t.material)}/{_shown(t.geometry)}"
            f"  F_r {t.reference_n:.3f} N  Kp={t.kp:.2f} Ki={t.ki:.2f} Kd={t.kd:.2f}"
            f" Kdd={t.kdd:.2f}  RMSE {rmse} N  {t.status}")


def _list(store: TrialStore, args: argparse.Namespace) -> int:
    trials = store.trials(material=args.material, geometry=args.geometry,
                          print_id=args.print_id)
    if args.last:
        trials = trials[-args.last:]
    for t in trials:
        print(_line(t))
    print(f"{len(trials)} trial(s) in {store.location}", file=sys.stderr)
    return 0


def _export(store: TrialStore, args: argparse.Namespace) -> int:
    if args.output and isinstance(store, SqliteTrialStore) and _is_store_file(
            Path(args.output), store.path):
        # It wrote the export over the store and said nothing (exit 0).
        print(f"{args.output}: that is the trial store itself (or one of its files);"
              " export to another file", file=sys.stderr)
        return 2
    if args.output and _is_sqlite_file(Path(args.output)):
        # Another store, say: an export used to replace it without a word.
        print(f"{args.output}: that is an SQLite database (another trial store?);"
              " export to another file", file=sys.stderr)
        return 2
    text = store.export(args.format)
    try:
        if args.output:
            _write_export(Path(args.output), text.encode("utf-8"))
        else:
            _write_stdout(text)
    except BrokenPipeError:
        raise  # `fcpd trials export | head`: run_trials ends quietly
    except OSError as exc:
        print(f"{args.output or 'stdout'}: cannot write: {exc.strerror or exc}",
              file=sys.stderr)
        return 2
    return 0


def _write_stdout(text: str) -> None:
    """``text`` to stdout, all of it or an OSError."""
    try:
        fd = sys.stdout.fileno()
    except (OSError, ValueError):  # no descriptor (a caller's capture): its own write
        sys.stdout.write(text)
        sys.stdout.flush()
        return
    sys.stdout.flush()
    _write_all(fd, text.encode("utf-8"))


def _write_all(fd: int, data: bytes) -> None:
    """Write all of ``data`` to ``fd``, or raise. (Python's buffered stdout let a short
    write pass: an export into a full disk or past `ulimit -f` was cut short, exit 0.)"""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


def _write_export(path: Path, data: bytes) -> None:
    """Put ``data`` at ``path``. A regular file (or a new one) gets it whole or not at all:
    written beside it, synced, then renamed over it, with the old file's mode and (where
    this user may) owner; through a symlink, at its target. (Writing in place, a full disk
    left a cut export where a whole one had been.) Anything else, a FIFO or a device
    (`-o >(gzip > x.gz)`, `/dev/stdout`), is written in place, as before."""
    try:
        st: os.stat_result | None = path.stat()  # through any symlink
    except FileNotFoundError:
        st = None
    if st is not None and not stat.S_ISREG(st.st_mode):
        # By its own name: /dev/stdout resolves to /proc/self/fd/pipe:[…], which is no path.
        with path.open("wb", buffering=0) as f:
            _write_all(f.fileno(), data)
        return
    target = path.resolve()
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)  # less the umask
        try:
            if st is not None:
                os.fchmod(fd, stat.S_IMODE(st.st_mode))  # not less the umask: as it was
                with contextlib.suppress(OSError):
                    os.fchown(fd, st.st_uid, st.st_gid)
            _write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    with contextlib.suppress(OSError):  # the rename itself, on disk
        fsync_dir(target.parent)


def _is_sqlite_file(path: Path) -> bool:
    """Whether ``path`` is a regular file that starts as an SQLite database does (a FIFO is
    not opened: that waited for a writer, for ever)."""
    try:
        if not stat.S_ISREG(path.stat().st_mode):
            return False
        with path.open("rb") as f:
            return f.read(16) == b"SQLite format 3\x00"
    except OSError:
        return False


def _is_store_file(out: Path, store: Path) -> bool:
    """Whether ``out`` is the SQLite store or its WAL, shared-memory or journal file."""
    for suffix in ("", "-wal", "-shm", "-journal"):
        twin = store.with_name(store.name + suffix)
        try:
            if out.resolve() == twin.resolve() or (out.exists() and out.samefile(twin)):
                return True
        except OSError:
            continue
    return False


def _migrate(store: TrialStore, args: argparse.Namespace) -> int:
    # Opening the store for writing created or migrated it; say where it stands.
    print(f"{store.location}: schema version {store.schema_version}")
    return 0


def _read_import(path: Path) -> list[Trial]:
    """The import file's trials, read and checked before any store is opened (a typo or a
    bad record must not leave an empty store behind). Bytes, decoded: a quoted CSV field
    keeps its \\r."""
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise StoreError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    except UnicodeDecodeError as exc:
        raise StoreError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    return parse_trials(text, str(path))


def _import(store: TrialStore, args: argparse.Namespace) -> int:
    # All or nothing: a bad record anywhere means nothing is added (the file's own checks
    # ran in _read_import; the store still refuses a window it already has).
    ids = store.add_many(args.import_trials)
    print(f"imported {len(ids)} trial(s) into {store.location}")
    return 0


ACTIONS = {"list": _list, "export": _export, "import": _import, "migrate": _migrate}
# list and export open the store read-only: no write lock taken, no writer waited for,
# nothing created or migrated (until 2026-12-20 a list gave any SQLite file fcpd's tables,
# and failed after 10 s while an import held the write lock).
READ_ONLY = ("list", "export")


def run_trials(args: argparse.Namespace) -> int:
    """Entry point of ``fcpd trials``; returns the exit code (130 after Ctrl-C)."""
    try:
        return _run_trials(args)
    except KeyboardInterrupt:
        # A traceback said nothing useful (found by review). An import is one transaction,
        # so it went in whole or not at all; which, the store says.
        what = (" (an import adds all its trials or none: `fcpd trials list` shows which)"
                if args.trials_command == "import" else "")
        print(f"fcpd trials {args.trials_command}: interrupted{what}", file=sys.stderr)
        return 130


def _run_trials(args: argparse.Namespace) -> int:
    where: str | Path = args.store or default_store_path()
    if args.config:
        from fcpd.config import ConfigError, load_config

        try:
            cfg = load_config(args.config)
        except ConfigError as exc:
            print(exc, file=sys.stderr)
            return 2
        # Without [store] path the daemon's default is the state directory of the user it
        # runs as (the service: XDG_STATE_HOME=/var/lib), which this user may not share.
        where = cfg.store.url or cfg.store.path or default_store_path()
    if (not is_postgres_url(str(where)) and args.trials_command in READ_ONLY
            and not Path(where).exists()):
        print(f"{where}: no trial store yet (run fcpd --simulate, or pass --store)",
              file=sys.stderr)
        return 2
    try:
        if args.trials_command == "import":
            args.import_trials = _read_import(Path(args.file))
        store = open_trial_store(where, interactive=True,
                                 read_only=args.trials_command in READ_ONLY)
    except StoreError as exc:
        print(exc, file=sys.stderr)
        return 2
    try:
        return ACTIONS[args.trials_command](store, args)
    except StoreError as exc:
        print(exc, file=sys.stderr)
        return 2
    except BrokenPipeError:
        stdout_gone()  # `fcpd trials list | head`
        return 0
    finally:
        store.close()
