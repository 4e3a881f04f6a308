"""Prometheus metrics built from a daemon snapshot at scrape time.

Nothing here runs on the control path: the control loop keeps its own counters
(:class:`fcpd.loop.control.LoopStats`, the guard's), and a scrape turns one
``Daemon.snapshot()`` into metric families. Values the snapshot does not have yet (no best
controller, no window finished, NaN) are left out rather than exported as 0 or NaN, so a
dashboard shows a gap, not a false reading.

Per-link metrics are generic: every boolean or finite number found in
``snapshot["links"][name]`` becomes a gauge ``fcpd_link_<key>{link="<name>"}`` (the key
with any character outside ``[A-Za-z0-9_]`` replaced by ``_``; booleans as 0/1). So
``up`` is ``fcpd_link_up`` and a driver's ``reconnects_n`` is ``fcpd_link_reconnects_n``.
They are gauges because a link's fields mix running counts with levels
(``bad_frames_in_row``); a driver adding a counter needs no change here.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any

from prometheus_client import CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from fcpd.loop.guard import AbortReason, FaultKind, GuardState

# The content type of the text exposition format generate_latest writes.
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"

GAIN_NAMES = ("kp", "ki", "kd", "kdd")

_BAD_NAME_CHARS = re.compile(r"[^A-Za-z0-9_]")


def _num(value: Any) -> float | None:
    """A finite float, or None for anything else (None, NaN, strings, nested data)."""
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, int | float) and math.isfinite(value):
        return float(value)
    return None


def _get(data: Mapping[str, Any] | None, *path: str) -> Any:
    """``data[a][b]...``, or None where a level is missing or not a mapping."""
    value: Any = data
    for key in path:
        if not isinstance(value, Mapping):
            return None
        value = value.get(key)
    return value


def _gauge(name: str, doc: str, value: Any) -> GaugeMetricFamily | None:
    num = _num(value)
    return None if num is None else GaugeMetricFamily(name, doc, value=num)


def _counter(name: str, doc: str, value: Any) -> CounterMetricFamily | None:
    num = _num(value)
    return None if num is None else CounterMetricFamily(name, doc, value=num)


def _labelled_counter(
    name: str, doc: str, label: str, known: Iterable[str], counts: Any
) -> CounterMetricFamily:
    """A counter per label value: every known value (0 until it happens, so the series
    exists from the first scrape and ``increase()`` sees the first event) plus any the
    snapshot has that this module does not know."""
    family = CounterMetricFamily(name, doc, labels=[label])
    found = counts if isinstance(counts, Mapping) else {}
    for key in [*known, *(k for k in found if k not in known)]:
        num = _num(found.get(key, 0))
        if num is not None:
            family.add_metric([str(key)], num)
    return family


def _gains(name: str, doc: str, gains: Any) -> GaugeMetricFamily | None:
    if not isinstance(gains, Mapping):
        return None
    family = GaugeMetricFamily(name, doc, labels=["gain"])
    for key in GAIN_NAMES:
        num = _num(gains.get(key))
        if num is not None:
            family.add_metric([key], num)
    return family


def _link_families(links: Any) -> list[GaugeMetricFamily]:
    """The generic per-link gauges (see the module docstring for the rule)."""
    families: dict[str, GaugeMetricFamily] = {}
    if not isinstance(links, Mapping):
        return []
    for link, info in links.items():
        if not isinstance(info, Mapping):
            continue
        seen: set[str] = set()
        for key, value in info.items():
            num = _num(value)
            name = "fcpd_link_" + _BAD_NAME_CHARS.sub("_", str(key))
            if num is None or name in seen:  # two keys that sanitise alike: the first wins
                continue
            seen.add(name)
            if name not in families:
                doc = ("1 if the link is up, else 0" if key == "up"
                       else f"the link's {key!r} field (from the driver's status)")
                families[name] = GaugeMetricFamily(name, doc, labels=["link"])
            families[name].add_metric([str(link)], num)
    return list(families.values())


def snapshot_families(snap: Mapping[str, Any]) -> list[Metric]:
    """All metric families of one snapshot, shaped like ``Daemon.snapshot()``."""
    state = str(snap.get("state"))
    states = GaugeMetricFamily("fcpd_state", "1 for the guard's current state, 0 for others",
                               labels=["state"])
    known = [str(s) for s in GuardState]
    for name in [*known, *([] if state in known else [state])]:
        states.add_metric([name], 1.0 if name == state else 0.0)
    window = snap.get("window")
    loop = snap.get("loop")
    force = snap.get("force")
    tuner = snap.get("tuner")
    candidates: list[Metric | None] = [
        states,
        GaugeMetricFamily("fcpd_fault_active", "1 while a fault is latched (extruder stopped)",
                          value=0.0 if snap.get("fault") is None else 1.0),
        _labelled_counter("fcpd_faults", "faults latched, by kind", "kind",
                          [str(k) for k in FaultKind], snap.get("faults_total")),
        _labelled_counter("fcpd_window_aborts", "windows aborted by a soft limit, by reason",
                          "reason", [str(r) for r in AbortReason], snap.get("aborts_total")),
        _counter("fcpd_windows_completed", "tuning windows completed",
                 _get(window, "completed")),
        _counter("fcpd_windows_aborted", "tuning windows aborted", _get(window, "aborted")),
        _counter("fcpd_windows_retried",
                 "tuning windows the guard ended before their gains acted, run again",
                 _get(window, "retried")),
        _gauge("fcpd_window_current", "the number of the window in progress",
               _get(window, "current")),
        _gauge("fcpd_last_window_rmse_newtons",
               "force RMSE of the last complete window, its cost (aborted windows left out)",
               _get(window, "last_scored", "rmse_n")),
        _gauge("fcpd_last_window_force_max_newtons", "peak force of the last finished window",
               _get(window, "last", "force_max_n")),
        _counter("fcpd_loop_ticks", "control loop ticks", _get(loop, "ticks")),
        _counter("fcpd_loop_missed_cycles", "control periods missed (late ticks)",
                 _get(loop, "missed_cycles")),
        _gauge("fcpd_loop_rate_hertz", "the control loop's nominal rate",
               _get(loop, "rate_hz")),
        _gauge("fcpd_loop_period_mean_seconds", "mean control period",
               _get(loop, "period_mean_s")),
        _gauge("fcpd_loop_jitter_max_seconds",
               "largest control period jitter in the last minute",
               _get(loop, "jitter_max_s")),
        _gauge("fcpd_force_newtons", "the last force sample", _get(force, "last_n")),
        _gauge("fcpd_reference_force_newtons", "the reference force F_r",
               snap.get("reference_n")),
        _gauge("fcpd_feed_mm3_per_second", "the last feed command",
               _get(force, "feed_mm3_s")),
        _gauge("fcpd_oscillation_rms_newtons", "the oscillation detector's running RMS",
               _get(force, "oscillation_rms_n")),
        _gains("fcpd_gain", "the gains the loop runs now", snap.get("gains")),
        _gains("fcpd_best_gain", "the best controller so far", _get(snap, "best", "gains")),
        _gauge("fcpd_best_rmse_newtons", "observed force RMSE of the best controller so far",
               _get(snap, "best", "rmse_n")),
        _gauge("fcpd_tuner_consecutive_failures",
               "tuner failures in a row (the print goes on untuned after a few)",
               _get(tuner, "failures")),
        _gauge("fcpd_tuner_observations", "windows the tuner has been told",
               _get(tuner, "observations")),
        *_link_families(snap.get("links")),
    ]
    return [m for m in candidates if m is not None]


class SnapshotCollector(Collector):
    """A prometheus_client collector that takes one snapshot per scrape."""

    def __init__(self, snapshot: Callable[[], Mapping[str, Any]]) -> None:
        self._snapshot = snapshot

    def collect(self) -> Iterator[Metric]:
        yield from snapshot_families(self._snapshot())


def metrics_registry(snapshot: Callable[[], Mapping[str, Any]]) -> CollectorRegistry:
    """A private registry (no process or platform collectors, nothing global)."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(SnapshotCollector(snapshot))
    return registry


def render_metrics(registry: CollectorRegistry) -> bytes:
    """The text exposition of one scrape."""
    return generate_latest(registry)
