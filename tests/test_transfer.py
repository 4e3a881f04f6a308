"""Transfer learning on a synthetic family of tasks whose optimum moves with F_r."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from fcpd.config import TunerConfig
from fcpd.loop.gains import Gains
from fcpd.tuner.bo import REFERENCE_SCALE_N, PriorTrial, Tuner
from fcpd.tuner.space import SearchSpace

SPACE = SearchSpace(TunerConfig().bounds, 0.0)


def linear_cfg(**overrides: Any) -> TunerConfig:
    """The tuner's defaults on the linear scale. The family is a bowl on the linear cube,
    and its tests were written on it; what the log-scaled derivative gains (the default)
    cost on such a bowl is bench/warp_price.py's measurement (docs/tuner.md)."""
    return TunerConfig(derivative_log_knee=0.0, **overrides)


SYNTHETIC = linear_cfg(model_drift=False, min_ki_fraction=0.0, integral_time_max_s=None,
                        explore_probability=0.0, length_scale_prior=False)


def centre(reference_n: float) -> np.ndarray:
    # The best Kp falls as F_r rises, as on the simulated plant.
    return np.array([0.7 - reference_n, 0.6, 0.3, 0.1])


def rmse(gains: Gains, reference_n: float, rng: np.random.Generator) -> float:
    x = SPACE.to_unit(gains)
    bowl = 1.0 + 20.0 * float(np.sum((x - centre(reference_n)) ** 2))
    return 0.1 * reference_n * bowl * math.exp(rng.normal(0, 0.02))


def true_rmse(gains: Gains, reference_n: float) -> float:
    x = SPACE.to_unit(gains)
    return 0.1 * reference_n * (1.0 + 20.0 * float(np.sum((x - centre(reference_n)) ** 2)))


def earlier_print(reference_n: float, windows: int, seed: int) -> list[PriorTrial]:
    # The synthetic task neither drifts nor inherits an integral term from one window to
    # the next, so the earlier prints are tuned without the drift model and the integral
    # rule, which exist for the printer (docs/tuner.md) and cost windows on a stationary
    # bowl, and with pure EI (no exploration steps) and plain maximum likelihood (no
    # length-scale prior), so the fixture's prints are the same as before those were added.
    tuner = Tuner(SYNTHETIC, seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(windows):
        g = tuner.ask()
        cost = rmse(g, reference_n, rng)
        tuner.tell(g, cost)
        out.append(PriorTrial(g, reference_n, cost / reference_n))
    return out


# Earlier prints of 30 windows: tuned prints, near their optima. Each is a trajectory of
# the tuner, and a trajectory leaves another CPU's (other BLAS kernels, other rounding)
# within a dozen windows, so no test here may rest on one print's luck: with 20-window
# prints the zero-shot window below ranged over 1.03-1.28 x the optimum across six seed
# pairs on one host, and the seeds a test had been written on passed on one host only.
PRIOR_WINDOWS = 30


def bracketing(seed: int) -> list[PriorTrial]:
    return (earlier_print(0.2, PRIOR_WINDOWS, seed=seed)
            + earlier_print(0.4, PRIOR_WINDOWS, seed=seed + 1))


@pytest.fixture(scope="module")
def bracketing_prior() -> list[PriorTrial]:
    return bracketing(1)


def test_first_window_at_a_bracketed_reference_is_already_good(
    bracketing_prior: list[PriorTrial],
) -> None:
    optimum = 0.1 * 0.3
    first = []
    for prior in (bracketing_prior, bracketing(3), bracketing(5)):
        tuner = Tuner(linear_cfg(), seed=3, reference_n=0.3, prior=prior)
        first.append(true_rmse(tuner.ask(), 0.3) / optimum)  # zero-shot: best mean at 0.3 N
    # Measured 1.00-1.02 on these three pairs, 1.20 at worst over six (seeds 1-12).
    assert float(np.median(first)) < 1.1
    assert max(first) < 1.3
    # Without transfer the first window is the manual controller, far off.
    cold = Tuner(linear_cfg(), seed=3).ask()
    assert true_rmse(cold, 0.3) > 3 * optimum


def test_transfer_keeps_improving_with_own_windows(bracketing_prior: list[PriorTrial]) -> None:
    tuner = Tuner(linear_cfg(), seed=4, reference_n=0.3, prior=bracketing_prior)
    rng = np.random.default_rng(4)
    for _ in range(6):
        g = tuner.ask()
        tuner.tell(g, rmse(g, 0.3, rng))
    best = tuner.best()
    assert best is not None
    assert true_rmse(best.gains, 0.3) < 1.1 * 0.1 * 0.3
    assert best.predicted_cost == pytest.approx(true_rmse(best.gains, 0.3), rel=0.15)


def test_the_prior_pool_is_capped_nearest_reference_first() -> None:
    prior = [PriorTrial(Gains(10, 10, 10, 10), r, 0.2) for r in (0.1, 0.2, 0.4, 0.9) * 10]
    tuner = Tuner(linear_cfg(transfer_max_prior=20), seed=0, reference_n=0.35, prior=prior)
    assert tuner.prior_used == 20
    used = sorted({round(float(x[-1]) * REFERENCE_SCALE_N, 3) for x in tuner._prior_X})
    assert used == [0.2, 0.4]


def test_prior_trials_outside_the_search_box_are_left_out() -> None:
    # A farm printer with wider bounds ran Kp = 80; on this box's face (Kp = 50) its cost
    # would describe gains that never ran, so it is not used, and the count says so.
    prior = [PriorTrial(Gains(10, 10, 10, 10), 0.2, 0.2),
             PriorTrial(Gains(80, 10, 10, 10), 0.2, 0.1),
             PriorTrial(Gains(20, 10, 10, 10), 0.4, 0.3)]
    tuner = Tuner(linear_cfg(), seed=0, reference_n=0.3, prior=prior)
    assert (tuner.prior_used, tuner.prior_outside_box) == (2, 1)
    assert tuner.transfer
    # None inside: the print is a cold start, as with no earlier prints at all.
    cold = Tuner(linear_cfg(), seed=0, reference_n=0.3, prior=prior[1:2])
    assert (cold.transfer, cold.prior_used, cold.prior_outside_box) == (False, 0, 1)


def test_transfer_needs_the_current_reference() -> None:
    with pytest.raises(ValueError, match="reference_n"):
        Tuner(linear_cfg(), seed=0, prior=[PriorTrial(Gains(1, 1, 1, 1), 0.2, 0.1)])


def test_a_thin_prior_does_not_send_the_first_window_to_an_arbitrary_corner() -> None:
    tried = Gains(20.0, 30.0, 10.0, 0.0)
    for seed in (1, 2, 3):
        tuner = Tuner(linear_cfg(), seed=seed, reference_n=0.3,
                      prior=[PriorTrial(tried, 0.2, 0.15)])
        first = SPACE.to_unit(tuner.ask())
        assert np.max(np.abs(first - SPACE.to_unit(tried))) <= 0.15 + 1e-9


# -- the negative-transfer guard --------------------------------------------------------


def misleading_centre(reference_n: float) -> np.ndarray:
    # Another process: its best gains sit elsewhere in the box (as on a stiffer plant).
    return np.array([0.15 + reference_n, 0.2, 0.8, 0.7])


def misleading_print(reference_n: float, windows: int, seed: int) -> list[PriorTrial]:
    tuner = Tuner(linear_cfg(), seed=seed)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(windows):
        g = tuner.ask()
        x = SPACE.to_unit(g)
        bowl = 1.0 + 20.0 * float(np.sum((x - misleading_centre(reference_n)) ** 2))
        cost = 0.1 * reference_n * bowl * math.exp(rng.normal(0, 0.02))
        tuner.tell(g, cost)
        out.append(PriorTrial(g, reference_n, cost / reference_n))
    return out


@pytest.fixture(scope="module")
def misleading_prior() -> list[PriorTrial]:
    return misleading_print(0.2, 10, seed=5) + misleading_print(0.4, 10, seed=6)


def _rows(prior: list[PriorTrial]) -> tuple[np.ndarray, np.ndarray]:
    X = np.array([np.append(SPACE.to_unit(p.gains), p.reference_n / REFERENCE_SCALE_N)
                  for p in prior])
    return X, np.log([p.cost_norm for p in prior])


def test_the_guard_keeps_a_consistent_prior_and_rejects_a_misleading_one(
    bracketing_prior: list[PriorTrial], misleading_prior: list[PriorTrial],
) -> None:
    from fcpd.tuner.gp import fit_gp
    from fcpd.tuner.negtransfer import MIN_WEIGHT, prior_weight

    rng = np.random.default_rng(9)
    own_g = [SPACE.from_unit(x) for x in rng.random((6, 4))]
    X_own = np.array([np.append(SPACE.to_unit(g), 0.3 / REFERENCE_SCALE_N) for g in own_g])
    y_own = np.log([rmse(g, 0.3, rng) / 0.3 for g in own_g])
    weights = {}
    for name, prior in (("consistent", bracketing_prior), ("misleading", misleading_prior)):
        X_p, y_p = _rows(prior)
        prior_gp = fit_gp(X_p, y_p, 0, 1, None)
        joint = fit_gp(np.vstack([X_p, X_own]), np.concatenate([y_p, y_own]), 0, 1, None)
        weights[name] = {kind: prior_weight(prior_gp, joint, X_own, y_own, kind, 0)
                         for kind in ("rank", "calibration", "none")}
    assert weights["consistent"]["calibration"] == 1.0
    assert weights["misleading"]["calibration"] == 0.0
    # The rank guard keeps the consistent prior (never dropped) and never trusts the
    # misleading one fully, but on six random own windows their weights overlap: over six
    # fixture seed pairs, consistent 0.19-0.55 and misleading 0.01-0.38 (docs/tuner.md,
    # "Negative-transfer guard"). Only these two bounds held in all six.
    assert weights["consistent"]["rank"] >= MIN_WEIGHT
    assert weights["misleading"]["rank"] < 0.5
    assert weights["misleading"]["none"] == 1.0


def test_the_calibration_test_only_counts_windows_worse_than_predicted(
    bracketing_prior: list[PriorTrial],
) -> None:
    """Own windows far *cheaper* than the prior predicts keep it; as far dearer, reject it."""
    from fcpd.tuner.gp import fit_gp
    from fcpd.tuner.negtransfer import prior_weight

    X_p, y_p = _rows(bracketing_prior)
    prior_gp = fit_gp(X_p, y_p, 0, 1, None)
    X_own = X_p[:3].copy()
    X_own[:, -1] = 0.3 / REFERENCE_SCALE_N
    predicted, latent_sd = prior_gp.predict(X_own)
    # Ten of the prior's own predictive std (latent and noise) at the dearest-judged row:
    # far outside what it promised however well the earlier prints pinned its noise down.
    spread = 10 * float(np.max(np.hypot(latent_sd, prior_gp.noise_std)))
    for shift, weight in ((-spread, 1.0), (spread, 0.0)):
        y_own = predicted + shift
        joint = fit_gp(np.vstack([X_p, X_own]), np.concatenate([y_p, y_own]), 0, 0, None)
        assert prior_weight(prior_gp, joint, X_own, y_own, "calibration", 0) == weight


def run_print(tuner: Tuner, windows: int, seed: int) -> list[float]:
    """True cost at 0.3 N of the incumbent after each window."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(windows):
        g = tuner.ask()
        tuner.tell(g, rmse(g, 0.3, rng))
        best = tuner.best()
        assert best is not None
        out.append(true_rmse(best.gains, 0.3))
    return out


def test_a_rejected_prior_leaves_the_print_to_the_cold_start_design(
    misleading_prior: list[PriorTrial],
) -> None:
    cfg = linear_cfg(transfer_guard="calibration")
    tuner = Tuner(cfg, seed=11, reference_n=0.3, prior=misleading_prior)
    cold = Tuner(cfg, seed=11)
    rng = np.random.default_rng(11)
    asked = []
    for _ in range(4):
        g = tuner.ask()
        asked.append(g)
        tuner.tell(g, rmse(g, 0.3, rng))
    # Window 1 is the prior's zero-shot pick, far off; window 1's cost rejects the prior.
    assert true_rmse(asked[0], 0.3) > 5 * 0.1 * 0.3
    assert tuner.prior_dropped_at == 1
    cold_design = [cold.space.from_unit(x) for x in cold._design[:3]]  # its first windows
    assert cold_design[0] == Gains(**cfg.first_gains().model_dump())
    assert asked[1:] == cold_design
    # Without the guard the same prior keeps the print in the wrong place.
    unguarded = Tuner(linear_cfg(transfer_guard="none"), seed=11, reference_n=0.3,
                      prior=misleading_prior)
    assert min(run_print(unguarded, 4, 11)) > min(run_print(
        Tuner(cfg, seed=11, reference_n=0.3, prior=misleading_prior), 4, 11))


def test_a_consistent_prior_is_kept_and_beats_the_cold_start(
    bracketing_prior: list[PriorTrial],
) -> None:
    tuner = Tuner(linear_cfg(transfer_guard="calibration"), seed=12, reference_n=0.3,
                  prior=bracketing_prior)
    helped = run_print(tuner, 6, 12)
    cold = run_print(Tuner(linear_cfg(), seed=12), 6, 12)
    assert TunerConfig().transfer_guard == "rank"  # the default; see docs/tuner.md
    ranked = run_print(Tuner(linear_cfg(), seed=12, reference_n=0.3,
                             prior=bracketing_prior), 6, 12)
    assert all(r < c for r, c in zip(ranked, cold, strict=True))
    assert tuner.prior_dropped_at is None
    assert all(h < c for h, c in zip(helped, cold, strict=True))
