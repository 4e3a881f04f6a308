"""bench.zero_shot_rules: where f* comes from, and what it says when it cannot."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from bench.zero_shot_rules import main


def _exit_message(argv: list[str], monkeypatch: pytest.MonkeyPatch,
                  capsys: pytest.CaptureFixture[str]) -> str:
    monkeypatch.setattr(sys, "argv", ["zero_shot_rules", *argv])
    with pytest.raises(SystemExit) as exit_info:
        main()
    assert exit_info.value.code == 2
    return capsys.readouterr().err


def test_a_missing_scoring_file_is_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    missing = tmp_path / "peers-scored.json"
    err = _exit_message(["--scored", str(missing)], monkeypatch, capsys)
    assert f"--scored {missing}: no such file" in err


def test_a_case_the_scoring_file_lacks_is_named(tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    scored = tmp_path / "peers-scored.json"
    scored.write_text(json.dumps({"default/0.3": {"f_star": 0.0284}}))
    err = _exit_message(["--scored", str(scored), "--cases", "0.2 from 0.3+0.4"],
                        monkeypatch, capsys)
    assert f"--scored {scored}: no f* for default/0.2" in err
