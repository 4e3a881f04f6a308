"""bench.peers --report --f-star-from: a few methods scored against the full table's f*."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from bench import peers
from fcpd.config import load_default_config
from fcpd.loop.gains import Gains


class _FakeTrueCost:
    """True cost = Kp / 10 N (the plant is not simulated)."""

    def __init__(self, _cfg: Any, _ref: float) -> None:
        self.cfg = load_default_config()
        self.cache: dict[tuple[float, ...], float] = {}
        self.evaluations = 0

    def __call__(self, g: Gains) -> float:
        self.evaluations += 1
        self.cache[g.as_tuple()] = g.kp / 10.0
        return g.kp / 10.0


def _record(kps: list[float], method: str = "fcpd") -> dict[str, Any]:
    return {"plant": "default", "reference_n": 0.3, "seed": 1, "method": method,
            "wall_s": 1.0,
            "windows": [{"gains": [k, 10.0, 0.0, 0.0], "incumbent": [k, 10.0, 0.0, 0.0],
                         "rmse_n": 0.01} for k in kps]}


@pytest.fixture
def fake_true_cost(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(peers, "TrueCost", _FakeTrueCost)


@pytest.mark.usefixtures("fake_true_cost")
def test_runs_are_scored_against_the_given_f_star_not_their_own(
        capsys: pytest.CaptureFixture[str]) -> None:
    # Incumbents cost 3, 2 then 1.05 N; with f* = 1 N given, the last one is 5 % above it
    # (estimated from these runs alone, f* would be their own best, 1.05 N).
    scored = peers.score([_record([30, 20, 10.5])], f_stars={"default/0.3": 1.0})
    case = scored["default/0.3"]
    assert case["f_star"] == 1.0 and case["g_star"] is None
    run = case["runs"][0]
    assert run["regret60"] == pytest.approx(0.05)
    assert run["w10"] == 3
    assert "| default | 0.3 | 1.0000 | given |" in peers.table(scored)
    assert "below the given f*" not in capsys.readouterr().out


@pytest.mark.usefixtures("fake_true_cost")
def test_an_incumbent_cheaper_than_the_given_f_star_is_reported(
        capsys: pytest.CaptureFixture[str]) -> None:
    scored = peers.score([_record([30, 9])], f_stars={"default/0.3": 1.0})
    assert scored["default/0.3"]["runs"][0]["regret60"] == pytest.approx(-0.1)
    assert "costs 0.9000 N at default 0.3 N, below the given f* 1.0000 N" in (
        capsys.readouterr().out)


def test_a_case_missing_from_the_f_star_file_is_named() -> None:
    with pytest.raises(SystemExit, match=r"no f\* for default/0.3 .*default/0.2"):
        peers.score([_record([30])], f_stars={"default/0.2": 1.0})


def test_the_f_star_file_is_never_overwritten_by_the_scores(tmp_path: Path) -> None:
    f_file = tmp_path / "peers-scored.json"
    f_file.write_text(json.dumps({"default/0.3": {"f_star": 1.0}}))
    before = f_file.read_bytes()
    runs = tmp_path / "runs.jsonl"
    runs.write_text(json.dumps(_record([30])) + "\n")
    with pytest.raises(SystemExit, match="would be overwritten"):
        peers.report(runs, write=False, f_star_from=f_file)
    assert f_file.read_bytes() == before
    with pytest.raises(SystemExit, match=r"missing\.json: no such file"):
        peers.report(runs, write=False, f_star_from=tmp_path / "missing.json")


@pytest.mark.parametrize("text", ["not json", '{"default/0.3": 1.0}', '{"default/0.3": {}}',
                                  '[1, 2]'])
def test_a_malformed_f_star_file_is_named(tmp_path: Path, text: str) -> None:
    f_file = tmp_path / "f.json"
    f_file.write_text(text)
    runs_dir = tmp_path / "runs"
    runs_dir.mkdir()
    runs = runs_dir / "runs.jsonl"
    runs.write_text(json.dumps(_record([30])) + "\n")
    with pytest.raises(SystemExit, match=r"f\.json: not a scoring file"):
        peers.report(runs, write=False, f_star_from=f_file)
    assert not (runs_dir / "peers-scored.json").exists()


def test_f_star_from_without_report_is_a_usage_error(monkeypatch: pytest.MonkeyPatch,
                                                     tmp_path: Path) -> None:
    monkeypatch.setattr("sys.argv", ["bench.peers", "--f-star-from", str(tmp_path / "f.json")])
    with pytest.raises(SystemExit) as exc:
        peers.main()
    assert exc.value.code == 2


def test_a_median_between_a_count_and_never_is_never_and_a_half_stays() -> None:
    # 20 of 40 runs settled at window 40 and 20 never (61): np.median said 50.5, a
    # number no run had; and a median of 12.5 showed as "12", meeting a "<= 12" target.
    from bench.scoring import median_windows, p90, windows_cell

    assert median_windows([40] * 20 + [61] * 20, 60) == 61
    assert windows_cell(median_windows([40] * 20 + [61] * 20, 60), 60) == ">60"
    assert median_windows([40] * 21 + [61] * 19, 60) == 40
    assert windows_cell(median_windows([12, 13], 60), 60) == "12.5"
    assert windows_cell(13.0, 60) == "13"
    # The P90 is the conservative observed value: the 37th of 40 (nearest rank: 36th).
    assert p90(list(range(1, 41))) == 37
    assert p90(list(range(1, 21))) == 19


@pytest.mark.usefixtures("fake_true_cost")
def test_the_same_run_twice_is_refused_not_scored_with_the_other_s_curve() -> None:
    with pytest.raises(SystemExit, match=r"fcpd seed 1 at default 0\.3 N is in the runs twice"):
        peers.score([_record([30, 20]), _record([10, 10])], f_stars={"default/0.3": 1.0})
