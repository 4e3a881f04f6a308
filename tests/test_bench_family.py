"""bench.plants' random family and bench.family's tables."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from bench import family, peers
from bench.benchmarks_md import ROOT
from bench.plants import FAMILY_DRIFT_N, FAMILY_RANGES, family_plant, plant_config


def test_family_plants_are_fixed_by_their_number_and_inside_their_ranges() -> None:
    assert family_plant(3) == family_plant(3)
    assert family_plant(3) != family_plant(4)
    for k in range(1, 30):
        sim = family_plant(k)["sim"]
        for section, key, low, high in FAMILY_RANGES:
            # 4 significant digits: the bounds hold to that rounding.
            assert low * (1 - 1e-3) <= sim[section][key] <= high * (1 + 1e-3), (k, key)
        assert FAMILY_DRIFT_N[0] <= sim["sensor"]["drift_per_10s_n"] <= FAMILY_DRIFT_N[1]


def test_a_family_plant_config_carries_its_draws() -> None:
    cfg = plant_config("family-2", 0.25)
    sim = family_plant(2)["sim"]
    assert cfg.control.reference_n == 0.25
    assert math.isclose(cfg.sim.plant.k_ref_n_mm, sim["plant"]["k_ref_n_mm"])
    assert math.isclose(cfg.sim.actuator.delay_s, sim["actuator"]["delay_s"])
    assert math.isclose(cfg.sim.sensor.drift_per_10s_n, sim["sensor"]["drift_per_10s_n"])


@pytest.mark.parametrize("name", ["family-0", "family-x", "family-", "nosuch"])
def test_an_unknown_plant_is_named_in_the_error(name: str) -> None:
    with pytest.raises(ValueError, match=f"unknown plant '{name}'.*family-N"):
        plant_config(name, 0.3)


def _run(method: str, seed: int, w10: int, regret60: float) -> dict[str, Any]:
    return {"method": method, "seed": seed, "w10": w10, "w5": w10 + 1, "regret20": 0.2,
            "regret60": regret60, "unstable": 0.0, "curve": [0.0] * 10, "wall_s": 0.1}


def _scored() -> dict[str, Any]:
    # fcpd settles sooner than random on family-1, later on family-2, the same on family-3.
    w = {1: (3, 8), 2: (9, 5), 3: (4, 4)}
    return {f"family-{k}/0.3": {"plant": f"family-{k}", "reference_n": 0.3, "f_star": 0.03,
                                "g_star": [20.0, 10.0, 5.0, 0.0], "manual": 0.2,
                                "runs": [_run("fcpd", 1, a, 0.01), _run("random", 1, b, 0.1)]}
            for k, (a, b) in w.items()}


def test_summary_pairs_fcpd_with_each_peer_plant_by_plant() -> None:
    lines = family.summary(_scored()).splitlines()
    fcpd = next(line for line in lines if line.startswith("| fcpd |"))
    rnd = next(line for line in lines if line.startswith("| random |"))
    assert "| 3 | 4 |" in fcpd  # three prints, median 4 windows
    assert rnd.rstrip().endswith("| 1 / 1 |")


def test_per_plant_lists_every_plant_in_number_order() -> None:
    text = family.per_plant(_scored())
    rows = [line for line in text.splitlines() if line.startswith("| family-")]
    assert [r.split(" | ")[0] for r in rows] == ["| family-1", "| family-2", "| family-3"]
    assert rows[1].rstrip().endswith("| 9 | 5 |")


def test_a_plant_at_two_references_counts_both_prints() -> None:
    # The summary keyed prints by (plant, seed): one reference's runs hid the other's.
    scored = _scored()
    other = dict(scored["family-1/0.3"], reference_n=0.2,
                 runs=[_run("fcpd", 1, 7, 0.02), _run("random", 1, 2, 0.1)])
    scored["family-1/0.2"] = other
    lines = family.summary(scored).splitlines()
    fcpd = next(line for line in lines if line.startswith("| fcpd |"))
    rnd = next(line for line in lines if line.startswith("| random |"))
    assert fcpd.startswith("| fcpd | 4 |")
    assert rnd.rstrip().endswith("| 1 / 2 |")
    rows = [line.split(" | ")[0] for line in family.per_plant(scored).splitlines()
            if line.startswith("| family-")]
    assert rows[:2] == ["| family-1 at 0.2 N", "| family-1 at 0.3 N"]


def test_tuner_overrides_reach_every_run_and_are_recorded(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from bench import methods, peers

    seen: list[float] = []

    def fake_run(method: object, cfg: Any, seed: int, windows: int) -> list[dict[str, Any]]:
        seen.append(cfg.tuner.judge_gain_margin)
        return [{"gains": [1.0, 1.0, 1.0, 1.0], "rmse_n": 0.03, "max_abs_error_n": 0.1,
                 "incumbent": [1.0, 1.0, 1.0, 1.0]}] * windows

    monkeypatch.setattr(peers, "self_check", lambda cfg: None)
    monkeypatch.setattr(methods, "make", lambda name, cfg, seed: object())
    monkeypatch.setattr(methods, "run", fake_run)
    out = tmp_path / "runs.jsonl"
    peers.run_all(out, "family-1", [0.3], [1, 2], ["fcpd"], 2, {"judge_gain_margin": 0.1})
    assert seen == [0.1, 0.1]
    recs = peers.load(out)
    assert [r["tuner_overrides"] for r in recs] == [{"judge_gain_margin": 0.1}] * 2
    # The same variant resumes (nothing left to run); another is refused, with the file
    # left as it was.
    peers.run_all(out, "family-1", [0.3], [1, 2], ["fcpd"], 2, {"judge_gain_margin": 0.1})
    assert len(seen) == 2
    before = out.read_text()
    with pytest.raises(SystemExit, match="other tuner overrides"):
        peers.run_all(out, "family-1", [0.3], [3], ["fcpd"], 2, {})
    assert out.read_text() == before


@pytest.mark.parametrize(("pairs", "match"), [
    (["judge_gain_margin"], "KEY=JSON"),
    (["judge_gain_margin=abc"], "not JSON"),
    (["no_such_key=1"], "no_such_key"),
    (["judge_gain_margin=0.9"], "judge_gain_margin"),
])
def test_a_bad_set_pair_is_refused_before_any_run(pairs: list[str], match: str) -> None:
    from bench import peers
    from fcpd.config import ConfigError

    with pytest.raises((ValueError, ConfigError), match=match):
        peers.checked_overrides(pairs)


def test_benchmarks_md_names_a_runs_file_inside_the_repo_relatively_and_others_as_given(
        tmp_path: Path) -> None:
    # bench.peers --report used to fail on a runs file kept outside the repository.
    inside = ROOT / "bench" / "results" / "runs.jsonl"
    assert peers.shown_path(inside) == Path("bench/results/runs.jsonl")
    outside = tmp_path / "runs.jsonl"
    assert peers.shown_path(outside) == outside
