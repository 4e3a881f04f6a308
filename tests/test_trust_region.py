"""Transfer learning's trust region: EI searches only near controllers some print ran."""

from __future__ import annotations

import numpy as np

from fcpd.loop.gains import Gains
from fcpd.tuner.acquisition import within
from fcpd.tuner.bo import PriorTrial, Tuner
from tests.test_transfer import SPACE, linear_cfg

CLUSTER = np.array([0.5, 0.5, 0.5, 0.5])
FAR = np.array([0.95, 0.2, 0.95, 0.05])  # where the new print's optimum is


def test_within_is_a_ball_around_each_tried_row() -> None:
    tried = np.array([[0.0, 0.0], [1.0, 1.0]])
    points = np.array([[0.1, 0.1], [0.5, 0.5], [0.8, 1.0], [0.0, 0.31]])
    assert within(points, tried, 0.3).tolist() == [True, False, True, False]


def clustered_prior(seed: int = 0) -> list[PriorTrial]:
    """An earlier print at 0.2 N that only ever ran controllers near ``CLUSTER``."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(30):
        x = np.clip(CLUSTER + rng.normal(0.0, 0.05, 4), 0.0, 1.0)
        cost = 0.1 * (1.0 + 20.0 * float(np.sum((x - CLUSTER) ** 2)))
        out.append(PriorTrial(SPACE.from_unit(x), 0.2, cost))
    return out


def far_rmse(gains: Gains) -> float:
    x = SPACE.to_unit(gains)
    return 0.03 * (1.0 + 20.0 * float(np.sum((x - FAR) ** 2)))


def distances(radius: float, windows: int = 8) -> list[float]:
    """Each GP proposal's distance from the nearest controller run before it."""
    prior = clustered_prior()
    # Without the gain scaling, so the centres are the controllers as they ran (with it
    # they are those controllers carried to 0.3 N: tests/test_scaling.py).
    tuner = Tuner(linear_cfg(transfer_trust_radius=radius, transfer_guard="none",
                             transfer_gain_scaling=False),
                  seed=4, reference_n=0.3, prior=prior)
    ran = [SPACE.to_unit(p.gains) for p in prior]
    out = []
    for w in range(windows):
        g = tuner.ask()
        x = SPACE.to_unit(g)
        if w:  # the zero-shot pick is a prior controller, refined within a short step
            out.append(float(np.min(np.linalg.norm(np.array(ran) - x, axis=1))))
        ran.append(x)
        tuner.tell(g, far_rmse(g))
    return out


def test_transfer_proposals_stay_near_what_some_print_ran() -> None:
    near = distances(0.3)
    assert max(near) <= 0.3 + 1e-9
    # Without the trust region the same print jumps into the unexplored box at once.
    assert max(distances(0.0)) > 0.3


def test_the_region_grows_with_the_print_s_own_windows() -> None:
    prior = clustered_prior()
    tuner = Tuner(linear_cfg(transfer_guard="none"), seed=4, reference_n=0.3, prior=prior)
    reach = []
    for _ in range(10):
        g = tuner.ask()
        reach.append(float(np.linalg.norm(SPACE.to_unit(g) - CLUSTER)))
        tuner.tell(g, far_rmse(g))
    # Beyond one radius of the cluster within ten windows: own windows extend the region.
    assert max(reach) > 0.3 + 0.15
