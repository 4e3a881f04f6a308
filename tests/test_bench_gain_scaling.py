"""bench.gain_scaling: one reference's incumbents scored at another, scaled."""

from __future__ import annotations

import numpy as np
import pytest

from bench.gain_scaling import scaled_costs
from fcpd.loop.gains import Gains


def test_every_gain_is_scaled_and_capped_at_the_box() -> None:
    seen: list[Gains] = []

    def cost(g: Gains) -> float:
        seen.append(g)
        return g.kp + g.ki / 100 + g.kd / 1e4 + g.kdd / 1e6

    high = np.array([50.0, 50.0, 100.0, 100.0])
    t = scaled_costs([[20.0, 10.0, 80.0, 2.0]], [0.5, 1.0, 1.5], cost, high)
    assert t.shape == (1, 3)
    assert seen[0] == Gains(10.0, 5.0, 40.0, 1.0)
    assert seen[2] == Gains(30.0, 15.0, 100.0, 3.0)  # Kd 120 capped at the box's 100
    assert t[0, 1] == pytest.approx(20.0 + 0.1 + 0.008 + 2e-6)
