"""``fcpd run``: the daemon as a service — on the real clock, until told to stop.

What it adds to the daemon: the HAL from config (the real links, or the simulated printer
on the real clock), the run folder and trial store, the status endpoint, and signals:

* SIGTERM / SIGINT: zero feed, finish the store's writes, exit 0;
* SIGHUP: re-read the config file (in a worker thread, never on the event loop). Only
  ``[log]`` is applied while printing; any other change is reported and waits for a
  restart, because changing the controller, the guard's limits, the tuner or the links
  under a running print would change the safety case and the experiment mid-window
  (docs/safety.md, "Reloading"). One that comes while fcpd starts is remembered and
  applied once the daemon runs.

A latched fault does not end the service: the extruder stays stopped and the status
endpoint (``fcpd status``, ``fcpd rearm``) says why and re-arms it.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import os
import signal
import stat
import threading
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import structlog

from fcpd.config import ConfigError, FcpdConfig, read_config
from fcpd.daemon import Daemon, Hal, TaskCrashError, run_or_crash
from fcpd.hal.clock import MonotonicClock
from fcpd.interlock import InterlockError, RestartInterlock, default_interlock_path
from fcpd.logs import configure_logging
from fcpd.loop.guard import Fault
from fcpd.printer_lock import PrinterBusyError, hold_printer
from fcpd.recording import PrintRecorder
from fcpd.runfolder import default_runs_dir
from fcpd.status_cookie import default_cookie_path
from fcpd.tuner.store import StoreError

log = structlog.get_logger("fcpd.service")

# Exit code when the hardware could not be opened (a link that does not answer).
EXIT_HAL = 4
# Exit code when the trial store could not be opened (a newer schema, a damaged file, no
# permission): the daemon does not print without the memory it was configured with.
EXIT_STORE = 5
# Exit code when the restart interlock's file cannot be used: another fcpd runs on it, or
# the state directory cannot be written (a restart could then forget a latched fault).
EXIT_INTERLOCK = 6
# Exit code when the status endpoint cannot listen (its port is taken).
EXIT_STATUS = 7


class HalOpenError(Exception):
    """The configured hardware could not be opened; the message says what to check."""


@dataclass
class OpenedHal:
    hal: Hal
    close: Callable[[], Awaitable[None]]


async def open_hal(cfg: FcpdConfig) -> OpenedHal:
    """The HAL ``[run] hal`` names."""
    if cfg.sim.motion.gcode:
        # Planned by fcpd --simulate only: here the simulated printer (and fcpd emulate)
        # prints the tower, and a path was taken without a word, even one that did not exist.
        log.warning("[sim.motion] gcode is read by fcpd --simulate only; fcpd run ignores it",
                    gcode=cfg.sim.motion.gcode)
    if cfg.run.hal == "simulated":
        from fcpd.hal.sim.printer import SimulatedPrinter

        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz, realtime=True,
                                   rt_priority=cfg.control.rt_priority)

        async def close_sim() -> None:
            printer.close()

        return OpenedHal(Hal(printer.sensor, printer.feed, printer.motion, printer.clock),
                         close_sim)
    from fcpd.hal_links import LinkOpenError, open_link_hal

    try:
        opened = await open_link_hal(cfg, MonotonicClock())
    except LinkOpenError as exc:
        raise HalOpenError(str(exc)) from exc
    return OpenedHal(opened.hal, opened.close)


async def _open_interlock(cfg: FcpdConfig) -> RestartInterlock | None:
    if not cfg.run.interlock:
        log.warning("[run] interlock = false: a restart after a fault or a crash arms as"
                    " configured, without a re-arm")
        return None
    path = Path(cfg.run.interlock_path) if cfg.run.interlock_path else default_interlock_path()
    return await RestartInterlock.open(path)


class _Stopper:
    """SIGTERM and SIGINT from the first moment of ``serve``. While it starts (the
    interlock, the links, the store) a stop is remembered and the start-up ends at its next
    step, as a clean stop; once the daemon runs it stops at its next tick. (Before, a
    signal in the start-up's first seconds killed the process outright, and the next start
    came up faulted by the interlock for a stop someone had asked for.)"""

    def __init__(self, hup: threading.Event | None = None) -> None:
        self.daemon: Daemon | None = None
        self.daemon_ran = False
        self.requested = False
        # A SIGHUP before the daemon runs, from the first moment of `fcpd run` (the CLI's
        # handler sets it too): the reload happens once there is a daemon.
        self.hup = hup if hup is not None else threading.Event()
        # What a SIGHUP does now: remember it (starting), reload (running), nothing
        # (stopping). serve()'s Python-level handler calls it on the event loop.
        self.on_hup: Callable[[], None] = self.hup_while_starting

    def dispatch_hup(self) -> None:
        """What the SIGHUP handler calls: whatever ``on_hup`` is at that moment."""
        self.on_hup()

    def hup_while_starting(self) -> None:
        if not self.hup.is_set():
            log.info("SIGHUP while starting: the config is re-read once fcpd runs")
        self.hup.set()

    def __call__(self) -> None:
        self.requested = True
        if self.daemon is not None:
            self.daemon.request_stop()

    def stopped_while_starting(self) -> bool:
        if self.requested:
            log.info("stopped while starting (SIGTERM/SIGINT); nothing was extruded")
        return self.requested


async def serve(cfg: FcpdConfig, config_path: Path | None,
                hup: threading.Event | None = None) -> int:
    """Run until SIGTERM/SIGINT; return the exit code. ``hup`` is set by a SIGHUP that
    came before this (the CLI's handler): the daemon re-reads the config once it runs."""
    loop = asyncio.get_running_loop()
    stopper = _Stopper(hup)
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stopper)
    # SIGHUP through a Python-level handler, not loop.add_signal_handler: removing an
    # asyncio handler restores the default action, which for SIGHUP is to die, so one at
    # exit could still kill a clean stop. _run_daemon sets what it does once the daemon runs.
    signal.signal(signal.SIGHUP,
                  lambda _signum, _frame: loop.call_soon_threadsafe(stopper.dispatch_hup))
    try:
        try:
            interlock = await _open_interlock(cfg)
        except InterlockError as exc:
            log.error("cannot use the restart interlock", error=str(exc),
                      hint="[run] interlock_path in the config; the state directory must be"
                      " writable, and each daemon needs its own file")
            return EXIT_INTERLOCK
        clean = False
        try:
            if stopper.stopped_while_starting():
                clean = True
                return 0
            code = await _serve(cfg, config_path, interlock, stopper)
            clean = True
            return code
        finally:
            if interlock is not None:
                # Whatever ended the run, an unacknowledged fault stays for the next start;
                # an error that escaped (after the loop had stopped, in the summary, say)
                # is no clean stop either: it was recorded as one, and the next start armed.
                await interlock.close(interlock.current, clean=clean)
    finally:
        signal.signal(signal.SIGHUP, signal.SIG_IGN)  # in one step: never the default
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)


def _cookie_path(cfg: FcpdConfig) -> Path | Callable[[int], Path] | None:
    """The status endpoint's re-arm cookie: none for ``rearm_auth = "none"``, else the
    configured file or the default for the port it binds."""
    if cfg.status.rearm_auth == "none":
        return None
    return Path(cfg.status.cookie_path) if cfg.status.cookie_path else default_cookie_path


def _clear_hint(cfg: FcpdConfig, interlock: RestartInterlock | None) -> str:
    if cfg.status.enabled:
        return "fcpd rearm"
    where = f" --path {interlock.path}" if interlock is not None else ""
    return f"no [status] endpoint: stop fcpd, run `fcpd interlock{where} clear`, start it"


async def _serve(cfg: FcpdConfig, config_path: Path | None,
                 interlock: RestartInterlock | None, stopper: _Stopper) -> int:
    # Until the daemon runs, the fault to keep is the one this start inherited (open()
    # has written it already).
    restored = interlock.restored if interlock is not None else None
    try:
        printer_lock = hold_printer(cfg)
    except PrinterBusyError as exc:
        log.error("cannot drive the printer", error=str(exc))
        return EXIT_INTERLOCK
    try:
        return await _serve_locked(cfg, config_path, interlock, stopper, restored)
    finally:
        if printer_lock is not None:
            printer_lock.close()


async def _serve_locked(cfg: FcpdConfig, config_path: Path | None,
                        interlock: RestartInterlock | None, stopper: _Stopper,
                        restored: Fault | None) -> int:
    """:func:`_serve` with the printer's lock held."""
    try:
        opened = await open_hal(cfg)
    except HalOpenError as exc:
        if stopper.stopped_while_starting():  # asked to stop while the links came up
            return 0
        log.error("cannot open the hardware", error=str(exc),
                  hint="no printer yet? `fcpd emulate` serves an emulated one on the links"
                  " of configs/emulated.toml; [run] hal = \"simulated\" runs the simulated"
                  " printer in the service")
        return EXIT_HAL
    if stopper.stopped_while_starting():
        await opened.close()
        return 0
    out_root = Path(cfg.run.out_dir or default_runs_dir())
    label = f"run-{cfg.control.reference_n:g}N"
    try:
        rec = await PrintRecorder.open(
            cfg, out_root, label, transfer=cfg.run.transfer,
            source="printer" if cfg.run.hal == "links" else "simulated")
    except (StoreError, OSError) as exc:
        what = "the trial store" if isinstance(exc, StoreError) else "the run folder"
        log.error(f"cannot open {what}", error=str(exc),
                  hint="[store] path or url in the config; `fcpd trials --store ... list`"
                  " checks a store" if isinstance(exc, StoreError) else
                  f"[run] out_dir in the config ({out_root}) must be a writable directory")
        await opened.close()
        return EXIT_STORE
    except BaseException:
        await opened.close()
        raise
    if stopper.stopped_while_starting():
        await rec.abandon()
        await opened.close()
        return 0
    try:
        return await _run_daemon(cfg, config_path, interlock, stopper, opened, rec, restored)
    except BaseException:
        if not stopper.daemon_ran:
            # Failed before the daemon ran (it closes all this itself once it has).
            await rec.abandon()
            with contextlib.suppress(Exception):
                await opened.close()
        raise


async def _run_daemon(cfg: FcpdConfig, config_path: Path | None,
                      interlock: RestartInterlock | None, stopper: _Stopper,
                      opened: OpenedHal, rec: PrintRecorder, restored: Fault | None) -> int:
    # A fresh seed per print (its exploration differs), recorded in the log and the
    # summary so the run folder says what ran.
    seed = int.from_bytes(os.urandom(4), "little")
    daemon = Daemon(cfg, opened.hal, virtual_time=False, max_windows=None,
                    seed=seed, on_window=rec.on_window,
                    on_record=rec.on_record,
                    prior=rec.prior, stop_on_fault=False, latched=restored,
                    on_latch=None if interlock is None else interlock.latched)
    stopper.daemon = daemon  # from here a stop request stops the daemon
    loop = asyncio.get_running_loop()
    current = {"cfg": cfg}
    reloading: dict[str, Any] = {"task": None, "again": False}

    async def reload_once() -> None:
        if config_path is None:
            log.warning("SIGHUP: running on the embedded defaults, nothing to reload")
            return
        try:
            # In a thread of its own: a file on a slow or hung mount must not stall the
            # control loop's event loop, nor the exit (asyncio.run waits for the default
            # executor's threads, without a timeout on 3.11). A FIFO is refused unread.
            new = await _in_daemon_thread(_load_for_reload, config_path)
        except ConfigError as exc:
            log.error("SIGHUP: config not reloaded; running on as before",
                      error=str(exc))
            return
        old = current["cfg"]
        changed = [name for name in type(new).model_fields
                   if getattr(new, name) != getattr(old, name)]
        if "log" in changed:
            configure_logging(new.log)
        pending = [c for c in changed if c != "log"]
        # At warning when something waits for a restart: at [log] level = "warning" the
        # info line was never seen, and the operator could not tell the change was pending.
        report = log.warning if pending else log.info
        report("SIGHUP: config reloaded", applied=["log"] if "log" in changed else [],
               need_restart=pending,
               hint="systemctl restart fcpd to apply" if pending else None)
        current["cfg"] = new.model_copy(update={n: getattr(old, n) for n in pending})

    async def reload_until_current() -> None:
        try:
            while True:
                reloading["again"] = False
                await reload_once()
                if not reloading["again"]:
                    return
        finally:
            reloading["task"] = None

    def reload() -> None:
        # One reload at a time; signals meanwhile read the file once more after it.
        if reloading["task"] is not None:
            reloading["again"] = True
            return
        reloading["task"] = loop.create_task(reload_until_current())

    server: Any = None
    if cfg.status.enabled:
        from fcpd.status import StatusServer
        from fcpd.status_cookie import CookieError

        server = StatusServer(cfg.status.host, cfg.status.port, daemon.snapshot, daemon.rearm,
                              cookie_path=_cookie_path(cfg))
        try:
            await server.start()  # it logs its URLs and cookie
        except (OSError, CookieError) as exc:
            taken = isinstance(exc, OSError) and exc.errno == errno.EADDRINUSE
            log.error("cannot serve the status endpoint", error=str(exc),
                      hint=str(exc) if isinstance(exc, CookieError) else
                      f"another process on {cfg.status.host}:{cfg.status.port} (a"
                      " second fcpd?): [status] port in the config" if taken else
                      f"check [status] host = {cfg.status.host!r} (it must be an address"
                      " of this machine, or a name that resolves to one)")
            await rec.abandon()
            await opened.close()
            return EXIT_STATUS
    if restored is not None:
        log.error("started faulted by the restart interlock: the extruder stays stopped",
                  reason=restored.message, interlock=str(interlock.path) if interlock else None,
                  rearm=_clear_hint(cfg, interlock))
    log.info("fcpd running", hal=cfg.run.hal, reference_n=cfg.control.reference_n,
             run_dir=str(rec.folder.path), store=rec.store.location if rec.store else None,
             # The trials the tuner uses: after the box filter and transfer_max_prior's
             # cap (len(rec.prior) counted before both, so a capped prior read as whole).
             transfer_prior_trials=daemon.tuner.prior_used if daemon.tuner else 0,
             transfer_prior_error=rec.prior_error, armed=daemon.guard.armed, seed=seed)
    started = time.perf_counter()
    stopper.daemon_ran = True  # from here the finally below closes the HAL and the records
    # Reloads from here, where the finally below cancels them: set before the status
    # server started, a SIGHUP during a start that then failed left a reload never awaited.
    stopper.on_hup = reload
    if stopper.hup.is_set():
        log.info("SIGHUP while starting: re-reading the config now")
        reload()
    try:
        # After a crash (the extruder stopped) the run folder still gets its summary
        # (below); then the crash goes on up: exit status 1 (and, for the service,
        # systemd's restart policy).
        result, crash = await run_or_crash(daemon)
    finally:
        # No reload from here on: one started during the close logged after "fcpd stopped".
        stopper.on_hup = _hup_while_stopping
        if interlock is not None:
            # The guard is the truth: a trip in another thread may not have reached the
            # event loop's handler yet.
            interlock.current = daemon.guard.fault
        if reloading["task"] is not None:
            reloading["task"].cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await reloading["task"]
        if server is not None:
            await server.close()
        with contextlib.suppress(Exception):
            await opened.close()
        await rec.close()
    from fcpd.simulate import summarise

    summary = summarise(result, cfg, time.perf_counter() - started, crash, seed=seed,
                        windows_planned=None)
    await rec.finish(summary)
    if crash is not None:
        raise crash
    log.info("fcpd stopped", windows=rec.windows_n, faults=len(result.faults),
             run_dir=str(rec.folder.path))
    return 0


def _hup_while_stopping() -> None:
    log.info("SIGHUP while stopping: ignored")


_T = TypeVar("_T")


def _in_daemon_thread(fn: Callable[[Path], _T], arg: Path) -> asyncio.Future[_T]:
    """``fn(arg)`` in a daemon thread: a call that never returns (a hung mount) holds
    neither the event loop nor the process's exit."""
    loop = asyncio.get_running_loop()
    future: asyncio.Future[_T] = loop.create_future()

    def settle(result: _T | None, error: BaseException | None) -> None:
        if future.done():  # cancelled meanwhile (the daemon stopped)
            return
        if error is not None:
            future.set_exception(error)
        else:
            future.set_result(result)  # type: ignore[arg-type]

    def run() -> None:
        try:
            result = fn(arg)
        except BaseException as exc:
            with contextlib.suppress(RuntimeError):  # the loop has closed
                loop.call_soon_threadsafe(settle, None, exc)
            return
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(settle, result, None)

    threading.Thread(target=run, name="fcpd-reload", daemon=True).start()
    return future


def _load_for_reload(path: Path) -> FcpdConfig:
    """``load_config`` for a reload: a path that is not a regular file (a FIFO, a device)
    is refused unread, since reading a FIFO blocks until a writer comes. The file is opened
    without blocking and checked on its descriptor, so a FIFO swapped in after a check by
    name cannot slip through."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from exc
    with os.fdopen(fd, "rb") as f:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ConfigError(f"{path}: not a regular file, so it is not read on a reload")
        return read_config(f, str(path))


def run_service(cfg: FcpdConfig, config_path: Path | None,
                hup: threading.Event | None = None) -> int:
    """The ``fcpd run`` entry point (logging already configured). ``hup``: set by a SIGHUP
    before the event loop runs (see :func:`serve`)."""
    try:
        return asyncio.run(serve(cfg, config_path, hup))
    except TaskCrashError as exc:
        log.error("fcpd stopped after a crash", error=str(exc))
        return 1
