"""bench.transfer: tuner overrides reach the transfer runs and are recorded with them."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from bench import methods, transfer


def _source(plant: str, ref: float, seed: int) -> dict[str, Any]:
    window = {"gains": [20.0, 15.0, 10.0, 0.0], "rmse_n": 0.1 * ref,
              "max_abs_error_n": 0.2 * ref, "incumbent": [20.0, 15.0, 10.0, 0.0]}
    return {"plant": plant, "reference_n": ref, "seed": seed, "method": "fcpd",
            "windows": [window] * 3, "wall_s": 0.0}


def test_overrides_reach_the_tuner_and_the_record(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    runs = tmp_path / "runs.jsonl"
    runs.write_text(json.dumps(_source("default", 0.4, 1)) + "\n")
    made: list[dict[str, Any]] = []

    class Recorder:
        def __init__(self, cfg: object, seed: int, prior: list[object],
                     tuner_overrides: dict[str, Any]) -> None:
            made.append({"seed": seed, "prior": len(prior), **tuner_overrides})

    def fake_run(method: object, cfg: object, seed: int, windows: int) -> list[dict[str, Any]]:
        return [{"gains": [1.0, 1.0, 1.0, 1.0], "rmse_n": 0.03, "max_abs_error_n": 0.1,
                 "incumbent": [1.0, 1.0, 1.0, 1.0]}] * windows

    monkeypatch.setattr(methods, "FcpdMethod", Recorder)
    monkeypatch.setattr(methods, "run", fake_run)
    out = tmp_path / "t.jsonl"
    transfer.run_cases(runs, out, [1], ["rank"], 2, ["0.3 from 0.4"], {"incumbent_margin": 0})
    assert made == [{"seed": 1, "prior": 3, "incumbent_margin": 0, "transfer_guard": "rank"}]
    rec = json.loads(out.read_text())
    assert rec["tuner_overrides"] == {"incumbent_margin": 0} and len(rec["windows"]) == 2
    # A second call finds the run done and runs nothing.
    transfer.run_cases(runs, out, [1], ["rank"], 2, ["0.3 from 0.4"], {"incumbent_margin": 0})
    assert len(made) == 1


def test_set_pairs_are_parsed_as_json_values() -> None:
    assert methods.parse_overrides(["incumbent_margin=0", "model_drift=false",
                                    'initial="random"']) == {
        "incumbent_margin": 0, "model_drift": False, "initial": "random"}


def test_the_soft_plant_cases_are_opt_in_and_name_known_plants() -> None:
    from bench.plants import PLANTS

    soft = [c for c in transfer.CASES if c.startswith("soft ")]
    assert soft == ["soft 0.3 from 0.2", "soft 0.2 from 0.3"]
    # A run without --cases takes the paper's cases only: the soft plant's earlier prints
    # are not in the peers table's runs file.
    assert not set(soft) & set(transfer.DEFAULT_CASES)
    assert tuple(soft) == transfer.OPT_IN_CASES
    assert len(transfer.DEFAULT_CASES) == 5
    for plant, _, sources, _ in transfer.CASES.values():
        assert plant in PLANTS and all(p in PLANTS for p, _ in sources)


def test_a_soft_case_takes_its_prior_from_the_soft_plants_prints(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    runs = tmp_path / "runs.jsonl"
    runs.write_text(json.dumps(_source("default", 0.2, 1)) + "\n"
                    + json.dumps(_source("soft", 0.2, 1)) + "\n")
    made: list[tuple[float, int]] = []

    class Recorder:
        def __init__(self, cfg: Any, seed: int, prior: list[Any],
                     tuner_overrides: dict[str, Any]) -> None:
            made.append((cfg.sim.plant.k_ref_n_mm, len(prior)))

    monkeypatch.setattr(methods, "FcpdMethod", Recorder)
    row = {"gains": [1.0] * 4, "rmse_n": 0.03, "max_abs_error_n": 0.1, "incumbent": [1.0] * 4}
    monkeypatch.setattr(methods, "run", lambda m, cfg, seed, w: [row] * w)
    transfer.run_cases(runs, tmp_path / "t.jsonl", [1], ["rank"], 2, ["soft 0.3 from 0.2"])
    assert made == [(10.0, 3)]  # the soft plant's stiffness, and the soft print's 3 windows


def test_two_passes_pair_by_seed() -> None:
    a = {1: 2, 2: 5, 3: 31, 4: 1}
    b = {1: 1, 2: 5, 3: 12, 5: 9}  # seed 4 and 5 are in one pass only
    c = transfer.paired_windows(a, b, 30)
    assert c["seeds"] == 3
    assert c["median"] == (5.0, 5.0)
    assert c["sooner"] == 2 and c["later"] == 0
    assert c["within_3"] == pytest.approx((1 / 3, 1 / 3))
    assert transfer.paired_windows(a, {9: 1}, 30) == {"seeds": 0}


def test_a_median_whose_upper_middle_never_settled_is_past_the_horizon() -> None:
    # 8 prints at 5 windows and 8 that never settled (31 of 30): the median was 18, a
    # count no print had; the tables say ">30" (a review, 2026-12-21).
    a = {s: (5 if s <= 8 else 31) for s in range(1, 17)}
    c = transfer.paired_windows(a, dict(a), 30)
    assert c["median"] == (31.0, 31.0)
    assert c["median_change_ci90"] == (0.0, 0.0)


def test_a_seed_twice_in_one_pass_is_refused() -> None:
    def rec(seed: int, kp: float) -> dict[str, Any]:
        return {"case": "0.3 from 0.2", "seed": seed,
                "windows": [{"incumbent": [kp, 10.0, 0.0, 0.0]}] * 2}

    w = transfer.seed_windows([rec(1, 10.0), rec(2, 30.0), {**rec(3, 10.0), "case": "x"}],
                              "0.3 from 0.2", lambda g: g.kp / 10.0, f_star=1.0)
    assert w == {1: 1, 2: 3}  # Kp 30 costs 3 x f*: never within 10 % (horizon + 1)
    with pytest.raises(ValueError, match="seed 1 twice"):
        transfer.seed_windows([rec(1, 10.0), rec(1, 10.0)], "0.3 from 0.2",
                              lambda g: 1.0, f_star=1.0)
