"""The recorded traces and the report drawn from a real (short) simulated run."""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from matplotlib.axes import Axes

from fcpd.cli import main
from fcpd.hal.clock import VirtualClock
from fcpd.hal.interfaces import ForceSensor
from fcpd.hal.types import ForceSample
from fcpd.report.figures import convergence_figure, gains_figure, trace_figure
from fcpd.report.run import RunFolderError, load_run
from fcpd.trace import TraceRecorder, read_window
from tests.fakes import RecordingFeed, ScriptedSensor, StillMotion

REPO = Path(__file__).resolve().parent.parent


def simulate(capsys: pytest.CaptureFixture[str], out: Path, *args: str) -> dict[str, Any]:
    assert main(["--simulate", "--json", "--out", str(out), *args]) == 0
    summary: dict[str, Any] = json.loads(capsys.readouterr().out)
    return summary


def windows_of(run_dir: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in (run_dir / "windows.jsonl").read_text().splitlines()]


def line_by_label(ax: Axes, prefix: str) -> np.ndarray:
    lines = [ln for ln in ax.get_lines() if str(ln.get_label()).startswith(prefix)]
    assert lines, f"no line labelled {prefix!r}"
    return np.asarray(lines[0].get_ydata(), dtype=float)


def test_simulate_draws_a_report_whose_numbers_are_the_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    s = simulate(capsys, tmp_path, "--windows", "3", "--seed", "2")
    run_dir = Path(s["run_dir"])
    report = run_dir / "report"
    assert s["report"] == str(report / "index.html")
    assert json.loads((run_dir / "summary.json").read_text())["report"] == s["report"]
    for name in ("index.html", "convergence.png", "gains.png", "traces.png"):
        assert (report / name).stat().st_size > 1000
    page = (report / "index.html").read_text()
    assert page.count("data:image/png;base64,") == 3  # self-contained
    assert f"{s['initial_rmse_n']:.4f} N" in page

    # The figures themselves (built again, not saved: that is the slow part).
    run = load_run(run_dir)
    windows = windows_of(run_dir)
    costs = np.array([w["rmse_n"] for w in windows if w["status"] == "ok"])
    conv = convergence_figure([run]).axes[0]
    assert conv.get_xlabel() == "window" and "RMSE [N]" in conv.get_ylabel()
    np.testing.assert_allclose(line_by_label(conv, "cost per window"), costs)
    np.testing.assert_allclose(line_by_label(conv, "best so far"), np.minimum.accumulate(costs))

    gains_axes = gains_figure(run).axes[:4]
    for ax, name in zip(gains_axes, ("kp", "ki", "kd", "kdd"), strict=True):
        assert ax.get_ylabel().lower().startswith(name + " [")
        assert ax.get_xlabel() == "window"
        offsets = np.asarray(ax.collections[0].get_offsets())
        np.testing.assert_allclose(offsets[:, 1], [w["gains"][name] for w in windows])

    traces = trace_figure(run)
    trace_ax = traces.axes[0]
    assert trace_ax.get_ylabel() == "force [N]" and "time" in trace_ax.get_xlabel()
    assert any(a.get_ylabel() == "head speed [mm/s]" for a in traces.axes)
    first = read_window(run_dir, 1)
    assert first is not None
    t = first["t_s"] - windows[0]["t_start_s"]
    np.testing.assert_allclose(line_by_label(trace_ax, "force"), first["force_n"][t >= 0])


def test_traces_are_what_the_loop_saw(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    s = simulate(capsys, tmp_path, "--windows", "2", "--no-report")
    run_dir = Path(s["run_dir"])
    assert s["report"] is None and not (run_dir / "report").exists()
    for w in windows_of(run_dir):
        tr = read_window(run_dir, w["index"])
        assert tr is not None
        assert np.median(np.diff(tr["t_s"])) == pytest.approx(0.005, abs=1e-6)  # 200 Hz
        assert tr["t_s"][-1] <= w["t_end_s"]
        scored = (tr["t_s"] >= w["t_start_s"] + w["settle_s"]) & (tr["t_s"] <= w["t_end_s"])
        err = tr["force_n"][scored] - tr["reference_n"][scored]
        # A 1-in-5 sample of the scored span has nearly the window's RMSE and feed.
        assert np.sqrt(np.mean(err**2)) == pytest.approx(w["rmse_n"], rel=0.1)
        assert tr["feed_mm3_s"][scored].mean() == pytest.approx(w["feed_mean_mm3_s"], rel=0.1)
        assert tr["head_speed_mm_s"].max() == pytest.approx(100.0, abs=0.5)


class PushSensor(ForceSensor):
    """Delivers samples only through push callbacks, as the real-time printer does."""

    def __init__(self) -> None:
        self.callback: Any = None

    @property
    def period_s(self) -> float:
        return 0.001

    async def read(self) -> ForceSample:
        raise AssertionError("push mode only")

    def push(self, callback: Any) -> bool:
        self.callback = callback
        return True


def test_recorder_sees_pushed_samples_and_takes_windows_by_time() -> None:
    inner = PushSensor()
    feed = RecordingFeed()
    rec = TraceRecorder(inner, feed, StillMotion(), reference_n=0.3, rate_hz=100.0)
    got: list[float] = []

    def tick(sample: ForceSample) -> None:  # what ControlLoop.on_sample does with a sample
        got.append(sample.force_n)
        rec.feed.send(2.0, sample.t_s)

    assert rec.sensor.push(tick)
    for k in range(1, 1001):
        inner.callback(ForceSample(t_s=k * 0.001, seq=k, force_n=0.3 + k * 1e-4))
    assert len(got) == 1000 and len(feed.commands) == 1000  # everything passed through
    first = rec.take_until(0.5)
    assert len(first) == 50 and first[-1][0] <= 0.5
    assert first[0][0] == 0.001 and first[0][1] == pytest.approx(0.3001)
    assert first[0][2:] == (0.3, 2.0, 100.0)
    assert len(rec.take_all()) == 50
    rec.feed.stop()  # the NaN time of a stop records nothing
    assert feed.commands[-1][1] == 0.0 and rec.rows == []
    assert rec.sensor.push(None) and inner.callback is None


def test_recorder_in_pull_mode() -> None:
    clock = VirtualClock()
    inner = ScriptedSensor(clock, 0.001, lambda t: 0.25, n_samples=100)
    rec = TraceRecorder(inner, RecordingFeed(), StillMotion(), reference_n=0.3, rate_hz=200.0)

    async def pull() -> None:
        for _ in range(100):
            sample = await rec.sensor.read()
            rec.feed.send(1.0, sample.t_s)

    asyncio.run(pull())
    rows = rec.take_all()
    assert len(rows) == 20 and all(r[1] == 0.25 for r in rows)


def test_compare_overlays_two_runs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    a = simulate(capsys, tmp_path, "--windows", "2", "--seed", "3", "--no-report")
    b = simulate(capsys, tmp_path, "--windows", "2", "--seed", "4", "--no-report")
    assert main(["report", a["run_dir"], "--compare", b["run_dir"], "--out",
                 str(tmp_path / "cmp")]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "cmp" / "index.html")
    assert (tmp_path / "cmp" / "convergence.png").is_file()
    conv = convergence_figure([load_run(a["run_dir"]), load_run(b["run_dir"])]).axes[0]
    steps = [ln for ln in conv.get_lines() if str(ln.get_label()).startswith("best so far")]
    assert len(steps) == 2
    assert Path(b["run_dir"]).name in str(steps[1].get_label())
    np.testing.assert_allclose(np.asarray(steps[1].get_ydata(), dtype=float),
                               np.minimum.accumulate([w["rmse_n"] for w in
                                                      windows_of(Path(b["run_dir"]))]))


def test_report_of_a_folder_that_is_not_a_run(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["report", str(tmp_path)]) == 2
    assert "not a run folder (no windows.jsonl)" in capsys.readouterr().err
    (tmp_path / "windows.jsonl").write_text(
        '{"index": 1, "gains": {"kp": 1, "ki": 1, "kd": 0, "kdd": 0}}\nnot json\n')
    with pytest.raises(RunFolderError, match=r"windows.jsonl:2: not JSON"):
        load_run(tmp_path)


def test_a_last_record_cut_short_is_left_out_and_said(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A run killed while writing a window's line was refused: "windows.jsonl:3: not JSON".
    s = simulate(capsys, tmp_path, "--windows", "2", "--no-report")
    run = Path(s["run_dir"])
    jsonl = run / "windows.jsonl"
    whole = jsonl.read_text()
    assert whole.count("\n") == 2
    jsonl.write_text(whole + whole.splitlines()[-1][:60])  # a third line, cut short
    assert main(["report", str(run)]) == 0
    captured = capsys.readouterr()
    assert captured.out.strip() == str(run / "report" / "index.html")
    assert f"the last record of {jsonl} (line 3) is incomplete" in captured.err
    assert f"the last record of {jsonl} (line 3) is incomplete" in (
        (run / "report" / "index.html").read_text())
    assert [w["index"] for w in load_run(run).windows] == [1, 2]
    # Cut short anywhere else it is damage, not a killed run: still refused.
    lines = whole.splitlines()
    jsonl.write_text(lines[0][:60] + "\n" + lines[1] + "\n")
    assert main(["report", str(run)]) == 2
    assert "windows.jsonl:1: not JSON" in capsys.readouterr().err


def test_a_damaged_run_folder_is_exit_2_naming_what_is_wrong(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # Each of these ended in a traceback and exit 1 (a review's damaged folders).
    s = simulate(capsys, tmp_path / "runs", "--windows", "2", "--no-report")
    good = Path(s["run_dir"])
    whole = (good / "windows.jsonl").read_text()
    first = json.loads(whole.splitlines()[0])

    def damaged(name: str, change: Any) -> Path:
        run = tmp_path / name
        run.mkdir()
        for file_name in ("windows.jsonl", "summary.json"):
            (run / file_name).write_bytes((good / file_name).read_bytes())
        (run / "traces").mkdir()
        for trace in (good / "traces").iterdir():
            (run / "traces" / trace.name).write_bytes(trace.read_bytes())
        change(run)
        return run

    cases = {
        "binary windows.jsonl": (
            lambda run: (run / "windows.jsonl").write_bytes(b"\xff\xfe\x00garbage\n"),
            "windows.jsonl: not UTF-8 text"),
        "summary that is a list": (
            lambda run: (run / "summary.json").write_text("[]"),
            "summary.json: not a run summary"),
        "an RMSE that is text": (
            lambda run: (run / "windows.jsonl").write_text(
                json.dumps({**first, "rmse_n": "x"}) + "\n"),
            "windows.jsonl:1: rmse_n is not a number (got 'x')"),
        "a record without gains": (
            lambda run: (run / "windows.jsonl").write_text(
                json.dumps({k: v for k, v in first.items() if k != "gains"}) + "\n"),
            "windows.jsonl:1: no gains (kp, ki, kd, kdd)"),
        "a trace that is garbage": (
            lambda run: (run / "traces" / "w0001.npz").write_bytes(b"not an npz"),
            "the trace of window 1 cannot be read"),
    }
    for name, (change, message) in cases.items():
        run = damaged(name.replace(" ", "_"), change)
        assert main(["report", str(run)]) == 2, name
        assert message in capsys.readouterr().err, name
    # An emptied windows.jsonl beside its summary: drawn, and said.
    run = damaged("emptied", lambda run: (run / "windows.jsonl").write_text(""))
    assert main(["report", str(run)]) == 0
    assert ("holds 0 scored window(s) where the run's summary counted 2"
            in capsys.readouterr().err)


def test_a_relay_window_is_no_controller_of_the_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # With initial = "relay", window 1 (all gains 0) was drawn as the initial controller
    # and counted as a cost.
    cfg = tmp_path / "relay.toml"
    cfg.write_text('[tuner]\ninitial = "relay"\n[store]\nenabled = false\n')
    s = simulate(capsys, tmp_path / "runs", "--config", str(cfg), "--windows", "3",
                 "--no-report")
    run = load_run(Path(s["run_dir"]))
    assert run.windows[0]["relay"] is True
    assert [w["index"] for w in run.scored] == [2, 3] and run.initial_window == 2
    assert s["windows"] == len(run.scored)


def test_report_into_a_folder_that_cannot_be_written_is_a_clear_error_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # A file as --out crashed with a FileExistsError traceback.
    s = simulate(capsys, tmp_path, "--windows", "1", "--no-report")
    afile = tmp_path / "afile"
    afile.write_text("")
    assert main(["report", s["run_dir"], "--out", str(afile)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"fcpd: {afile}: cannot make the report folder: a file is in the way")
    assert main(["report", s["run_dir"], "--out", str(afile / "sub")]) == 2
    assert "sub: cannot make the report folder: Not a directory" in capsys.readouterr().err
    blocked = tmp_path / "blocked"
    (blocked / "convergence.png").mkdir(parents=True)  # a folder where a PNG goes
    assert main(["report", s["run_dir"], "--out", str(blocked)]) == 2
    err = capsys.readouterr().err
    assert "convergence.png: cannot write the report: Is a directory" in err


def test_without_matplotlib_report_says_how_to_get_it_and_simulate_still_works(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib now fails
    s = simulate(capsys, tmp_path, "--windows", "1")
    assert s["report"] is None
    assert "pip install 'fcpd[report]'" in s["report_hint"]
    assert main(["report", s["run_dir"]]) == 3
    assert "pip install 'fcpd[report]'" in capsys.readouterr().err
    # A path that is no run is said first, as with matplotlib (it was "install", exit 3).
    assert main(["report", str(tmp_path / "nowhere")]) == 2
    assert "no such folder" in capsys.readouterr().err
    assert main(["--simulate", "--windows", "1", "--out", str(tmp_path)]) == 0
    assert "pip install 'fcpd[report]'" in capsys.readouterr().out


def test_a_curved_part_simulates_and_tunes(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    part = REPO / "examples" / "rounded-square.gcode"
    s = simulate(capsys, tmp_path, "--gcode", str(part), "--windows", "3", "--no-report")
    assert s["windows"] == 3 and s["gcode"] == str(part)
    assert s["best_rmse_n"] is not None and s["best_rmse_n"] < s["initial_rmse_n"]
    windows = windows_of(Path(s["run_dir"]))
    # The rounded square never stops: its mean speed sits between the curves' and 100 mm/s.
    assert all(60.0 < w["head_speed_mean_mm_s"] < 100.0 for w in windows)
    assert "gcode:rounded-square" in (Path(s["run_dir"]) / "config.toml").read_text()
