"""The command line, and one end-to-end simulated print through it."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from fcpd import __version__
from fcpd.cli import main
from fcpd.config import FcpdConfig
from tests.realtime import REALTIME_GUARD_TOML

SUMMARY_KEYS = {"initial_rmse_n", "best_rmse_n", "reduction_pct", "best_gains", "best_window",
                "windows", "wall_s"}


def run_json(capsys: pytest.CaptureFixture[str], *args: str) -> dict[str, Any]:
    assert main(["--simulate", "--json", *args]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1, "stdout must hold only the JSON summary"
    summary: dict[str, Any] = json.loads(out[0])
    return summary


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"fcpd {__version__}"


def test_help_names_the_commands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert "fcpd --simulate" in text
    assert "check-config" in text


def test_check_config(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    good = tmp_path / "good.toml"
    good.write_text("[control]\nreference_n = 0.2\n")
    assert main(["check-config", str(good)]) == 0
    assert capsys.readouterr().out.strip() == f"{good}: OK"
    bad = tmp_path / "bad.toml"
    bad.write_text("[control]\nreference = 0.2\n")
    assert main(["check-config", str(bad)]) == 2
    assert "[control] reference: unknown key" in capsys.readouterr().err
    # Valid, but not for fcpd run: said (it said OK, and fcpd run exited 4).
    assert main(["check-config", str(good)]) == 0
    assert ("note: fcpd run would refuse it: [run] hal = \"links\" needs [links.sensor] and"
            " [links.stepper]") in capsys.readouterr().err
    assert main(["check-config", "configs/emulated.toml"]) == 0
    assert "note" not in capsys.readouterr().err
    # A sensor rate unlike the loop's: decided by the file alone, so said here too (it
    # said OK, and fcpd run exited 4: found by review).
    text = Path("configs/emulated.toml").read_text(encoding="utf-8")
    sensor = text.index("[links.sensor]")
    rate = text.index("rate_hz", sensor)
    line_end = text.index("\n", rate)
    faster = tmp_path / "faster.toml"
    faster.write_text(text[:rate] + "rate_hz = 1000.0" + text[line_end:], encoding="utf-8")
    assert main(["check-config", str(faster)]) == 0
    assert ("note: fcpd run would refuse it: [links.sensor] rate_hz (1000) differs from"
            " [control] rate_hz (500)") in capsys.readouterr().err


def test_check_config_notes_a_first_window_scored_on_the_ramp(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Valid (short test prints do it), but the first window's cost would include the
    # reference ramp, which no gain set causes: said, not refused.
    cfg = tmp_path / "ramp.toml"
    cfg.write_text("[control]\nstart_ramp_s = 1.0\n[window]\nwarmup_s = 0.3\n"
                   "settle_s = 0.5\n")
    assert main(["check-config", str(cfg)]) == 0
    err = capsys.readouterr().err
    assert ("note: [window] warmup_s + settle_s = 0.8 s is shorter than [control]"
            " start_ramp_s = 1 s") in err
    # The defaults (2 s + 1 s against 1 s) and a ramp that ends as scoring starts: nothing.
    assert FcpdConfig().advisories() == []
    cfg.write_text("[window]\nwarmup_s = 0.0\nsettle_s = 1.0\n")
    assert main(["check-config", str(cfg)]) == 0
    err = capsys.readouterr().err
    assert "warmup_s + settle_s" not in err
    # But the relay autotune (the first controller without manual gains) has no feed level
    # to swing around before the ramp is over, and was skipped without a word.
    assert ("note: [window] warmup_s = 0 s is shorter than [control] start_ramp_s = 1 s:"
            " the relay autotune has no settled feed level") in err
    cfg.write_text("[window]\nwarmup_s = 0.0\nsettle_s = 1.0\n[tuner]\ninitial = \"manual\"\n")
    assert main(["check-config", str(cfg)]) == 0
    assert "start_ramp_s" not in capsys.readouterr().err


def test_simulated_print_cuts_rmse_far_below_the_initial_controller(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    s = run_json(capsys, "--reference", "0.3", "--windows", "12", "--seed", "1",
                 "--out", str(tmp_path))
    assert set(s) >= SUMMARY_KEYS
    assert s["windows"] == 12
    assert 0.2 <= s["initial_rmse_n"] <= 0.3  # the manual controller: the paper's "before"
    assert s["reduction_pct"] >= 70.0
    assert s["best_rmse_n"] < 0.3 * s["initial_rmse_n"]
    assert set(s["best_gains"]) == {"kp", "ki", "kd", "kdd"}
    assert 1 <= s["best_window"] <= 12

    run_dir = Path(s["run_dir"])
    assert run_dir.parent == tmp_path
    lines = (run_dir / "windows.jsonl").read_text().splitlines()
    windows = [json.loads(line) for line in lines]
    assert [w["index"] for w in windows if w["status"] == "ok"] == list(range(1, 13))
    assert windows[0]["rmse_n"] == s["initial_rmse_n"]
    assert windows[s["best_window"] - 1]["rmse_n"] == s["best_rmse_n"]
    assert json.loads((run_dir / "summary.json").read_text()) == s
    assert "reference_n = 0.3" in (run_dir / "config.toml").read_text()


def test_same_seed_gives_identical_summaries(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # 10 windows: the first controller, 4 design points, then 5 GP proposals.
    args = ("--reference", "0.2", "--windows", "10", "--seed", "5", "--out", str(tmp_path))
    first, second = run_json(capsys, *args), run_json(capsys, *args)
    for s in (first, second):
        s.pop("wall_s")
        s.pop("run_dir")
        s.pop("report")  # a path inside run_dir
    assert first == second
    other = run_json(capsys, "--reference", "0.2", "--windows", "10", "--seed", "6",
                     "--out", str(tmp_path))
    assert other["initial_rmse_n"] != first["initial_rmse_n"]


def test_human_output_has_a_line_per_window_and_a_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["--simulate", "--windows", "3", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert out.count("window ") >= 3
    for label in ("Initial controller", "Best controller", "Reduction", "Best gains",
                  "Run folder"):
        assert label in out


def test_a_crash_still_leaves_a_summary_and_exits_1(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # A crashed run used to leave its folder without summary.json.
    from fcpd.recording import PrintRecorder

    real = PrintRecorder.on_window

    async def on_window(self: PrintRecorder, ev: Any) -> None:
        if ev.record.index == 2:
            raise OSError("disk full")
        await real(self, ev)

    monkeypatch.setattr(PrintRecorder, "on_window", on_window)
    assert main(["--simulate", "--windows", "5", "--out", str(tmp_path)]) == 1
    assert "fcpd-tuner crashed" in capsys.readouterr().err
    (run,) = tmp_path.iterdir()
    summary = json.loads((run / "summary.json").read_text())
    assert "fcpd-tuner crashed: OSError('disk full')" in summary["crashed"]
    assert any("ended on a crash" in n for n in summary["notes"])
    assert [f["kind"] for f in summary["faults"]] == ["task_crashed"]
    written = [json.loads(x)["index"] for x in (run / "windows.jsonl").read_text().splitlines()]
    assert written[0] == 1 and 2 not in written and summary["windows"] >= 2


def test_bad_option_value_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["--simulate", "--windows", "0"])
    assert "must be >= 1" in capsys.readouterr().err
    # Not a number at all: named as such, not as "invalid _positive_int value".
    with pytest.raises(SystemExit):
        main(["trials", "list", "--last", "abc"])
    err = capsys.readouterr().err
    assert "--last: must be a whole number >= 1, got 'abc'" in err and "_positive" not in err
    # The same for a force (a review, 2026-12-21: "invalid _positive_float value"; and
    # "must be > 0, got nan").
    for text, said in (("abc", "must be a number > 0, got 'abc'"),
                       ("nan", "must be a finite number > 0, got 'nan'")):
        with pytest.raises(SystemExit):
            main(["--simulate", "--reference", text])
        err = capsys.readouterr().err
        assert f"--reference: {said}" in err and "_positive" not in err


def test_a_reference_above_what_the_limits_allow_says_what_to_change(
    capsys: pytest.CaptureFixture[str]
) -> None:
    # It blamed only [guard] hard_limit_n, which the user never set (a review).
    assert main(["--simulate", "--reference", "1.0", "--windows", "1"]) == 2
    err = capsys.readouterr().err
    assert "the reference must stay below 0.714 N" in err
    assert "raise [guard] hard_limit_n" in err and "lower [guard] soft_limit_factor" in err


def test_ctrl_c_stops_cleanly_and_keeps_what_was_done(tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "fcpd", "--simulate", "--json", "--windows", "200",
         "--out", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.stderr is not None
    deadline = time.monotonic() + 60
    seen = 0
    while seen < 3 and time.monotonic() < deadline:  # wait for three finished windows
        if proc.stderr.readline().startswith("window "):
            seen += 1
    proc.send_signal(signal.SIGINT)
    out, _ = proc.communicate(timeout=30)
    assert proc.returncode == 130
    summary = json.loads(out)
    assert summary["interrupted"] is True
    assert 3 <= summary["windows"] < 200
    run_dir = Path(summary["run_dir"])
    lines = (run_dir / "windows.jsonl").read_text().splitlines()
    assert len([ln for ln in lines if '"status": "ok"' in ln]) == summary["windows"]
    assert json.loads((run_dir / "summary.json").read_text()) == summary


def test_with_the_tuner_disabled_the_print_runs_the_manual_gains(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "untuned.toml"
    cfg.write_text("[tuner]\nenabled = false\n[tuner.manual_gains]\nkp = 40\nki = 30\n")
    assert main(["--simulate", "--config", str(cfg), "--windows", "3", "--out",
                 str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "tuner disabled" in out
    assert out.count("Kp=40.00 Ki=30.00 Kd=0.00 Kdd=0.00") == 3


def test_with_no_gains_given_the_print_starts_with_a_relay_autotune(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # No [tuner.manual_gains]: the first controller is found, not the paper's Kp = Ki = 50
    # assumed. With the tuner disabled the relay's controller then stays, as M303's does.
    cfg = tmp_path / "untuned.toml"
    cfg.write_text("[tuner]\nenabled = false\n")
    assert main(["--simulate", "--config", str(cfg), "--windows", "3", "--out",
                 str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "window   1/3  relay autotune" in out
    (seed,) = {line.split("-> ")[1].strip() for line in out.splitlines()
               if line.startswith("window   1/3")}
    assert out.count(seed) >= 3 and "Kp=50.00 Ki=50.00" not in out
    (run_dir,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    assert 'initial = "relay"' in (run_dir / "config.toml").read_text()


def test_ctrl_c_in_real_time_reaches_the_whole_process_group_and_still_stops_cleanly(
    tmp_path: Path,
) -> None:
    """A terminal's Ctrl-C goes to every process of the group, the tuner's worker too."""
    import os
    import signal
    import subprocess
    import sys
    import time

    cfg = tmp_path / "fast.toml"
    # The guard: a loaded CI box may hold the sample clock or the loop up; this test is
    # about Ctrl-C (tests/realtime.py).
    cfg.write_text("[window]\nduration_s = 1.0\nsettle_s = 0.1\nwarmup_s = 0.1\n"
                   "[tuner]\nn_initial = 1\n[guard]\n" + REALTIME_GUARD_TOML)
    proc = subprocess.Popen(
        [sys.executable, "-m", "fcpd", "--simulate", "--realtime", "--json", "--config",
         str(cfg), "--windows", "50", "--out", str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.stderr is not None
    deadline = time.monotonic() + 60
    seen = 0
    while seen < 4 and time.monotonic() < deadline:  # windows 3+ are GP proposals
        if proc.stderr.readline().startswith("window "):
            seen += 1
    time.sleep(0.5)  # likely in the middle of the worker's next proposal
    os.killpg(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    summary = json.loads(out)
    assert summary["interrupted"] is True
    assert summary["windows"] >= 4


def test_a_fault_ends_a_simulation_even_with_status_on(tmp_path: Path) -> None:
    # It waited for a re-arm when [status] was on, but a simulation serves no endpoint:
    # simulating the service's template (status on) hung after a fault until killed.
    import subprocess
    import sys

    cfg = tmp_path / "c.toml"
    cfg.write_text('[status]\nenabled = true\nport = 0\n[tuner]\ninitial = "manual"\n'
                   "[store]\nenabled = false\n")
    out = subprocess.run(
        [sys.executable, "-m", "fcpd", "--simulate", "--config", str(cfg), "--windows", "4",
         "--inject", "dropout@15", "--no-report", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=60, check=False)  # ~1 s; it hung before
    assert out.returncode == 3, out.stderr[-2000:]
    assert "sensor_dropout" in out.stdout + out.stderr


def test_an_out_that_is_a_file_is_a_clear_error_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # It crashed with a NotADirectoryError traceback from the run folder's mkdir.
    afile = tmp_path / "afile"
    afile.write_text("not a folder\n")
    assert main(["--simulate", "--windows", "1", "--no-report", "--out", str(afile)]) == 2
    err = capsys.readouterr().err
    assert f"fcpd: cannot make the run folder under {afile}" in err
    assert "Not a directory" in err and "--out" in err
    assert afile.read_text() == "not a folder\n"


def test_real_time_records_and_prints_seconds_into_the_print(tmp_path: Path) -> None:
    # The fault line said "sensor_frozen at 31585.510 s" (perf_counter), and windows.jsonl
    # and the traces carried the same clock; virtual time counts from the print's start.
    import subprocess
    import sys

    from fcpd.trace import read_window

    cfg = tmp_path / "fast.toml"
    cfg.write_text("[window]\nduration_s = 1.0\nsettle_s = 0.1\nwarmup_s = 0.1\n"
                   "[tuner]\nn_initial = 1\n[guard]\n" + REALTIME_GUARD_TOML)
    out = subprocess.run(
        [sys.executable, "-m", "fcpd", "--simulate", "--realtime", "--config", str(cfg),
         "--windows", "5", "--inject", "frozen@1.5", "--no-report", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=60, check=False)
    assert out.returncode == 3, out.stderr[-2000:]
    (run,) = [p for p in tmp_path.iterdir() if p.is_dir()]
    (fault,) = json.loads((run / "summary.json").read_text())["faults"]
    assert fault["kind"] == "sensor_frozen" and 1.5 <= fault["t_s"] < 2.5
    assert f"sensor_frozen at {fault['t_s']:.3f} s" in out.stdout
    windows = [json.loads(x) for x in (run / "windows.jsonl").read_text().splitlines()]
    assert 0.0 < windows[0]["t_start_s"] < 0.5  # after the 0.1 s warm-up
    assert windows[-1]["t_end_s"] == pytest.approx(fault["t_s"], abs=0.5)
    for w in windows:  # the traces are on the same time base as the windows
        trace = read_window(run, w["index"])
        assert trace is not None
        # 1e-6: the trace keeps its times as float32 offsets from the first (fcpd.trace).
        assert w["t_start_s"] < trace["t_s"][-1] <= w["t_end_s"] + 1e-6


def test_an_injected_fault_the_guard_never_latched_is_said(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Both ran a normal print and exited 0 without a word, as if the guard had passed the
    # test. A check of the start before the run refused faults that did fire (real time's
    # gain swaps lengthen a print) and let through ones no detector could see in time.
    cfg = tmp_path / "short.toml"
    cfg.write_text("[window]\nduration_s = 5.0\nwarmup_s = 1.0\n[store]\nenabled = false\n")
    base = ["--simulate", "--config", str(cfg), "--windows", "3", "--no-report",
            "--out", str(tmp_path / "runs")]
    assert main([*base, "--inject", "plc@1", "--inject", "frozen@5+0"]) == 2
    assert "--inject 'frozen@5+0': the duration must be > 0 s" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists(), "refused before any run folder is made"
    assert main([*base, "--inject", "dropout@16.5"]) == 4
    out = capsys.readouterr().out
    assert ("NOT SEEN             --inject dropout@16.5 never latched a fault: it starts at"
            " 16.5 s; the print ended at 1") in out
    # Started inside the print, but too late for the detector (0.2 s without motion).
    assert main([*base, "--json", "--inject", "plc@15.9"]) == 4
    (miss,) = json.loads(capsys.readouterr().out)["inject_unseen"]
    assert miss == {"inject": "plc@15.9", "why": "the print ended at 16.000 s, 0.100 s"
                    " after it started, before the guard saw it"}
    # One that fires is not listed; one after the print ended on it is, with why.
    assert main([*base, "--json", "--inject", "dropout@8", "--inject", "frozen@12"]) == 3
    summary = json.loads(capsys.readouterr().out)
    assert [f["kind"] for f in summary["faults"]] == ["sensor_dropout"]
    (miss,) = summary["inject_unseen"]
    assert miss["inject"] == "frozen@12"
    assert miss["why"].startswith("the print ended on sensor_dropout at 8.00")
    assert miss["why"].endswith(" s, before it started")
    # A fault of the same kind later is not this one's: matched by time, not kind.
    # (1 s later: a first version credited it with any of its kind up to 1.5 s after.)
    assert main([*base, "--json", "--inject", "dropout@5+0.001", "--inject", "dropout@6"]) == 3
    assert json.loads(capsys.readouterr().out)["inject_unseen"] == [
        {"inject": "dropout@5+0.001", "why": "it was over at 5.001 s, too short for the"
                                             " guard to see"}]
    # A jump at the very first sample has nothing to be a gap from: said so.
    assert main([*base, "--json", "--inject", "overrun@0"]) == 4
    assert json.loads(capsys.readouterr().out)["inject_unseen"] == [
        {"inject": "overrun@0", "why": "a jump at the first sample is no gap: there is no"
                                       " sample before it"}]
    # A sensor silent from the start is a dropout (it ran for ever on virtual time).
    assert main([*base, "--json", "--inject", "dropout@0"]) == 3
    summary = json.loads(capsys.readouterr().out)
    assert [f["kind"] for f in summary["faults"]] == ["sensor_dropout"]
    assert summary["inject_unseen"] == []
    # At the very end it still meets the last sample: it happens.
    assert main([*base, "--inject", "dropout@16"]) == 3
    assert "NOT SEEN" not in capsys.readouterr().out



def test_ctrl_c_while_the_report_is_drawn_still_shows_the_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # A KeyboardInterrupt out of matplotlib was a traceback, and the finished print's
    # summary was never shown (a review, 2026-12-21).
    pytest.importorskip("matplotlib")
    import fcpd.report.render

    def interrupted(run_dir: Path) -> None:
        (run_dir / "report").mkdir()
        raise KeyboardInterrupt

    monkeypatch.setattr(fcpd.report.render, "render_report", interrupted)
    assert main(["--simulate", "--windows", "2", "--out", str(tmp_path)]) == 130
    out = capsys.readouterr().out
    assert "Windows " in out and "not drawn (interrupted); fcpd report" in out
    (run_dir,) = tmp_path.iterdir()
    assert not (run_dir / "report").exists()  # the empty folder it had begun
    assert json.loads((run_dir / "summary.json").read_text())["report_interrupted"] is True


def test_ctrl_c_while_the_start_reads_earlier_trials_leaves_no_run_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # A CancelledError traceback, and a run folder with its config only, which `fcpd
    # report` refused as "not a run folder" (a review, 2026-12-21).
    import os
    import signal
    import time

    import fcpd.recording

    def slow_read(*args: Any) -> tuple[list[Any], dict[str, int]]:
        os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C while the prior is read
        time.sleep(0.3)
        return [], {}

    monkeypatch.setattr(fcpd.recording, "prior_selection", slow_read)
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    out_dir = tmp_path / "runs"
    assert main(["--simulate", "--transfer", "--windows", "2", "--no-report",
                 "--out", str(out_dir)]) == 130
    err = capsys.readouterr().err
    assert "interrupted before the print started; it left no run folder" in err
    assert not out_dir.exists() or list(out_dir.iterdir()) == []


def test_a_state_folder_that_cannot_be_made_is_said_once_with_what_to_check(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # "fcpd: cannot open the trial store: ...: cannot open the trial store: [Errno 20]
    # Not a directory", with no word on what to change (a review, 2026-12-21).
    afile = tmp_path / "afile"
    afile.write_text("")
    monkeypatch.setenv("XDG_STATE_HOME", str(afile))
    assert main(["--simulate", "--windows", "1", "--no-report",
                 "--out", str(tmp_path / "runs")]) == 2
    err = capsys.readouterr().err
    assert err.count("cannot open the trial store") == 1
    assert "check XDG_STATE_HOME, or [store] path / --store" in err


def test_interrupted_counts_the_relay_s_window_as_the_plan_does(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # "Interrupted after N of P": P counts the relay's window, N did not (a review).
    import io

    from fcpd.simulate import Display

    cfg = tmp_path / "relay.toml"
    cfg.write_text('[tuner]\ninitial = "relay"\n[store]\nenabled = false\n')
    summary = run_json(capsys, "--config", str(cfg), "--windows", "3",
                       "--no-report", "--out", str(tmp_path))
    assert summary["relay"] and summary["windows"] + summary["aborted_windows"] == 2
    summary["interrupted"] = True  # as if stopped after its third window
    out = io.StringIO()
    Display(out, 3).summary(summary, Path("run"))
    assert "Interrupted after 3 of 3 windows." in out.getvalue()


def test_ctrl_c_while_the_records_are_closed_still_writes_the_summary(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # The print's handlers were removed before its records were closed: a Ctrl-C there
    # left a folder without summary.json and said the print had not begun (a review).
    import os
    import signal

    from fcpd.recording import PrintRecorder

    finish = PrintRecorder.finish

    async def interrupted_finish(self: PrintRecorder, summary: dict[str, Any]) -> None:
        os.kill(os.getpid(), signal.SIGINT)
        import asyncio

        await asyncio.sleep(0.05)  # the handler runs: it asks the stopped daemon to stop
        await finish(self, summary)

    monkeypatch.setattr(PrintRecorder, "finish", interrupted_finish)
    assert main(["--simulate", "--windows", "2", "--no-report", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "Windows " in out
    (run_dir,) = tmp_path.iterdir()
    assert (run_dir / "summary.json").exists()


@pytest.mark.parametrize("where", ["matplotlib_available", "summary"])
def test_ctrl_c_just_after_the_print_is_no_traceback(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch,
    where: str
) -> None:
    # The first fix caught a Ctrl-C only while the report was drawn: in matplotlib's
    # import (0.9 s) or while the summary was shown it was a traceback (a review).
    import fcpd.report
    from fcpd.simulate import Display

    def interrupted(*args: Any) -> bool:
        raise KeyboardInterrupt

    if where == "matplotlib_available":
        monkeypatch.setattr(fcpd.report, "matplotlib_available", interrupted)
    else:
        monkeypatch.setattr(Display, "summary", interrupted)
    assert main(["--simulate", "--windows", "2", "--out", str(tmp_path)]) == 130
    (run_dir,) = tmp_path.iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["windows"] == 2
    if where == "matplotlib_available":
        assert "not drawn (interrupted)" in capsys.readouterr().out


def test_ctrl_c_as_a_drawn_report_is_recorded_keeps_its_path(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # The interrupt came as summary.json was rewritten with the report's path: the note
    # then said "not drawn" of a report whose files were there (a review).
    pytest.importorskip("matplotlib")
    from fcpd.runfolder import RunFolder

    rewrite = RunFolder.rewrite_summary
    calls = {"n": 0}

    def interrupted_once(run_dir: Path, summary: dict[str, Any]) -> None:
        if summary.get("report") and calls["n"] == 0:
            calls["n"] += 1
            raise KeyboardInterrupt
        rewrite(run_dir, summary)

    monkeypatch.setattr(RunFolder, "rewrite_summary", staticmethod(interrupted_once))
    assert main(["--simulate", "--windows", "2", "--out", str(tmp_path)]) == 130
    out = capsys.readouterr().out
    assert "not drawn" not in out
    (run_dir,) = tmp_path.iterdir()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["report"] and Path(summary["report"]).exists()


def test_a_long_gcode_file_name_makes_a_geometry_that_fits_and_stays_distinct() -> None:
    # A 120-character file name failed the print with an error about [context] geometry,
    # which the user never set (a review, 2026-12-21).
    from fcpd.cli import gcode_geometry

    assert gcode_geometry("part") == "gcode:part"
    a, b = gcode_geometry("p" * 120), gcode_geometry("p" * 119 + "q")
    assert len(a) == len(b) == 100 and a != b
    assert a.startswith("gcode:pppp")
    assert FcpdConfig().with_overrides({"context": {"geometry": a}}).context.geometry == a
