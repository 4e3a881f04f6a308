"""What other programs read is strict JSON: no NaN or Infinity tokens."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from fcpd import jsonsafe
from fcpd.runfolder import RunFolder


def strict_loads(text: str) -> object:
    def refuse(token: str) -> None:
        raise ValueError(f"not JSON: {token}")

    return json.loads(text, parse_constant=refuse)


def test_non_finite_numbers_become_null_at_any_depth() -> None:
    value = {"a": math.inf, "b": [1.0, math.nan, (np.float64(-math.inf), 2)],
             3: {"c": np.float64(0.5)}}
    out = strict_loads(jsonsafe.dumps(value))
    assert out == {"a": None, "b": [1.0, None, [None, 2]], "3": {"c": 0.5}}


def test_the_run_summary_file_is_strict_json(tmp_path: Path) -> None:
    RunFolder.rewrite_summary(tmp_path, {"predicted_rmse_n": math.inf, "windows": 3})
    text = (tmp_path / "summary.json").read_text(encoding="utf-8")
    assert strict_loads(text) == {"predicted_rmse_n": None, "windows": 3}
    with pytest.raises(ValueError):
        strict_loads(json.dumps({"x": math.inf}))  # the check itself can fail


def test_the_json_log_lines_are_strict_json() -> None:
    import io

    import structlog

    from fcpd.config import LogConfig
    from fcpd.logs import configure_logging

    out = io.StringIO()
    configure_logging(LogConfig(format="json", level="info"), stream=out)
    structlog.get_logger("fcpd.test").info("window", rmse_n=math.nan, cost=math.inf)
    line, = out.getvalue().splitlines()
    event = strict_loads(line)
    assert isinstance(event, dict)
    assert event["rmse_n"] is None and event["cost"] is None and event["event"] == "window"
