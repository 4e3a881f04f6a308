"""bench.rejudge: a replayed print is the recorded print, and only the judgement varies."""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest

from bench import methods
from bench.fastplant import WindowResult
from bench.plants import plant_config
from bench.rejudge import replay, replay_overrides
from fcpd.loop.gains import Gains

CFG = plant_config("default", 0.3)


@pytest.fixture(scope="module")
def record() -> dict[str, object]:
    """A 12-window fcpd 'print' on a synthetic noisy cost (fast, deterministic)."""
    rng = np.random.default_rng(4)

    def window(g: Gains) -> WindowResult:
        x = np.array(g.as_tuple()) / np.array([50.0, 50.0, 100.0, 100.0])
        cost = 0.03 * (1 + 8 * float(np.sum((x - [0.45, 0.3, 0.1, 0.0]) ** 2)))
        return WindowResult(cost * math.exp(0.15 * rng.standard_normal()), 0.1, math.nan,
                            math.nan)

    rows = methods.run(methods.FcpdMethod(CFG, 7), CFG, 7, 12, window)
    return {"seed": 7, "windows": rows}


def test_without_overrides_the_replay_reproduces_every_incumbent(
        record: dict[str, object]) -> None:
    rows = record["windows"]
    assert isinstance(rows, list)
    assert replay(record, CFG) == [Gains(*r["incumbent"]) for r in rows]


def test_overrides_change_the_judgement_and_never_the_windows(
        record: dict[str, object], monkeypatch: pytest.MonkeyPatch) -> None:
    rows = record["windows"]
    assert isinstance(rows, list)
    told: list[tuple[Gains, float]] = []
    real_tell = methods.FcpdMethod.tell

    def spy(self: methods.FcpdMethod, gains: Gains, result: WindowResult) -> None:
        told.append((gains, result.rmse_n))
        real_tell(self, gains, result)

    monkeypatch.setattr(methods.FcpdMethod, "tell", spy)
    # A margin this large keeps whichever controller first held the place.
    held = replay(record, CFG, {"incumbent_margin": 0.9})
    assert told == [(Gains(*r["gains"]), r["rmse_n"]) for r in rows]
    recorded = [Gains(*r["incumbent"]) for r in rows]

    def changes(incumbents: list[Gains]) -> int:
        return sum(a != b for a, b in itertools.pairwise(incumbents))

    assert changes(held) < changes(recorded)


def test_a_variant_s_runs_replay_with_their_own_settings(record: dict[str, object]) -> None:
    rows = record["windows"]
    assert isinstance(rows, list)
    costs = iter([float(r["rmse_n"]) for r in rows])

    def window(_: Gains) -> WindowResult:  # the recorded print's costs, in order
        return WindowResult(next(costs), 0.1, math.nan, math.nan)

    method = methods.FcpdMethod(CFG, 7, tuner_overrides={"incumbent_margin": 0.0})
    windows = methods.run(method, CFG, 7, 12, window)
    variant: dict[str, Any] = {"seed": 7, "windows": windows,
                               "tuner_overrides": {"incumbent_margin": 0.0}}
    recorded = [Gains(*r["incumbent"]) for r in windows]
    assert replay(variant, CFG, replay_overrides(variant, {})) == recorded
    assert replay(variant, CFG, {}) != recorded  # the defaults alone judge otherwise
    assert replay_overrides(variant, {"incumbent_margin": 0.1}) == {"incumbent_margin": 0.1}
