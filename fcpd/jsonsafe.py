"""Strict JSON for what other programs read: JSON has no NaN or infinity.

Python's ``json.dumps`` writes ``NaN`` and ``Infinity`` by default, which ``jq``,
JavaScript and most JSON parsers refuse; a non-finite number is written as ``null``
instead (the value is unknown or unbounded, and a reader sees that it is missing).
"""

from __future__ import annotations

import json
import math
from typing import Any


def finite(value: Any) -> Any:
    """``value`` with every non-finite float, in dicts, lists and tuples at any depth,
    replaced by None (dict keys as strings, as JSON has them)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value


def dumps(value: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`finite` ``(value)``, refusing any NaN left (``kwargs``
    as json.dumps takes them)."""
    return json.dumps(finite(value), allow_nan=False, **kwargs)
