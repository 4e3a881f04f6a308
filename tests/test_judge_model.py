"""The judge's own model (``judge_drift_interaction = false``): the incumbent is judged by
the additive drift model while EI searches on the interaction model."""

from __future__ import annotations

import math

import numpy as np

from fcpd.config import TunerConfig
from fcpd.tuner import Tuner


def _print(judge_interaction: bool, model_drift: bool = True,
           windows: int = 10) -> tuple[Tuner, list[tuple[float, float, float, float]],
                                       list[int]]:
    """A print on a bowl whose level drifts down over the print, with window noise."""
    tuner = Tuner(TunerConfig(initial="random", model_drift=model_drift,
                              judge_drift_interaction=judge_interaction), seed=6)
    rng = np.random.default_rng(6)
    asked, seen = [], []
    for k in range(windows):
        g = tuner.ask()
        asked.append(g.as_tuple())
        best = tuner.best(refit=False)
        seen.append(-1 if best is None else best.index)
        x = tuner.space.to_unit(g)
        drift = 1.0 - 0.4 * k / windows
        tuner.tell(g, 0.03 * drift * (1.0 + float(np.sum((x - 0.4) ** 2)))
                   * math.exp(rng.normal(0.0, 0.05)))
    return tuner, asked, seen


def test_the_judge_model_changes_no_proposal() -> None:
    with_interaction, asked_a, _ = _print(True)
    own_judge, asked_b, _ = _print(False)
    assert asked_a == asked_b
    # The judge's fit is kept for the next step's warm start; without one there is none.
    assert own_judge._judge_theta is not None
    assert with_interaction._judge_theta is None


def test_without_the_drift_model_there_is_no_separate_judge() -> None:
    tuner, _, _ = _print(False, model_drift=False, windows=8)
    assert tuner._judge_theta is None


def test_best_refits_the_judge_model() -> None:
    tuner, _, _ = _print(False)
    # After the last window no step has judged it; best(refit=True) judges with the
    # judge's model, warm-started from its last fit, and names a told controller.
    b = tuner.best(refit=True)
    assert b is not None and 0 <= b.index < tuner.n_observations
    assert tuner._incumbent == b.index
