"""The tuner on an FFF extruder written by an outside tester who never read fcpd's plant.

fcpd's plants (fcpd/hal/sim and bench.family's variations of it) follow
docs/plant-model.md, and several of the tuner's defaults were measured on them. For the
acceptance's "independent plant" check (2026-12-21) an outside tester wrote this extruder
from scratch, outside the repo, with its own physics, controller, print path and scoring.
It is kept here as written (the same constants, the same integration, the same random
streams), so the same seeds give the same windows as the tester's scripts did:

- the signal chain, at 1 kHz with the plant integrated in 4 explicit Euler sub-steps: the
  PID's feed command [mm³/s] is clipped to [−2, 12], slew-limited at 400 mm³/s², delayed
  3 ms and passed through the drive train (a 40 Hz, ζ 0.6 second-order velocity response);
  the delivered feed carries the stepper's electrical-cycle, gear-tooth and eccentricity
  ripple and the filament's diameter variation (1.75 mm filament);
- the melt: the filament column is a 5 N/mm spring between the delivered feed and the
  outflow, the melt pressure lags its force by 30 ms, and the outflow is shear-thinning
  (power law, n = 0.4: 4 mm³/s at 0.3 N with no back pressure), scaled ± 8 % by the
  hot-end heater's 37 s temperature cycling;
- the bead squeeze: the extruded volume the head does not carry away (0.45 × 0.2 mm bead)
  piles up under the nozzle and pushes back (0.8 N/mm³, spreading away in 0.4 s), so the
  back force jumps at every corner, where the head slows to its 4 mm/s junction speed;
- the print path: one layer of a 30 × 20 mm block (two perimeters at 30 mm/s, zig-zag
  infill at 60 mm/s, 2000 mm/s² acceleration, 15.9 s a layer with a 0.5 s layer change
  with the nozzle off the part), repeated; the windows of a print follow each other on it;
- the sensor: the force 2 ms late, low-passed at 12 ms, with white noise (3 mN), 50 Hz hum
  (1.5 mN) and a drifting zero (a random walk plus a 400 s thermal sine of 4 mN);
- the controller, the tester's own choice: u = Kp e + I + D_fast + D_slow with a
  conditional anti-windup integral (frozen while saturated the same way; bumpless across
  gain changes) and both derivative terms on the measured force, low-passed at 10 ms
  (Kd) and 150 ms (Kdd), per N / 10 ms; a measured force above 2.5 N or below −1 N ends
  the window as diverged and the print is re-primed to a settled state;
- a window is 10 s; its cost is the RMSE of the measured force about F_r. The true cost of
  a controller is its mean RMSE over 12 fixed windows spread over the layer and the print,
  each after 3 s of unscored settling, with the same noise for every controller. A window
  is unstable when the guard tripped or the feed sat on a limit for over 5 % of it.

f* (the true cost at the best gains) is the best true cost of any method's incumbent,
polished by Nelder–Mead from the three best: 8.67 mN at Kp 30.92, Ki 50.00, Kd 30.01,
Kdd 0 for F_r = 0.3 N, and 3.39 mN at Kp 22.83, Ki 50.00, Kd 3.85, Kdd 0 for 0.2 N: the
best gains lie on the box's Ki edge, with no slow derivative; the paper's hand tuning
(Kp = Ki = 50, Kd = Kdd = 0) costs 17.7 × f* at 0.3 N and 48 × at 0.2 N. ``--find-f-star``
re-derives it from this run's incumbents. Each method tunes the box [0, 50]² × [0, 100]²;
fcpd's incumbent is ``Tuner.best()`` after each window, the others' the best observed
window; a diverged window is told to fcpd as ``math.inf`` and to Optuna as ln(10).
``fcpd-trace`` (fcpd's addition, 2026-12-21) tells fcpd each window with its trace, the
measured force, feed command and head speed per period, as the daemon does; the tester's
PID is described to the trace model by :func:`loop_constants`.

    python -m bench.extruder2                                  # 16 seeds × 60 windows, 0.3 N
    python -m bench.extruder2 --methods fcpd-trace fcpd        # told the traces, and not
    python -m bench.extruder2 --reference 0.2 --methods fcpd fcpd-off random
    python -m bench.extruder2 --methods fcpd --set model_drift=false derivative_log_knee=0
    python -m bench.extruder2 --find-f-star --reference 0.2    # a few minutes
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from bench.scoring import median_windows, p90
from fcpd.config import TunerConfig
from fcpd.tuner.tracemodel import HISTORY, LoopConstants, WindowTrace

# ---------------- constants (the tester's) ----------------
DT = 1e-3  # control period [s] (1 kHz)
SUB = 4  # plant sub-steps per control period
A_FIL = math.pi * 1.75**2 / 4  # filament cross-section [mm²] (2.405)
K_F = 5.0  # effective filament column + drive stiffness [N/mm] (direct drive)
TAU_MELT = 0.030  # melt-pressure lag [s]
Q_REF = 4.0  # outflow at F_Q with no back pressure [mm³/s]
F_Q = 0.30  # [N]
N_FLOW = 0.40  # power-law index (shear thinning); Q ~ F^(1/n)
W_BEAD = 0.45  # bead width [mm]
H_LAYER = 0.20  # layer height [mm]
TAU_BEAD = 0.40  # squeezed excess spreads away [s]
K_BEAD = 0.80  # back force per excess volume [N/mm³]
V_MIN = -0.10  # max bead deficit that matters [mm³]
U_MIN, U_MAX = -2.0, 12.0  # feed limits [mm³/s] (retract .. max motor speed)
SLEW = 400.0  # feed slew limit [mm³/s²]
ACT_DELAY = 3  # command latency [control periods]
W_ACT = 2 * math.pi * 40.0  # drive-train resonance [rad/s]
Z_ACT = 0.60  # its damping ratio
RIP_E = 0.03  # ripple of the stepper's electrical cycle (4 full steps)
P_E = 0.23  # filament mm per electrical cycle
RIP_T = 0.02  # drive-gear tooth ripple
P_T = 1.33  # tooth pitch in filament mm
RIP_R = 0.01  # drive-gear eccentricity, once per revolution
P_R = 34.5  # filament mm per drive-gear revolution
DIA_A1, DIA_P1 = 0.034, 53.0  # filament diameter variation -> area factor
DIA_A2, DIA_P2 = 0.015, 17.0
SENS_DELAY = 2  # sensor + link delay [control periods]
TAU_SENS = 0.012  # sensor + amplifier low-pass [s]
NOISE_SD = 0.003  # white sensor noise [N]
HUM_AMP = 0.0015  # 50 Hz hum [N]
DRIFT_RW = 0.0003  # zero random walk [N/sqrt(s)]
DRIFT_SIN = 0.004  # slow thermal zero drift amplitude [N]
DRIFT_PERIOD = 400.0  # [s]
TAU_D_FAST = 0.010  # fast derivative filter [s]
D_UNIT = 0.010  # derivative gains are per (N / 10 ms)
TEMP_AMP = 0.08  # nozzle temperature cycling -> outflow factor amplitude
TEMP_PERIOD = 37.0  # [s]
TAU_D_SLOW = 0.150  # slow derivative filter [s]
F_HI, F_LO = 2.5, -1.0  # guard [N]

WIN = 10_000  # control periods per 10 s window
BOX_HIGH = np.array([50.0, 50.0, 100.0, 100.0])  # the box: [0, 50]² × [0, 100]²
SAT_UNSTABLE = 0.05  # a window that sat on a feed limit for more than this share is unstable
SETTLE_BAND = 0.10  # "settled": the incumbent's true cost within 10 % of f*
OPTUNA_DIVERGED = math.log(10.0)  # what Optuna is told for a diverged window
WINDOWS_N = 60  # windows per print

# Measured by the tester's score.py (2026-12-21; score_0.3.json / score_0.2.json): f* [N]
# and its gains (Kp, Ki, Kd, Kdd); 0.00867 N at (30.92, 50, 30.01, 0) and 0.00339 N at
# (22.83, 50, 3.85, 0) rounded.
F_STAR: dict[float, tuple[float, tuple[float, float, float, float]]] = {
    0.3: (0.008666478679219118, (30.9192346321301, 50.0, 30.00746685218168, 0.0)),
    0.2: (0.0033912209049932955, (22.828212064740494, 50.0, 3.845196817177133, 0.0)),
}
METHODS = ("fcpd", "fcpd-trace", "fcpd-off", "random", "optuna-tpe")
Gains4 = tuple[float, float, float, float]


# ---------------- print path: head speed at 1 kHz ----------------


def _segment_profile(L: float, v0: float, v1: float, vmax: float, acc: float,
                     dt: float) -> list[float]:
    """Trapezoidal speed samples along one segment (time-sampled)."""
    vp = min(vmax, math.sqrt((2 * acc * L + v0 * v0 + v1 * v1) / 2))  # peak speed reachable
    d_acc = (vp * vp - v0 * v0) / (2 * acc)
    d_dec = (vp * vp - v1 * v1) / (2 * acc)
    d_cru = max(L - d_acc - d_dec, 0.0)
    out = []
    s, v = 0.0, v0
    while s < L:
        if s < d_acc:
            v = min(vp, v + acc * dt)
        elif s < d_acc + d_cru:
            v = vp
        else:
            v = max(v1, math.sqrt(max(v1 * v1, 2 * acc * max(L - s, 0.0) + v1 * v1)))
            v = max(v, 0.5)
        out.append(v)
        s += v * dt
    return out


def layer_speed(dt: float = DT) -> np.ndarray:
    """One layer of the part: a 30 × 20 mm block, two perimeters at 30 mm/s, zig-zag infill
    (18 mm lines, 1.2 mm step-over) at 60 mm/s, 90-degree corners at 4 mm/s junction speed,
    accel 2000 mm/s², and a 0.5 s layer-change travel (nozzle lifted)."""
    acc, vj = 2000.0, 4.0
    segs: list[tuple[float, float]] = []
    for inset in (0.0, 0.45):
        for L in (30 - 2 * inset, 20 - 2 * inset, 30 - 2 * inset, 20 - 2 * inset):
            segs.append((L, 30.0))
    for _ in range(23):
        segs.append((18.0, 60.0))
        segs.append((1.2, 60.0))
    v: list[float] = []
    for L, vmax in segs:
        v += _segment_profile(L, vj, vj, vmax, acc, dt)
    # Layer change: z-hop and travel back to the start, 0.5 s with the nozzle off the part
    # (no bead squeeze; the melt oozes). Marked by a large 'speed' so the bead deficit
    # saturates at V_MIN and the back force vanishes.
    v += [150.0] * int(0.5 / dt)
    return np.array(v)


LAYER = layer_speed()


def head_speed(t0_idx: int, n: int) -> np.ndarray:
    """The head speed [mm/s] for ``n`` control periods from period ``t0_idx`` of the print."""
    idx = (np.arange(t0_idx, t0_idx + n)) % len(LAYER)
    return LAYER[idx]


# ---------------- state ----------------
S_F, S_FM, S_V, S_XD, S_QA, S_QAD, S_UPREV, S_I, S_LF, S_LS, S_SENS, S_DRIFT = range(12)
N_STATE = 12 + ACT_DELAY + SENS_DELAY + 1


def q_out(Fm: float, Fb: float) -> float:
    """The outflow [mm³/s] at melt force ``Fm`` against back force ``Fb`` (no cycling)."""
    x = max(Fm - Fb, 0.0) / F_Q
    return float(Q_REF * x ** (1.0 / N_FLOW))


def settled_state(F_r: float, v_head: float = 30.0) -> np.ndarray:
    """Equilibrium-ish state at F_r while printing at v_head (used at the start and after a
    guard trip): bisect the bead excess that balances outflow."""
    lo, hi = V_MIN, 2.0
    for _ in range(60):
        V = 0.5 * (lo + hi)
        Fb = K_BEAD * max(V, 0.0)
        r = q_out(F_r, Fb) - W_BEAD * H_LAYER * v_head - V / TAU_BEAD
        if r > 0:
            lo = V
        else:
            hi = V
    V = 0.5 * (lo + hi)
    q = q_out(F_r, K_BEAD * max(V, 0.0))
    s = np.zeros(N_STATE)
    s[S_F] = F_r
    s[S_FM] = F_r
    s[S_V] = V
    s[S_XD] = 0.0
    s[S_QA] = q
    s[S_QAD] = 0.0
    s[S_UPREV] = q
    s[S_I] = q
    s[S_LF] = F_r
    s[S_LS] = F_r
    s[S_SENS] = F_r
    s[S_DRIFT] = 0.0
    s[12:12 + ACT_DELAY] = q
    s[12 + ACT_DELAY:12 + ACT_DELAY + SENS_DELAY + 1] = F_r
    return s


@njit(cache=False, fastmath=False)
def run_window(state: np.ndarray, kp: float, ki: float, kd: float, kdd: float, F_r: float,
               vhead: np.ndarray, noise: np.ndarray, rw: np.ndarray,
               t0: float, rec: np.ndarray) -> tuple[float, bool, float]:
    """Run len(vhead) control periods from ``state`` (modified in place).

    noise, rw: standard normals per period (sensor noise, drift random walk); t0: print
    time at the window start [s] (for the hum and thermal drift phases); rec: (n, 3), filled
    with each period's measured force, feed command and head speed (fcpd's addition, for
    the trace model: it changes nothing else). Returns the RMSE of the measured force (inf
    if the guard tripped), whether it did, and the share of periods the feed sat on a limit
    (1 if it tripped)."""
    n = vhead.shape[0]
    F = state[0]
    Fm = state[1]
    V = state[2]
    xd = state[3]
    qa = state[4]
    qad = state[5]
    uprev = state[6]
    integ = state[7]
    lf = state[8]
    ls = state[9]
    sens = state[10]
    drift = state[11]
    abuf0 = 12
    sbuf0 = 12 + ACT_DELAY
    dtp = DT / SUB
    a_s = 1.0 - math.exp(-DT / TAU_SENS)
    a_f = 1.0 - math.exp(-DT / TAU_D_FAST)
    a_sl = 1.0 - math.exp(-DT / TAU_D_SLOW)
    kfa = K_F / A_FIL
    whd = W_BEAD * H_LAYER
    sse = 0.0
    nsat = 0
    diverged = False
    for k in range(n):
        t = t0 + k * DT
        # ---- sensor: delayed true force -> LP -> noise, hum, drift
        Fdel = state[sbuf0 + SENS_DELAY]
        for j in range(SENS_DELAY, 0, -1):
            state[sbuf0 + j] = state[sbuf0 + j - 1]
        state[sbuf0] = F
        sens += a_s * (Fdel - sens)
        drift += DRIFT_RW * math.sqrt(DT) * rw[k]
        z = drift + DRIFT_SIN * math.sin(2 * math.pi * t / DRIFT_PERIOD + 0.7)
        Fmeas = sens + NOISE_SD * noise[k] + HUM_AMP * math.sin(2 * math.pi * 50.0 * t) + z
        if not (Fmeas < F_HI and Fmeas > F_LO) or not math.isfinite(Fmeas):
            diverged = True
            break
        err = F_r - Fmeas
        sse += err * err
        # ---- controller
        lf += a_f * (Fmeas - lf)
        ls += a_sl * (Fmeas - ls)
        u_noI = (kp * err - kd * D_UNIT * (Fmeas - lf) / TAU_D_FAST
                 - kdd * D_UNIT * (Fmeas - ls) / TAU_D_SLOW)
        u = u_noI + integ
        sat_hi = u > U_MAX
        sat_lo = u < U_MIN
        if not ((sat_hi and err > 0) or (sat_lo and err < 0)):
            integ += ki * err * DT
        u = u_noI + integ
        if u > U_MAX:  # noqa: PLR1730 - the tester's clamps, as written
            u = U_MAX
        if u < U_MIN:  # noqa: PLR1730 - the tester's clamps, as written
            u = U_MIN
        du = u - uprev
        if du > SLEW * DT:  # noqa: PLR1730 - the tester's clamps, as written
            du = SLEW * DT
        if du < -SLEW * DT:  # noqa: PLR1730 - the tester's clamps, as written
            du = -SLEW * DT
        u = uprev + du
        if u >= U_MAX - 1e-9 or u <= U_MIN + 1e-9:
            nsat += 1
        uprev = u
        rec[k, 0] = Fmeas
        rec[k, 1] = u
        rec[k, 2] = vhead[k]
        # ---- actuator delay line
        ucmd = state[abuf0 + ACT_DELAY - 1]
        for j in range(ACT_DELAY - 1, 0, -1):
            state[abuf0 + j] = state[abuf0 + j - 1]
        state[abuf0] = u
        vh = vhead[k]
        qref = Q_REF * (1.0 + TEMP_AMP * math.sin(2 * math.pi * t / TEMP_PERIOD + 1.9))
        # ---- plant sub-steps
        for _m in range(SUB):
            # drive-train 2nd order: qa'' = w^2 (ucmd - qa) - 2 z w qa'
            qadd = W_ACT * W_ACT * (ucmd - qa) - 2.0 * Z_ACT * W_ACT * qad
            qad += qadd * dtp
            qa += qad * dtp
            vd = qa / A_FIL
            rip = (1.0 + RIP_E * math.sin(2 * math.pi * xd / P_E)
                   + RIP_T * math.sin(2 * math.pi * xd / P_T + 1.1)
                   + RIP_R * math.sin(2 * math.pi * xd / P_R + 2.3))
            area = (1.0 + DIA_A1 * math.sin(2 * math.pi * xd / DIA_P1)
                    + DIA_A2 * math.sin(2 * math.pi * xd / DIA_P2 + 0.4))
            qin = qa * rip * area
            Fb = K_BEAD * V if V > 0.0 else 0.0
            x = Fm - Fb
            qo = qref * (x / F_Q) ** (1.0 / N_FLOW) if x > 0.0 else 0.0
            F += kfa * (qin - qo) * dtp
            Fm += (F - Fm) / TAU_MELT * dtp
            V += (qo - whd * vh - V / TAU_BEAD) * dtp
            if V < V_MIN:  # noqa: PLR1730 - the tester's clamps, as written
                V = V_MIN
            xd += vd * dtp
        if not math.isfinite(F):
            diverged = True
            break
    state[0] = F
    state[1] = Fm
    state[2] = V
    state[3] = xd
    state[4] = qa
    state[5] = qad
    state[6] = uprev
    state[7] = integ
    state[8] = lf
    state[9] = ls
    state[10] = sens
    state[11] = drift
    if diverged:
        return math.inf, True, 1.0
    return math.sqrt(sse / n), False, nsat / n


class Print:
    """One print: windows continue from the previous window's state; seeded noise."""

    def __init__(self, seed: int, F_r: float, t_offset_s: float = 0.0) -> None:
        self.rng = np.random.default_rng(seed)
        self.F_r = F_r
        self.k = round(t_offset_s / DT)
        self.state = settled_state(F_r)
        self.trips = 0
        self.last_sat = 0.0
        self.last_trace = np.zeros((WIN, 3))  # force, feed command, head speed per period

    def window(self, gains: Sequence[float]) -> tuple[float, bool]:
        """Run one window with ``gains`` (Kp, Ki, Kd, Kdd): its RMSE (inf if the guard
        tripped, after which the print is re-primed) and whether it tripped. The share of
        the window spent on a feed limit is left in ``last_sat``."""
        kp, ki, kd, kdd = gains
        vh = head_speed(self.k, WIN)
        noise = self.rng.standard_normal(WIN)
        rw = self.rng.standard_normal(WIN)
        drift = self.state[S_DRIFT]
        self.last_trace = np.zeros((WIN, 3))
        rmse, div, sat = run_window(self.state, float(kp), float(ki), float(kd), float(kdd),
                                    self.F_r, vh, noise, rw, self.k * DT, self.last_trace)
        self.k += WIN
        if div:
            self.trips += 1
            s = settled_state(self.F_r)
            s[S_DRIFT] = drift
            self.state = s
        self.last_sat = float(sat)
        return float(rmse), bool(div)


# ---------------- true expected cost (common random numbers) ----------------
_LAYER_S = len(LAYER) * DT
# 12 scored windows whose start phases are stratified over the layer (period 15.9 s) and
# spread over the print (temperature and drift phases differ); each with fresh noise.
EVAL_OFFSETS = tuple(20.0 + j * (3 * _LAYER_S + _LAYER_S / 12) for j in range(12))
SETTLE = 3000  # unscored settling periods before each eval window


def true_cost(gains: Sequence[float] | np.ndarray, F_r: float, n_eval: int = 12) -> float:
    """The mean RMSE over the fixed eval windows (inf if any of them tripped the guard)."""
    kp, ki, kd, kdd = (float(g) for g in gains)
    tot = 0.0
    for i in range(n_eval):
        rng = np.random.default_rng(9000 + i)
        k0 = int(EVAL_OFFSETS[i] / DT)
        st = settled_state(F_r)
        vh = head_speed(k0 - SETTLE, SETTLE)
        _, div, _s = run_window(st, kp, ki, kd, kdd, F_r, vh, rng.standard_normal(SETTLE),
                                rng.standard_normal(SETTLE), (k0 - SETTLE) * DT,
                                np.empty((SETTLE, 3)))
        if div:
            return math.inf
        vh = head_speed(k0, WIN)
        r, div, _s = run_window(st, kp, ki, kd, kdd, F_r, vh, rng.standard_normal(WIN),
                                rng.standard_normal(WIN), k0 * DT, np.empty((WIN, 3)))
        if div:
            return math.inf
        tot += r
    return tot / n_eval


_TRUE_COSTS: dict[tuple[float, str], float] = {}


def _key(gains: Sequence[float]) -> str:
    return ",".join(f"{v:.9g}" for v in gains)


def cached_true_cost(gains: Sequence[float], F_r: float) -> float:
    """:func:`true_cost`, cached per gains (to 9 significant digits, as score.py keyed it)."""
    k = (F_r, _key(gains))
    if k not in _TRUE_COSTS:
        _TRUE_COSTS[k] = true_cost(gains, F_r)
    return _TRUE_COSTS[k]


# ---------------- the methods ----------------


@dataclass
class PrintRecord:
    """One tuned print: per window the gains run, the RMSE (inf if it diverged), the share
    on a feed limit, whether the guard tripped, and the incumbent after it (None before
    there is one)."""

    method: str
    F_r: float
    seed: int
    gains: list[Gains4] = field(default_factory=list)
    rmse: list[float] = field(default_factory=list)
    sat: list[float] = field(default_factory=list)
    tripped: list[bool] = field(default_factory=list)
    incumbent: list[Gains4 | None] = field(default_factory=list)
    cpu_s: float = 0.0


Ask = Callable[[], Gains4]
Learn = Callable[[Gains4, float], Gains4 | None]


def _optuna() -> Any:
    try:
        import optuna
    except ImportError as exc:
        raise RuntimeError("optuna-tpe needs Optuna, which comes with the bench extra:"
                           " pip install -e '.[bench]'") from exc
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


def _fcpd(cfg: TunerConfig, seed: int, traced: Print | None = None) -> tuple[Ask, Learn]:
    """fcpd's Tuner told each window's cost; with ``traced``, also each window's trace
    from that print, as the daemon tells it (a diverged window without one)."""
    from fcpd.loop.gains import Gains
    from fcpd.tuner.bo import Tuner

    tuner = (Tuner(cfg, seed=seed) if traced is None
             else Tuner(cfg, seed=seed, reference_n=traced.F_r))
    asked: list[Gains] = []  # the Gains the tuner asked for, told back as they were

    def ask() -> Gains4:
        asked[:] = [tuner.ask()]
        return asked[0].as_tuple()

    def learn(gains: Gains4, cost: float) -> Gains4 | None:
        trace = (window_trace(traced.last_trace, traced.F_r)
                 if traced is not None and math.isfinite(cost) else None)
        tuner.tell(asked[0], cost, trace)
        inc = tuner.best()
        return None if inc is None else inc.gains.as_tuple()

    return ask, learn


def loop_constants() -> LoopConstants:
    """The tester's controller in the trace model's terms (fcpd.tuner.tracemodel's
    LoopConstants): its derivative terms are Kd·D_UNIT·(y − f)/τ with f the filter state
    after this period's update, that is (1 − a)·(y − f_before), so each one's scale is
    D_UNIT·(1 − a)·T / (τ·a); the feed is clamped to [U_MIN, U_MAX], slewed at SLEW."""
    a_fast = 1.0 - math.exp(-DT / TAU_D_FAST)
    a_slow = 1.0 - math.exp(-DT / TAU_D_SLOW)
    return LoopConstants(DT, U_MAX, SLEW * DT,
                         D_UNIT * (1.0 - a_fast) * DT / (TAU_D_FAST * a_fast),
                         a_fast, a_slow,
                         slow_derivative_scale=D_UNIT * (1.0 - a_slow) * DT
                         / (TAU_D_SLOW * a_slow),
                         u_min_mm3_s=U_MIN)


def window_trace(rec: np.ndarray, F_r: float) -> WindowTrace:
    """A window's record as the trace model takes it: scored from HISTORY (the tester's
    cost counts every period; the model needs HISTORY of them before its first row)."""
    return WindowTrace(rec[:, 0].copy(), rec[:, 1].copy(), rec[:, 2].copy(), HISTORY, F_r,
                       loop_constants())


def _best_observed() -> Learn:
    best: list[tuple[float, Gains4]] = []

    def learn(gains: Gains4, cost: float) -> Gains4 | None:
        if cost < (best[0][0] if best else math.inf):
            best[:] = [(cost, gains)]
        return best[0][1] if best else None

    return learn


def _random(seed: int) -> tuple[Ask, Learn]:
    rng = np.random.default_rng(seed)

    def ask() -> Gains4:
        kp, ki, kd, kdd = (float(v) for v in BOX_HIGH * rng.random(4))
        return kp, ki, kd, kdd

    return ask, _best_observed()


def _optuna_tpe(seed: int) -> tuple[Ask, Learn]:
    optuna = _optuna()
    study = optuna.create_study(sampler=optuna.samplers.TPESampler(seed=seed))
    names = ("kp", "ki", "kd", "kdd")
    dists = {n: optuna.distributions.FloatDistribution(0.0, float(h))
             for n, h in zip(names, BOX_HIGH, strict=True)}
    trials: list[Any] = []
    keep = _best_observed()

    def ask() -> Gains4:
        trials[:] = [study.ask(dists)]
        kp, ki, kd, kdd = (float(trials[0].params[n]) for n in names)
        return kp, ki, kd, kdd

    def learn(gains: Gains4, cost: float) -> Gains4 | None:
        study.tell(trials[0], math.log(cost) if math.isfinite(cost) else OPTUNA_DIVERGED)
        return keep(gains, cost)

    return ask, learn


def make_method(method: str, seed: int, overrides: dict[str, Any] | None = None,
                pr: Print | None = None) -> tuple[Ask, Learn]:
    """The ``ask`` and ``learn`` of a method of :data:`METHODS`: ``learn`` takes a window's
    gains and cost and returns the incumbent. ``overrides`` are TunerConfig fields for
    "fcpd" and "fcpd-trace" (which reads each window's trace from the print ``pr``);
    "fcpd-off" is ``TunerConfig.without_plant_assumptions()``."""
    if method == "fcpd":
        return _fcpd(TunerConfig(**(overrides or {})), seed)
    if method == "fcpd-trace":
        if pr is None:
            raise ValueError("fcpd-trace needs the print whose traces it is told")
        return _fcpd(TunerConfig(**(overrides or {})), seed, pr)
    if method == "fcpd-off":
        return _fcpd(TunerConfig.without_plant_assumptions(), seed)
    if method == "random":
        return _random(seed)
    if method == "optuna-tpe":
        return _optuna_tpe(seed)
    raise ValueError(f"unknown method {method!r}; one of {', '.join(METHODS)}")


def run_print(method: str, F_r: float, seed: int, windows_n: int = WINDOWS_N,
              overrides: dict[str, Any] | None = None) -> PrintRecord:
    """One print of ``windows_n`` windows tuned by ``method`` (each window continues the
    last one's state), with one BLAS thread."""
    from threadpoolctl import threadpool_limits

    t = time.process_time()
    rec = PrintRecord(method, F_r, seed)
    with threadpool_limits(1):
        pr = Print(seed, F_r)
        ask, learn = make_method(method, seed, overrides, pr)
        for _ in range(windows_n):
            gains = ask()
            rmse, div = pr.window(gains)
            cost = math.inf if (div or not math.isfinite(rmse)) else rmse
            rec.incumbent.append(learn(gains, cost))
            rec.gains.append(gains)
            rec.rmse.append(cost)
            rec.sat.append(pr.last_sat)
            rec.tripped.append(div)
    rec.cpu_s = time.process_time() - t
    return rec


# ---------------- scoring ----------------


def regrets(rec: PrintRecord, f_star: float) -> list[float]:
    """The incumbent's true cost / f* − 1 after each window (inf without an incumbent)."""
    return [cached_true_cost(g, rec.F_r) / f_star - 1 if g is not None else math.inf
            for g in rec.incumbent]


def settled(regret: Sequence[float], band: float = SETTLE_BAND) -> int:
    """The first window (1-based) from which the regret stays within ``band`` to the end;
    len + 1 if it never does."""
    w = len(regret) + 1
    for i in range(len(regret) - 1, -1, -1):
        if regret[i] <= band:
            w = i + 1
        else:
            break
    return w


@dataclass(frozen=True)
class Summary:
    """One method's figures over its prints (regrets as fractions of f*, shares of all
    windows). ``regret_20_*`` is at window min(20, W)."""

    method: str
    seeds: int
    windows: int
    settle_median: float  # > windows: the median print never settles
    settle_p90: int
    regret_20_median: float
    regret_end_median: float
    regret_end_p90: float
    unstable_share: float
    tripped_share: float
    cpu_s_per_print: float


def summarize(method: str, records: Sequence[PrintRecord], f_star: float) -> Summary:
    """The table's row for ``method`` (as the tester's score.py computes it)."""
    regs = [regrets(r, f_star) for r in records]
    n = len(regs[0])
    settle = np.array([settled(reg) for reg in regs])
    r20 = [reg[min(20, n) - 1] for reg in regs]
    end = [reg[n - 1] for reg in regs]
    windows = sum(len(r.rmse) for r in records)
    unstable = sum(1 for r in records for s, t in zip(r.sat, r.tripped, strict=True)
                   if t or s > SAT_UNSTABLE)
    tripped = sum(sum(r.tripped) for r in records)
    # The project's P90 ("higher": an observed print, never one interpolated between two)
    # and median of windows (a never-settled upper middle print shows ">W"); the tester's
    # score.py interpolated the P90, which put the regret P90s published until 2026-12-21
    # 0.2-8.4 points low, and took a plain median (a review).
    p90_end = p90(end)
    return Summary(
        method=method, seeds=len(records), windows=n,
        settle_median=median_windows(settle, n),
        settle_p90=int(np.percentile(settle, 90, method="higher")),
        regret_20_median=float(np.median(r20)), regret_end_median=float(np.median(end)),
        regret_end_p90=p90_end,
        unstable_share=unstable / windows, tripped_share=tripped / windows,
        cpu_s_per_print=float(np.mean([r.cpu_s for r in records])))


def header(windows_n: int) -> str:
    at20 = min(20, windows_n)
    return (f"{'method':15s} {'seeds':>5s} {'settle med':>10s} {'settle P90':>10s}"
            f" {f'regret@{at20} med':>13s} {f'regret@{windows_n} med':>13s}"
            f" {f'regret@{windows_n} P90':>13s} {'unstable %':>10s} {'tripped %':>9s}"
            f" {'cpu s/print':>11s}")


def row(s: Summary, label: str | None = None) -> str:
    def shown(v: float) -> str:
        return f">{s.windows}" if v > s.windows else f"{v:g}"

    return (f"{label or s.method:15s} {s.seeds:5d} {shown(s.settle_median):>10s}"
            f" {shown(s.settle_p90):>10s} {s.regret_20_median * 100:12.1f}%"
            f" {s.regret_end_median * 100:12.1f}% {s.regret_end_p90 * 100:12.1f}%"
            f" {s.unstable_share * 100:9.1f}% {s.tripped_share * 100:8.1f}%"
            f" {s.cpu_s_per_print:11.1f}")


def find_f_star(records: Sequence[PrintRecord], F_r: float) -> tuple[float, np.ndarray]:
    """f* as score.py derives it: the best true cost of any incumbent in ``records``,
    refined by Nelder–Mead (200 evaluations) from the three best distinct ones."""
    from scipy.optimize import minimize

    costs: dict[str, float] = {}
    for r in records:
        for g in r.incumbent:
            if g is not None:
                costs[_key(g)] = cached_true_cost(g, F_r)
    items = sorted((v, k) for k, v in costs.items() if math.isfinite(v))
    if not items:
        raise ValueError("no incumbent with a finite true cost")
    starts = [np.array([float(x) for x in k.split(",")]) for _, k in items[:3]]
    fstar, xstar = items[0][0], starts[0]

    def obj(x: np.ndarray) -> float:
        c = cached_true_cost(np.clip(x, 0, BOX_HIGH).tolist(), F_r)
        return c if math.isfinite(c) else 1.0

    for x0 in starts:
        simplex = [x0] + [np.clip(x0 + np.eye(4)[i] * BOX_HIGH[i] * 0.05
                                  * (1 if x0[i] < BOX_HIGH[i] * 0.9 else -1), 0, BOX_HIGH)
                          for i in range(4)]
        res = minimize(obj, x0, method="Nelder-Mead",
                       options={"maxfev": 200, "xatol": 0.02, "fatol": 1e-7,
                                "initial_simplex": np.array(simplex)})
        if res.fun < fstar:
            fstar, xstar = float(res.fun), np.clip(res.x, 0, BOX_HIGH)
    return fstar, xstar


def _overrides(pairs: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"needs KEY=JSON pairs, got {pair!r}")
        out[key] = json.loads(value)
    TunerConfig(**out)  # refuses an unknown key or a bad value
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=16, help="prints per method (seeds 1..N)")
    ap.add_argument("--windows", type=int, default=WINDOWS_N, help="windows per print")
    ap.add_argument("--reference", type=float, default=0.3, help="F_r [N]")
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=JSON",
                    help="[tuner] settings for fcpd, e.g. model_drift=false")
    ap.add_argument("--find-f-star", action="store_true",
                    help="re-derive f* from the methods' incumbents (score.py's way)")
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.windows < 1:
        print("--seeds and --windows must be >= 1", file=sys.stderr)
        return 2
    try:
        overrides = _overrides(args.set)
    except (ValueError, TypeError) as exc:
        print(f"--set: {exc}", file=sys.stderr)
        return 2
    try:
        if "optuna-tpe" in args.methods:
            _optuna()
    except RuntimeError as exc:
        print(exc, file=sys.stderr)
        return 2
    F_r = args.reference
    if not args.find_f_star and F_r not in F_STAR:
        print(f"no f* measured for F_r = {F_r} N (only {', '.join(map(str, F_STAR))}):"
              " run with --find-f-star", file=sys.stderr)
        return 2
    runs: dict[str, list[PrintRecord]] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # as the tester's run_tuning.py did
        for method in args.methods:
            runs[method] = [run_print(method, F_r, s, args.windows,
                                      overrides if method in ("fcpd", "fcpd-trace") else None)
                            for s in range(1, args.seeds + 1)]
            if not args.find_f_star:
                if len(runs) == 1:
                    print(f"F_r = {F_r} N, f* = {F_STAR[F_r][0]:.5f} N")
                    print(header(args.windows))
                label = method + (f" {' '.join(args.set)}"
                                  if method in ("fcpd", "fcpd-trace") and args.set else "")
                print(row(summarize(method, runs[method], F_STAR[F_r][0]), label), flush=True)
    if args.find_f_star:
        fstar, x = find_f_star([r for rs in runs.values() for r in rs], F_r)
        print(f"F_r={F_r} N  f*={fstar:.5f} N at Kp={x[0]:.2f} Ki={x[1]:.2f} Kd={x[2]:.2f}"
              f" Kdd={x[3]:.2f}")
        print(f"reference controllers: warm-up (5,10,0,0)"
              f" {cached_true_cost((5.0, 10.0, 0.0, 0.0), F_r) / fstar:.2f} x f*, paper hand"
              f" tuning (50,50,0,0) {cached_true_cost((50.0, 50.0, 0.0, 0.0), F_r) / fstar:.2f}"
              " x f*")
        print(header(args.windows))
        for method, rs in runs.items():
            print(row(summarize(method, rs, fstar)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
