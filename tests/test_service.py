"""``fcpd run`` as systemd runs it: a real process on the real clock, with a status endpoint
on 127.0.0.1, sd_notify to a real Unix datagram socket, SIGHUP and SIGTERM."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import pytest
from prometheus_client.parser import text_string_to_metric_families

from fcpd.service import _in_daemon_thread
from tests.linkkit import closed_port
from tests.realtime import REALTIME_GUARD_TOML
from tests.statuskit import current_umask

CONFIG = """\
[run]
hal = "simulated"
out_dir = "{out}"

[status]
enabled = true
port = 0

[store]
path = "{store}"

[window]
duration_s = 1.0
settle_s = 0.1
warmup_s = 0.1

[tuner]
n_initial = 1

[guard]
# The real clock on a CI box that may be loaded (tests/realtime.py).
{guard}
[log]
format = "json"
"""


class LogReader:
    """Collects the daemon's JSON log lines from stderr in a thread."""

    def __init__(self, stream: IO[str]) -> None:
        self.events: list[dict[str, Any]] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            try:
                event = json.loads(line)
            except ValueError:
                continue
            with self._lock:
                self.events.append(event)

    def wait_for(self, event: str, timeout_s: float = 30.0, skip: int = 0) -> dict[str, Any]:
        """The first ``event`` logged after ``skip`` earlier ones."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                found = [e for e in self.events if e.get("event") == event]
                if len(found) > skip:
                    return found[skip]
            time.sleep(0.02)
        raise AssertionError(f"no {event!r} in {[e.get('event') for e in self.events]}")


def _get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=5) as resp:
        body: bytes = resp.read()
        return body


def test_fcpd_run_serves_status_reloads_and_stops_cleanly(tmp_path: Path) -> None:
    cfg_path = tmp_path / "fcpd.toml"
    store = tmp_path / "trials.sqlite"
    cfg_text = CONFIG.format(out=tmp_path / "runs", store=store, guard=REALTIME_GUARD_TOML)
    cfg_path.write_text(cfg_text)
    notify_path = str(tmp_path / "notify.sock")
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(notify_path)
    notify.settimeout(0.5)
    proc = subprocess.Popen(
        [sys.executable, "-m", "fcpd", "run", "--config", str(cfg_path)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1", "NOTIFY_SOCKET": notify_path,
             "WATCHDOG_USEC": "1000000"},
    )
    assert proc.stderr is not None
    logs = LogReader(proc.stderr)
    try:
        # A SIGHUP while it starts (before the service's handler): not fatal, and applied
        # once the daemon runs. It killed the process in its first 1.5-2.5 s, and systemd
        # counted a failure; then it was ignored, and the reload it asked for was lost.
        # Sent as soon as the process catches SIGHUP (bit 0 of /proc's SigCgt mask).
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and proc.poll() is None:
            status_text = Path(f"/proc/{proc.pid}/status").read_text()
            caught = int(next(line.split()[1] for line in status_text.splitlines()
                              if line.startswith("SigCgt:")), 16)
            if caught & 1:
                break
            time.sleep(0.005)
        proc.send_signal(signal.SIGHUP)
        logs.wait_for("SIGHUP while starting: re-reading the config now")
        early = logs.wait_for("SIGHUP: config reloaded")
        assert early["need_restart"] == [] and early["level"] == "info"
        url = logs.wait_for("status endpoint listening")["url"]
        base = url.rsplit("/", 1)[0]
        messages: list[str] = []
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (
            any(m.startswith("READY=1") for m in messages)
            and any(m == "WATCHDOG=1" for m in messages)
        ):
            try:
                messages.append(notify.recv(4096).decode())
            except TimeoutError:
                continue
        assert any(m.startswith("READY=1") for m in messages)
        assert "WATCHDOG=1" in messages

        # A couple of windows, then the status and the metrics describe them.
        deadline = time.monotonic() + 30
        status: dict[str, Any] = {}
        while time.monotonic() < deadline:
            status = json.loads(_get(f"{base}/status"))
            if status["window"]["completed"] >= 2:
                break
            time.sleep(0.2)
        assert status["state"] == "armed" and status["window"]["completed"] >= 2, (
            status, [e for e in logs.events if e.get("level") in ("warning", "error")])
        families = {f.name: f for f in text_string_to_metric_families(
            _get(f"{base}/metrics").decode())}
        assert any(name.startswith("fcpd_") for name in families)

        # SIGHUP with a broken file: refused, the daemon runs on.
        # (An invalid value: the broken file used to be a TOML error, a [guard] twice.)
        cfg_path.write_text(cfg_text.replace("duration_s = 1.0", "duration_s = -1.0"))
        proc.send_signal(signal.SIGHUP)
        refused = logs.wait_for("SIGHUP: config not reloaded; running on as before")
        assert "[window] duration_s" in refused["error"]
        assert proc.poll() is None
        # A FIFO at the config path: refused unopened (opening one blocks until a writer
        # comes, and the reload used to read the file on the event loop).
        cfg_path.unlink()
        os.mkfifo(cfg_path)
        proc.send_signal(signal.SIGHUP)
        refused = logs.wait_for("SIGHUP: config not reloaded; running on as before", skip=1)
        assert "not a regular file" in refused["error"]
        assert json.loads(_get(f"{base}/status"))["state"] == "armed"
        cfg_path.unlink()
        # SIGHUP with a valid change: [log] applies, [window] waits for a restart.
        cfg_path.write_text(cfg_text.replace("duration_s = 1.0", "duration_s = 2.0"))
        proc.send_signal(signal.SIGHUP)
        reloaded = logs.wait_for("SIGHUP: config reloaded", skip=1)
        assert reloaded["need_restart"] == ["window"]
        # At warning: at [log] level = "warning" an info line was never seen.
        assert reloaded["level"] == "warning"

        # A stop with SIGHUPs raining on it (a logrotate at the wrong moment): a clean exit,
        # and no reload once the stop began (one started during the close and logged
        # after "fcpd stopped"; between asyncio's handler going and SIG_IGN, one killed).
        proc.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 20
        while proc.poll() is None and time.monotonic() < deadline:
            with contextlib.suppress(ProcessLookupError):
                proc.send_signal(signal.SIGHUP)
            time.sleep(0.002)
        assert proc.wait(timeout=1) == 0
        stopped = logs.wait_for("fcpd stopped")
        names = [e.get("event") for e in logs.events]
        assert "SIGHUP while stopping: ignored" in names
        assert "SIGHUP: config reloaded" not in names[names.index("fcpd stopped"):]
        assert stopped["windows"] >= 2
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and "STOPPING=1" not in messages:
            try:
                messages.append(notify.recv(4096).decode())
            except TimeoutError:
                continue
        assert "STOPPING=1" in messages
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        notify.close()
    run_dir = Path(stopped["run_dir"])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["windows"] >= 2
    # The seed the tuner ran on (drawn per print, logged) and no window budget: it used to
    # record [sim]'s seed 1 and 60 planned windows, which the service never used.
    seed = logs.wait_for("fcpd running")["seed"]
    assert isinstance(seed, int) and summary["seed"] == seed
    assert summary["windows_planned"] is None
    import sqlite3

    with sqlite3.connect(store) as db:
        (n,) = db.execute("SELECT count(*) FROM trials").fetchone()
    assert n == stopped["windows"]


def test_a_hung_reload_read_holds_neither_the_loop_nor_the_exit() -> None:
    # asyncio.to_thread's thread is joined when asyncio.run ends, with no timeout on 3.11:
    # a reload read hung on a dead mount kept the process from ever exiting.
    release = threading.Event()

    async def main() -> None:
        hung = _in_daemon_thread(lambda _path: release.wait(), Path("fcpd.toml"))
        with pytest.raises(TimeoutError):
            await asyncio.wait_for(hung, 0.1)

    runner = threading.Thread(target=lambda: asyncio.run(main()))
    runner.start()
    runner.join(5.0)
    still_running = runner.is_alive()
    release.set()
    runner.join()
    assert not still_running, "asyncio.run waited for the hung read"


def test_fcpd_run_without_links_says_what_is_missing(tmp_path: Path) -> None:
    cfg = tmp_path / "c.toml"
    cfg.write_text('[log]\nformat = "json"\n')
    out = subprocess.run([sys.executable, "-m", "fcpd", "run", "--config", str(cfg)],
                         capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 4
    assert "[links.sensor]" in out.stderr and "simulated" in out.stderr


def test_fcpd_run_with_a_store_it_cannot_open_stops_before_printing(tmp_path: Path) -> None:
    store = tmp_path / "trials.sqlite"
    with sqlite3.connect(store) as db:
        db.execute("PRAGMA user_version = 99")  # written by a newer fcpd
    cfg = tmp_path / "c.toml"
    runs = tmp_path / "runs"
    cfg.write_text(CONFIG.format(out=runs, store=store, guard=REALTIME_GUARD_TOML))
    out = subprocess.run([sys.executable, "-m", "fcpd", "run", "--config", str(cfg)],
                         capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 5, out.stderr
    assert "cannot open the trial store" in out.stderr and "schema version 99" in out.stderr
    assert "Traceback" not in out.stderr
    assert not runs.exists() or not any(runs.iterdir())


def _serve(cfg_path: Path) -> tuple[subprocess.Popen[str], LogReader]:
    # A session of its own, as systemd gives the service a cgroup: whatever it starts can
    # be found (and, after the test, killed) by session id.
    proc = subprocess.Popen(
        [sys.executable, "-m", "fcpd", "run", "--config", str(cfg_path)],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"}, start_new_session=True)
    assert proc.stderr is not None
    return proc, LogReader(proc.stderr)


def _alive_in_session(sid: int) -> list[int]:
    """Processes of session ``sid`` still running (zombies have ended)."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":  # state, ppid, pgrp, session
            alive.append(int(stat.parent.name))
    return alive


def _kill_session(sid: int) -> None:
    for pid in _alive_in_session(sid):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGKILL)


def _status_when(base: str, done: Callable[[dict[str, Any]], Any],
                 timeout_s: float = 30.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    status: dict[str, Any] = {}
    while time.monotonic() < deadline:
        status = dict(json.loads(_get(f"{base}/status")))
        if done(status):
            return status
        time.sleep(0.1)
    raise AssertionError(status)


def test_a_restart_after_a_kill_starts_faulted_until_rearmed(tmp_path: Path) -> None:
    # kill -9 mid-print (a crash, a hang systemd killed, a power cut): the next start must
    # not extrude until someone re-arms it; after a clean stop it arms as configured.
    interlock = tmp_path / "interlock.json"
    cfg_path = tmp_path / "fcpd.toml"
    cfg_path.write_text(CONFIG.format(out=tmp_path / "runs", store=tmp_path / "t.sqlite",
                                      guard=REALTIME_GUARD_TOML).replace(
        "[run]\n", f'[run]\ninterlock_path = "{interlock}"\n', 1)
                        # Gentle first gains: the paper's Kp = Ki = 50 can reach the hard
                        # limit on a loaded box, and the windows after the re-arm count.
                        + "[tuner.manual_gains]\nkp = 20.0\nki = 20.0\n")
    procs: list[subprocess.Popen[str]] = []
    try:
        proc, logs = _serve(cfg_path)
        procs.append(proc)
        base = logs.wait_for("status endpoint listening")["url"].rsplit("/", 1)[0]
        # Under way (a loaded box may latch a real fault meanwhile: the restart must be
        # faulted either way).
        _status_when(base, lambda s: s["loop"]["ticks"] >= 500)
        # A second daemon on the same interlock file refuses to start.
        second = subprocess.run([sys.executable, "-m", "fcpd", "run", "--config",
                                 str(cfg_path)], capture_output=True, text=True,
                                timeout=60, check=False)
        assert second.returncode == 6, second.stderr
        assert f"another fcpd (the lock file names pid {proc.pid})" in second.stderr
        assert len(_alive_in_session(proc.pid)) > 1  # the tuner's worker, its forkserver
        proc.kill()
        proc.wait(timeout=10)
        # Nothing it started outlives it: the worker waited for work for ever, and the
        # forkserver with it, until the worker watched for its daemon's end.
        deadline = time.monotonic() + 10
        while _alive_in_session(proc.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _alive_in_session(proc.pid) == []

        proc, logs = _serve(cfg_path)
        procs.append(proc)
        listening = logs.wait_for("status endpoint listening")
        base = listening["url"].rsplit("/", 1)[0]
        cookie = Path(listening["rearm_cookie"])
        port = int(base.rsplit(":", 1)[1])
        # The default cookie: this user's state directory, one file per port, 0640.
        assert cookie == Path(os.environ["XDG_STATE_HOME"]) / f"fcpd/status-{port}.cookie"
        assert cookie.stat().st_mode & 0o777 == 0o640 & ~current_umask()
        logs.wait_for("started faulted by the restart interlock: the extruder stays stopped")
        # A second of control ticks: time to extrude, had it armed.
        status = _status_when(base, lambda s: s["loop"]["ticks"] >= 1000)
        assert status["state"] == "faulted", status
        assert status["fault"]["kind"] == "restart_interlock"
        assert status["fault"]["previous_pid"] == procs[0].pid
        assert status["force"]["feed_mm3_s"] == 0.0 and status["window"]["completed"] == 0
        req = urllib.request.Request(f"{base}/rearm", method="POST")
        with pytest.raises(urllib.error.HTTPError) as refused:  # no cookie, no re-arm
            urllib.request.urlopen(req, timeout=5)
        assert refused.value.code == 401
        req.add_header("Authorization", f"Bearer {cookie.read_text().strip()}")
        try:
            with urllib.request.urlopen(req, timeout=5) as resp:
                assert json.loads(resp.read()) == {"armed": True}
        except urllib.error.HTTPError as exc:
            raise AssertionError(exc.read()) from exc
        _status_when(base, lambda s: s["window"]["completed"] >= 1)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        state = json.loads(interlock.read_text())
        assert state["clean_exit"] is True and state["fault"] is None
        assert not cookie.exists()  # a clean stop removes it

        proc, logs = _serve(cfg_path)  # after a clean stop: armed at once
        procs.append(proc)
        base = logs.wait_for("status endpoint listening")["url"].rsplit("/", 1)[0]
        assert json.loads(_get(f"{base}/status"))["state"] == "armed"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
            _kill_session(p.pid)


def test_a_stop_while_the_links_come_up_is_a_clean_stop(tmp_path: Path) -> None:
    # SIGTERM before the daemon runs (systemctl stop while the printer is off and the
    # links wait for it) used to kill the process, and the interlock then faulted the next
    # start for a stop someone had asked for.
    port = closed_port()
    interlock = tmp_path / "interlock.json"
    cfg_path = tmp_path / "fcpd.toml"
    cfg_path.write_text(
        f'[run]\ninterlock_path = "{interlock}"\n[links.sensor]\n'
        f'url = "tcp://127.0.0.1:{port}"\nrate_hz = 1000.0\n[links.stepper]\n'
        f'url = "tcp://127.0.0.1:{port}"\n[log]\nformat = "json"\n')
    proc, logs = _serve(cfg_path)
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (
                interlock.exists() and json.loads(interlock.read_text())["pid"] == proc.pid):
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        logs.wait_for("stopped while starting (SIGTERM/SIGINT); nothing was extruded")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        _kill_session(proc.pid)
    state = json.loads(interlock.read_text())
    assert state["clean_exit"] is True and state["fault"] is None


def test_a_status_port_in_use_is_named_and_leaves_nothing_open(tmp_path: Path) -> None:
    # It escaped as a traceback (exit 1) with the hardware and the store left open.
    interlock = tmp_path / "interlock.json"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        cfg_path = tmp_path / "fcpd.toml"
        cfg_path.write_text(CONFIG.format(out=tmp_path / "runs", store=tmp_path / "t.sqlite",
                                          guard=REALTIME_GUARD_TOML)
                            .replace("port = 0", f"port = {port}")
                            .replace("[run]\n", f'[run]\ninterlock_path = "{interlock}"\n', 1))
        out = subprocess.run([sys.executable, "-m", "fcpd", "run", "--config", str(cfg_path)],
                             capture_output=True, text=True, timeout=60, check=False,
                             start_new_session=True)
    assert out.returncode == 7, out.stderr
    assert "cannot serve the status endpoint" in out.stderr and "Traceback" not in out.stderr
    assert "a second fcpd?" in out.stderr
    # No print ran, so no run folder is left for `fcpd report` to read as a killed run.
    assert list((tmp_path / "runs").iterdir()) == []
    assert "its run folder is removed" in out.stderr
    state = json.loads(interlock.read_text())
    assert state["clean_exit"] is True and state["fault"] is None


def test_a_status_host_that_does_not_resolve_is_not_called_a_taken_port(
        tmp_path: Path) -> None:
    # The hint said "another process on no.such.host.invalid:0 (a second fcpd?)".
    cfg_path = tmp_path / "fcpd.toml"
    cfg_path.write_text(CONFIG.format(out=tmp_path / "runs", store=tmp_path / "t.sqlite",
                                      guard=REALTIME_GUARD_TOML)
                        .replace('[status]\n', '[status]\nhost = "no.such.host.invalid"\n', 1))
    out = subprocess.run([sys.executable, "-m", "fcpd", "run", "--config", str(cfg_path)],
                         capture_output=True, text=True, timeout=60, check=False,
                         start_new_session=True)
    assert out.returncode == 7, out.stderr
    assert "check [status] host = 'no.such.host.invalid'" in out.stderr
    assert "a second fcpd?" not in out.stderr


def test_fcpd_run_says_it_ignores_a_gcode_file(tmp_path: Path) -> None:
    # [sim.motion] gcode is planned by fcpd --simulate only; fcpd run printed the tower
    # without a word, even for a path that did not exist.
    from structlog.testing import capture_logs

    from fcpd.config import FcpdConfig
    from fcpd.service import open_hal

    cfg = FcpdConfig().with_overrides({"run": {"hal": "simulated"},
                                       "sim": {"motion": {"gcode": str(tmp_path / "no.gcode")}}})

    async def main() -> None:
        opened = await open_hal(cfg)
        await opened.close()

    with capture_logs() as logs:
        asyncio.run(main())
    assert any(e["event"].startswith("[sim.motion] gcode is read by fcpd --simulate only")
               and e["log_level"] == "warning" for e in logs)


def test_fcpd_run_logs_the_prior_the_tuner_uses(tmp_path: Path) -> None:
    # "fcpd running" logged the trials read before transfer_max_prior's cap (3 here), where
    # fcpd --simulate says how many the tuner uses (a review, 2026-12-21).
    from fcpd.tuner.store import SqliteTrialStore
    from tests.test_store import trial

    store = tmp_path / "trials.sqlite"
    SqliteTrialStore(store).add_many([trial(i, reference_n=0.2) for i in range(1, 4)])
    cfg_path = tmp_path / "fcpd.toml"
    cfg_path.write_text(CONFIG.format(out=tmp_path / "runs", store=store,
                                      guard=REALTIME_GUARD_TOML)
                        .replace("[tuner]\n", "[tuner]\ntransfer_max_prior = 1\n", 1))
    proc = subprocess.Popen([sys.executable, "-m", "fcpd", "run", "--config", str(cfg_path)],
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        assert proc.stderr is not None
        logs = LogReader(proc.stderr)
        running = logs.wait_for("fcpd running")
        assert running["transfer_prior_trials"] == 1
        assert running["transfer_prior_error"] is None
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="abstract sockets: Linux")
def test_a_second_daemon_on_the_printer_s_links_is_refused_before_touching_them(
        tmp_path: Path) -> None:
    # A second `fcpd run` from a shell keeps its interlock in its own state directory, so
    # the interlock let it start: its connections knocked the running print's sensor and
    # stepper links down (link_lost) before it found the status port taken (a review).
    from fcpd.config import FcpdConfig
    from fcpd.printer_lock import PrinterBusyError, hold_printer

    with socket.socket() as sensor, socket.socket() as stepper:
        for s in (sensor, stepper):
            s.bind(("127.0.0.1", 0))
            s.listen()
            s.settimeout(0.5)
        text = (f'[links.sensor]\nurl = "tcp://127.0.0.1:{sensor.getsockname()[1]}"\n'
                f'rate_hz = 1000.0\n[links.stepper]\n'
                f'url = "tcp://127.0.0.1:{stepper.getsockname()[1]}"\n[log]\nformat = "json"\n')
        cfg_path = tmp_path / "fcpd.toml"
        cfg_path.write_text(f'[run]\ninterlock_path = "{tmp_path / "il.json"}"\n' + text)
        cfg = FcpdConfig.model_validate({"links": {
            "sensor": {"url": f"tcp://127.0.0.1:{sensor.getsockname()[1]}", "rate_hz": 1000.0},
            "stepper": {"url": f"tcp://127.0.0.1:{stepper.getsockname()[1]}"}}})
        held = hold_printer(cfg)  # the running daemon, as it holds the printer
        assert held is not None
        try:
            with pytest.raises(PrinterBusyError, match="another fcpd on this machine drives"):
                hold_printer(cfg)
            # Sharing only the sensor is refused too (one lock for the pair let it connect
            # and knock the sensor link down; a review of the fix).
            only_sensor = cfg.model_copy(update={"links": cfg.links.model_copy(update={
                "stepper": cfg.links.stepper.model_copy(  # type: ignore[union-attr]
                    update={"url": "tcp://127.0.0.1:1"})})})
            with pytest.raises(PrinterBusyError, match="this printer's sensor link"):
                hold_printer(only_sensor)
            out = subprocess.run([sys.executable, "-m", "fcpd", "run", "--config",
                                  str(cfg_path)], capture_output=True, text=True,
                                 timeout=60, check=False, start_new_session=True,
                                 env={**os.environ, "XDG_STATE_HOME": str(tmp_path / "st")})
            assert out.returncode == 6, out.stderr
            assert "another fcpd on this machine drives this printer's sensor link" in out.stderr
            for s in (sensor, stepper):  # neither link was touched
                with pytest.raises(TimeoutError):
                    s.accept()
        finally:
            held.close()
        again = hold_printer(cfg)  # freed with its holder
        assert again is not None
        again.close()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="abstract sockets: Linux")
def test_one_url_named_for_two_links_locks_once_and_does_not_refuse_itself() -> None:
    # With a lock per link, a config naming one URL for the sensor and the stepper (as a
    # test of a stop during start-up does) refused itself, exit 6 (found by CI).
    from fcpd.config import FcpdConfig
    from fcpd.printer_lock import hold_printer

    url = f"tcp://127.0.0.1:{closed_port()}"
    cfg = FcpdConfig.model_validate({"links": {"sensor": {"url": url, "rate_hz": 1000.0},
                                               "stepper": {"url": url}}})
    lock = hold_printer(cfg)
    assert lock is not None
    lock.close()
