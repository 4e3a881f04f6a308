"""The peer benchmark's fcpd variants are the tuner with the documented overrides."""

from __future__ import annotations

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
