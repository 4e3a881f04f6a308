"""bench.paired: print-by-print comparison of two scored passes."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bench.paired import compare, load_pass, main, table


def scored(settle_at: list[int], f_star: float, windows: int = 20) -> dict[str, Any]:
    """A scored pass whose run for seed s reaches 1.05 f* at window settle_at[s - 1]."""
    runs = []
    for seed, w in enumerate(settle_at, start=1):
        cost = np.where(np.arange(1, windows + 1) < w, 2.0, 1.05) * 0.02
        runs.append({"method": "fcpd", "seed": seed, "curve": list(cost / f_star - 1.0)})
    return {"default/0.3": {"f_star": f_star, "runs": runs}}


def test_a_pass_that_settles_one_window_later_in_every_print_is_one_window_worse() -> None:
    a = scored([3, 5, 7, 9], 0.02)
    b = scored([4, 6, 8, 10], 0.02)
    (row,) = compare(a, b, "fcpd", "fcpd")
    assert row["seeds"] == 4
    assert row["w10"] == (6.0, 7.0)
    assert row["sooner_later"] == (0, 4)
    assert row["w10_diff_ci90"] == (1.0, 1.0)
    assert "| default, 0.3 N | 4 | 6 / 7 |" in table([row])


def test_both_passes_are_scored_against_the_lower_f_star() -> None:
    # The same true costs; B's f* estimate is 10 % higher, so its stored regrets are lower.
    # Against the common f* they are the same prints: no difference.
    a = scored([3, 5], 0.02)
    b = scored([3, 5], 0.022)
    (row,) = compare(a, b, "fcpd", "fcpd")
    assert row["regret"][0] == row["regret"][1]
    assert abs(row["regret"][0] - 0.05) < 1e-12
    assert row["sooner_later"] == (0, 0)


def test_only_seeds_in_both_passes_are_paired() -> None:
    a = scored([3, 5, 7], 0.02)
    b = scored([3, 5], 0.02)
    (row,) = compare(a, b, "fcpd", "fcpd")
    assert row["seeds"] == 2


def gap_file(path: Path, settle_at: dict[int, int], f_star: float = 0.02,
             windows: int = 20) -> Path:
    """An ``incumbent_gap --out`` file whose run for each seed settles at 1.05 f* at the
    given window (cost ÷ f*, as incumbent_gap writes it)."""
    runs = [{"seed": seed, "incumbent": list(np.where(np.arange(1, windows + 1) < w, 2.0, 1.05))}
            for seed, w in settle_at.items()]
    path.write_text(json.dumps({"case": "default/0.2", "method": "fcpd", "f_star": f_star,
                                "summary": {}, "runs": runs}))
    return path


def test_incumbent_gap_curves_pair_and_several_files_make_one_pass(tmp_path: Path) -> None:
    a = load_pass([gap_file(tmp_path / "a1.json", {1: 3, 2: 5}),
                   gap_file(tmp_path / "a41.json", {41: 7, 42: 9})])
    b = load_pass([gap_file(tmp_path / "b1.json", {1: 4, 2: 6}),
                   gap_file(tmp_path / "b41.json", {41: 8, 42: 10})])
    (row,) = compare(a, b, "fcpd", "fcpd")
    assert row["group"] == "default/0.2"
    assert row["seeds"] == 4
    assert row["w10"] == (6.0, 7.0)
    assert row["sooner_later"] == (0, 4)
    assert row["regret_lower_higher"] == (0, 0)
    assert abs(row["regret"][0] - 0.05) < 1e-12


def test_a_seed_twice_or_two_f_stars_in_one_pass_is_refused_by_file(tmp_path: Path) -> None:
    first = gap_file(tmp_path / "first.json", {1: 3, 2: 5})
    with pytest.raises(ValueError, match=r"again\.json: seeds 2 of default/0\.2"):
        load_pass([first, gap_file(tmp_path / "again.json", {2: 4, 3: 6})])
    with pytest.raises(ValueError, match=r"other\.json: f\* of default/0\.2 is 0\.03"):
        load_pass([first, gap_file(tmp_path / "other.json", {3: 4}, f_star=0.03)])


def test_the_command_names_a_pass_it_cannot_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    good = gap_file(tmp_path / "good.json", {1: 3})
    monkeypatch.setattr("sys.argv", ["paired", str(good), str(tmp_path / "missing.json")])
    with pytest.raises(SystemExit):
        main()
    assert "missing.json" in capsys.readouterr().err


def test_the_bootstrap_takes_each_draw_s_median_as_the_tables_do() -> None:
    # A draw of 5, 5, never, never (31 of 30) has the median 31 (">30"), as the tables
    # show it; a plain median gave 18, a count no print had (a review, 2026-12-21).
    from bench.paired import _draw_medians

    draws = np.array([[5.0, 5.0, 31.0, 31.0], [5.0, 5.0, 5.0, 31.0]])
    assert list(_draw_medians(draws, 30)) == [31.0, 5.0]
    assert list(_draw_medians(draws, None)) == [18.0, 5.0]


def test_passes_of_different_lengths_are_refused() -> None:
    # A never-settled print counts windows + 1, so a pass of 10 windows read against one of
    # 20 as settling at window 11 (a review, 2026-12-21).
    with pytest.raises(ValueError, match="different numbers of windows \\(10, 20\\)"):
        compare(scored([3, 3, 11], 0.02, windows=10), scored([15, 15, 15], 0.02), "fcpd",
                "fcpd")
    from bench.paired import one_horizon

    assert one_horizon({20}, "x") == 20  # bench.transfer's compare checks its cases so too
    with pytest.raises(ValueError, match=r"0\.3 from 0\.2: the passes' runs"):
        one_horizon({10, 20}, "0.3 from 0.2")
