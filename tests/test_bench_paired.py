"""bench.paired: print-by-print comparison of two scored passes."""

from __future__ import annotations

from typing import Any

import numpy as np

from bench.paired import compare, table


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
