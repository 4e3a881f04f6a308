"""The benchmark's compiled plant must be fcpd's plant (numba comes with the test and bench
extras; skipped where it is missing)."""

from __future__ import annotations

import pytest

pytest.importorskip("numba")

from bench.fastplant import Lane, reference_rmses, self_check
from fcpd.config import load_default_config
from fcpd.loop.gains import Gains


def test_the_kernel_reproduces_fcpds_plant_window_for_window() -> None:
    assert self_check(load_default_config()) <= 1e-9


def test_a_changed_plant_changes_both_alike() -> None:
    cfg = load_default_config().with_overrides(
        {"control": {"reference_n": 0.2}, "window": {"duration_s": 3.0}})
    stiff = cfg.model_copy(update={"sim": cfg.sim.model_copy(update={
        "plant": cfg.sim.plant.model_copy(update={"k_ref_n_mm": 35.0})})})
    gains = [Gains(20, 30, 10, 5), Gains(40, 10, 0, 50)]
    lane = Lane(stiff, 3)
    lane.warmup()
    got = [lane.window(g).rmse_n for g in gains]
    want = reference_rmses(stiff, 3, gains)
    assert got == pytest.approx(want, rel=1e-9)
    base = Lane(cfg, 3)
    base.warmup()
    assert base.window(gains[0]).rmse_n != pytest.approx(got[0], rel=1e-3)
