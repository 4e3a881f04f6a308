"""Keeping a print's record: every finished window goes to the run folder (with its force
trace, when traced) and to the trial store; earlier prints' trials come back as the
transfer prior. Shared by ``fcpd --simulate`` and ``fcpd run``.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, Literal

import structlog

from fcpd import __version__
from fcpd.config import FcpdConfig
from fcpd.daemon import WindowEvent
from fcpd.loop.gains import Gains
from fcpd.loop.window import WindowRecord
from fcpd.runfolder import RunFolder
from fcpd.trace import TraceRecorder, write_window
from fcpd.tuner.bo import PriorTrial
from fcpd.tuner.store import (
    SqliteTrialStore,
    StoredContext,
    StoreError,
    Trial,
    TrialStore,
    default_store_path,
    open_trial_store,
)
from fcpd.tuner.store_writer import TrialWriter

log = structlog.get_logger("fcpd.recording")

# Where a trial's window ran: on a real printer (`fcpd run` on the links) or in a simulation.
Source = Literal["printer", "simulated"]


def open_store(cfg: FcpdConfig) -> TrialStore:
    """The configured trial store: PostgreSQL for ``[store] url``, else the SQLite file.
    Opening a PostgreSQL store does not connect yet, so a server that is down does not
    stop the daemon from starting."""
    if cfg.store.url:
        return open_trial_store(cfg.store.url)
    return SqliteTrialStore(cfg.store.path or default_store_path())


def open_writer(cfg: FcpdConfig) -> TrialWriter:
    """The daemon side's writer: with PostgreSQL, windows wait in a local SQLite outbox
    while the server is unreachable (see fcpd.tuner.store_writer)."""
    store = open_store(cfg)
    outbox = None
    if cfg.store.url:
        try:
            outbox = SqliteTrialStore(cfg.store.outbox_path
                                      or default_store_path().with_name("trials-outbox.sqlite"))
        except StoreError:
            store.close()
            raise
    return TrialWriter(store, outbox)


def trial_of(rec: WindowRecord, cfg: FcpdConfig, print_id: str, printer_id: str,
             source: Source = "simulated") -> Trial:
    """The stored form of a finished window; ``source`` (a real printer or a simulation)
    goes into its stats, so that transfer keeps the two apart.

    ``started_at`` is wall-clock time: on real time, now minus the window's length; on
    virtual time a simulated window has no wall-clock start, so it is the recording time.
    """
    now = datetime.now(UTC)
    if cfg.sim.realtime:
        now -= timedelta(seconds=rec.t_end_s - rec.t_start_s)
    ctx = cfg.context
    g = rec.gains
    stats = {k: v for k, v in rec.as_dict().items()
             if k not in ("gains", "reference_n", "status", "index", "extra")}
    # Why the window ended early: the guard's reason (with the force that tripped it), or
    # the fault that cut it short.
    reason = str(rec.extra.get("abort_reason") or rec.extra.get("fault") or "")
    if "abort_force_n" in rec.extra:
        stats["abort_force_n"] = rec.extra["abort_force_n"]
    stats["source"] = source
    return Trial(
        print_id=print_id, printer_id=printer_id, window_index=rec.index,
        material=ctx.material, nozzle_mm=ctx.nozzle_mm, temperature_c=ctx.temperature_c,
        geometry=ctx.geometry, reference_n=rec.reference_n,
        kp=g.kp, ki=g.ki, kd=g.kd, kdd=g.kdd,
        # An aborted window's RMSE covers only the part before the abort: not its cost
        # (the tuner was told a capped one), so it is not stored as one (docs/store.md).
        rmse_n=None if math.isnan(rec.rmse_n) or rec.status == "aborted" else rec.rmse_n,
        status="ok" if rec.scored else ("aborted" if rec.status == "aborted" else "partial"),
        fcpd_version=__version__,
        started_at=now.isoformat(timespec="milliseconds"),
        abort_reason="" if rec.scored else reason,
        stats=stats,
    )


# Earlier trials count as the same context within this temperature difference.
TRANSFER_TEMPERATURE_TOL_C = 5.0


def prior_selection(store: TrialStore, cfg: FcpdConfig, source: Source = "simulated"
                    ) -> tuple[list[PriorTrial], dict[str, int]]:
    """The transfer prior: scored trials of earlier prints with this print's material,
    nozzle and geometry, a temperature within TRANSFER_TEMPERATURE_TOL_C and the same
    ``source`` (a real printer learns from real prints, a simulation from simulations),
    at any reference force; and how many trials of this material, nozzle and geometry
    were left out and why: ``other_source``, ``not_ok`` (aborted or partial windows),
    ``temperature`` (more than TRANSFER_TEMPERATURE_TOL_C away), ``no_cost`` (an ok trial
    without a positive RMSE whose ratio to F_r is finite, or with a reference that is not
    a force > 0: a store another version or tool wrote may hold one, and the Tuner would
    refuse the whole prior for it), ``bad_gains`` (a gain that is not a finite number, which
    the Tuner would refuse too: until 2026-12-21 one such row stopped every print of its
    context at start-up) and ``unreadable`` (a row whose columns hold the wrong kind of
    value: until 2026-12-21 one such row hid every other trial, and the print started
    cold). A trial stored before sources were recorded (2026-12-20)
    has none: it is a simulation's when its print id says so (``fcpd --simulate`` names
    its run folders ``...-sim-...``), else it counts for either."""
    ctx = cfg.context
    used: list[PriorTrial] = []
    left = {"other_source": 0, "not_ok": 0, "temperature": 0, "no_cost": 0,
            "bad_gains": 0, "unreadable": 0}
    unreadable: list[str] = []
    found = store.trials(material=ctx.material, nozzle_mm=ctx.nozzle_mm,
                         geometry=ctx.geometry, unreadable=unreadable)
    if unreadable:
        left["unreadable"] = len(unreadable)
        # Each message names its trial id; the first says what to correct.
        log.warning("earlier trials left out of the transfer prior: their rows cannot be"
                    " read", store=store.location, rows=len(unreadable),
                    first=unreadable[0])
    for t in found:
        gains = (t.kp, t.ki, t.kd, t.kdd)
        if _source_of(t, source) != source:
            left["other_source"] += 1
        elif t.status != "ok":
            left["not_ok"] += 1
        elif not abs(t.temperature_c - ctx.temperature_c) <= TRANSFER_TEMPERATURE_TOL_C:
            # (Written so: a NaN temperature, which PostgreSQL can hold, is no match.)
            left["temperature"] += 1
        elif (cost := t.cost_norm if t.reference_n > 0 else None) is None or not (
                0 < cost < math.inf):
            left["no_cost"] += 1
        elif not all(math.isfinite(g) for g in gains):
            left["bad_gains"] += 1
            log.warning("an earlier trial left out of the transfer prior: a gain is not"
                        " finite", store=store.location, trial_id=t.id,
                        gains=str(gains))
        else:
            used.append(PriorTrial(Gains(*gains), t.reference_n, cost))
    return used, left


def _source_of(t: Trial, unknown: Source) -> str:
    recorded = t.stats.get("source")
    if isinstance(recorded, str):
        return recorded
    return "simulated" if "-sim-" in t.print_id else unknown


class PrintRecorder:
    """The run folder and the trial store of one print. Every call is off the event loop
    (threads), so a slow disk or database never holds up control."""

    def __init__(self, cfg: FcpdConfig, folder: RunFolder, store: TrialWriter | None,
                 prior: list[PriorTrial], trace: TraceRecorder | None,
                 source: Source = "simulated") -> None:
        self.cfg = cfg
        self.source: Source = source
        self.folder = folder
        self.store = store
        self.prior = prior
        self.trace = trace
        self.print_id = folder.path.name
        self.printer_id = cfg.store.printer_id or socket.gethostname()
        self.store_failures: list[str] = []
        self.folder_failures: list[str] = []  # run-folder writes that failed (a full disk)
        self.windows_n = 0
        self._left_n = 0
        # Earlier trials of this context left out of the prior, by reason (prior_selection).
        self.prior_left_out: dict[str, int] = {}
        # Why the transfer prior could not be read at all (the store unreachable), if so.
        self.prior_error: str | None = None
        # Whether transfer was asked for, and, when the store held no trial of this
        # context at all, the contexts it does hold (the fullest first).
        self.transfer = False
        self.prior_other_contexts: list[StoredContext] = []
        # Trials being stored, by the id of their window's record (the daemon hands the
        # same object to on_record and, in its event, to on_window).
        self._storing: dict[int, asyncio.Task[None]] = {}

    @classmethod
    async def open(cls, cfg: FcpdConfig, out_root: Path, label: str, *, transfer: bool,
                   trace: TraceRecorder | None = None,
                   source: Source = "simulated") -> PrintRecorder:
        """A new run folder under ``out_root``; the store if enabled (or for transfer).
        ``source``: ``"printer"`` for ``fcpd run`` on the real links, else
        ``"simulated"``; stored with every trial and matched by the transfer prior.
        A store that cannot be opened (a newer schema, a damaged file, no permission)
        raises :class:`StoreError` before any run folder is made."""
        store = (await asyncio.to_thread(open_writer, cfg)
                 if cfg.store.enabled or transfer else None)
        folder: RunFolder | None = None
        try:
            folder = await asyncio.to_thread(RunFolder, out_root, label)
            await asyncio.to_thread(folder.write_config, cfg)
        except BaseException:
            if folder is not None:  # its config could not be written (a full disk, say)
                with contextlib.suppress(OSError):
                    await asyncio.to_thread(folder.remove_if_unused)
            if store is not None:
                await store.close()
            raise
        try:
            recorder = await cls._open_store(cfg, folder, store, transfer, trace, source)
        except BaseException:
            # A store that cannot start, or a start interrupted (Ctrl-C while the prior
            # was read left a run folder with its config only, which `fcpd report`
            # refused, and the store open; a review, 2026-12-21).
            if store is not None:
                with contextlib.suppress(Exception):
                    await store.close()
            with contextlib.suppress(OSError):
                await asyncio.to_thread(folder.remove_if_unused)
            raise
        return recorder

    @classmethod
    async def _open_store(cls, cfg: FcpdConfig, folder: RunFolder, store: TrialWriter | None,
                          transfer: bool, trace: TraceRecorder | None,
                          source: Source) -> PrintRecorder:
        """The rest of :meth:`open`: start the writer, read the transfer prior."""
        prior: list[PriorTrial] = []
        left: dict[str, int] = {}
        prior_error: str | None = None
        others: list[StoredContext] = []
        if store is not None:
            await store.start()
        if transfer and store is not None:
            try:
                prior, left = await asyncio.to_thread(prior_selection, store.store, cfg,
                                                      source)
            except StoreError as exc:
                prior_error = str(exc)
                log.warning("cannot read earlier trials; tuning without transfer",
                            error=prior_error)
            # (After a read that failed, said above: "no usable trials" would be wrong.)
            if prior_error is None and not prior:
                ctx = cfg.context
                if not any(left.values()):
                    # Nothing of this context at all: name what the store does hold, so
                    # "lcp" against the store's "LCP" is seen (a review, 2026-12-21).
                    try:
                        others = await asyncio.to_thread(store.store.contexts)
                    except StoreError as exc:
                        log.warning("cannot list the store's contexts", error=str(exc))
                log.warning("no usable earlier trials with this context; tuning without"
                            " transfer", store=store.location, material=ctx.material,
                            nozzle_mm=ctx.nozzle_mm, geometry=ctx.geometry,
                            temperature_c=ctx.temperature_c, source=source,
                            other_contexts=[f"{c.material} / {c.nozzle_mm:g} mm /"
                                            f" {c.geometry}: {c.trials}" for c in others[:3]],
                            **left)
            elif prior:
                ctx = cfg.context
                log.info("transfer: warm start from earlier prints of this context",
                         trials=len(prior), store=store.location, material=ctx.material,
                         nozzle_mm=ctx.nozzle_mm, geometry=ctx.geometry,
                         temperature_c=ctx.temperature_c, source=source, **left)
        if store is not None:
            # After the prior's read, whose connection it asks on (none is opened for it).
            store.check_insert()
        recorder = cls(cfg, folder, store, prior, trace, source)
        recorder.prior_left_out = left
        recorder.prior_error = prior_error
        recorder.transfer = transfer
        recorder.prior_other_contexts = others
        return recorder

    def on_record(self, rec: WindowRecord) -> asyncio.Task[None] | None:
        """Start storing a window the moment it ends (the daemon's record handler), so it is
        committed while the tuner fits the next proposal, not after: a crash during the fit
        then loses only the window in progress."""
        # A relay window ran no PID: as a trial it would teach later prints nothing (its
        # "gains" are zeros), so only the run folder keeps it (with "relay": true).
        if self.store is None or not self.cfg.store.enabled or rec.relay:
            return None
        task = asyncio.create_task(self._store(rec))
        self._storing[id(rec)] = task
        return task

    async def _store(self, rec: WindowRecord) -> None:
        assert self.store is not None
        trial = trial_of(rec, self.cfg, self.print_id, self.printer_id, self.source)
        try:
            # The writer commits off the event loop, to the outbox if the database is
            # unreachable; this runs beside the tuner's task, never in the control loop's.
            await self.store.add(trial)
        except StoreError as exc:
            # Losing a record must not stop a print: the run folder still has it.
            self.store_failures.append(str(exc))
            log.error("trial not stored; printing on", error=str(exc), window=rec.index)

    async def on_window(self, ev: WindowEvent) -> None:
        """Keep one finished window (the daemon's window handler): the run folder's line and
        trace, once the trial store has it (started by :meth:`on_record`)."""
        storing = self._storing.pop(id(ev.record), None)
        if storing is not None:
            await asyncio.shield(storing)
        extra = {"best_window": ev.best_window,
                 "next_gains": ev.next_gains.as_dict() if ev.next_gains else None}
        self.windows_n += 1
        # Taken whatever the writes do: left in the buffer after a failed write, a window's
        # rows went into the next window's file, and a disk that stayed full grew it for good.
        rows = self.trace.take_until(ev.record.t_end_s) if self.trace is not None else None
        try:
            await asyncio.to_thread(self.folder.append_window, ev.record, extra)
            if rows is not None:
                await asyncio.to_thread(write_window, self.folder.path, ev.record.index, rows)
        except OSError as exc:
            # A full disk or a folder gone: as with the store, losing a record must not
            # stop a print (it crashed the tuner's task, and the extruder stopped).
            self.folder_failures.append(str(exc))
            log.error("run folder write failed; printing on", error=str(exc),
                      window=ev.record.index, path=str(self.folder.path))

    async def close(self) -> None:
        """Finish the store's writes (and deliveries); safe to call once."""
        # Every commit still under way finishes; one that failed or was cancelled must
        # not stop the store from closing (its error is logged by _store).
        pending = list(self._storing.values())
        self._storing.clear()
        await asyncio.gather(*pending, return_exceptions=True)
        if self.store is not None:
            self._left_n = await self.store.close()

    async def abandon(self) -> None:
        """Close, for a start that ended before the print ran: the run folder goes too if
        nothing but its config reached it (a folder with windows stays)."""
        await self.close()
        try:
            removed = await asyncio.to_thread(self.folder.remove_if_unused)
        except OSError as exc:
            log.warning("cannot remove the unused run folder", path=str(self.folder.path),
                        error=str(exc))
            return
        if removed:
            log.info("start ended before the print ran; its run folder is removed",
                     path=str(self.folder.path))

    async def finish(self, summary: dict[str, Any]) -> None:
        """Add the record's notes and locations to ``summary`` and write summary.json."""
        notes = summary.setdefault("notes", [])
        if self.store_failures:
            notes.append(f"{len(self.store_failures)} window(s) could not be stored in the"
                         f" trial store (first: {self.store_failures[0]}); the run folder"
                         " has them all.")
        store = self.store
        if self._left_n:
            where = store.outbox.location if store and store.outbox else ""
            bad = store.unreadable if store is not None else {}
            waiting_n = self._left_n - len(bad)
            parts = []
            if waiting_n > 0:
                parts.append(f"{waiting_n} trial(s) wait in the outbox {where} for the trial"
                             " store to come back; the next start delivers them")
            if bad:
                # They hold nothing back since 2026-12-21, but stay until someone acts.
                parts.append(f"{len(bad)} row(s) of the outbox {where} cannot be read and"
                             f" stay there (first: {next(iter(bad.values()))}): correct or"
                             " delete them with sqlite3")
            notes.append("; ".join(parts) + ".")
        if self.folder_failures:
            # (Said of the trial store when there was none too, until 2026-12-21.)
            stored = ("; the trial store has those it could store"
                      if store is not None and self.cfg.store.enabled else "")
            notes.append(f"{len(self.folder_failures)} window(s) could not be written to"
                         f" this folder whole (first: {self.folder_failures[0]}){stored}.")
        summary["run_dir"] = str(self.folder.path)
        # A store opened only to read the transfer prior ([store] enabled = false) stored
        # nothing: "Trials stored in" it was false (a review, 2026-12-21).
        location = store.location if store is not None else None
        summary["store"] = location if self.cfg.store.enabled else None
        summary["transfer_store"] = location if self.transfer else None
        try:
            await asyncio.to_thread(self.folder.write_summary, summary)
        except OSError as exc:  # the print is over: say so, and let the exit code stand
            log.error("summary.json not written", error=str(exc), path=str(self.folder.path))
