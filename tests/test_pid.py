"""The dual-derivative PID: proportional/integral action, filtered derivatives on the
measurement, clamp, slew, anti-windup and bumpless swaps."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from fcpd.config import ControlConfig
from fcpd.loop.gains import Gains
from fcpd.loop.pid import DualDerivativePid

PERIOD_S = 1e-3


def make(gains: Gains, **cfg: float) -> DualDerivativePid:
    base = {"slew_mm3_s2": 1e6}  # slew out of the way unless a test is about it
    base.update(cfg)
    return DualDerivativePid(ControlConfig(**base), gains, PERIOD_S)


def test_proportional_and_integral_terms() -> None:
    pid = make(Gains(kp=10.0, ki=100.0, kd=0.0, kdd=0.0))
    u1 = pid.step(0.3, 0.2)  # e = 0.1
    assert u1 == pytest.approx(10.0 * 0.1 + 100.0 * 0.1 * PERIOD_S)
    u2 = pid.step(0.3, 0.2)
    assert u2 - u1 == pytest.approx(100.0 * 0.1 * PERIOD_S)


def test_closed_loop_step_response_settles_without_offset() -> None:
    """A first-order plant F' = (q − F·4)/0.02 reaches the reference with PI control."""
    pid = make(Gains(kp=5.0, ki=50.0, kd=0.0, kdd=0.0))
    force = 0.0
    for _ in range(3000):
        u = pid.step(0.3, force)
        force += PERIOD_S * (u - 4.0 * force) / 0.02
    assert force == pytest.approx(0.3, abs=1e-4)
    assert pid.integral == pytest.approx(4.0 * 0.3, rel=1e-3)


def test_no_derivative_kick_on_reference_change() -> None:
    pid = make(Gains(kp=2.0, ki=0.0, kd=100.0, kdd=100.0))
    for _ in range(200):
        pid.step(0.2, 0.2)
    before = pid.step(0.2, 0.2)
    after = pid.step(0.4, 0.2)  # reference step, measurement unchanged
    assert after - before == pytest.approx(2.0 * 0.2)


def test_derivatives_act_on_measurement_with_fast_and_slow_filters() -> None:
    pid = make(Gains(kp=0.0, ki=0.0, kd=0.0, kdd=0.0))
    pid.step(0.0, 0.0)
    # A ramp of 1 N/s: both filtered derivatives converge to 1 N/s, the fast one sooner.
    fast_hist, slow_hist = [], []
    for k in range(1, 400):
        pid.step(0.0, k * PERIOD_S)
        fast_hist.append(pid.d_fast_n_s)
        slow_hist.append(pid.d_slow_n_s)
    assert fast_hist[20] > slow_hist[20]
    assert fast_hist[-1] == pytest.approx(1.0, rel=1e-3)
    assert slow_hist[-1] == pytest.approx(1.0, rel=1e-2)
    # Kd = 100 on a 1 N/s rise, scaled to N/ms, subtracts 0.1 mm³/s.
    pid.set_gains(Gains(kp=0.0, ki=0.0, kd=100.0, kdd=0.0))
    pid.integral = 1.0
    u = pid.step(0.0, 400 * PERIOD_S)
    assert u == pytest.approx(1.0 - 0.1, abs=2e-3)


def test_output_clamped_to_zero_and_u_max() -> None:
    pid = make(Gains(kp=1000.0, ki=0.0, kd=0.0, kdd=0.0), u_max_mm3_s=12.0)
    assert pid.step(1.0, 0.0) == 12.0
    assert pid.step(0.0, 1.0) == 0.0


@pytest.mark.parametrize("periods", [0, -1, -5])
def test_a_repeated_or_backward_sequence_keeps_the_clamp(periods: int) -> None:
    # periods = 0 divided by zero; -1 made the slew limit negative and commanded a
    # retract (-5 mm3/s) from rest, where the clamp says [0, u_max].
    pid = make(Gains(kp=20.0, ki=30.0, kd=10.0, kdd=5.0), slew_mm3_s2=5000.0)
    pid.step(0.3, 0.1)
    u = pid.step(0.3, 0.1, periods=periods)
    assert 0.0 <= u <= 12.0


def test_slew_limit() -> None:
    pid = make(Gains(kp=1000.0, ki=0.0, kd=0.0, kdd=0.0), slew_mm3_s2=5000.0)
    outputs = [pid.step(1.0, 0.0) for _ in range(5)]
    assert outputs == pytest.approx([5.0 * k for k in range(1, 3)] + [12.0] * 3)


def test_conditional_integration_prevents_windup() -> None:
    """Saturate for 10 s with an unreachable reference, then reverse: the output must leave
    saturation at once, not after unwinding 10 s of integral."""
    pid = make(Gains(kp=1.0, ki=50.0, kd=0.0, kdd=0.0), u_max_mm3_s=12.0)
    outputs = [pid.step(1.0, 0.0) for _ in range(10_000)]
    assert outputs[-1] == 12.0
    assert sum(u == 12.0 for u in outputs) > 9_000  # saturated for most of the 10 s
    # The integral stopped where the output saturated (12 − Kp·e), it did not grow on.
    assert pid.integral == pytest.approx(11.0)
    steps_to_leave = next(k for k in range(1, 10_000) if pid.step(0.0, 1.0) < 12.0)
    assert steps_to_leave <= 300  # 12 mm³/s of integral unwinds at Ki·e = 50/s


def test_gain_swap_is_bumpless_for_the_integral_term() -> None:
    pid = make(Gains(kp=5.0, ki=40.0, kd=0.0, kdd=0.0))
    for _ in range(500):
        pid.step(0.3, 0.25)
    integral_before = pid.integral
    u_before = pid.step(0.3, 0.25)
    pid.set_gains(Gains(kp=5.0, ki=1.0, kd=0.0, kdd=0.0))
    u_after = pid.step(0.3, 0.25)
    # Only the new, smaller Ki·e·dt increment differs; no jump from rescaling ∫e.
    assert u_after - u_before == pytest.approx(1.0 * 0.05 * PERIOD_S, abs=1e-9)
    assert pid.integral > integral_before


gain = st.floats(min_value=0.0, max_value=200.0)


@settings(max_examples=200, deadline=None)
@given(
    gains=st.tuples(gain, gain, gain, gain),
    # Absurd but finite samples too: they made NaN commands until 2026-12-21 (the range
    # was [-1, 5], so this test could not see it; a review).
    forces=st.lists(st.floats(min_value=-1.0, max_value=5.0)
                    | st.sampled_from([-1e306, 1e306, -1.7e308, 1.7e308]),
                    min_size=1, max_size=60),
    periods=st.lists(st.integers(min_value=1, max_value=5), min_size=60, max_size=60),
)
def test_output_always_within_clamp_and_slew_whatever_the_input(
    gains: tuple[float, float, float, float], forces: list[float], periods: list[int]
) -> None:
    pid = make(Gains(*gains), u_max_mm3_s=12.0, slew_mm3_s2=5000.0)
    u_prev = 0.0
    for force, n in zip(forces, periods, strict=False):
        u = pid.step(0.3, force, n)
        assert 0.0 <= u <= 12.0
        assert abs(u - u_prev) <= 5000.0 * PERIOD_S * n + 1e-9
        u_prev = u


def test_missed_samples_scale_the_derivative_and_integral_by_elapsed_time() -> None:
    pid_a = make(Gains(kp=0.0, ki=10.0, kd=100.0, kdd=0.0))
    pid_b = make(Gains(kp=0.0, ki=10.0, kd=100.0, kdd=0.0))
    for pid in (pid_a, pid_b):
        pid.step(0.3, 0.2)
    pid_a.step(0.3, 0.2)
    pid_a.step(0.3, 0.2)
    pid_a.step(0.3, 0.2)  # three periods, one tick each
    pid_b.step(0.3, 0.2, periods=3)  # the same three periods in one late tick
    assert pid_b.integral == pytest.approx(pid_a.integral)


@pytest.mark.parametrize("gains", [Gains(50.0, 50.0, 0.0, 0.0), Gains(10.0, 20.0, 5.0, 5.0)])
@pytest.mark.parametrize("absurd_n", [-1e306, 1e306, 1.7e308])
def test_an_absurd_sample_sends_no_nan_and_leaves_the_state_as_it_was(
        gains: Gains, absurd_n: float) -> None:
    # -1e306 N with Kd = Kdd = 0: 0 x inf in the derivative term made a NaN command,
    # which passed the clamp, and the integral went to 5e304 (a review, 2026-12-21).
    pid = make(gains, slew_mm3_s2=2000.0)
    for _ in range(200):
        pid.step(0.3, 0.25)
    before = (pid.integral, pid.u, pid._fast, pid._slow)
    u = pid.step(0.3, absurd_n)
    assert u == pytest.approx(max(0.0, before[1] - 2000.0 * PERIOD_S))  # towards 0
    assert (pid.integral, pid._fast, pid._slow) == (before[0], before[2], before[3])
    # Finite and within the clamp on the next sound samples.
    for _ in range(5):
        v = pid.step(0.3, 0.25)
        assert 0.0 <= v <= pid.u_max


def test_an_absurd_first_sample_does_not_start_the_filters_on_it() -> None:
    pid = make(Gains(50.0, 50.0, 10.0, 10.0))
    assert pid.step(0.3, 1.7e308) == 0.0
    assert pid._fast is None
    assert 0.0 < pid.step(0.3, 0.25) <= pid.u_max
