"""The simulated printer checked against its own physics."""

from __future__ import annotations

import numpy as np
import pytest

from fcpd.config import ActuatorConfig, MotionConfig, PlantConfig, SensorConfig, SimConfig
from fcpd.hal.sim.motion import TowerMotion, side_duration_s
from fcpd.hal.sim.plant import ExtruderPlant
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.hal.sim.sensor import SensorModel

PERIOD_S = 1e-3
NO_RIPPLE = ActuatorConfig(ripple_tooth_frac=0.0, ripple_ecc_frac=0.0)


class ConstantSpeed:
    def __init__(self, v_mm_s: float) -> None:
        self.v = v_mm_s

    def speed_at(self, t_s: float) -> float:
        return self.v


def run_constant_feed(plant: ExtruderPlant, q: float, seconds: float) -> list[float]:
    return [plant.step(q) for _ in range(round(seconds / PERIOD_S))]


@pytest.mark.parametrize("speed_mm_s", [20.0, 100.0])
@pytest.mark.parametrize("q_mm3_s", [1.0, 2.5, 5.0])
def test_steady_state_equals_static_map(speed_mm_s: float, q_mm3_s: float) -> None:
    plant = ExtruderPlant(PlantConfig(), NO_RIPPLE, ConstantSpeed(speed_mm_s), PERIOD_S)
    trace = run_constant_feed(plant, q_mm3_s, 15.0)  # > 10 slow time constants
    expected = plant.static_force_n(q_mm3_s, speed_mm_s)
    assert trace[-1] == pytest.approx(expected, rel=1e-3)
    assert plant.outflow_mm3_s(trace[-1], speed_mm_s) == pytest.approx(q_mm3_s, rel=1e-3)


def test_static_map_and_outflow_are_inverses() -> None:
    plant = ExtruderPlant(PlantConfig(), NO_RIPPLE, ConstantSpeed(100.0), PERIOD_S)
    for force in (0.1, 0.2, 0.3, 0.4):
        for v in (5.0, 50.0, 100.0):
            q = plant.outflow_mm3_s(force, v)
            assert plant.static_force_n(q, v) == pytest.approx(force, rel=1e-9)


def test_stiffness_rises_with_force() -> None:
    plant = ExtruderPlant(PlantConfig(), NO_RIPPLE, ConstantSpeed(100.0), PERIOD_S)
    assert plant.stiffness_n_mm(0.4) > plant.stiffness_n_mm(0.1)
    assert plant.stiffness_n_mm(0.23) == pytest.approx(20.0)  # (F + F_k0)/F_ref = 1


def test_constant_feed_through_a_corner_raises_the_force() -> None:
    motion = TowerMotion(MotionConfig())
    plant = ExtruderPlant(PlantConfig(), NO_RIPPLE, motion, PERIOD_S)
    q_straight = plant.outflow_mm3_s(0.3, 100.0)
    trace = np.array(run_constant_feed(plant, q_straight, 5 * motion.layer_s))
    t = np.arange(1, len(trace) + 1) * PERIOD_S
    speed = np.array([motion.speed_at(x) for x in t])
    last_layer = t > 4 * motion.layer_s
    # Near a corner the head slows, the bead is squeezed and the force climbs well above
    # the straight-line value; it is highest just after the head was slowest.
    assert trace[last_layer].max() > 0.3 * 1.5
    assert trace[last_layer & (speed > 99.0)].min() < trace[last_layer].max() * 0.8


def test_sensor_noise_is_what_the_config_says() -> None:
    cfg = SensorConfig(noise_rms_n=0.003, drift_per_10s_n=0.0, lsb_n=0.0)
    sensor = SensorModel(cfg, PERIOD_S, np.random.default_rng(3))
    out = np.array([sensor.measure(0.3) for _ in range(20_000)])
    assert out[100:].mean() == pytest.approx(0.3, abs=1e-4)
    assert out[100:].std() == pytest.approx(0.003, rel=0.03)


def test_sensor_delay_and_adc_filter_are_what_the_config_says() -> None:
    cfg = SensorConfig(delay_s=0.004, adc_tau_s=0.002, noise_rms_n=0.0,
                       drift_per_10s_n=0.0, lsb_n=0.0)
    sensor = SensorModel(cfg, PERIOD_S, np.random.default_rng(0))
    out = [sensor.measure(0.0 if k < 10 else 1.0) for k in range(40)]
    # The step enters at sample 10; a 4 ms delay holds the output at 0 through sample 13.
    assert out[13] == 0.0
    assert out[14] > 0.0
    # First-order ADC filter, τ = 2 ms: after 2 more samples, 1 − e^(−1) of the step.
    assert out[15] == pytest.approx(1.0 - np.exp(-1.0), rel=1e-9)


def test_sensor_quantises_to_lsb() -> None:
    cfg = SensorConfig(lsb_n=0.001, noise_rms_n=0.002, drift_per_10s_n=0.0)
    sensor = SensorModel(cfg, PERIOD_S, np.random.default_rng(1))
    out = np.array([sensor.measure(0.3) for _ in range(1000)])
    assert np.allclose(np.round(out / 0.001) * 0.001, out, atol=1e-12)


def test_sensor_drift_is_a_random_walk_of_the_configured_size() -> None:
    period_s = 0.01
    cfg = SensorConfig(noise_rms_n=0.0, drift_per_10s_n=0.005, lsb_n=0.0, delay_s=0.0,
                       adc_tau_s=0.0)
    sensor = SensorModel(cfg, period_s, np.random.default_rng(5))
    out = np.array([sensor.measure(0.0) for _ in range(300 * 1000)])
    steps_10s = np.diff(out[::1000])  # change over each 10 s
    assert steps_10s.std() == pytest.approx(0.005, rel=0.15)


def test_same_seed_same_trace_other_seed_other_trace() -> None:
    def trace(seed: int) -> list[float]:
        printer = SimulatedPrinter(SimConfig(seed=seed), rate_hz=1000.0)
        printer.command_mm3_s = 2.5
        return [printer._tick().force_n for _ in range(3000)]

    assert trace(7) == trace(7)
    assert trace(7) != trace(8)


def test_tower_side_timing_matches_hand_computation() -> None:
    # 5 → 100 → 5 mm/s over 30 mm at 2000 mm/s²: 2·47.5 ms ramps + 25.0125 mm at 100 mm/s.
    assert side_duration_s(30.0, 5.0, 100.0, 5.0, 2000.0) == pytest.approx(0.345125)
    motion = TowerMotion(MotionConfig())
    first = side_duration_s(30.0, 0.0, 100.0, 5.0, 2000.0)
    last = side_duration_s(30.0, 5.0, 100.0, 0.0, 2000.0)
    assert motion.layer_s == pytest.approx(first + 2 * 0.345125 + last + 0.020, abs=5e-4)
    table = motion.speed_table()
    assert table.max() == pytest.approx(100.0)
    assert motion.speed_at(0.0) < 1.0  # the seam: starting from rest
    assert motion.speed_at(first) == pytest.approx(5.0, abs=0.5)  # first corner


def test_slow_adc_holds_each_conversion_noise_and_all() -> None:
    cfg = SensorConfig(adc_rate_hz=80.0, noise_rms_n=0.003, lsb_n=0.0)
    sensor = SensorModel(cfg, PERIOD_S, np.random.default_rng(2))
    out = np.array([sensor.measure(0.3) for _ in range(1000)])
    changes = np.flatnonzero(np.diff(out)) + 1
    # An 80 Hz ADC read at 1 kHz: a new value every 1/80 s ≈ 12.5 → 12 or 13 samples.
    assert set(np.diff(changes)) <= {12, 13}
    assert len(changes) == pytest.approx(80 - 1, abs=2)


def test_delays_the_simulation_rounds_away_are_said() -> None:
    # The plant and the sensor model delay by whole sample periods: at 100 Hz the 5 ms
    # actuator and the 2 ms sensor delays were 0, silently (a review measured it).
    from fcpd.config import SimConfig
    from fcpd.hal.sim.printer import rounded_delays

    cfg = SimConfig()
    assert rounded_delays(cfg, 0.001) == []  # 1 kHz: whole periods
    assert rounded_delays(cfg, 0.01) == ["actuator 5 ms -> 0 ms", "sensor 2 ms -> 0 ms"]
    assert rounded_delays(cfg, 0.004) == ["actuator 5 ms -> 4 ms", "sensor 2 ms -> 0 ms"]
    assert rounded_delays(cfg, 0.002) == ["actuator 5 ms -> 4 ms"]  # 500 Hz (emulated)
