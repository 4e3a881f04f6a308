"""The relay autotune: its math on known traces, its controller, and `initial = "relay"` in
the daemon on the simulated printer (virtual time)."""

from __future__ import annotations

import asyncio
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from structlog.testing import capture_logs

from fcpd.cli import main
from fcpd.config import BoundsConfig, ConfigError, FcpdConfig, parse_config
from fcpd.daemon import Daemon, DaemonResult, Hal, WindowEvent
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.hal.types import ForceSample
from fcpd.loop.gains import Gains
from fcpd.loop.relay import RelayController
from fcpd.tuner.bo import PriorTrial, Tuner
from fcpd.tuner.relay import CycleCounter, relay_estimate, rule_gains
from fcpd.tuner.tracemodel import WindowTrace

WIDE = BoundsConfig(kp=(0.0, 1000.0), ki=(0.0, 1000.0), kd=(0.0, 1000.0))
MANUAL = Gains(50.0, 50.0, 0.0, 0.0)


# -- the shared math --------------------------------------------------------------------
def test_square_wave_gives_the_hand_computed_ziegler_nichols_gains() -> None:
    # 0.3 N ± 0.1 N, 20 samples high then 20 low at 1 kHz: Pu = 40 ms, a = 0.1 N.
    trace = ([0.4] * 20 + [0.2] * 20) * 6
    est = relay_estimate(trace, 1e-3, 0.3, relay_amp_mm3_s=2.0, hyst_n=0.015)
    assert est is not None
    assert est.cycles_n == 4  # five low-to-high switches, four whole cycles between them
    assert est.period_s == pytest.approx(0.040)
    assert est.amplitude_n == pytest.approx(0.1)
    # Ku = 4·2 / (π·sqrt(0.1² − 0.015²)) = 8 / (π·0.0988686) = 25.7562
    assert est.ultimate_gain == pytest.approx(25.7562, rel=1e-5)
    g = rule_gains(est.ultimate_gain, est.period_s, "zn", WIDE, derivative_scale=1e-3)
    # Kp = 0.6·Ku = 15.4537; Ki = Kp / (0.5·0.04) = 772.69; Kd = Kp·0.005 s / 1e-3 = 77.27
    assert (g.kp, g.ki, g.kd, g.kdd) == pytest.approx((15.4537, 772.686, 77.2686, 0.0),
                                                      rel=1e-5)
    tl = rule_gains(est.ultimate_gain, est.period_s, "tl", WIDE, derivative_scale=1e-3)
    # Kp = Ku/2.2 = 11.7074; Ki = Kp / (2.2·0.04) = 133.04; Kd = Kp·0.04/6.3 / 1e-3 = 74.33
    assert (tl.kp, tl.ki, tl.kd) == pytest.approx((11.7074, 133.039, 74.3329), rel=1e-5)


def test_sampled_sine_amplitude_and_period_and_clipping_to_the_bounds() -> None:
    # Sampled half a period off its zeros, the peaks seen are A·cos(π/40), not A.
    amp_n, n = 0.05, 40
    trace = [0.3 + amp_n * math.sin(2 * math.pi * (k + 0.5) / n) for k in range(10 * n)]
    est = relay_estimate(trace, 1e-3, 0.3, relay_amp_mm3_s=1.0, hyst_n=0.0)
    assert est is not None and est.cycles_n == 8  # up-crossings at samples 40, 80 ... 360
    assert est.period_s == pytest.approx(0.040)
    assert est.amplitude_n == pytest.approx(amp_n * math.cos(math.pi / n))
    g = rule_gains(est.ultimate_gain, est.period_s, "zn", BoundsConfig(), 1e-3)
    assert g.ki == 50.0  # 0.6·Ku / 0.02 s is far above the box: clipped to its top
    assert g.kp == pytest.approx(0.6 * 4 / (math.pi * est.amplitude_n))


def test_the_rule_gains_obey_the_integral_rule_and_the_kdd_bounds() -> None:
    # A slow cycle gives a weak integral: ZN's Ki = 0.6 Ku / (0.5 Pu) = 1.416 at Ku 1.18,
    # Pu 1 s, below the default rule's 5 (10 % of Ki's range); the relay deployed such a
    # controller at 0.01 N, which the tuner itself never proposes (a review, 2026-12-21).
    assert rule_gains(1.18, 1.0, "zn", BoundsConfig(), 1e-3).ki == pytest.approx(1.416)
    g = rule_gains(1.18, 1.0, "zn", BoundsConfig(), 1e-3, min_ki_fraction=0.1,
                   integral_time_max_s=2.0)
    assert g.ki == pytest.approx(5.0) and g.kp == pytest.approx(0.708)
    # The Ti limit: Kp 36 needs Ki >= 18, where ZN's 7.2 (Pu 10 s) is below it.
    g = rule_gains(60.0, 10.0, "zn", BoundsConfig(), 1e-3, min_ki_fraction=0.1,
                   integral_time_max_s=2.0)
    assert (g.kp, g.ki) == pytest.approx((36.0, 18.0))
    # Kdd was a hard 0, outside a box whose Kdd starts at 1.
    assert rule_gains(1.18, 1.0, "zn", BoundsConfig(kdd=(1.0, 100.0)), 1e-3).kdd == 1.0


def test_fewer_than_three_cycles_is_no_estimate() -> None:
    counter = CycleCounter(0.3)
    for k, f in enumerate(([0.4] * 20 + [0.2] * 20) * 4):  # three switches: two cycles
        counter.add(k * 1e-3, f)
    assert counter.cycles_n == 2
    assert counter.estimate(1.0, 0.01) is None


# -- the relay controller ---------------------------------------------------------------
def test_relay_switches_with_hysteresis_and_is_clamped_and_slew_limited() -> None:
    cfg = FcpdConfig().with_overrides({"control": {"slew_mm3_s2": 1000.0}})  # 1 per tick
    relay = RelayController(cfg.control, cfg.tuner, 1e-3, 0.3, bias_mm3_s=3.0, u_mm3_s=3.0)
    assert relay.amp == 3.0 and relay.hyst_n == pytest.approx(0.015)
    # Low: push, one slew step a tick up to bias + amplitude; inside the band: no switch.
    outputs = [relay.step(0.3, f) for f in (0.0, 0.0, 0.0, 0.0, 0.31, 0.32, 0.29)]
    assert outputs == pytest.approx([4.0, 5.0, 6.0, 6.0, 6.0, 5.0, 4.0])
    assert relay.step(0.3, 0.29, periods=3) == pytest.approx(1.0)  # 3 periods: 3 steps
    assert relay.step(0.3, 0.29) == pytest.approx(0.0)  # bias - amplitude, not below 0
    # A bias near u_max: the symmetric swing is the room left above it; past it: none.
    high = RelayController(cfg.control, cfg.tuner, 1e-3, 0.3, bias_mm3_s=11.0, u_mm3_s=11.0)
    assert high.amp == pytest.approx(1.0)
    over = RelayController(cfg.control, cfg.tuner, 1e-3, 0.3, bias_mm3_s=13.0, u_mm3_s=12.0)
    assert (over.bias, over.amp) == (12.0, 0.0)
    assert "no relay amplitude" in str(over.result(MANUAL).fallback)
    half = cfg.tuner.model_copy(update={"relay": cfg.tuner.relay.model_copy(
        update={"amplitude_fraction": 0.5})})
    assert RelayController(cfg.control, half, 1e-3, 0.3, 3.0, 3.0).amp == 1.5


def test_the_hysteresis_band_is_never_below_the_sensor_noise_floor() -> None:
    # At 0.03 N the 5 % band was 1.5 mN, under the 3 mN noise: the relay chattered, and
    # noise counted 611 "cycles" of 13 ms.
    cfg = FcpdConfig()
    low = RelayController(cfg.control, cfg.tuner, 1e-3, 0.03, bias_mm3_s=0.5, u_mm3_s=0.5)
    assert low.hyst_n == pytest.approx(0.005)
    at_01 = RelayController(cfg.control, cfg.tuner, 1e-3, 0.1, bias_mm3_s=1.0, u_mm3_s=1.0)
    assert at_01.hyst_n == pytest.approx(0.005)  # the fraction's, unchanged from 0.1 N up


# -- in the daemon ----------------------------------------------------------------------
def relay_cfg(reference_n: float = 0.3, **tuner: object) -> FcpdConfig:
    return FcpdConfig().with_overrides({"control": {"reference_n": reference_n},
                                        "tuner": {"initial": "relay", **tuner}})


def run_daemon(cfg: FcpdConfig, windows: int,
               prior: list[PriorTrial] | None = None) -> tuple[Daemon, DaemonResult, float,
                                                               list[Gains]]:
    """Run on the simulated printer; also return the relay window's peak force and the
    gains told to the tuner."""

    async def go() -> tuple[Daemon, DaemonResult, float, list[Gains]]:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=True, max_windows=windows, seed=1,
                        prior=prior or [])
        peak = [0.0]
        told: list[Gains] = []
        tick = daemon.loop.on_sample

        def on_sample(sample: ForceSample) -> bool:
            if daemon.loop.relay_running:
                peak[0] = max(peak[0], sample.force_n)
            return tick(sample)

        daemon.loop.on_sample = on_sample  # type: ignore[method-assign]
        tuner = daemon.tuner
        if tuner is not None:
            tell, tell_aborted = tuner.tell, tuner.tell_aborted

            def spy_tell(gains: Gains, cost: float, trace: WindowTrace | None = None) -> None:
                told.append(gains)
                tell(gains, cost, trace)

            def spy_aborted(gains: Gains, rmse_so_far_n: float | None = None) -> float:
                told.append(gains)
                return tell_aborted(gains, rmse_so_far_n)

            tuner.tell = spy_tell  # type: ignore[method-assign]
            tuner.tell_aborted = spy_aborted  # type: ignore[method-assign]
        result = await daemon.run()
        return daemon, result, peak[0], told

    return asyncio.run(go())


def in_bounds(g: Gains, b: BoundsConfig) -> bool:
    return all(getattr(b, n)[0] <= getattr(g, n) <= getattr(b, n)[1]
               for n in ("kp", "ki", "kd", "kdd"))


def test_relay_window_seeds_window_two_and_the_cold_design_follows() -> None:
    cfg = relay_cfg(0.3)
    daemon, result, _, told = run_daemon(cfg, 3)
    relay, seed, third = result.records
    assert relay.relay and relay.status == "ok" and relay.gains == Gains(0, 0, 0, 0)
    assert not relay.told_to_tuner and not relay.scored
    info = relay.extra["relay"]
    assert info["fallback"] is None and info["cycles_n"] >= 3
    res = daemon.loop.relay_result
    assert res is not None and res.estimate is not None
    assert in_bounds(res.gains, cfg.tuner.bounds) and res.gains.kdd == 0.0
    # The shared math applied to what the loop measured gives the deployed gains.
    assert res.gains == rule_gains(res.estimate.ultimate_gain, res.estimate.period_s, "zn",
                                   cfg.tuner.bounds, cfg.control.derivative_scale,
                                   min_ki_fraction=cfg.tuner.min_ki_fraction,
                                   integral_time_max_s=cfg.tuner.integral_time_max_s)
    # (The tuner hands gains out rounded to 1e-6.)
    assert seed.gains.as_tuple() == pytest.approx(res.gains.as_tuple(), abs=1e-6)
    assert not seed.relay and seed.scored
    # Only the PID windows were told, the seed first; window 3 is the design's second point.
    assert told == [seed.gains, third.gains]
    cold = Tuner(cfg.tuner, 1, reference_n=0.3)
    cold.tell(cold.ask(), 1.0)
    assert third.gains == cold.ask()
    assert daemon.tuner is not None and daemon.tuner.n_observations == 2
    # The seed beats the paper's manual controller at 0.3 N by far (measured 0.047 N vs
    # 0.213 N on seed 1).
    _, manual, _, _ = run_daemon(cfg.with_overrides({"tuner": {"initial": "manual"}}), 1)
    assert manual.records[0].gains == MANUAL
    assert result.best is not None
    assert result.best.observed_cost < 0.5 * manual.records[0].rmse_n


def test_a_box_whose_kdd_starts_above_zero_deploys_the_relay_gains() -> None:
    # The relay's Kdd = 0 lay outside [1, 100]: the tuner refused it, window 2 ran the
    # warm-up gains, and the summary still reported the relay's gains as deployed.
    cfg = relay_cfg(0.3, bounds={"kdd": [1.0, 100.0]},
                    relay={"warmup_gains": {"kp": 5.0, "ki": 10.0, "kdd": 1.0}})
    daemon, result, _, told = run_daemon(cfg, 2)
    res = daemon.loop.relay_result
    assert res is not None and res.fallback is None and res.gains.kdd == 1.0
    seed = result.records[1]
    assert seed.gains.as_tuple() == pytest.approx(res.gains.as_tuple(), abs=1e-6)
    assert told == [seed.gains] and daemon.tuner_failures == 0


@pytest.mark.parametrize("reference_n", [0.1, 0.4])
def test_relay_force_peak_stays_under_the_soft_limit(reference_n: float) -> None:
    cfg = relay_cfg(reference_n)
    _, result, peak_n, _ = run_daemon(cfg, 2)
    assert result.records[0].relay and result.records[0].status == "ok"
    # Measured on seed 1: 1.68 x F_r at 0.1 N, 1.96 x at 0.4 N (2026-12-20, the warm-up
    # gains); the soft limit is 3.5 x.
    assert reference_n < peak_n < cfg.guard.soft_limit_factor * reference_n
    assert result.stats.aborted_windows_n == 0


SHORT = {"duration_s": 1.0, "settle_s": 0.2, "warmup_s": 2.0}
# With initial = "relay" no manual gains are assumed: the warm-up and the fallback
# run these (RelayConfig.warmup_gains).
WARMUP = Gains(5.0, 10.0, 0.0, 0.0)


def test_too_few_cycles_fall_back_to_the_warm_up_gains_and_say_so() -> None:
    cfg = relay_cfg(0.3, relay={"skip_s": 0.95}).with_overrides({"window": SHORT})
    with capture_logs() as logs:
        daemon, result, _, told = run_daemon(cfg, 2)
    assert daemon.loop.relay_result is not None
    assert "relay cycle(s)" in str(daemon.loop.relay_result.fallback)
    assert any("falling back to the warm-up gains" in e["event"] for e in logs)
    assert result.records[0].relay and result.records[1].gains == WARMUP
    assert told == [WARMUP]


def test_a_soft_abort_during_the_relay_falls_back_and_is_not_told() -> None:
    cfg = relay_cfg(0.3, relay={"skip_s": 0.3}).with_overrides(
        {"guard": {"soft_limit_factor": 1.3}, "window": SHORT})
    _, result, _, told = run_daemon(cfg, 2)
    relay = result.records[0]
    assert relay.relay and relay.status == "aborted"
    assert relay.extra["abort_reason"] == "soft_force_limit"
    assert relay.extra["relay"]["fallback"] == "relay aborted: soft_force_limit"
    assert result.records[1].gains == WARMUP
    assert Gains(0, 0, 0, 0) not in told and told[:1] == [WARMUP]


def test_without_the_tuner_the_relay_gains_stay() -> None:
    cfg = relay_cfg(0.3, enabled=False, relay={"skip_s": 0.3}).with_overrides(
        {"window": SHORT})
    daemon, result, _, _ = run_daemon(cfg, 3)
    res = daemon.loop.relay_result
    assert res is not None and res.fallback is None
    assert [r.gains for r in result.records[1:]] == [res.gains, res.gains]
    assert result.best is not None and result.best.gains == res.gains


def test_a_transfer_prior_replaces_the_relay() -> None:
    cfg = relay_cfg(0.3, relay={"skip_s": 0.3}).with_overrides({"window": SHORT})
    prior = [PriorTrial(Gains(20.0, 30.0, 40.0, 10.0), 0.3, 0.1),
             PriorTrial(Gains(40.0, 10.0, 10.0, 50.0), 0.2, 0.4)]
    _, result, _, _ = run_daemon(cfg, 1, prior)
    assert not result.records[0].relay and result.records[0].scored


def test_seed_first_replaces_the_first_design_point_only_before_a_tell() -> None:
    cfg = relay_cfg(0.3)
    tuner = Tuner(cfg.tuner, 3, reference_n=0.3)
    plain = Tuner(cfg.tuner.model_copy(update={"initial": "manual"}), 3, reference_n=0.3)
    seed = Gains(12.0, 40.0, 50.0, 0.0)
    tuner.seed_first(seed)
    assert tuner.ask() == seed and plain.ask() == MANUAL
    tuner.tell(seed, 0.05)
    plain.tell(MANUAL, 0.2)
    assert tuner.ask() == plain.ask()  # the same Latin hypercube after it
    with pytest.raises(RuntimeError, match="already been told"):
        tuner.seed_first(seed)


# -- configuration and recording --------------------------------------------------------
@pytest.mark.parametrize(("body", "expected"), [
    ("[tuner.relay]\namplitude_fraction = 0", "[tuner.relay] amplitude_fraction:"),
    ("[tuner.relay]\nhysteresis_fraction = 0.9", "[tuner.relay] hysteresis_fraction:"),
    ('[tuner.relay]\nrule = "cohen-coon"', "[tuner.relay] rule: Input should be 'zn' or"),
    ("[tuner.relay]\nskip = 1", "[tuner.relay] skip: unknown key"),
    ('[tuner]\ninitial = "relay"\n[tuner.relay]\nskip_s = 12',
     "[tuner.relay] skip_s: must be shorter than [window] duration_s (10.0)"),
    ('[tuner]\ninitial = "relays"', "[tuner] initial: Input should be 'auto', 'manual', 'random'"),
])
def test_bad_relay_settings_are_named(body: str, expected: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(body, "relay.toml")
    assert expected in str(info.value)


def test_simulate_keeps_the_relay_window_in_the_run_folder_not_the_store(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    conf = tmp_path / "relay.toml"
    store = tmp_path / "trials.sqlite"
    conf.write_text(f'[tuner]\ninitial = "relay"\n[window]\nduration_s = 2.0\n'
                    f'settle_s = 0.2\n[tuner.relay]\nskip_s = 0.5\n[store]\npath = "{store}"\n')
    assert main(["--simulate", "--json", "--config", str(conf), "--windows", "3",
                 "--out", str(tmp_path), "--no-report"]) == 0
    summary = json.loads(capsys.readouterr().out)
    lines = (Path(summary["run_dir"]) / "windows.jsonl").read_text().splitlines()
    windows = [json.loads(line) for line in lines]
    assert [w["relay"] for w in windows] == [True, False, False]
    assert windows[1]["gains"] == pytest.approx(windows[0]["extra"]["relay"]["gains"], abs=1e-6)
    assert summary["windows"] == 2 and summary["initial_gains"] == windows[1]["gains"]
    from fcpd.tuner.store import SqliteTrialStore

    trials = SqliteTrialStore(store).trials()
    assert [t.window_index for t in trials] == [2, 3]


def test_status_shows_the_relay_window() -> None:
    cfg = relay_cfg(0.3, relay={"skip_s": 0.3}).with_overrides({"window": SHORT})
    seen: list[tuple[bool, bool]] = []

    async def go() -> None:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)

        async def on_window(ev: WindowEvent) -> None:
            w = daemon.snapshot()["window"]
            seen.append((w["last"]["relay"], w["relay_running"]))

        daemon = Daemon(cfg, hal, virtual_time=True, max_windows=2, seed=1,
                        on_window=on_window)
        await daemon.run()

    asyncio.run(go())
    assert seen == [(True, False), (False, False)]


def test_noise_inside_the_hysteresis_band_counts_no_cycle() -> None:
    # Without the band, noise crossing F_r back and forth near each zero crossing was
    # counted as cycles: the period came out short, the amplitude small and Ku high (on
    # the soft plant at 0.1 N, 563 counted crossings for 224 relay switches).
    from fcpd.tuner.relay import CycleCounter

    rng = np.random.default_rng(0)
    period_s, dt = 0.036, 0.001
    t = np.arange(0.0, 2.0, dt)
    force = 0.1 + 0.02 * np.sin(2 * np.pi * t / period_s) + rng.normal(0, 0.003, len(t))
    plain, banded = CycleCounter(0.1), CycleCounter(0.1, hyst_n=0.005)
    for ti, fi in zip(t, force, strict=True):
        plain.add(float(ti), float(fi))
        banded.add(float(ti), float(fi))
    true_cycles = int(2.0 / period_s) - 1
    assert plain.cycles_n > 1.2 * true_cycles  # the noise's extra crossings
    assert abs(banded.cycles_n - true_cycles) <= 2
    est = banded.estimate(1.0, 0.005)
    assert est is not None and est.period_s == pytest.approx(period_s, rel=0.05)


@pytest.mark.parametrize("plant", ["stiff", "soft"])
def test_the_relay_seeds_plants_on_which_the_manual_gains_are_unstable(plant: str) -> None:
    # The warm-up and the fallback used to run manual_gains (Kp = Ki = 50): on the stiff
    # plant the warm-up hit the hard force limit before the relay began. With no manual
    # gains assumed, the relay's gentle warm-up gains run instead.
    from bench.plants import plant_overrides

    cfg = relay_cfg(0.3).with_overrides(plant_overrides(plant))
    daemon, result, peak_n, told = run_daemon(cfg, 2)
    assert not result.faults
    relay = daemon.loop.relay_result
    assert relay is not None and relay.fallback is None
    assert result.records[0].relay and result.records[0].status == "ok"
    # Window 2 runs the relay's gains (as the tuner's first design point: rounded).
    assert result.records[1].gains.as_tuple() == pytest.approx(relay.gains.as_tuple(), abs=1e-5)
    assert told == [result.records[1].gains] and result.records[1].status == "ok"
    assert peak_n < cfg.guard.soft_limit_factor * 0.3
    if plant == "stiff":  # the old warm-up on this plant: a fault in window 1
        old = cfg.with_overrides({"tuner": {"initial": "manual"}})
        _, manual, _, _ = run_daemon(old, 1)
        assert manual.faults or manual.stats.aborted_windows_n


def relay_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                  window: str) -> tuple[dict[str, Any], str]:
    """A one-window relay run's --json summary and its text summary."""
    cfg = tmp_path / "c.toml"
    cfg.write_text('[tuner]\ninitial = "relay"\n[store]\nenabled = false\n'
                   f"[window]\n{window}\n[tuner.relay]\nskip_s = 0.5\n")
    args = ["--simulate", "--config", str(cfg), "--windows", "1", "--no-report",
            "--out", str(tmp_path)]
    assert main([*args, "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert main(args) == 0
    return s, capsys.readouterr().out


def test_the_summary_says_what_the_relay_measured(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    # The relay's window is no PID trial, and the summary used to leave it out altogether
    # ("No window finished; nothing to summarise" after a relay-only run).
    s, out = relay_summary(tmp_path, capsys, "duration_s = 3.0\nsettle_s = 0.2")
    assert s["relay"]["window"] == 1 and s["relay"]["fallback"] is None
    assert s["relay"]["cycles_n"] >= 3 and s["windows"] == 0
    assert "Relay autotune       Ku" in out and "No PID window finished" in out


def test_without_a_feed_level_to_swing_about_the_relay_is_skipped_not_run_empty() -> None:
    # warmup_s = 0 leaves the warm-up's integral at 0: the relay's swing is 0, and it used
    # to hold the feed at 0 for all of window 1 while the head moved.
    cfg = relay_cfg(0.3, relay={"skip_s": 0.3}).with_overrides(
        {"window": {**SHORT, "warmup_s": 0.0}})
    daemon, result, _, told = run_daemon(cfg, 2)
    res = daemon.loop.relay_result
    assert res is not None and "no relay amplitude" in str(res.fallback)
    first = result.records[0]
    assert not first.relay and first.status == "ok" and first.gains == WARMUP
    assert first.feed_mean_mm3_s > 0.5 and told[0] == WARMUP


def test_a_warm_up_too_short_to_reach_f_r_skips_the_relay() -> None:
    # A short warm-up (0.3 s) left a small bias, and the relay held the feed near it,
    # 0.15 mm3/s, for the whole window (force 0.023 N at F_r 0.3 N) before falling back.
    cfg = relay_cfg(0.3).with_overrides({"window": {"warmup_s": 0.3}})
    daemon, result, _, told = run_daemon(cfg, 1)
    res = daemon.loop.relay_result
    assert res is not None and "below 0.5 x F_r" in str(res.fallback)
    first = result.records[0]
    assert not first.relay and first.status == "ok" and first.gains == WARMUP
    assert first.force_mean_n > 0.2 and told[0] == WARMUP


@pytest.mark.parametrize("sim", [{"sensor": {"adc_rate_hz": 80.0}},
                                 {"plant": {"k_ref_n_mm": 40.0}}], ids=["hx711", "stiff2x"])
def test_the_relay_completes_with_a_slow_adc_and_a_stiffer_plant(sim: dict[str, Any]) -> None:
    # A relay whose bias was balanced to the feed level swung further and aborted at the
    # soft limit on an 80 Hz (HX711-class) sensor and on a twice stiffer plant, where the
    # relay about the warm-up's integral completes: the balancing was not kept.
    cfg = relay_cfg(0.3).with_overrides({"sim": sim})
    daemon, result, _peak, _ = run_daemon(cfg, 1)
    res = daemon.loop.relay_result
    assert result.records[0].status == "ok", result.records[0].extra
    assert res is not None and res.estimate is not None and res.fallback is None


def test_a_skipped_relay_is_in_the_summary(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    s, out = relay_summary(tmp_path, capsys,
                           "duration_s = 2.0\nsettle_s = 0.2\nwarmup_s = 0.0")
    assert s["relay"]["status"] == "skipped" and "no relay amplitude" in s["relay"]["fallback"]
    assert s["windows"] == 1
    assert "Relay autotune       gave no controller (no relay amplitude" in out


def test_a_stop_during_the_relay_is_not_reported_as_a_failed_autotune() -> None:
    # A user stop used to be logged as "relay autotune gave no controller" (a warning).
    cfg = relay_cfg(0.3, relay={"skip_s": 0.3}).with_overrides({"window": SHORT})

    async def go() -> tuple[Daemon, DaemonResult]:
        printer = SimulatedPrinter(cfg.sim, cfg.control.rate_hz)
        hal = Hal(printer.sensor, printer.feed, printer.motion, printer.clock)
        daemon = Daemon(cfg, hal, virtual_time=True, max_windows=3, seed=1)
        seen = [0]
        tick = daemon.loop.on_sample

        def on_sample(sample: ForceSample) -> bool:
            if daemon.loop.relay_running:
                seen[0] += 1
                if seen[0] == 200:
                    daemon.request_stop()
            return tick(sample)

        daemon.loop.on_sample = on_sample  # type: ignore[method-assign]
        return daemon, await daemon.run()

    with capture_logs() as logs:
        _, result = asyncio.run(go())
    assert result.records[0].relay and result.records[0].status == "partial"
    events = [e["event"] for e in logs]
    assert any(e.startswith("relay autotune cut short") for e in events)
    assert not any("gave no controller" in e for e in events)
