"""The restart interlock: its file, its lock, the daemon starting latched, and
``fcpd interlock``."""

from __future__ import annotations

import asyncio
import json
import os
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from fcpd.config import FcpdConfig
from fcpd.daemon import Daemon, Hal
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.interlock import (
    InterlockBusyError,
    InterlockError,
    InterlockState,
    NotInterlockError,
    RestartInterlock,
    clear,
    read_state,
    restored_fault,
    write_state,
)
from fcpd.loop.guard import Fault, FaultKind, GuardState
from tests.test_guard import TapFeed

FAULT = Fault(FaultKind.SENSOR_DROPOUT, "no sample for 3.5 periods", 12.0,
              {"window": 4, "last_forces_n": [0.3, 0.31]})


def _state(*, clean: bool, fault: Fault | None = None) -> InterlockState:
    return InterlockState(4242, "2026-12-20T18:00:00+00:00", clean,
                          None if fault is None else fault.as_dict())


def test_a_start_is_faulted_after_an_unclean_exit_or_a_fault_not_rearmed() -> None:
    assert restored_fault(None, None, 1.0) is None  # first start ever
    assert restored_fault(_state(clean=True), None, 1.0) is None  # stopped on purpose

    unclean = restored_fault(_state(clean=False), None, 1.0)
    assert unclean is not None and unclean.kind is FaultKind.RESTART_INTERLOCK
    assert "pid 4242" in unclean.message and "without a clean stop" in unclean.message

    # A clean stop does not acknowledge a fault still latched at the stop.
    kept = restored_fault(_state(clean=True, fault=FAULT), None, 1.0)
    assert kept is not None and kept.kind is FaultKind.RESTART_INTERLOCK
    assert "sensor_dropout" in kept.message and "no sample" in kept.message
    assert kept.details["previous_fault"]["kind"] == "sensor_dropout"

    # Restarted again before a re-arm: the same interlock, not wrapped once more.
    again = restored_fault(_state(clean=False, fault=kept), None, 2.0)
    assert again is not None and again.message == kept.message
    assert again.details["previous_fault"] == kept.details["previous_fault"]
    assert again.details["restarts_n"] == 2

    damaged = restored_fault(None, "not JSON", 1.0)
    assert damaged is not None and "could not be read (not JSON)" in damaged.message


def test_the_file_round_trips_and_a_damaged_one_is_named(tmp_path: Path) -> None:
    path = tmp_path / "interlock.json"
    assert read_state(path) is None
    write_state(path, _state(clean=False, fault=FAULT))
    back = read_state(path)
    assert back == _state(clean=False, fault=FAULT)
    assert not (tmp_path / "interlock.json.tmp").exists()

    for text, what in (("{", "not JSON"), ('{"version": 7}', "version 7"),
                       ('{"version": 1, "pid": "x", "started_at": "t", "clean_exit": 1}',
                        "bad or missing pid, clean_exit")):
        path.write_text(text)
        with pytest.raises(InterlockError, match=what) as info:
            read_state(path)
        assert str(path) in str(info.value)


def test_open_records_this_start_and_close_a_clean_stop(tmp_path: Path) -> None:
    path = tmp_path / "state" / "interlock.json"  # the directory is made

    async def main() -> None:
        first = await RestartInterlock.open(path)
        assert first.previous is None and first.problem is None
        running = read_state(path)
        assert running is not None and running.pid == os.getpid()
        assert not running.clean_exit and running.fault is None
        # A second daemon on the same file is refused while the first runs.
        with pytest.raises(InterlockBusyError, match=f"pid {os.getpid()}"):
            await RestartInterlock.open(path)
        with pytest.raises(InterlockBusyError):
            clear(path)
        first.latched(FAULT)
        first.latched(None)  # re-armed
        first.latched(FAULT)
        await first.close(first.current)
        stopped = read_state(path)
        assert stopped is not None and stopped.clean_exit
        assert stopped.fault is not None and stopped.fault["kind"] == "sensor_dropout"

        second = await RestartInterlock.open(path)
        assert second.previous == stopped
        await second.close(None)

    asyncio.run(main())
    existed, cleared = clear(path)
    assert existed and cleared is not None
    assert (cleared.pid, cleared.clean_exit, cleared.fault) == (os.getpid(), True, None)
    assert not path.exists()
    assert clear(path) == (False, None)


def test_a_damaged_file_faults_the_start_and_is_kept(tmp_path: Path) -> None:
    path = tmp_path / "interlock.json"
    path.write_text('{"version": 1, "pi')  # a write cut short

    async def main() -> RestartInterlock:
        lock = await RestartInterlock.open(path)
        await lock.close(None)
        return lock

    lock = asyncio.run(main())
    assert lock.problem is not None and "not JSON" in lock.problem
    assert (tmp_path / "interlock.json.bad").read_text() == '{"version": 1, "pi'
    fault = restored_fault(lock.previous, lock.problem, 0.0)
    assert fault is not None and fault.kind is FaultKind.RESTART_INTERLOCK


def test_a_daemon_started_latched_holds_the_feed_until_a_rearm() -> None:
    cfg = FcpdConfig().with_overrides({
        "window": {"duration_s": 1.0, "settle_s": 0.2, "warmup_s": 0.2}})
    restored = restored_fault(_state(clean=False), None, 123.0)
    assert restored is not None
    heard: list[Fault | None] = []

    async def main() -> tuple[list[tuple[float, float]], list[GuardState]]:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        feed = TapFeed(printer)
        hal = Hal(printer.sensor, feed, printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=True, max_windows=2, seed=1,
                        stop_on_fault=False, latched=restored, on_latch=heard.append)
        states: list[GuardState] = []

        async def operator() -> None:
            while printer.clock.now_s() < 2.0:  # noqa: ASYNC110 - polling virtual time
                await asyncio.sleep(0)
            states.append(daemon.guard.state)
            assert daemon.rearm() is None
            states.append(daemon.guard.state)
            await asyncio.Event().wait()

        daemon.add_task("operator", operator())
        result = await daemon.run()
        assert [f.kind for f in result.faults] == [FaultKind.RESTART_INTERLOCK]
        assert [r.status for r in result.records] == ["ok", "ok"]
        return feed.log, states

    log, states = asyncio.run(main())
    # Two seconds of ticks, every command zero, whatever arm_on_start says; then control.
    before = [q for t, q in log if t < 2.0]
    assert len(before) > 1000 and set(before) == {0.0}
    assert any(q > 0 for t, q in log if t > 2.0)
    assert states == [GuardState.FAULTED, GuardState.ARMED]
    assert len(heard) == 2 and heard[1] is None
    assert heard[0] is not None and heard[0].kind is FaultKind.RESTART_INTERLOCK
    assert heard[0].t_s == 0.0  # re-stamped on the daemon's clock, not the caller's


def _fcpd(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "fcpd", "interlock", *args],
                          capture_output=True, text=True, timeout=60, check=False)


def test_what_is_not_an_interlock_file_is_never_moved_or_replaced(tmp_path: Path) -> None:
    # Paths a slip of the hand may give: the state directory itself, the config (for
    # --config), the trial store, another program's JSON, a big file.
    (tmp_path / "state").mkdir()
    (tmp_path / "state" / "keep").write_text("a run folder\n")
    (tmp_path / "fcpd.toml").write_text('[run]\nhal = "simulated"\n')
    sqlite3.connect(tmp_path / "trials.sqlite").execute("CREATE TABLE t (x)").connection.close()
    (tmp_path / "other.json").write_text('{"name": "not ours"}\n')
    (tmp_path / "big.json").write_text("{" + " " * 70_000 + "}")
    damaged = {"empty": "", "zeros": "\x00" * 512, "cut": '{"version": 1, "pid": 4'}
    for name, text in damaged.items():
        (tmp_path / name).write_text(text)

    def snapshot() -> dict[str, bytes | None]:
        return {str(p.relative_to(tmp_path)): None if p.is_dir() else p.read_bytes()
                for p in sorted(tmp_path.rglob("*"))}

    before = snapshot()
    for name, what in (("state", "a directory"), ("fcpd.toml", "holds something else"),
                       ("trials.sqlite", "holds something else"),
                       ("other.json", "a JSON file of something else"),
                       ("big.json", "a file of 70002 bytes")):
        path = tmp_path / name
        with pytest.raises(NotInterlockError, match=what) as info:
            read_state(path)
        assert "nothing was changed" in str(info.value)
        with pytest.raises(NotInterlockError):
            clear(path)
        with pytest.raises(NotInterlockError):
            asyncio.run(RestartInterlock.open(path))
        out = _fcpd("--path", str(path), "clear")
        assert out.returncode == 2 and what in out.stderr, out.stderr
        assert snapshot() == before, name  # nothing renamed, no lock file beside it
    # What a power cut or a cut write may leave is damaged, and kept aside as before.
    for name in damaged:
        assert clear(tmp_path / name) == (True, None)
        assert (tmp_path / f"{name}.bad").exists() and not (tmp_path / name).exists()


def test_fcpd_interlock_show_and_clear(tmp_path: Path) -> None:
    path = tmp_path / "interlock.json"
    out = _fcpd("--path", str(path), "show")
    assert out.returncode == 0 and "no interlock file" in out.stdout
    write_state(path, _state(clean=True, fault=FAULT))
    out = _fcpd("--path", str(path), "show")
    assert out.returncode == 0 and out.stdout.startswith(f"{path}:\n")
    assert json.loads(out.stdout.split("\n", 1)[1])["fault"]["kind"] == "sensor_dropout"
    cfg = tmp_path / "c.toml"
    cfg.write_text(f'[run]\ninterlock_path = "{path}"\n')
    out = _fcpd("--config", str(cfg), "clear")
    assert out.returncode == 0, out.stderr
    assert "cleared (the fault sensor_dropout; pid 4242" in out.stdout
    assert not path.exists()
    # Nothing there: not 0, so that nobody takes it for an acknowledgement.
    out = _fcpd("--path", str(path), "clear")
    assert out.returncode == 3 and "no interlock file here, nothing cleared" in out.stderr
    out = _fcpd("clear")  # this user's own state directory: the service's file is named
    assert out.returncode == 3 and "/var/lib/fcpd/interlock.json" in out.stderr
    # Nothing made where it looked (no stray lock file, no directory).
    assert not (Path(os.environ["XDG_STATE_HOME"]) / "fcpd").exists()
    path.write_text("{")
    out = _fcpd("--path", str(path), "show")
    assert out.returncode == 2 and "not JSON" in out.stderr


def test_a_crash_is_heard_as_a_latch_to_keep() -> None:
    from fcpd.daemon import TaskCrashError

    cfg = FcpdConfig().with_overrides({
        "window": {"duration_s": 1.0, "settle_s": 0.2, "warmup_s": 0.2}})
    heard: list[Fault | None] = []

    async def main() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=True, max_windows=5, seed=1,
                        stop_on_fault=False, on_latch=heard.append)

        async def boom() -> None:
            while daemon.loop.stats.windows_n < 1:  # noqa: ASYNC110 - polling the loop
                await asyncio.sleep(0)
            raise RuntimeError("status server died")

        daemon.add_task("boom", boom())
        with pytest.raises(TaskCrashError):
            await daemon.run()

    asyncio.run(main())
    assert [f.kind if f else None for f in heard] == [FaultKind.TASK_CRASHED]


def test_the_inherited_fault_is_written_before_the_daemon_runs(tmp_path: Path) -> None:
    # A start that dies before its daemon runs (a power cut while the links come up) must
    # still pass the earlier fault on: open() writes it in its first write.
    path = tmp_path / "interlock.json"
    write_state(path, _state(clean=True, fault=FAULT))

    async def main() -> None:
        lock = await RestartInterlock.open(path)
        assert lock.restored is not None and lock.current is lock.restored
        on_disk = read_state(path)
        assert on_disk is not None and on_disk.fault is not None
        assert on_disk.fault["previous_fault"]["kind"] == "sensor_dropout"
        lock._lock.close()  # the process "dies": no close()

    asyncio.run(main())
    again = restored_fault(read_state(path), None, 0.0)
    assert again is not None and again.details["previous_fault"]["kind"] == "sensor_dropout"
    assert again.details["restarts_n"] == 2


def _refuse_lock_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                      *, read_too: bool) -> Path:
    """The interlock file's path, its lock file made and refused to this user as the kernel
    would refuse another user's file: for writing, and with ``read_too`` for reading (the
    tests may run as root, for whom chmod refuses nothing)."""
    lock_file = tmp_path / "interlock.json.lock"
    lock_file.write_text("")
    real_open = Path.open

    def refusing_open(self: Path, mode: str = "r", *args: Any, **kw: Any) -> Any:
        if self == lock_file and (read_too or mode != "r"):
            raise PermissionError(13, "Permission denied", str(self))
        return real_open(self, mode, *args, **kw)

    monkeypatch.setattr(Path, "open", refusing_open)
    return tmp_path / "interlock.json"


def test_a_lock_file_this_user_cannot_write_still_locks(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # A `sudo fcpd ...` made it as root: the service's user opens it read-only (flock
    # needs no write access) instead of failing every start.
    path = _refuse_lock_file(tmp_path, monkeypatch, read_too=False)

    async def main() -> None:
        lock = await RestartInterlock.open(path)
        with pytest.raises(InterlockBusyError, match=r"another fcpd or an `fcpd interlock"):
            await RestartInterlock.open(path)
        await lock.close(None)

    asyncio.run(main())
    state = read_state(path)
    assert state is not None and state.clean_exit


def test_a_lock_file_this_user_cannot_even_read_is_named(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _refuse_lock_file(tmp_path, monkeypatch, read_too=True)
    with pytest.raises(InterlockError, match="neither write nor read it"):
        asyncio.run(RestartInterlock.open(path))


def test_a_stop_before_the_daemon_runs_arms_nothing_and_waits_for_no_worker() -> None:
    # A SIGTERM between the daemon's creation and its run armed the feed drive, and
    # waited up to 30 s for the tuner's worker, longer than systemd's stop timeout.
    from concurrent.futures import Future

    cfg = FcpdConfig()

    class CountingFeed(TapFeed):
        arms = 0

        def arm(self) -> None:
            CountingFeed.arms += 1
            super().arm()

    class NeverReady:
        def submit(self, fn: Any, *args: Any) -> Future[Any]:
            return Future()  # a worker that never starts

    async def main() -> float:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, CountingFeed(printer), printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=True, max_windows=3, seed=1)
        daemon.request_stop()
        result = await daemon.run()
        assert result.interrupted and not result.records
        t0 = asyncio.get_running_loop().time()
        await asyncio.wait_for(daemon._worker_ready(NeverReady()), 5.0)  # type: ignore[arg-type]
        return asyncio.get_running_loop().time() - t0

    waited_s = asyncio.run(main())
    assert CountingFeed.arms == 0
    assert waited_s < 1.0


def test_an_error_escaping_the_service_is_no_clean_stop(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Any error other than a supervised task crash (in the summary after the loop stopped,
    # say) reached serve()'s finally with no fault latched, was recorded as a clean stop,
    # and the next start armed without anyone's re-arm.
    from fcpd import service

    path = tmp_path / "interlock.json"
    cfg = FcpdConfig().with_overrides({"run": {"interlock_path": str(path)}})

    async def broken(*_args: Any) -> int:
        raise RuntimeError("a bug after the print")

    monkeypatch.setattr(service, "_serve", broken)
    with pytest.raises(RuntimeError, match="a bug after the print"):
        asyncio.run(service.serve(cfg, None))
    state = read_state(path)
    assert state is not None and not state.clean_exit and state.fault is None
    again = restored_fault(state, None, 0.0)
    assert again is not None and "ended without a clean stop" in again.message
