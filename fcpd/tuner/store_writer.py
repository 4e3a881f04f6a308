"""Writing trials from the event loop: off it, and through an outage of the store.

:class:`TrialWriter` is what the daemon side calls once per finished window. Every store
call runs in a worker thread (``asyncio.to_thread``), so neither SQLite's fsync nor a slow
or unreachable database server ever holds up the event loop.

With an *outbox* (a local SQLite store, used with PostgreSQL), a window the primary store
cannot take because it is unreachable (:class:`StoreUnavailableError`) is committed to the
outbox instead, with the same durability as the SQLite store: kill -9 during an outage
still loses at most the window in progress, and a restarted daemon delivers what the last
one left. A background task retries with exponential backoff (``retry_s`` doubling up to
``retry_max_s``) and moves the outbox to the primary in batches: insert with
``on_duplicate="skip"``, commit, then delete from the outbox. A crash between the two
delivers the batch again, and the skip makes that harmless, so each window is stored
exactly once. While the outbox holds trials to deliver, new windows join its end, which
keeps them in order. A row another program broke (unreadable, or one fcpd would not
store) is passed over and left in the outbox, named in the log, and holds nothing back. The outbox
is bounded by the disk only; a window that neither store takes raises
:class:`StoreError` and the caller carries on (the run folder keeps every window).

Without an outbox (the SQLite store) the writer is a plain thread offload: each window is
committed, or fails, before ``add`` returns, exactly as before.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Literal

import structlog

from fcpd.tuner.store import (
    SqliteTrialStore,
    StoreError,
    StoreUnavailableError,
    Trial,
    TrialStore,
)

log = structlog.get_logger("fcpd.store")

Outcome = Literal["stored", "queued"]
FLUSH_BATCH_N = 200


class TrialWriter:
    """Stores trials from async code; see the module docstring for the outage policy."""

    def __init__(self, store: TrialStore, outbox: SqliteTrialStore | None = None, *,
                 retry_s: float = 1.0, retry_max_s: float = 60.0) -> None:
        self.store = store
        self.outbox = outbox
        self.retry_s = retry_s
        self.retry_max_s = retry_max_s
        self._pending = False
        self._flusher: asyncio.Task[None] | None = None
        self._checker: asyncio.Task[None] | None = None
        # Outbox rows another program broke, by id: they cannot be delivered, so they stay
        # in the outbox (named once in the log) and later trials are delivered past them.
        # Until 2026-12-21 the first such row held back every later one, and as the
        # outbox's first row it stopped every start.
        self.unreadable: dict[int, str] = {}
        # One delivery at a time: a direct write never overtakes a flush in progress.
        self._lock = asyncio.Lock()

    @property
    def location(self) -> str:
        return self.store.location

    @property
    def pending(self) -> bool:
        """True while trials wait in the outbox for the primary store."""
        return self._pending

    async def start(self) -> None:
        """Deliver what an earlier run left in the outbox (in the background). An outbox
        that cannot be read at all raises :class:`StoreError`."""
        if self.outbox is None:
            return
        if await asyncio.to_thread(self.outbox.count):
            self._pending = True
            self._ensure_flusher()

    async def add(self, trial: Trial) -> Outcome:
        """Commit one trial to the primary store, or to the outbox when the primary is
        unreachable. Raises :class:`StoreError` for a bad trial or when neither takes it."""
        async with self._lock:
            if self.outbox is None:
                await asyncio.to_thread(self.store.add, trial)
                return "stored"
            if not self._pending:
                try:
                    await asyncio.to_thread(self.store.add, trial)
                    return "stored"
                except StoreUnavailableError as exc:
                    log.warning("trial store unreachable; keeping trials in the outbox",
                                store=self.store.location, outbox=self.outbox.location,
                                error=str(exc))
            await asyncio.to_thread(self.outbox.add, trial)
            self._pending = True
        self._ensure_flusher()
        return "queued"

    def _ensure_flusher(self) -> None:
        if self._flusher is None or self._flusher.done():
            self._flusher = asyncio.create_task(self._flush_until_empty(),
                                                name="trial-outbox-flush")

    async def _flush_until_empty(self) -> None:
        delay_s = self.retry_s
        while self._pending:
            try:
                await self.flush()
            except StoreUnavailableError:
                await asyncio.sleep(delay_s)
                delay_s = min(2.0 * delay_s, self.retry_max_s)
            except StoreError as exc:
                # Bad data cannot get into the outbox (it is checked on the way in, and a
                # row broken there later is passed over); a disk error there, or a row
                # the primary refuses, is not ours to fix by retrying fast.
                log.error("cannot deliver the outbox; will retry", error=str(exc),
                          outbox=self.outbox.location if self.outbox else None)
                await asyncio.sleep(self.retry_max_s)
            except Exception:
                # Anything else (a RecursionError out of a row's JSON killed this task, and
                # every later window then waited in the outbox): logged, retried slowly.
                log.exception("outbox delivery failed; will retry",
                              outbox=self.outbox.location if self.outbox else None)
                await asyncio.sleep(self.retry_max_s)

    async def flush(self) -> int:
        """Move every trial from the outbox to the primary store; return how many were
        delivered. Raises :class:`StoreUnavailableError` if the primary is still down."""
        if self.outbox is None:
            return 0
        outbox = self.outbox
        moved = 0
        after_id = 0
        async with self._lock:
            while True:
                batch, broken, last_id = await asyncio.to_thread(
                    outbox.outbox_batch, FLUSH_BATCH_N, after_id)
                if last_id == after_id:  # nothing more to read
                    self._pending = False
                    break
                after_id = last_id
                for row_id, message in broken:
                    if row_id not in self.unreadable:
                        self._name_unreadable(row_id, message)
                if batch:
                    # A store that refuses the batch for a reason of its own (a trigger, a
                    # schema changed under it) is retried later with every row: a first
                    # version went one by one and filed every good trial as unreadable,
                    # for good (a review). Rows fcpd itself would refuse are above.
                    await asyncio.to_thread(self.store.add_many, batch,
                                            on_duplicate="skip")
                    await asyncio.to_thread(outbox.delete,
                                            [t.id for t in batch if t.id is not None])
                    moved += len(batch)
                    for t in batch:  # corrected by hand since it was named
                        if t.id is not None:
                            self.unreadable.pop(t.id, None)
        if moved:
            log.info("outbox delivered", trials=moved, store=self.store.location)
        return moved

    def _recount(self) -> int:
        """Every row left in the outbox, and :attr:`unreadable` made exactly those of them
        that cannot be read or that fcpd would not store (a row corrected by hand reads
        again, and is no longer one): the rows this run saw were all the note counted, so
        a broken row behind an outage went unsaid and one deleted by hand still counted
        (a review). Blocking; 10 000 rows take under a second."""
        assert self.outbox is not None
        left, after_id = 0, 0
        found: dict[int, str] = {}
        while True:
            good, broken, last_id = self.outbox.outbox_batch(FLUSH_BATCH_N, after_id)
            if last_id == after_id:  # nothing more to read
                break
            left += len(good) + len(broken)
            found.update(broken)
            after_id = last_id
        self.unreadable = found
        return left

    def _name_unreadable(self, row_id: int, message: str) -> None:
        assert self.outbox is not None
        log.error("an outbox row cannot be read and stays in the outbox; the trials after"
                  " it are delivered: correct or delete it with sqlite3",
                  outbox=self.outbox.location, error=message)
        self.unreadable[row_id] = message

    def check_insert(self) -> None:
        """Ask the store, in the background, whether it will take trials at all, and warn
        if not (:meth:`TrialStore.insert_denied`: a PostgreSQL role without INSERT, asked
        on the connection a read has opened). Once per writer; :meth:`close` waits for it."""
        if self._checker is None:
            self._checker = asyncio.create_task(self._check_insert())

    async def _check_insert(self) -> None:
        denied = await asyncio.to_thread(self.store.insert_denied)
        if denied is not None:
            log.warning("the trial store will refuse this print's windows"
                        + ("; they wait in the outbox until it takes them"
                           if self.outbox is not None else ""),
                        store=self.store.location, error=denied)

    async def close(self) -> int:
        """Stop retrying, try one last delivery, close both stores. Returns how many
        trials stay in the outbox for the next start (0 when all were delivered)."""
        if self._checker is not None:
            # Waited for, not cancelled: its thread holds the store until it answers.
            with contextlib.suppress(Exception):
                await self._checker
        if self._flusher is not None:
            self._flusher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._flusher
        left = 0
        try:
            if self.outbox is not None:
                error: str | None = None
                if self._pending:
                    try:
                        await self.flush()
                    except StoreError as exc:
                        error = str(exc)
                try:
                    left = await asyncio.to_thread(self._recount)
                except StoreError as count_exc:  # the file itself cannot be read
                    error, left = error or str(count_exc), max(left, 1)
                if left:
                    # Until 2026-12-21 this count raised on a row another program broke
                    # and left both stores open.
                    log.warning("trials left in the outbox for the next start", trials=left,
                                outbox=self.outbox.location, error=error,
                                unreadable=len(self.unreadable),
                                **({"first_unreadable": next(iter(self.unreadable.values()))}
                                   if self.unreadable else {}))
        finally:
            await asyncio.to_thread(self.store.close)
            if self.outbox is not None:
                await asyncio.to_thread(self.outbox.close)
        return left
