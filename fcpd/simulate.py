"""``fcpd --simulate``: the real daemon against a simulated printer printing the tower."""

from __future__ import annotations

import asyncio
import contextlib
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any, TextIO

import structlog

from fcpd import __version__
from fcpd.config import FcpdConfig
from fcpd.daemon import Daemon, DaemonResult, Hal, WindowEvent, run_or_crash
from fcpd.hal.interfaces import FeedDrive, ForceSensor, MotionMonitor
from fcpd.hal.sim.faults import FaultyMotion, FaultySensor, InjectedFault, unseen
from fcpd.hal.sim.motion import PathProfile
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.loop.gains import Gains
from fcpd.recording import PrintRecorder
from fcpd.runfolder import RunFolder, RunFolderCreateError, default_runs_dir
from fcpd.trace import Row, TraceRecorder

log = structlog.get_logger("fcpd.simulate")


def summarise(result: DaemonResult, cfg: FcpdConfig, wall_s: float,
              crash: BaseException | None = None,
              time_origin_s: float | None = None, *, seed: int | None = None,
              windows_planned: int | None = -1) -> dict[str, Any]:
    """The run's summary as plain data (what ``--json`` prints and summary.json holds);
    ``crash`` is the TaskCrashError that ended the run, if one did. ``time_origin_s``, if
    given, is subtracted from the faults' times (see :func:`print_time_origin`). ``seed``
    and ``windows_planned`` are the tuner's seed and the window budget the daemon ran with
    (``fcpd run`` draws a seed and has no budget: None); by default ``[sim]``'s."""
    ok = [r for r in result.records if r.scored]
    first = ok[0] if ok else None
    best = result.best
    best_rec = result.record_of(best)
    initial = first.rmse_n if first else None
    best_rmse = best_rec.rmse_n if best_rec else None
    reduction = (
        100.0 * (1.0 - best_rmse / initial) if initial and best_rmse is not None else None
    )
    # A relay autotune's window is no PID trial, so the counts above leave it out; what it
    # measured, or why it gave nothing, is reported on its own.
    relay_rec = next((r for r in result.records if r.relay), None)
    relay = None
    if result.relay is not None:
        # Skipped (no feed level to swing about): no relay window, window 1 was a PID's.
        relay = {"window": relay_rec.index if relay_rec else None,
                 "status": relay_rec.status if relay_rec else "skipped",
                 **result.relay.as_dict()}
    notes = []
    if crash is not None:
        notes.append(f"The run ended on a crash ({crash}). Every window that had ended is"
                     " kept in this folder and in the trial store; the tuner learned"
                     " nothing after the crash.")
    ki_low, ki_high = cfg.tuner.bounds.ki
    if best is not None and best.gains.ki <= ki_low + 0.01 * (ki_high - ki_low):
        notes.append(
            "Ki is ~0: the best controller holds the force with the integral term built by"
            " the controllers before it; started cold it leaves an offset until integral"
            " action builds one (see docs/controller.md, 'Gain swaps and Ki = 0')."
        )
    return {
        "fcpd_version": __version__,
        "reference_n": cfg.control.reference_n,
        "seed": cfg.sim.seed if seed is None else seed,
        "windows": len(ok),
        "windows_planned": cfg.sim.windows if windows_planned == -1 else windows_planned,
        "relay": relay,
        "interrupted": result.interrupted,
        "crashed": str(crash) if crash is not None else None,
        "tuned": cfg.tuner.enabled,
        "initial_gains": first.gains.as_dict() if first else None,
        "initial_rmse_n": initial,
        "best_rmse_n": best_rmse,
        "best_predicted_rmse_n": best.predicted_cost if best else None,
        "reduction_pct": reduction,
        "best_gains": best.gains.as_dict() if best else None,
        "best_window": best_rec.index if best_rec else None,
        "missed_cycles": result.stats.missed_cycles_n,
        "aborted_windows": result.stats.aborted_windows_n,
        "retried_windows": result.stats.retried_windows_n,
        "faults": [f.as_dict() if time_origin_s is None
                   else {**f.as_dict(), "t_s": f.t_s - time_origin_s} for f in result.faults],
        "sim_s": round(result.stats.elapsed_s, 6),
        "wall_s": round(wall_s, 3),
        "notes": notes,
    }


def transfer_found_nothing(ctx: dict[str, Any], others: list[dict[str, Any]]) -> str:
    """The summary's line for a --transfer print whose context the store holds no trial
    of: what it looked for, and the fullest contexts the store does hold."""
    where = (f"{ctx.get('material')}, {ctx.get('nozzle_mm', 0):g} mm nozzle,"
             f" {ctx.get('geometry')}" if ctx else "this context")
    text = (f"Transfer             no earlier trials of {where}: tuned without transfer"
            " (the context must match exactly, the material's case included)\n")
    if others:
        shown = "; ".join(f"{o['material']} / {o['nozzle_mm']:g} mm / {o['geometry']}:"
                          f" {o['trials']}" for o in others[:3])
        text += f"                     the store holds: {shown}\n"
    return text


def print_time_origin(printer: SimulatedPrinter) -> Callable[[], float] | None:
    """On real time, the perf_counter time at which the sample clock began (read when it
    is needed: the clock starts with the print); subtracted from what the run records and
    prints, its times count seconds into the print, as virtual time's do (that clock
    starts at 0, and what --inject KIND@S counts). None on virtual time: nothing changes."""
    if not printer.realtime:
        return None
    return lambda: printer.origin_s


class _PrintTimeTrace(TraceRecorder):
    """A trace whose rows leave in seconds into the print (``origin()`` subtracted), to
    match the run folder's window times; rows are kept and taken in the loop's time."""

    def __init__(self, sensor: ForceSensor, feed: FeedDrive, motion: MotionMonitor,
                 reference_n: float, origin: Callable[[], float]) -> None:
        super().__init__(sensor, feed, motion, reference_n)
        self._origin = origin

    def take_until(self, t_end_s: float) -> list[Row]:
        origin_s = self._origin()
        return [(t - origin_s, f, r, q, v) for t, f, r, q, v in super().take_until(t_end_s)]


class Display:
    """The live view: one line per window, a progress bar on a TTY, then the summary."""

    def __init__(self, out: TextIO, planned: int) -> None:
        self.out = out
        self.planned = planned
        self.tty = out.isatty()
        self.started = time.perf_counter()
        self.counted = 0  # windows that count towards the plan (not the partial ones)

    def window(self, ev: WindowEvent) -> None:
        r, b = ev.record, ev.best
        best = f"best {b.observed_cost:.4f} N (w{ev.best_window})" if b else ""
        # A window aborted or cut before its settle time ended scored no sample: its RMSE
        # is NaN, shown as such until 2026-12-21 ("RMSE nan N"; a review).
        rmse = f"{r.rmse_n:.4f} N" if math.isfinite(r.rmse_n) else "   —    "
        line = (f"window {r.index:>3}/{self.planned}  {r.gains}  "
                f"RMSE {rmse}  {best}")
        if r.relay:
            seed = r.extra.get("relay", {})
            line = (f"window {r.index:>3}/{self.planned}  relay autotune  "
                    f"RMSE {r.rmse_n:.4f} N  -> {Gains(**seed['gains'])}"
                    + (f"  [{r.status}; {seed['fallback']}]" if seed.get("fallback") else ""))
        elif r.status != "ok":
            line += f"  [{r.status}, not scored]"
        if r.status != "partial":  # a partial window is retried: it does not count
            self.counted += 1
        if self.tty:
            self.out.write("\r\033[K" + line + "\n" + self._bar(self.counted))
        else:
            self.out.write(line + "\n")
        self.out.flush()

    def _bar(self, done: int) -> str:
        width = 30
        done = min(done, self.planned)
        filled = round(width * done / max(self.planned, 1))
        elapsed = time.perf_counter() - self.started
        eta = elapsed / max(done, 1) * (self.planned - done)
        return f"[{'#' * filled}{'.' * (width - filled)}] {done}/{self.planned}  eta {eta:4.0f} s"

    def summary(self, s: dict[str, Any], run_dir: Path) -> None:
        w = self.out.write
        if self.tty:
            w("\r\033[K")
        w("\n")
        if s["interrupted"]:
            # The plan counts aborted windows too (a retried one does not): "after 11 of
            # 60" for 13 run, 2 of them aborted, until 2026-12-21 (a review).
            run_n = (s["windows"] + (s.get("aborted_windows") or 0)
                     + (1 if s.get("relay") else 0))  # the relay's window is in the plan
            w(f"Interrupted after {run_n} of {s['windows_planned']} windows.\n")
        relay = s.get("relay")
        if relay:
            if relay.get("fallback"):
                w(f"Relay autotune       gave no controller ({relay['fallback']}); the"
                  " warm-up gains ran instead\n")
            else:
                g = relay["gains"]
                w(f"Relay autotune       Ku {relay['ultimate_gain']:.3g}, Pu"
                  f" {1e3 * relay['period_s']:.1f} ms over {relay['cycles_n']} cycles ->"
                  f" Kp={g['kp']:.2f} Ki={g['ki']:.2f} Kd={g['kd']:.2f} (window"
                  f" {relay['window']}, not counted below)\n")
        if s["initial_rmse_n"] is None:
            w("No PID window finished; nothing more to summarise.\n")
        else:
            bg = s["best_gains"]
            w(f"Reference force      {s['reference_n']:.3f} N\n")
            w(f"Initial controller   RMSE {s['initial_rmse_n']:.4f} N\n")
            model = (f", model predicts {s['best_predicted_rmse_n']:.4f} N" if s["tuned"]
                     else "; tuner disabled")
            w(f"Best controller      RMSE {s['best_rmse_n']:.4f} N  (window {s['best_window']}"
              f"{model})\n")
            w(f"Reduction            {s['reduction_pct']:.1f} %\n")
            w(f"Best gains           Kp={bg['kp']:.3f} Ki={bg['ki']:.3f} "
              f"Kd={bg['kd']:.3f} Kdd={bg['kdd']:.3f}\n")
            aborted = (f", {s['aborted_windows']} aborted" if s.get("aborted_windows")
                       else "")
            w(f"Windows              {s['windows']} scored{aborted} ({s['sim_s']:.0f} s"
              f" printed, {s['wall_s']:.1f} s wall)\n")
        if s.get("transfer_prior_outside_box"):
            w(f"Transfer             {s['transfer_prior_outside_box']} earlier trials left"
              " out: their gains lie outside [tuner.bounds]\n")
        if s.get("transfer_prior_error"):
            w(f"Transfer             earlier trials could not be read, tuned without"
              f" transfer: {s['transfer_prior_error']}\n")
        left = s.get("transfer_prior_left_out") or {}
        if left:
            why = {"not_ok": "aborted or partial", "temperature": "at another temperature",
                   "no_cost": "without a cost", "other_source": "from a real printer",
                   "bad_gains": "with a gain that is not a finite number",
                   "unreadable": "whose rows cannot be read (see the log)"}
            w(f"Transfer             {sum(left.values())} earlier trials of this context left"
              " out: " + ", ".join(f"{n} {why.get(k, k)}" for k, n in left.items()) + "\n")
        if (s.get("transfer") and not s.get("transfer_prior_trials") and not left
                and not s.get("transfer_prior_error")
                and not s.get("transfer_prior_outside_box")):
            w(transfer_found_nothing(s.get("transfer_context") or {},
                                     s.get("transfer_other_contexts") or []))
        if s.get("transfer_prior_trials"):
            refs = ", ".join(f"{r:g}" for r in s["transfer_references_n"])
            capped = s.get("transfer_prior_capped_from")
            w(f"Transfer             {s['transfer_prior_trials']} earlier trials"
              f" (F_r = {refs} N)"
              + (f", the nearest in F_r of {capped} (transfer_max_prior)" if capped else "")
              + "\n")
            if s.get("transfer_guard"):
                dropped = s.get("transfer_prior_dropped_at_window")
                trust = s.get("transfer_trust_radius") or 0.0
                w(f"                     guard {s['transfer_guard']}: "
                  + (f"earlier prints dropped at window {dropped + 1}"
                     if dropped is not None else
                     f"weight {s['transfer_prior_weight']:.2f} at the last step")
                  + (f"; search within {trust:g} of tried gains" if trust > 0 else "")
                  + "\n")
            exponent = s.get("transfer_gain_exponent")
            if exponent is not None:
                factors = ", ".join(
                    f"× {(s['reference_n'] / r) ** exponent:.2f} from {r:g} N"
                    for r in s["transfer_references_n"] if r != s["reference_n"])
                w(f"                     gain scaling p = {exponent:g}: earlier gains "
                  + (factors if exponent != 0 and factors else "as they ran") + "\n")
        for f in s.get("faults", []):
            w(f"FAULT                {f['kind']} at {f['t_s']:.3f} s: {f['message']}"
              " (extruder stopped)\n")
        for miss in s.get("inject_unseen", []):
            w(f"NOT SEEN             --inject {miss['inject']} never latched a fault:"
              f" {miss['why']}\n")
        if s.get("aborted_windows"):
            w(f"Aborted windows      {s['aborted_windows']} (ended early by the guard;"
              " last good gains restored)\n")
        if s.get("retried_windows"):
            w(f"Retried windows      {s['retried_windows']} (ended by the guard on their first"
              " samples, before their gains acted: not charged to them, run again)\n")
        for note in s["notes"]:
            w(f"Note: {note}\n")
        w(f"Run folder           {run_dir}\n")
        if s.get("report"):
            w(f"Report               {s['report']}\n")
        elif s.get("report_hint"):
            w(f"Report               {s['report_hint']}\n")
        if s.get("store"):
            w(f"Trials stored in     {s['store']}  (fcpd trials list)\n")
        elif s.get("transfer_store"):
            w(f"Trials read from     {s['transfer_store']}  (for transfer; [store] enabled ="
              " false stored none of this print's)\n")
        self.out.flush()


async def simulate(
    cfg: FcpdConfig, out_root: Path, display: Display | None = None, transfer: bool = False,
    inject: Sequence[InjectedFault] = (),
) -> dict[str, Any]:
    """Run one simulated print into a new run folder under ``out_root``; return its summary.

    ``transfer`` warm-starts the tuner from earlier prints in the trial store; ``inject``
    makes the simulated hardware fail on schedule (docs/safety.md). A run folder that
    cannot be made raises :class:`RunFolderCreateError` before the print starts.
    """
    sim = cfg.sim
    motion_model: PathProfile | None = None
    if sim.motion.gcode:
        from fcpd.gcode import plan_file

        # Planned once, before anything is written: a bad file stops here, naming its line.
        # Only as far as the print reaches (a long slicer file cost ~1 kB a line, all of
        # it, before): the warm-up and the windows, with a margin.
        print_s = cfg.window.warmup_s + sim.windows * cfg.window.duration_s
        motion_model = await asyncio.to_thread(plan_file, sim.motion.gcode, sim.motion,
                                               1.2 * print_s + 60.0)
    printer = SimulatedPrinter(sim, cfg.control.rate_hz, realtime=sim.realtime,
                               rt_priority=cfg.control.rt_priority, motion_model=motion_model)
    sensor: ForceSensor = printer.sensor
    motion: MotionMonitor = printer.motion
    faulty: FaultySensor | None = None
    if inject:
        faulty = FaultySensor(printer.sensor, list(inject))
        sensor = faulty
        motion = FaultyMotion(printer.motion, list(inject), lambda: faulty.t0_s)
    # The report's force traces are recorded here, from the HAL the loop really drives.
    origin = print_time_origin(printer)
    trace = (TraceRecorder(sensor, printer.feed, motion, cfg.control.reference_n)
             if origin is None else
             _PrintTimeTrace(sensor, printer.feed, motion, cfg.control.reference_n, origin))
    label = f"sim-{cfg.control.reference_n:g}N-seed{sim.seed}"
    try:
        rec = await PrintRecorder.open(cfg, out_root, label, transfer=transfer, trace=trace)
    except OSError as exc:
        # The store's own errors are StoreError; an OSError here is the run folder's.
        printer.close()
        raise RunFolderCreateError(
            f"cannot make the run folder under {out_root}: {exc} (--out or [run] out_dir"
            " must name a directory fcpd can write)") from exc
    except BaseException:
        printer.close()
        raise
    prior = rec.prior
    rec.folder.time_origin_s = origin

    async def on_window(ev: WindowEvent) -> None:
        await rec.on_window(ev)
        if display is not None:
            # Off the event loop: a slow terminal or pipe must not stall the control loop.
            await asyncio.to_thread(display.window, ev)

    try:
        daemon = Daemon(
            cfg,
            Hal(trace.sensor, trace.feed, motion, printer.clock),
            virtual_time=not sim.realtime,
            max_windows=sim.windows,
            seed=sim.seed,
            on_window=on_window,
            on_record=rec.on_record,
            prior=prior,
            # A simulation serves no status endpoint, so nothing could re-arm a fault: it
            # ends the run, whatever [status] says. (It waited when [status] was on, for
            # good: simulating the service's template, which turns the endpoint on, hung
            # there.)
            stop_on_fault=True,
        )
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, daemon.request_stop)
    except BaseException:
        # The records were open and nothing closed them (the store's background check,
        # the writer, the run folder), as the service's start does with abandon().
        printer.close()
        await rec.abandon()
        raise
    log.info("simulation started", reference_n=cfg.control.reference_n, seed=sim.seed,
             windows=sim.windows, realtime=sim.realtime, run_dir=str(rec.folder.path))
    started = time.perf_counter()
    try:
        return await _print_and_record(daemon, printer, rec, cfg, prior, origin, started,
                                       inject, faulty)
    finally:
        # Kept through the records' close and summary: a Ctrl-C then only asks the
        # stopped daemon to stop (a KeyboardInterrupt there left a folder without its
        # summary, said to be a start's; a review, 2026-12-21).
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
        _sigterm_as_interrupt()  # remove_signal_handler put SIGTERM's default back


async def _print_and_record(daemon: Daemon, printer: SimulatedPrinter, rec: PrintRecorder,
                            cfg: FcpdConfig, prior: Sequence[Any],
                            origin: Callable[[], float] | None, started: float,
                            inject: Sequence[InjectedFault],
                            faulty: FaultySensor | None) -> dict[str, Any]:
    """The print, then its records closed and its summary written (:func:`simulate`)."""
    sim = cfg.sim
    try:
        # After a crash (the extruder stopped) the run folder still gets its summary
        # (below); then the crash goes on up: exit status 1 (and, for the service,
        # systemd's restart policy).
        result, crash = await run_or_crash(daemon)
    finally:
        printer.close()
        await rec.close()
    summary = summarise(result, cfg, time.perf_counter() - started, crash,
                        origin() if origin is not None else None)
    tuner = daemon.tuner
    summary["transfer_prior_trials"] = tuner.prior_used if tuner else 0
    # Earlier trials whose gains lie outside this config's box are left out (fcpd.tuner.bo),
    # and the references are those of the trials used.
    summary["transfer_prior_outside_box"] = tuner.prior_outside_box if tuner else 0
    summary["transfer_references_n"] = tuner.prior_references_n if tuner else []
    # Trials of this context the prior left out, by reason, and how many the cap
    # (transfer_max_prior, the nearest in F_r) kept of those inside the box.
    summary["transfer_prior_left_out"] = {k: v for k, v in rec.prior_left_out.items() if v}
    # Set when --transfer was asked for and the store could not be read at all.
    summary["transfer_prior_error"] = rec.prior_error
    # Asked for, so a print that found nothing says so (it looked like one without).
    summary["transfer"] = rec.transfer
    summary["transfer_context"] = cfg.context.model_dump() if rec.transfer else None
    summary["transfer_other_contexts"] = [asdict(c) for c in rec.prior_other_contexts]
    inside = len(prior) - tuner.prior_outside_box if tuner is not None else 0
    summary["transfer_prior_capped_from"] = (
        inside if tuner is not None and tuner.prior_used < inside else None)
    if tuner is not None and tuner.prior_used:
        # How far the earlier prints were trusted, so a user can tell a warm start that
        # helped from one the guard set aside (docs/tuner.md, "Transfer learning").
        summary["transfer_guard"] = tuner.cfg.transfer_guard
        summary["transfer_prior_weight"] = round(tuner.last_prior_weight, 3)
        summary["transfer_prior_dropped_at_window"] = tuner.prior_dropped_at
        summary["transfer_trust_radius"] = tuner.cfg.transfer_trust_radius
        # The common gain scaling that carried the earlier prints' controllers to this
        # reference at the last step (fcpd.tuner.scaling); null when it is off.
        summary["transfer_gain_exponent"] = (tuner.scale_exponent
                                             if tuner.cfg.transfer_gain_scaling else None)
    if inject:
        # The faults' times count from the first sample the faulty sensor passed.
        st = result.stats
        t0_s = (faulty.t0_s if faulty is not None and faulty.t0_s is not None
                else st.first_t_s if st.ticks_n else origin() if origin is not None else 0.0)
        summary["inject_unseen"] = unseen(
            inject, [(str(f.kind), f.t_s - t0_s) for f in result.faults],
            st.last_t_s - t0_s if st.ticks_n else None)
        for miss in summary["inject_unseen"]:
            log.warning("injected fault never latched", **miss)
    summary["gcode"] = sim.motion.gcode or None
    summary["report"] = None
    await rec.finish(summary)
    if crash is not None:
        raise crash
    log.info("simulation finished", windows=summary["windows"],
             interrupted=summary["interrupted"], reduction_pct=summary["reduction_pct"],
             wall_s=summary["wall_s"])
    return summary


def add_report(summary: dict[str, Any]) -> None:
    """Draw the run's report if matplotlib is there; record its path (or why not) in the
    summary and in summary.json. A Ctrl-C (or SIGTERM) meanwhile leaves the report to
    ``fcpd report`` and marks the summary ``report_interrupted``."""
    run_dir = Path(summary["run_dir"])
    try:
        _draw_report(summary, run_dir)
    except KeyboardInterrupt:
        # The print is done and its summary must still be shown: a traceback out of
        # matplotlib (or its import, 0.9 s) hid it (reviews, 2026-12-21).
        summary["report_interrupted"] = True
        if summary.get("report"):  # drawn: the interrupt came as summary.json was written
            log.warning("report drawn; interrupted while its path was recorded")
        else:
            log.warning("report not drawn: interrupted")
            summary["report"] = None
            summary["report_hint"] = (f"not drawn (interrupted); fcpd report {run_dir}"
                                      " draws it")
            with contextlib.suppress(OSError):
                (run_dir / "report").rmdir()  # only if nothing reached it
        RunFolder.rewrite_summary(run_dir, summary)


def _draw_report(summary: dict[str, Any], run_dir: Path) -> None:
    from fcpd.report import INSTALL_HINT, matplotlib_available

    if not matplotlib_available():
        summary["report_hint"] = (f"for a report with plots: {INSTALL_HINT}, then"
                                  f" fcpd report {run_dir}")
        return
    from fcpd.report.render import render_report

    try:
        report = render_report(run_dir)
    except Exception as exc:  # a failed plot must not cost the run's results
        log.error("report not drawn", error=repr(exc))
        summary["report_hint"] = f"the report could not be drawn ({exc}); try fcpd report"
        return
    summary["report"] = str(report.html_path)
    log.info("report drawn", path=str(report.html_path), render_s=round(report.render_s, 3))
    RunFolder.rewrite_summary(run_dir, summary)


class StartInterruptedError(Exception):
    """Ctrl-C or SIGTERM during a simulation's start: nothing was printed, and the start
    removed the run folder it had begun."""


def _sigterm_as_interrupt() -> Any:
    """Make SIGTERM raise KeyboardInterrupt, as SIGINT does; return the handler before
    (only the main thread may set one: elsewhere nothing changes)."""
    if threading.current_thread() is not threading.main_thread():
        return signal.getsignal(signal.SIGTERM)
    return signal.signal(signal.SIGTERM, signal.default_int_handler)


def run_simulation(
    cfg: FcpdConfig, out_dir: str | None, json_out: bool, transfer: bool = False,
    inject: Sequence[InjectedFault] = (),
    report: bool = True,
) -> dict[str, Any]:
    """Run a simulated print; print live lines and the summary (or JSON); return it.

    With ``report`` (and matplotlib installed) the run's report is drawn at the end.
    """
    root = Path(out_dir or cfg.run.out_dir or default_runs_dir())
    display = Display(sys.stderr if json_out else sys.stdout, cfg.sim.windows)
    # SIGTERM as Ctrl-C outside the print (the start-up, the report), where the event
    # loop's own handlers are not installed: by default it killed the process, leaving a
    # run folder with its config only (a review, 2026-12-21). The asyncio runner cancels
    # the start, which cleans up after itself.
    as_interrupt = _sigterm_as_interrupt()
    try:
        try:
            summary = asyncio.run(simulate(cfg, root, display, transfer, inject))
        except KeyboardInterrupt:
            # The print's own handlers stop it cleanly, through its summary: this one
            # came during the start, which cleaned up after itself.
            raise StartInterruptedError from None
        if report:
            add_report(summary)
        try:
            if json_out:
                from fcpd import jsonsafe

                # Strict JSON for jq and the like (a NaN or infinity as null).
                sys.stdout.write(jsonsafe.dumps(summary) + "\n")
            else:
                display.summary(summary, Path(summary["run_dir"]))
        except KeyboardInterrupt:
            # While the summary is shown: summary.json has it already (a traceback, a
            # review).
            summary["output_interrupted"] = True
    finally:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, as_interrupt)
    return summary
