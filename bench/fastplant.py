"""fcpd's simulated print, compiled: plant, sensor, PID and windowing in one numba kernel.

The peer benchmark needs tens of thousands of simulated windows (every method, seed and
reference, plus the noise-averaged "true" cost of every incumbent). The pure-Python plant
does about 100 simulated seconds per wall second; this kernel runs the same equations, in
the same order and with the same random streams, about 40 times faster (2.4 ms per 10 s
window on this machine).

It is a copy of the physics, so it is checked against the original: :func:`self_check`
runs a few windows through fcpd's own ``SimulatedPrinter`` + ``DualDerivativePid`` +
``WindowAccumulator`` and through the kernel, and refuses a relative RMSE difference above
1e-9. ``bench.peers`` runs that check before every benchmark.

Only what the score needs is reproduced: the tower's head speed (not its position), the
window's force errors (not its motion statistics), virtual time (no missed cycles).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import cast

import numpy as np
from numba import njit

from fcpd.config import FcpdConfig
from fcpd.hal.sim.motion import TowerMotion
from fcpd.loop.gains import Gains

_BLOCK = 8192  # fcpd.hal.sim.sensor draws its noise in blocks of this size
_TABLE_RES_S = 1e-4  # fcpd.hal.sim.motion's speed table resolution

# Indices into the lane's state vector.
T, F, V_SLOW, U_ACT, FED, CMD = 0, 1, 2, 3, 4, 5
S_FILT, S_PHASE, S_HELD, S_DRIFT = 6, 7, 8, 9
P_INT, P_U, P_FAST, P_SLOW, P_STARTED = 10, 11, 12, 13, 14
A_IDX, S_IDX = 15, 16
N_STATE = 17

MODE_PID, MODE_RELAY = 0, 1


def _kernel_py(  # one flat loop on purpose: it is compiled
    mode: int, gains: np.ndarray, relay: np.ndarray, ref: float,
    pp: np.ndarray, ap: np.ndarray, sp: np.ndarray, cp: np.ndarray,
    speed: np.ndarray, layer_s: float,
    st: np.ndarray, a_ring: np.ndarray, s_ring: np.ndarray,
    noise: np.ndarray, walk: np.ndarray,
    t_stop: float, duration_s: float, settle_s: float, trace: np.ndarray,
) -> np.ndarray:
    """Run ticks; return [ticks used, sum e², n scored, max |e|, max F, sum e].

    ``t_stop`` > 0: warm-up, stop before the tick whose sample time reaches ``t_stop``.
    Otherwise one window: its first tick opens it; it ends on the tick at or past its last
    sample time (as fcpd.loop.window.WindowAccumulator decides).
    """
    # plant constants (fcpd.hal.sim.plant.ExtruderPlant.step)
    substeps = int(pp[0])
    area = pp[1]
    period = cp[0]
    h = period / substeps
    n_exp, m_exp = pp[2], pp[3]
    inv_nm = 1.0 / (n_exp + m_exp)
    v_exp = m_exp / (n_exp + m_exp)
    c_slow, inv_tau_slow = pp[4], 1.0 / pp[5]
    f_fric, inv_c, v0_sq = pp[6], 1.0 / pp[7], pp[8] * pp[8]
    half_v_exp = 0.5 * v_exp
    q_scale = pp[9] * pp[10] ** -v_exp
    k_gain = h / area * pp[11]
    f_k0, inv_f_ref, gamma = pp[12], 1.0 / pp[13], pp[14]
    fed_per_q = h / area
    u_max_act, slew_act = ap[0], ap[1]
    w_tooth = 2.0 * math.pi / ap[2]
    w_ecc = 2.0 * math.pi / ap[3]
    a_tooth, a_ecc = ap[4], ap[5]
    phi_tooth, phi_ecc = ap[6], ap[7]
    n_speed = len(speed)
    # sensor constants (fcpd.hal.sim.sensor.SensorModel)
    s_alpha, conv_every, drift_step, noise_rms, lsb = sp[0], sp[1], sp[2], sp[3], sp[4]
    # PID constants (fcpd.loop.pid.DualDerivativePid)
    u_max, du_max, scale, a_fast, a_slow = cp[1], cp[2], cp[3], cp[4], cp[5]
    kp, ki, kd, kdd = gains[0], gains[1], gains[2], gains[3]
    n_a, n_s = len(a_ring), len(s_ring)
    half = 0.5 * period
    t_last = 0.0
    t_score = 0.0
    sum_e2 = 0.0
    sum_e = 0.0
    n_scored = 0.0
    max_abs_e = 0.0
    f_max = 0.0
    k = 0
    n_max = len(noise)
    while k < n_max:
        if t_stop > 0.0:
            t_next = st[T]
            for _ in range(substeps):
                t_next += h
            if t_next >= t_stop:
                break
        # -- plant step with the command sent on the previous tick
        u_cmd = st[CMD]
        if n_a > 0:
            ia = int(st[A_IDX])
            u = a_ring[ia]
            a_ring[ia] = u_cmd
            st[A_IDX] = (ia + 1) % n_a
        else:
            u = u_cmd
        u = min(max(u, 0.0), u_max_act)
        dmax = slew_act * period
        u_act = st[U_ACT]
        u_act += min(max(u - u_act, -dmax), dmax)
        st[U_ACT] = u_act
        f = st[F]
        v_slow = st[V_SLOW]
        fed = st[FED]
        t = st[T]
        for _ in range(substeps):
            q_in = u_act * (1.0 + a_tooth * math.sin(w_tooth * fed + phi_tooth)
                            + a_ecc * math.sin(w_ecc * fed + phi_ecc))
            excess = f - f_fric
            if excess > 0.0:
                rem = t % layer_s
                v = speed[min(int(rem / 1e-4), n_speed - 1)]
                q_out = q_scale * (excess * inv_c) ** inv_nm * (v * v + v0_sq) ** half_v_exp
            else:
                q_out = 0.0
            dv_slow = (c_slow * f - v_slow) * inv_tau_slow
            f += k_gain * ((f + f_k0) * inv_f_ref) ** gamma * (q_in - q_out - dv_slow)
            f = max(f, 0.0)
            v_slow += h * dv_slow
            fed += fed_per_q * q_in
            t += h
        st[F] = f
        st[V_SLOW] = v_slow
        st[FED] = fed
        st[T] = t
        # -- sensor
        if n_s > 0:
            i_s = int(st[S_IDX])
            x = s_ring[i_s]
            s_ring[i_s] = f
            st[S_IDX] = (i_s + 1) % n_s
        else:
            x = f
        st[S_FILT] += s_alpha * (x - st[S_FILT])
        st[S_DRIFT] += drift_step * walk[k]
        st[S_PHASE] -= 1.0
        if st[S_PHASE] > -1e-9:
            y = st[S_HELD]
        else:
            st[S_PHASE] += conv_every
            y = st[S_FILT] + st[S_DRIFT] + noise_rms * noise[k]
            if lsb > 0:
                y = round(y / lsb) * lsb
            st[S_HELD] = y
        k += 1
        if k == 1 and t_stop <= 0.0:
            t_last = t + duration_s - period - half
            t_score = t + settle_s - half
        # -- controller
        if st[P_STARTED] == 0.0:
            st[P_FAST] = y
            st[P_SLOW] = y
            st[P_STARTED] = 1.0
        prev_fast, prev_slow = st[P_FAST], st[P_SLOW]
        fast = prev_fast + a_fast * (y - prev_fast)
        slow = prev_slow + a_slow * (y - prev_slow)
        st[P_FAST], st[P_SLOW] = fast, slow
        e = ref - y
        if mode == MODE_RELAY:
            # A relay with hysteresis around a bias (as an M303 / PID_CALIBRATE autotune).
            bias, amp, hyst = relay[0], relay[1], relay[2]
            last = relay[3]
            if e > hyst:
                last = 1.0
            elif e < -hyst:
                last = -1.0
            relay[3] = last
            u = min(max(bias + last * amp, 0.0), u_max)
            st[P_INT] = bias  # hand over to the next PID at the bias, bumplessly
        else:
            d_fast = (fast - prev_fast) / period
            d_slow = (slow - prev_slow) / period
            pd = kp * e - scale * (kd * d_fast + kdd * d_slow)
            candidate_i = st[P_INT] + ki * e * period
            raw = pd + candidate_i
            if raw > u_max and e > 0:
                st[P_INT] = max(st[P_INT], u_max - pd)
            elif raw < 0.0 and e < 0:
                st[P_INT] = min(st[P_INT], -pd)
            else:
                st[P_INT] = candidate_i
            raw = pd + st[P_INT]
            u = min(max(raw, 0.0), u_max)
        du = u - st[P_U]
        if du > du_max:
            u = st[P_U] + du_max
        elif du < -du_max:
            u = st[P_U] - du_max
        st[P_U] = u
        st[CMD] = u
        if len(trace) >= 3 * k:
            # The measured force, the command sent after it and the head speed at the
            # tick (the trace model's inputs, fcpd.tuner.tracemodel).
            trace[3 * (k - 1)] = y
            trace[3 * (k - 1) + 1] = u
            rem_t = st[T] % layer_s
            trace[3 * (k - 1) + 2] = speed[min(int(rem_t / 1e-4), n_speed - 1)]
        if t_stop <= 0.0:
            if t >= t_score:
                n_scored += 1.0
                sum_e2 += e * e
                sum_e += e
                max_abs_e = max(max_abs_e, abs(e))
                f_max = max(f_max, y)
            if t >= t_last:
                break
    out = np.empty(6)
    out[0], out[1], out[2], out[3], out[4], out[5] = k, sum_e2, n_scored, max_abs_e, f_max, sum_e
    return out


# Compiled on first use and cached on disk (numba's cache=True) for later processes.
_kernel = cast(Callable[..., np.ndarray], njit(cache=True)(_kernel_py))


class NoiseStream:
    """The sensor's two normal streams, drawn in the same blocks and order as fcpd's."""

    def __init__(self, rng: np.random.Generator) -> None:
        self._rng = rng
        self._noise = np.empty(0)
        self._walk = np.empty(0)

    def peek(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        while len(self._noise) < n:
            self._noise = np.concatenate([self._noise, self._rng.standard_normal(_BLOCK)])
            self._walk = np.concatenate([self._walk, self._rng.standard_normal(_BLOCK)])
        return self._noise[:n], self._walk[:n]

    def consume(self, n: int) -> None:
        self._noise = self._noise[n:]
        self._walk = self._walk[n:]

    def copy(self) -> NoiseStream:
        other = NoiseStream.__new__(NoiseStream)
        other._rng = np.random.Generator(type(self._rng.bit_generator)())
        other._rng.bit_generator.state = self._rng.bit_generator.state
        other._noise = self._noise.copy()
        other._walk = self._walk.copy()
        return other


@dataclass(frozen=True)
class WindowResult:
    """What the score needs from one window."""

    rmse_n: float
    max_abs_error_n: float
    force_max_n: float
    mean_error_n: float
    trace: np.ndarray | None = None  # measured force per tick, when asked for
    feed_trace: np.ndarray | None = None  # the command sent after each sample (mm³/s)
    speed_trace: np.ndarray | None = None  # the head speed at each tick (mm/s)
    score_from: int = 0  # the first scored tick (the settle time)


class Lane:
    """One simulated print: ``warmup`` once, then one ``window`` per controller.

    Same config and seed, same numbers as ``fcpd --simulate`` (virtual time).
    """

    def __init__(self, cfg: FcpdConfig, seed: int, reference_n: float | None = None) -> None:
        sim, ctl, win = cfg.sim, cfg.control, cfg.window
        self.reference_n = ctl.reference_n if reference_n is None else reference_n
        period = 1.0 / ctl.rate_hz
        rng = np.random.default_rng(seed)
        phases = (float(rng.uniform(0, 2 * math.pi)), float(rng.uniform(0, 2 * math.pi)))
        p, a, s = sim.plant, sim.actuator, sim.sensor
        self.pp = np.array([p.substeps, math.pi * (p.filament_diameter_mm / 2) ** 2, p.n, p.m,
                            p.slow_compliance_mm3_n, p.slow_tau_s, p.f_fric_n, p.c_n,
                            p.v0_mm_s, p.q_ref_mm3_s, p.v_ref_mm_s, p.k_ref_n_mm, p.f_k0_n,
                            p.f_ref_n, p.gamma], dtype=float)
        self.ap = np.array([a.u_max_mm3_s, a.slew_mm3_s2, a.ripple_tooth_mm, a.ripple_ecc_mm,
                            a.ripple_tooth_frac, a.ripple_ecc_frac, *phases], dtype=float)
        alpha = 1.0 - math.exp(-period / s.adc_tau_s) if s.adc_tau_s > 0 else 1.0
        conv_every = 1.0 / (s.adc_rate_hz * period) if s.adc_rate_hz > 0 else 1.0
        self.sp = np.array([alpha, conv_every, s.drift_per_10s_n * math.sqrt(period / 10.0),
                            s.noise_rms_n, s.lsb_n], dtype=float)
        self.cp = np.array([period, ctl.u_max_mm3_s, ctl.slew_mm3_s2 * period,
                            ctl.derivative_scale, 1.0 - math.exp(-period / ctl.fast_tau_s),
                            1.0 - math.exp(-period / ctl.slow_tau_s)], dtype=float)
        self.speed = np.asarray(TowerMotion(sim.motion).speed_table(), dtype=float)
        self.layer_s = len(self.speed) * _TABLE_RES_S
        self.st = np.zeros(N_STATE)
        self.a_ring = np.zeros(round(a.delay_s / period))
        self.s_ring = np.zeros(round(s.delay_s / period))
        self.noise = NoiseStream(rng)
        self.period_s = period
        self.duration_s, self.settle_s, self.warmup_s = win.duration_s, win.settle_s, win.warmup_s
        self._max_ticks = round(max(win.duration_s, win.warmup_s) / period) + 16
        self.manual = Gains(**cfg.tuner.first_gains().model_dump())

    def copy(self) -> Lane:
        """An independent lane in the same state (the print forks here)."""
        other = Lane.__new__(Lane)
        other.__dict__.update(self.__dict__)
        other.st, other.a_ring, other.s_ring = self.st.copy(), self.a_ring.copy(), \
            self.s_ring.copy()
        other.noise = self.noise.copy()
        return other

    def _run(self, mode: int, gains: Gains, relay: np.ndarray, t_stop: float,
             keep_trace: bool) -> np.ndarray:
        noise, walk = self.noise.peek(self._max_ticks)
        trace = np.empty(3 * self._max_ticks if keep_trace else 0)
        out = _kernel(mode, np.array(gains.as_tuple(), dtype=float), relay, self.reference_n,
                      self.pp, self.ap, self.sp, self.cp, self.speed, self.layer_s,
                      self.st, self.a_ring, self.s_ring, noise, walk, t_stop,
                      self.duration_s, self.settle_s, trace)
        used = int(out[0])
        self.noise.consume(used)
        self._trace = trace[:3 * used].reshape(used, 3) if keep_trace else None
        return out

    def warmup(self, gains: Gains | None = None) -> None:
        """Run the warm-up (the manual controller by default) until the first window."""
        # The loop's first sample is the first tick's; the first window opens warmup_s later.
        t_first = 0.0
        for _ in range(int(self.pp[0])):
            t_first += self.period_s / int(self.pp[0])
        self._run(MODE_PID, gains or self.manual, np.zeros(4), t_first + self.warmup_s,
                  False)

    def hold(self, seconds: float, gains: Gains | None = None) -> None:
        """Keep controlling (the manual controller by default) for ``seconds``, unscored."""
        t_stop = float(self.st[T]) + seconds
        while True:  # at most one window's worth of noise per kernel call
            out = self._run(MODE_PID, gains or self.manual, np.zeros(4), t_stop, False)
            if out[0] < self._max_ticks:
                return

    def window(self, gains: Gains, keep_trace: bool = False) -> WindowResult:
        """Deploy ``gains`` for one window; return its score."""
        return self._result(self._run(MODE_PID, gains, np.zeros(4), 0.0, keep_trace))

    def relay_window(self, bias_mm3_s: float, amp_mm3_s: float, hyst_n: float) -> WindowResult:
        """One window of relay feedback (for the relay autotune); the trace is kept."""
        relay = np.array([bias_mm3_s, amp_mm3_s, hyst_n, 1.0])
        return self._result(self._run(MODE_RELAY, Gains(0, 0, 0, 0), relay, 0.0, True))

    def _result(self, out: np.ndarray) -> WindowResult:
        n = out[2] or math.nan
        return WindowResult(math.sqrt(out[1] / n), float(out[3]), float(out[4]),
                            float(out[5] / n), *self._columns(),
                            round(self.settle_s / self.period_s))

    def _columns(self) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        if self._trace is None:
            return None, None, None
        return self._trace[:, 0], self._trace[:, 1], self._trace[:, 2]

    @property
    def feed_mm3_s(self) -> float:
        """The controller's current output."""
        return float(self.st[P_U])

    @property
    def integral_mm3_s(self) -> float:
        return float(self.st[P_INT])


def reference_rmses(cfg: FcpdConfig, seed: int, gains: list[Gains]) -> list[float]:
    """Window RMSEs of fcpd's own simulated printer, PID and windowing (pure Python)."""
    from fcpd.hal.sim.printer import SimulatedPrinter
    from fcpd.loop.pid import DualDerivativePid
    from fcpd.loop.window import WindowAccumulator

    sim = cfg.sim.model_copy(update={"seed": seed})
    printer = SimulatedPrinter(sim, cfg.control.rate_hz)
    period = printer.period_s
    pid = DualDerivativePid(cfg.control, Gains(**cfg.tuner.first_gains().model_dump()), period)
    ref = cfg.control.reference_n
    t_first: float | None = None
    pending = list(gains)
    acc: WindowAccumulator | None = None
    out: list[float] = []
    while len(out) < len(gains):
        s = printer._tick()
        if t_first is None:
            t_first = s.t_s + cfg.window.warmup_s
        if acc is None and pending and s.t_s >= t_first:
            pid.set_gains(pending.pop(0))
            acc = WindowAccumulator(len(out) + 1, pid.gains, ref, s.t_s, cfg.window.duration_s,
                                    cfg.window.settle_s, period)
        u = pid.step(ref, s.force_n)
        printer.command_mm3_s = u
        if acc is not None:
            acc.add(s.t_s, s.force_n, u, 0.0, True, 0)
            if acc.done(s.t_s):
                out.append(acc.finish().rmse_n)
                acc = None
    printer.close()
    return out


def self_check(cfg: FcpdConfig, seed: int = 7, tol: float = 1e-9) -> float:
    """Compare the kernel with fcpd's own plant over a few windows; raise on a mismatch.

    Returns the largest relative difference seen.
    """
    gains = [Gains(50, 50, 0, 0), Gains(10, 20, 30, 5), Gains(3, 40, 80, 60),
             Gains(45, 0.5, 5, 90)]
    want = reference_rmses(cfg, seed, gains)
    lane = Lane(cfg, seed)
    lane.warmup()
    got = [lane.window(g).rmse_n for g in gains]
    worst = max(abs(a - b) / b for a, b in zip(got, want, strict=True))
    if not worst <= tol:
        raise RuntimeError(f"bench.fastplant differs from fcpd's plant: {got} vs {want}")
    return worst


if __name__ == "__main__":
    import time

    from fcpd.config import load_default_config

    c = load_default_config()
    t0 = time.perf_counter()
    print("self-check, worst relative difference:", self_check(c))
    print(f"({time.perf_counter() - t0:.1f} s)")
    lane = Lane(c, 1)
    lane.warmup()
    t0 = time.perf_counter()
    for _ in range(20):
        lane.window(Gains(20, 20, 20, 20))
    print(f"one window: {(time.perf_counter() - t0) / 20 * 1000:.2f} ms")
