"""bench.noise_ceiling: the tuner on a known cost with a chosen window noise."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from bench.noise_ceiling import main, run
from fcpd.config import load_default_config
from fcpd.loop.gains import Gains
from fcpd.tuner.space import SearchSpace

CFG = load_default_config()
SPACE = SearchSpace(CFG.tuner.bounds, 0.0)
OPTIMUM = np.array([0.45, 0.3, 0.1, 0.05])


class Bowl:
    """A smooth synthetic true cost, minimum 0.03 N at OPTIMUM; remembers every value."""

    def __init__(self) -> None:
        self.values: set[float] = set()

    def __call__(self, g: Gains) -> float:
        d = SPACE.to_unit(g) - OPTIMUM
        v = 0.03 * (1.0 + 4.0 * float(d @ d))
        self.values.add(v)
        return v


def test_the_curve_is_the_true_cost_of_controllers_the_tuner_tried() -> None:
    # With a large noise the told costs are far from the true ones; the curve must hold the
    # incumbents' true costs (each a controller the tuner ran), not what it was told.
    told = Bowl()
    curve = run(told, CFG, seed=3, sigma=1.0, windows=7)
    assert curve.shape == (7,)
    assert all(v in told.values for v in curve)
    assert curve.min() >= 0.03


def test_a_run_is_deterministic_for_its_seed_and_the_noise_reaches_the_tuner() -> None:
    a = run(Bowl(), CFG, seed=5, sigma=0.3, windows=7)
    b = run(Bowl(), CFG, seed=5, sigma=0.3, windows=7)
    quiet = run(Bowl(), CFG, seed=5, sigma=0.0, windows=7)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, quiet)


def test_a_missing_scoring_file_is_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "peers-scored.json"
    monkeypatch.setattr(sys, "argv", ["noise_ceiling", "--scored", str(missing)])
    with pytest.raises(SystemExit) as exit_info:
        main()
    assert exit_info.value.code == 2
    assert f"--scored {missing}: no such file" in capsys.readouterr().err
