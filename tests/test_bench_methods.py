"""The peer benchmark's fcpd variants are the tuner with the documented overrides."""

from __future__ import annotations

import pytest

from bench import methods
from bench.methods import FcpdMethod
from fcpd.config import FcpdConfig


def test_fcpd_variants_differ_from_fcpd_only_by_their_overrides() -> None:
    cfg = FcpdConfig()
    base = methods.make("fcpd", cfg, 1)
    no_drift = methods.make("fcpd-no-drift-model", cfg, 1)
    pure = methods.make("fcpd-pure-ei", cfg, 1)
    assert isinstance(base, FcpdMethod) and isinstance(no_drift, FcpdMethod)
    assert isinstance(pure, FcpdMethod)
    assert base.tuner.time_aware and not no_drift.tuner.time_aware
    assert no_drift.tuner.cfg == cfg.tuner.model_copy(update={"model_drift": False})
    assert pure.tuner.cfg == cfg.tuner.model_copy(update={"explore_probability": 0.0})
    # The same design windows (manual gains, then the Latin hypercube): only the model
    # that follows them differs.
    for _ in range(cfg.tuner.n_initial + 1):
        g = base.ask()
        assert no_drift.ask() == g
        base.tuner.tell(g, 0.05)
        no_drift.tuner.tell(g, 0.05)


def test_the_bo_peers_take_their_first_model_step_at_window_6_as_fcpd_does() -> None:
    # Manual gains, then four space-filling points, then the model (fcpd's n_initial = 4).
    # scikit-optimize was once given one design point fewer, so its GP started at window 5.
    from typing import Any

    cfg = FcpdConfig()
    assert cfg.tuner.n_initial + 1 == methods.N_DESIGN

    class Result:
        def __init__(self, rmse_n: float) -> None:
            self.rmse_n = rmse_n

    opt: Any = methods.make("skopt-gp", cfg, 1)
    first_model_window = None
    for window in range(1, 9):
        modelled = len(opt.opt.models) > 0  # skopt fits a model once its design is told
        g = opt.ask()
        if modelled and first_model_window is None:
            first_model_window = window
        opt.tell(g, Result(0.05 + 0.001 * window))
    assert first_model_window == methods.N_DESIGN + 1


def test_fcpd_relay_runs_the_relay_then_seeds_the_tuner_with_its_controller() -> None:
    # The daemon's initial = "relay" on the benchmark's print: window 1 is the relay (not
    # told), window 2 deploys the relay's controller, the Latin hypercube follows.
    from bench.fastplant import Lane
    from fcpd.loop.gains import Gains

    cfg = FcpdConfig()
    m = methods.make("fcpd-relay", cfg, 1)
    assert isinstance(m, methods.FcpdRelay)
    rows = methods.run(m, cfg, 1, 4)
    seed = Gains(*rows[1]["gains"])
    # (window 2 deploys the seed as the tuner's unit cube rounds it)
    assert rows[0]["gains"] == [0, 0, 0, 0]
    assert rows[0]["incumbent"] == pytest.approx(list(seed.as_tuple()), rel=1e-6)
    assert m.tuner.n_observations == 3  # the relay window was not told
    assert seed != m.warmup_gains and 0 < seed.kp < 50  # a measured controller
    # The same seed as the daemon's rule on the same print: a second lane, warmed up
    # on the gentle gains, gives the relay the same bias.
    lane = Lane(cfg, 1)
    lane.warmup(m.warmup_gains)
    again = methods.FcpdRelay(cfg, 1)
    again.relay_window(lane)
    assert again.ask() == seed
