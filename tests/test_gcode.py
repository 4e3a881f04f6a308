"""G-code: parsing, the trapezoidal planner against hand-computed moves, the generators."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fcpd.cli import main
from fcpd.config import FcpdConfig, MotionConfig
from fcpd.gcode import GcodeError, GcodeMotion, load_gcode, parse_gcode, plan_file
from fcpd.gcode.generate import rounded_square_gcode, tower_gcode
from fcpd.gcode.parse import ARC_MAX_CHORDS
from fcpd.hal.sim.motion import TowerMotion

A = 2000.0  # mm/s²
VC = 5.0  # mm/s at a 90° corner


def plan(text: str, corner: float = VC, accel: float = A) -> GcodeMotion:
    return GcodeMotion(parse_gcode(text, "t.gcode", accel), corner, accel, "t.gcode")


def test_single_move_accelerates_cruises_and_decelerates() -> None:
    # 0 → 100 → 0 mm/s over 100 mm at 2000 mm/s²: ramps of 50 ms over 2.5 mm each,
    # 95 mm cruise at 100 mm/s = 0.95 s; 1.05 s in all.
    m = plan("G1 X100 F6000")
    assert m.period_s == pytest.approx(1.05)
    assert m.speed_at(0.025) == pytest.approx(50.0)
    assert m.speed_at(0.5) == pytest.approx(100.0)
    assert m.speed_at(1.05 - 0.01) == pytest.approx(20.0)
    assert m.position_at(0.05)[0] == pytest.approx(2.5)
    assert m.position_at(0.55)[0] == pytest.approx(2.5 + 50.0)


def test_short_move_is_a_triangle() -> None:
    # 1 mm cannot reach 100 mm/s: peak √(a·d) = 44.72 mm/s after √(d/a) = 22.36 ms.
    m = plan("G1 X1 F6000")
    t_half = math.sqrt(1.0 / A)
    assert m.period_s == pytest.approx(2 * t_half)
    assert m.move_times()[0, 3] == pytest.approx(math.sqrt(A * 1.0))
    assert m.speed_at(t_half) == pytest.approx(math.sqrt(A * 1.0), rel=1e-3)


def test_right_angle_corner_is_taken_at_the_corner_speed() -> None:
    # Move 1: 0 → 100 (2.5 mm, 50 ms), cruise, 100 → 5 ((100² − 5²)/2a = 2.49375 mm,
    # 47.5 ms): 0.05 + 45.00625/100 + 0.0475 = 0.5475625 s.
    m = plan("G1 X50 F6000\nG1 Y50")
    rows = m.move_times()
    assert rows[0, 1] == pytest.approx(0.5475625)
    assert rows[0, 4] == pytest.approx(VC)
    assert rows[1, 2] == pytest.approx(VC)
    assert m.speed_at(0.5475625 - 1e-9) == pytest.approx(VC, abs=1e-3)
    assert m.period_s == pytest.approx(2 * 0.5475625)


def test_junction_speed_follows_the_angle() -> None:
    straight = plan("G1 X50 F6000\nG1 X100")
    assert straight.period_s == pytest.approx(1.05)  # no slow-down on a straight line
    reverse = plan("G1 X50 F6000\nG1 X0")
    assert reverse.move_times()[0, 4] == pytest.approx(0.0)  # a reversal stops
    # 45° turn: R = jd·sin(θ/2)/(1 − sin(θ/2)), θ = 135° between reversed-in and out.
    shallow = plan("G1 X50 F6000\nG1 X100 Y50")
    jd = VC**2 * (math.sqrt(2) - 1) / A
    s = math.sin(math.radians(135) / 2)
    assert shallow.move_times()[0, 4] == pytest.approx(math.sqrt(A * jd * s / (1 - s)))
    assert VC < shallow.move_times()[0, 4] < 100.0


def test_relative_moves_g91_and_g92() -> None:
    # G91: two 10 mm steps along X at 10 mm/s, straight on: 20 mm + one ramp's worth
    # (each ramp covers 0.025 mm in 5 ms) = 2.005 s; the head ends at X = 20.
    m = plan("G91\nG1 X10 F600\nG1 X10")
    assert m.period_s == pytest.approx(2.005)
    assert m.position_at(m.period_s - 1e-9)[0] == pytest.approx(20.0, abs=1e-6)
    # G92 re-bases the position: the move to X5 is 10 mm long from X=-5.
    rebased = plan("G92 X-5\nG1 X5 F600")
    assert rebased.period_s == pytest.approx(1.005)


def test_feedrate_units_dwell_extrusion_and_layers() -> None:
    text = "\n".join([
        "G21", "M83", "G1 X10 E1 F600", "G4 P500", "G1 E-1 F1200",  # retract: 1 mm at 20 mm/s
        "G0 Z0.2 F600", "G1 X0 E1", "G20", "G1 X0.5 E0.1 F60"])  # inches: 12.7 mm at 25.4 mm/s
    m = plan(text)
    rows = m.move_times()
    assert rows[1, 1] == pytest.approx(0.5)  # G4 P500: 0.5 s standing
    assert rows[2, 1] == pytest.approx(0.05)  # E-only: 1 mm / 20 mm/s
    assert rows[1, 3] == 0.0 and rows[2, 3] == 0.0
    assert rows[-1, 3] == pytest.approx(25.4)
    t_second = rows[4, 0] + rows[4, 1] / 2
    assert m.printing_at(t_second)
    assert m.position_at(t_second)[2] == 1  # a new Z with extrusion: layer 1
    assert not m.printing_at(rows[3, 0] + rows[3, 1] / 2)  # the G0 Z travel
    assert m.speed_at(rows[3, 0] + rows[3, 1] / 2) == 0.0  # Z only: no XY speed


def test_arcs_are_cut_into_chords_in_the_right_direction() -> None:
    # Quarter circle of radius 10 about (0, 0) from (10, 0) to (0, 10).
    ccw = parse_gcode("G92 X10 Y0\nG3 X0 Y10 I-10 J0 F6000", "a", A)
    assert len(ccw) == math.ceil(math.pi / 2 * 10 / 1.0)
    assert sum(mv.length_mm for mv in ccw) == pytest.approx(math.pi / 2 * 10, rel=1e-3)
    mid = ccw[len(ccw) // 2].start
    assert mid[0] > 0 and mid[1] > 0  # through the first quadrant
    cw = parse_gcode("G92 X10 Y0\nG2 X0 Y10 I-10 J0 F6000", "a", A)
    assert sum(mv.length_mm for mv in cw) == pytest.approx(3 * math.pi / 2 * 10, rel=1e-3)
    by_r = parse_gcode("G92 X10 Y0\nG3 X0 Y10 R10 F6000", "a", A)
    assert by_r[len(by_r) // 2].start == pytest.approx(mid)


@pytest.mark.parametrize(("text", "line", "what"), [
    ("G1 X1 F600\nG1 X1O", 2, "cannot read"),
    ("G28\n\nG1 X5", 3, "without a feedrate"),
    ("G1 X5 F0", 1, "F must be > 0"),
    ("G1 X5 F600\nG5 X1 Y1", 2, "unsupported G-code G5"),
    ("G18", 1, "outside the XY plane"),
    ("G1 X5 F600 G90", 1, "one command per line"),
    ("G1 X5 Y5 F600\nG2 X20 Y5 R1", 2, "cannot reach"),
    ("G1 X0 F600\nG2 X10 Y10 I5 J0", 2, "not on the arc"),
    ("G1 X5 S3 F600", 1, "does not take S"),
    ("X5", 1, "must start with a G or M"),
    ("M204 S0", 1, "M204 S must be > 0"),
    ("; only comments\nM104 S200", 0, "no head moves"),
    # Read word by word, X1e3 was X1 and E3: an extrusion to X = 1 mm.
    ("G1 X1e3 F600", 1, "a number with an exponent (1e3...) is not G-code"),
    # Parsed as inf, it crashed the control task after the run folder was made.
    ("G1 X" + "9" * 400 + " F600", 1, "the number after X is too large"),
    # Finite, but the arc's chord count and the junction's F² overflowed (a traceback).
    ("G1 X10 F600\nG2 X0 Y0 I" + "9" * 308 + " J0", 2, "the number after I is too large"),
    ("G1 X10 F" + "9" * 308, 1, "the number after F is too large"),
])
def test_bad_gcode_names_the_line(text: str, line: int, what: str) -> None:
    with pytest.raises(GcodeError) as info:
        parse_gcode(text, "part.gcode", A)
    msg = str(info.value)
    assert msg.startswith(f"part.gcode:{line}: " if line else "part.gcode: ")
    assert what in msg


def test_comments_checksums_and_ignored_codes_are_skipped() -> None:
    text = "N10 G1 X10 F600*37 ; move\n(setup) M104 S210\nT0\nG29\nG1 X20 (more) Y0"
    moves = parse_gcode(text, "c", A)
    assert [mv.line for mv in moves] == [1, 5]
    assert moves[-1].end == (20.0, 0.0, 0.0)


def test_klipper_extended_commands_are_skipped_and_set_velocity_limit_is_read() -> None:
    # OrcaSlicer's Klipper flavour writes these by default; each failed the file.
    text = "\n".join([
        "PRINT_START EXTRUDER=215 BED=60", "EXCLUDE_OBJECT_DEFINE NAME=cube_1 CENTER=10,10",
        "SET_VELOCITY_LIMIT ACCEL=1500 SQUARE_CORNER_VELOCITY=5", "G1 X10 F600 E1",
        "EXCLUDE_OBJECT_START NAME=cube_1", "set_velocity_limit accel=800", "G1 X20 E2",
        "PRINT_END"])
    first, second = parse_gcode(text, "orca.gcode", A)
    assert (first.line, first.accel_mm_s2) == (4, 1500.0)
    assert (second.line, second.accel_mm_s2) == (7, 800.0)
    with pytest.raises(GcodeError, match=r"orca\.gcode:1: SET_VELOCITY_LIMIT ACCEL='fast'"):
        parse_gcode("SET_VELOCITY_LIMIT ACCEL=fast\nG1 X1 F600", "orca.gcode", A)


def test_line_numbers_are_not_bound_like_coordinates() -> None:
    # The bound on values (1e9) had refused an N word, which is skipped.
    (move,) = parse_gcode("N1000000001 G1 X10 F600*12", "n", A)
    assert move.end == (10.0, 0.0, 0.0)


def test_slicer_lines_that_carry_no_motion_are_skipped_whole() -> None:
    # Every Prusa file has M862.x; Cura's Creality end code has M84 X Y E; M117 and M486
    # carry text. Their arguments were parsed anyway, and each failed the file.
    text = "\n".join([
        "%", "M862.3 P \"MK3S\"", "M862.1 P0.4", "M115 U3.10.0", "M117 Printing part",
        'M486 S0 A"cube"', "G29 P1 X23 Y5 W80 H20 C", "G29 A ; activate mbl", "G80",
        "G1 X10 Y10 Z5 F600", "G28 X Y",
        "G1 X20 F600", "M84 X Y E", "%"])
    moves = parse_gcode(text, "slicer.gcode", A)
    assert [mv.line for mv in moves] == [10, 12]
    # G28 X Y homed X and Y only (it was refused for the bare axis letters).
    assert moves[1].start == (0.0, 0.0, 5.0) and moves[1].end == (20.0, 0.0, 5.0)


def test_lines_end_at_lf_only_and_a_byte_order_mark_is_skipped(tmp_path: Path) -> None:
    # splitlines() also split at the form feed inside the comment, and read its rest as
    # code; the BOM made line 1 unreadable.
    text = "\ufeffG21\r\nG1 X10 F600 ; a\x0cb\u2028c\r\nG1 X20\n"
    assert [mv.line for mv in parse_gcode(text, "t", A)] == [2, 3]
    path = tmp_path / "bom.gcode"
    path.write_bytes(text.encode("utf-8"))
    assert [mv.line for mv in load_gcode(path, A)] == [2, 3]
    path.write_bytes(b"G1 X10 F600\n" * 2000 + b"G1 X\xff\n")
    # Named by its line and byte (it said "after line N", N from 8 kB chunks: a review).
    with pytest.raises(GcodeError, match=r"bom.gcode:2001: not UTF-8 text \(byte 0xff at"
                                         r" byte 5 of the line\)"):
        load_gcode(path, A)


def test_a_huge_arc_is_cut_into_a_bounded_number_of_chords() -> None:
    # A radius of 1e6 mm made 6 million chords (53 s, 5.3 GB).
    moves = parse_gcode("G1 X10 Y0 F600 E1\nG2 X10 Y0 I1000000 J0 E2", "arc", A)
    assert len(moves) == 1 + ARC_MAX_CHORDS


def test_only_the_motion_the_print_reaches_is_read(tmp_path: Path) -> None:
    # 100,000 moves of 0.1 s each: 5 s of motion needs about 50 of them (each line cost
    # about 1 kB, the whole file, before).
    path = tmp_path / "long.gcode"
    path.write_text("G1 F600\n" + "".join(f"G1 X{i % 2}\n" for i in range(100_000)))
    moves = load_gcode(path, A, max_time_s=5.0)
    assert 50 <= len(moves) <= 52
    assert len(load_gcode(path, A)) == 99_999  # the first, to X0, stays put
    # A dwell longer than that before the first head move is not the whole program (it
    # was "no head moves found").
    path.write_text("G4 S200\nG1 X10 F600\nG1 X20\n")
    assert [mv.line for mv in load_gcode(path, A, max_time_s=5.0)] == [1, 2]


def test_generated_tower_reproduces_the_tower_planner() -> None:
    cfg = FcpdConfig()
    tower = TowerMotion(cfg.sim.motion)
    planned = plan("\n".join(tower_gcode(cfg, layers=3)))
    assert planned.period_s / 3 == pytest.approx(tower.layer_s, abs=2e-4)
    expected = tower.speed_table()
    res = 1e-4
    for layer in range(3):
        got = np.array([planned.speed_at(layer * planned.period_s / 3 + (k + 0.5) * res)
                        for k in range(len(expected))])
        # The tower's table rounds each side to whole 0.1 ms steps: ≤ 0.2 ms × 2000 mm/s².
        assert np.abs(got - expected).max() < 0.5
        assert np.abs(got - expected).mean() < 0.02


def test_the_plan_repeats_and_counts_layers_on() -> None:
    cfg = FcpdConfig()
    m = plan("\n".join(tower_gcode(cfg, layers=2)))
    t = 0.3
    assert m.speed_at(t + m.period_s) == pytest.approx(m.speed_at(t))
    assert m.position_at(t)[2] == 0
    assert m.position_at(t + m.period_s)[2] == 2


def test_rounded_square_slows_in_its_curves_but_never_stops() -> None:
    cfg = FcpdConfig()
    m = plan("\n".join(rounded_square_gcode(cfg, radius_mm=3.0, layers=2)))
    speeds = m.speed_table(1e-3)
    within = speeds[200:-200]  # between the first acceleration and the final stop
    assert within.min() > 40.0
    # A 3 mm radius at 2000 mm/s² is taken at about √(a·r) = 77 mm/s.
    assert np.percentile(within, 5) == pytest.approx(math.sqrt(A * 3.0), rel=0.15)


def test_gcode_cli_writes_a_plannable_tower(tmp_path: Path) -> None:
    out = tmp_path / "tower.gcode"
    assert main(["gcode", "tower", "--layers", "4", "-o", str(out)]) == 0
    m = plan_file(out, MotionConfig())
    assert m.layers_n == 4
    assert m.period_s == pytest.approx(4 * TowerMotion(MotionConfig()).layer_s, abs=1e-3)


def test_gcode_cli_into_a_path_that_cannot_be_written_is_a_clear_error_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # It crashed with a NotADirectoryError traceback.
    afile = tmp_path / "afile"
    afile.write_text("")
    out = afile / "x.gcode"
    assert main(["gcode", "tower", "--layers", "1", "-o", str(out)]) == 2
    assert capsys.readouterr().err.strip() == f"{out}: cannot write: Not a directory"


def test_simulate_rejects_a_bad_gcode_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    bad = tmp_path / "bad.gcode"
    bad.write_text("G1 X10 F600\nG1 X10 Q4\n")
    assert main(["--simulate", "--gcode", str(bad), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert f"{bad}:2:" in err and "does not take Q" in err
    assert not any(tmp_path.glob("*-sim-*")), "no run folder for a file that cannot be planned"


def test_a_relative_gcode_path_in_a_config_is_the_config_files(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    # Read relative to wherever fcpd ran, and stored as written: the run folder's
    # config.toml, passed back with --config from elsewhere, named a file not there.
    job = tmp_path / "job"
    job.mkdir()
    (job / "part.gcode").write_text("\n".join(rounded_square_gcode(FcpdConfig(), layers=2)))
    (job / "c.toml").write_text('[sim.motion]\ngcode = "part.gcode"\n[window]\n'
                                'duration_s = 2.0\n[store]\nenabled = false\n')
    monkeypatch.chdir(tmp_path)  # not the config's directory
    assert main(["--simulate", "--config", "job/c.toml", "--windows", "1", "--json",
                 "--no-report", "--out", str(tmp_path / "runs")]) == 0
    (run_dir,) = (tmp_path / "runs").iterdir()
    recorded = FcpdConfig.model_validate(
        __import__("tomllib").loads((run_dir / "config.toml").read_text()))
    assert recorded.sim.motion.gcode == str(job / "part.gcode")
    capsys.readouterr()
    # Through a pipe the config has no folder: the working directory, as before (it was
    # resolved against /proc/PID/fd).
    (tmp_path / "part.gcode").write_text((job / "part.gcode").read_text())
    read_end, write_end = os.pipe()
    os.write(write_end, (job / "c.toml").read_bytes())
    os.close(write_end)
    try:
        assert main(["--simulate", "--config", f"/proc/self/fd/{read_end}", "--windows",
                     "1", "--json", "--no-report", "--out", str(tmp_path / "runs2")]) == 0
    finally:
        os.close(read_end)
    capsys.readouterr()
    # /dev/stdin redirected from the file is that file (it was taken for a folder /dev).
    with (job / "c.toml").open("rb") as stdin:
        out = subprocess.run([sys.executable, "-m", "fcpd", "check-config", "/dev/stdin"],
                             stdin=stdin, capture_output=True, text=True, timeout=60,
                             check=False, cwd=tmp_path / "runs")
    assert out.returncode == 0 and "does not exist" not in out.stderr, out.stderr
    (job / "part.gcode").unlink()
    assert main(["check-config", "job/c.toml"]) == 0
    assert "gcode 'job/part.gcode' does not exist" in capsys.readouterr().err


# -- a review with real slicers' habits, 2026-12-21 --------------------------------------

def test_m204_after_g20_is_in_inches_as_marlin_reads_it() -> None:
    # It was taken as mm/s² while X and F were scaled by 25.4.
    (move,) = parse_gcode("G20\nG90\nM83\nM204 S100\nG1 X1 Y0 F600 E0.01", "t", A)
    assert move.accel_mm_s2 == pytest.approx(2540.0)
    assert move.feed_mm_s == pytest.approx(254.0)


def test_g4_with_a_word_it_does_not_take_is_refused() -> None:
    # A CNC-style G4 X2 (2 s) planned a dwell of 0 without a word.
    with pytest.raises(GcodeError, match=r"t:2: G4 takes P \(ms\) or S \(s\), not X"):
        parse_gcode("G1 X10 Y0 F1800 E1\nG4 X2\nG1 X20 E2", "t", A)
    moves = parse_gcode("G1 X10 Y0 F1800 E1\nG4 P500\nG1 X20 E2", "t", A)
    assert [m.dwell_s for m in moves] == [0.0, 0.5, 0.0]


def test_a_semicolon_inside_a_parenthesis_comment_is_part_of_it() -> None:
    # The line was cut at the ";" and "(note" failed it.
    (move,) = parse_gcode("G1 X10 (note; see below) Y10 F1800 E1", "t", A)
    assert move.end == (10.0, 10.0, 0.0)
    with pytest.raises(GcodeError, match=r"cannot read '\(open"):
        parse_gcode("G1 X10 (open Y10 F1800 E1", "t", A)


def test_an_r_arc_short_by_a_slicer_s_rounding_is_a_half_circle() -> None:
    # Chord 5.001 mm for R2.5 was refused (Marlin takes it as a half circle); the same arc
    # as I/J was accepted, with 0.01 mm of tolerance.
    moves = parse_gcode("G1 X0 Y0 F1800\nG2 X3 Y4.001 R2.5 E1", "t", A)
    assert moves[-1].end == (3.0, 4.001, 0.0)
    with pytest.raises(GcodeError, match="cannot reach the end point"):
        parse_gcode("G1 X0 Y0 F1800\nG2 X3 Y4.1 R2.5 E1", "t", A)
    # A tolerance of 0.01 mm took R0 and R0.001 for half circles of a 0.02 mm chord (a
    # review of the fix): it is 10⁻³ of the chord.
    for r in ("0", "-0", "0.001"):
        with pytest.raises(GcodeError, match="cannot reach the end point"):
            parse_gcode(f"G1 X0 Y0 F600\nG2 X0.02 Y0 R{r} E1", "t", A)


def test_a_byte_that_is_not_utf8_is_named_by_its_line(tmp_path: Path) -> None:
    # "after line 230" for line 251, "after line 0" for line 4: the file was decoded in
    # 8 kB chunks.
    path = tmp_path / "latin1.gcode"
    path.write_bytes(b"G21\nG90\nM83\n; caf\xe9\nG1 X1 F600 E1\n")
    with pytest.raises(GcodeError, match=r"latin1.gcode:4: not UTF-8 text \(byte 0xe9 at"
                                         r" byte 6 of the line\)"):
        load_gcode(path, A)
    # After a byte-order mark on line 1, the byte named is the bad one (its position was
    # counted past the mark and looked up before it: a review of the fix).
    path.write_bytes(b"\xef\xbb\xbfG1 X10 F600 \xff\nG1 X20\n")
    with pytest.raises(GcodeError, match=r"latin1.gcode:1: not UTF-8 text \(byte 0xff at"
                                         r" byte 13 of the line\)"):
        load_gcode(path, A)


def test_gcode_through_a_pipe_is_read(tmp_path: Path) -> None:
    # --gcode /dev/stdin (or <(...)) was resolved to /proc/PID/fd/pipe:[N], which cannot
    # be opened: "cannot read: No such file or directory".
    gcode = "G21\nG90\nM83\n" + "".join(f"G1 X{i % 2 * 20} Y0 F1800 E0.5\n" for i in range(400))
    out = subprocess.run([sys.executable, "-m", "fcpd", "--simulate", "--gcode", "/dev/stdin",
                          "--windows", "1", "--no-report", "--json", "--out", str(tmp_path)],
                         input=gcode, capture_output=True, text=True, timeout=120,
                         check=False, env={**os.environ,
                                           "XDG_STATE_HOME": str(tmp_path / "state")})
    assert out.returncode == 0, out.stderr[-1500:]
    assert json.loads(out.stdout)["gcode"] == "/dev/stdin"


def test_a_gcode_path_is_stored_as_the_file_it_names(tmp_path: Path) -> None:
    # The first fix for pipes stored the path as given (absolute, not resolved): a symlink
    # later repointed, or a ".." under a folder since removed, changed or broke the run's
    # config.toml passed back with --config (a review of the fix).
    real = tmp_path / "real"
    real.mkdir()
    part = real / "part.gcode"
    part.write_text("G21\nG90\nM83\n" + "G1 X20 Y0 F1800 E1\nG1 X0 Y0 E1\n" * 200)
    (tmp_path / "link.gcode").symlink_to(part)
    for given in (str(tmp_path / "link.gcode"), str(tmp_path / "real" / ".." / "real" /
                                                    "part.gcode")):
        out = subprocess.run([sys.executable, "-m", "fcpd", "--simulate", "--gcode", given,
                              "--windows", "1", "--no-report", "--json", "--out",
                              str(tmp_path / "runs")], capture_output=True, text=True,
                             timeout=120, check=False,
                             env={**os.environ, "XDG_STATE_HOME": str(tmp_path / "state")})
        assert out.returncode == 0, out.stderr[-1500:]
        assert json.loads(out.stdout)["gcode"] == str(part.resolve())


def test_a_file_with_cr_alone_line_ends_is_named_as_such() -> None:
    # Read as one line, it failed with "one command per line, found G90 and M83", or with
    # "no head moves" when it began with a comment: neither named the line ends (a review).
    with pytest.raises(GcodeError, match=r"t:1: a carriage return inside the line: does the"
                                         r" file end its lines with CR alone"):
        parse_gcode("G90\rM83\rG1 X10 F600 E1\r", "t", A)
    with pytest.raises(GcodeError, match=r"no head moves .* a comment held a carriage"
                                         r" return"):
        parse_gcode("; generated by Simplify3D\rG90\rG1 X10 F600 E1\r", "t", A)
    # A CR inside a comment of an ordinary file, and CRLF, are read as before.
    assert len(parse_gcode("G21\nG1 X10 F600 E1 ; a\rb\n", "t", A)) == 1
    assert len(parse_gcode("G21\r\nG1 X10 F600 E1\r\n", "t", A)) == 1
