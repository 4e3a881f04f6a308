"""The restart interlock: an unacknowledged fault survives a restart of ``fcpd run``.

A latched fault waits for ``fcpd rearm``. If the process ends first, the next start must not
extrude on its own: systemd restarts a crashed or hung fcpd within seconds, and the printer
PC boots it after a power cut. So ``fcpd run`` keeps one small file (``interlock.json`` in
the state directory) that says which process runs, whether it stopped cleanly and which
fault is latched. A start that finds a latched fault, or no clean stop, comes up faulted
(``restart_interlock``) whatever ``arm_on_start`` says, and waits for ``fcpd rearm`` (or,
with no status endpoint, ``fcpd interlock clear`` before the start). A machine must not
restart by itself after a stop it did not ask for (IEC 60204-1, 7.5); a clean ``SIGTERM``
with nothing latched is a stop it asked for.

The file is replaced atomically (write, fsync, rename, fsync the directory), on a thread of
its own, in the order the event loop asked: the event loop never waits for the disk. A lock
file held for the process's life keeps a second daemon off the same file (two daemons on
one printer would be worse than either) and tells ``fcpd interlock clear`` whether one runs.
"""

from __future__ import annotations

import asyncio
import contextlib
import fcntl
import json
import os
import stat
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import IO, Any

import structlog

from fcpd.loop.guard import Fault, FaultKind
from fcpd.statedir import fsync_dir, state_dir

log = structlog.get_logger("fcpd.interlock")

VERSION = 1


class InterlockError(Exception):
    """The interlock file cannot be used; the message names the file and what is wrong."""


class InterlockBusyError(InterlockError):
    """Another running fcpd (or an ``fcpd interlock clear``) holds the interlock file."""


class NotInterlockError(InterlockError):
    """The path holds something that is not an interlock file, damaged or whole (a
    directory, a config, a trial store): it is never moved aside or replaced."""


# An interlock file is under 1 kB; a bigger file is something else.
MAX_FILE_BYTES = 64 * 1024


@dataclass(frozen=True)
class InterlockState:
    """What one ``fcpd run`` left behind."""

    pid: int
    started_at: str  # ISO 8601, UTC
    clean_exit: bool
    fault: dict[str, Any] | None  # Fault.as_dict() of the fault latched, or None

    def as_json(self) -> str:
        return json.dumps({"version": VERSION, **asdict(self)}, default=str, indent=1) + "\n"


def default_interlock_path() -> Path:
    """``$XDG_STATE_HOME/fcpd/interlock.json`` (``/var/lib/fcpd/interlock.json`` for the
    service, whose unit sets ``XDG_STATE_HOME=/var/lib``)."""
    return state_dir() / "interlock.json"


def _not_ours(path: Path, what: str) -> NotInterlockError:
    return NotInterlockError(
        f"{path}: {what}, not an fcpd interlock file; nothing was changed. Check the path"
        " ([run] interlock_path, or `fcpd interlock --path`; --config takes the daemon's"
        " config). If it is the interlock file, damaged: check the printer, then remove it")


def read_state(path: Path) -> InterlockState | None:
    """The state in ``path``; None if there is no file. Raises InterlockError, naming the
    file and what is wrong with it, if it cannot be read, and NotInterlockError if what is
    there is something else: not a regular file, too big, or content no interlock file
    could have become (only empty, NUL-filled or JSON-object text is a damaged one)."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise InterlockError(f"{path}: cannot be read: {exc}") from exc
    if not stat.S_ISREG(st.st_mode):
        raise _not_ours(path, "a directory" if stat.S_ISDIR(st.st_mode) else "not a file")
    if st.st_size > MAX_FILE_BYTES:
        raise _not_ours(path, f"a file of {st.st_size} bytes")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise InterlockError(f"{path}: cannot be read: {exc}") from exc
    # A power cut may leave an empty or zero-filled file, a cut write a JSON prefix.
    head = data.strip(b" \t\r\n\x00")
    if head and not head.startswith(b"{"):
        raise _not_ours(path, "a file that holds something else")
    try:
        raw = json.loads(data.decode("utf-8"))
    except (ValueError, UnicodeError) as exc:
        raise InterlockError(f"{path}: not JSON: {exc}") from exc
    if isinstance(raw, dict) and not {"version", "pid"} & raw.keys():
        raise _not_ours(path, "a JSON file of something else")
    if not isinstance(raw, dict) or raw.get("version") != VERSION:
        version = raw.get("version") if isinstance(raw, dict) else None
        raise InterlockError(f"{path}: not an fcpd interlock file of version {VERSION}"
                             f" (version {version!r})")
    pid, started, clean, fault = (raw.get(k) for k in ("pid", "started_at", "clean_exit",
                                                          "fault"))
    problems = [name for name, ok in (
        ("pid", isinstance(pid, int)), ("started_at", isinstance(started, str)),
        ("clean_exit", isinstance(clean, bool)),
        ("fault", fault is None or isinstance(fault, dict))) if not ok]
    if problems:
        raise InterlockError(f"{path}: bad or missing {', '.join(problems)}")
    assert isinstance(pid, int) and isinstance(started, str) and isinstance(clean, bool)
    return InterlockState(pid, started, clean, fault)


def write_state(path: Path, state: InterlockState) -> None:
    """Replace ``path`` by ``state`` atomically: a reader (or a power cut) sees the old file
    or the new one, never part of one."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", encoding="utf-8") as f:
        f.write(state.as_json())
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    fsync_dir(path.parent)


def _lock_path(path: Path) -> Path:
    return path.with_name(path.name + ".lock")


def _take_lock(path: Path, *, owner: bool) -> IO[str]:
    """The lock file, locked for this process (released when it ends, however it ends).
    The daemon (``owner``) writes its pid into it for the message a second one shows."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lock_path = _lock_path(path)
    try:
        f = lock_path.open("a+", encoding="utf-8")
    except PermissionError:
        # Made by another user (a `sudo fcpd ...` as root): flock works on a read-only
        # descriptor too, and a lock nobody can take would keep fcpd down.
        try:
            f = lock_path.open("r", encoding="utf-8")
        except PermissionError as exc:
            raise InterlockError(
                f"{lock_path}: this user can neither write nor read it (made by another"
                " user, e.g. a `sudo fcpd` as root?): remove it, or give it to this user")\
                from exc
        if owner:
            log.warning("interlock lock file not writable by this user: a second daemon's"
                        " refusal cannot name this one's pid; remove the file while fcpd is"
                        " stopped", path=str(lock_path))
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip()
        f.close()
        who = (f"another fcpd (the lock file names pid {holder})" if holder else
               "another fcpd or an `fcpd interlock clear`")
        raise InterlockBusyError(
            f"{path}: {who} holds this interlock file; two daemons need their own"
            " [run] interlock_path") from None
    except OSError:
        f.close()
        raise
    if owner and f.writable():
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
    return f


def restored_fault(previous: InterlockState | None, problem: str | None,
                   now_s: float) -> Fault | None:
    """The fault a start comes up with, or None to start as configured. ``problem`` is why
    the previous state could not be read (a damaged file is treated as unsafe)."""
    if problem is not None:
        return Fault(FaultKind.RESTART_INTERLOCK,
                     f"the interlock file could not be read ({problem}): check the printer,"
                     " then fcpd rearm", now_s, {"interlock_error": problem})
    if previous is None:
        return None
    details: dict[str, Any] = {"previous_pid": previous.pid,
                               "previous_started_at": previous.started_at}
    fault = previous.fault
    if fault is not None and fault.get("kind") == FaultKind.RESTART_INTERLOCK:
        # Restarted again before anyone re-armed: the same interlock, carried forward (not
        # wrapped once per restart).
        kept = {k: v for k, v in fault.items()
                if k not in ("kind", "message", "t_s", "window", "last_forces_n")}
        kept["restarts_n"] = int(kept.get("restarts_n", 1)) + 1
        return Fault(FaultKind.RESTART_INTERLOCK, str(fault.get("message", "")), now_s, kept)
    if fault is not None:
        details["previous_fault"] = fault
        kind = fault.get("kind", "?")
        message = fault.get("message", "")
        return Fault(FaultKind.RESTART_INTERLOCK,
                     f"the fault {kind} latched before this start was never re-armed"
                     f" ({message}): check the printer, then fcpd rearm", now_s, details)
    if not previous.clean_exit:
        return Fault(FaultKind.RESTART_INTERLOCK,
                     f"the previous fcpd (pid {previous.pid}, started"
                     f" {previous.started_at}) ended without a clean stop (killed, crashed,"
                     " hung or a power cut): check the printer, then fcpd rearm", now_s,
                     details)
    return None


class RestartInterlock:
    """The interlock file of one running ``fcpd run``; see the module docstring.

    :meth:`open` reads what the previous process left and marks this one as running;
    :meth:`latched` records each latch and re-arm (from the event loop, without waiting);
    :meth:`close` records the clean stop and waits for the writes.
    """

    def __init__(self, path: Path, lock: IO[str], previous: InterlockState | None,
                 problem: str | None) -> None:
        self.path = path
        self.previous = previous
        self.problem = problem  # why the previous file could not be read, if it could not
        self._lock = lock
        self._pid = os.getpid()
        self._started_at = datetime.now(UTC).isoformat(timespec="seconds")
        # The fault this start comes up with (None: start as configured).
        self.restored = restored_fault(previous, problem, 0.0)
        # The fault latched now, as last recorded. At first the inherited one, so that the
        # first write has it: a start that dies before its daemon runs (a power cut, a
        # kill) must not forget it.
        self.current: Fault | None = self.restored
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fcpd-interlock")

    @classmethod
    async def open(cls, path: Path) -> RestartInterlock:
        """Lock ``path``, read the previous state and record this start (off the event
        loop). Raises InterlockBusyError if another fcpd holds it, InterlockError if the
        directory cannot be written."""
        def blocking() -> RestartInterlock:
            _check_ours(path)  # before a lock file is made beside it
            try:
                lock = _take_lock(path, owner=True)
            except OSError as exc:  # InterlockError (busy, unreadable) goes on up as it is
                raise InterlockError(f"{path}: cannot lock: {exc}") from exc
            problem = None
            try:
                previous = read_state(path)
            except NotInterlockError:
                lock.close()
                raise
            except InterlockError as exc:
                # Kept for whoever looks into it; this start is faulted because of it.
                problem = str(exc)
                previous = None
                with contextlib.suppress(OSError):
                    os.replace(path, path.with_name(path.name + ".bad"))
            self = cls(path, lock, previous, problem)
            try:
                write_state(path, self._state(clean_exit=False))
            except OSError as exc:
                lock.close()
                raise InterlockError(f"{path}: cannot be written: {exc}") from exc
            return self

        return await asyncio.to_thread(blocking)

    def _state(self, *, clean_exit: bool) -> InterlockState:
        fault = None if self.current is None else self.current.as_dict()
        return InterlockState(self._pid, self._started_at, clean_exit, fault)

    def _write(self, state: InterlockState) -> None:
        try:
            write_state(self.path, state)
        except OSError as exc:
            # The guard still holds the extruder; only the memory across a restart is lost.
            log.error("interlock file not written", path=str(self.path), error=str(exc))

    def latched(self, fault: Fault | None) -> None:
        """Record the fault latched now (None: re-armed). Returns at once: the file is
        written on the interlock's own thread, in the order of the calls."""
        self.current = fault
        self._writer.submit(self._write, self._state(clean_exit=False))

    async def close(self, fault: Fault | None, clean: bool = True) -> None:
        """Record the stop with ``fault`` (the one still latched, if any), wait for the
        writes and let go of the lock. ``clean`` False (an error escaped the service)
        records it as an exit without a clean stop, as a kill would leave it."""
        self.current = fault
        last = self._writer.submit(self._write, self._state(clean_exit=clean))
        await asyncio.wrap_future(last)
        self._writer.shutdown(wait=False)
        self._lock.close()


def _check_ours(path: Path) -> None:
    """Raise NotInterlockError if ``path`` holds something that is not an interlock file
    (other errors wait for the read under the lock)."""
    try:
        read_state(path)
    except NotInterlockError:
        raise
    except InterlockError:
        pass  # damaged or unreadable: handled under the lock, as before


def clear(path: Path) -> tuple[bool, InterlockState | None]:
    """Acknowledge offline (``fcpd interlock clear``): the next start arms as configured.
    Returns whether there was a file and what it held (None if it was unreadable; it is
    then kept as ``interlock.json.bad``). Raises InterlockBusyError while a daemon runs on
    the file: then ``fcpd rearm`` is the way, through the checks a re-arm makes."""
    if not path.exists():
        # Nothing to acknowledge (a running daemon always has its file): and no stray lock
        # file or directory is made where the operator looked by mistake.
        return False, None
    _check_ours(path)
    lock = _take_lock(path, owner=False)
    try:
        try:
            previous = read_state(path)
        except NotInterlockError:
            raise
        except InterlockError:
            os.replace(path, path.with_name(path.name + ".bad"))
            return True, None
        if previous is None:
            return False, None
        path.unlink()
        return True, previous
    finally:
        lock.close()
