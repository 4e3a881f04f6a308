"""The tuning methods the peer benchmark compares, behind one sequential ask/tell shape.

Every method tunes the same box (``[tuner.bounds]``) and deploys the same first controller,
the manual gains, in window 1 (the paper starts from a practitioner's controller), except
the relay autotune, whose window 1 is its relay experiment. The optimisers are given
ln(RMSE), the cost fcpd models by default, so none is handicapped by a raw scale that
spans 10×; TPE is rank-based and does not care.

"Incumbent" is what the method would deploy as its best after a window:

* fcpd: ``Tuner.best()`` (posterior mean over the controllers tried);
* random search, Optuna, scikit-optimize, bayesian-optimization: the best *observed*
  window, which is what ``study.best_trial``, ``OptimizeResult.x`` / ``Optimizer``'s
  best ``yi`` and ``BayesianOptimization.max`` return;
* relay autotune: the gains its rule computed, deployed from window 2 on.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from bench.fastplant import Lane, WindowResult
from fcpd.config import FcpdConfig, RelayConfig
from fcpd.loop.gains import Gains
from fcpd.tuner.bo import PriorTrial, Tuner
from fcpd.tuner.relay import RelayRule, relay_estimate, rule_gains
from fcpd.tuner.space import GAIN_NAMES, SearchSpace
from fcpd.tuner.tracemodel import WindowTrace

N_DESIGN = 5  # manual + 4 space-filling points, as fcpd's default (n_initial = 4)


class Method(Protocol):
    """A sequential tuner: one ``ask`` per window, then ``tell`` of its result."""

    def ask(self) -> Gains: ...

    def tell(self, gains: Gains, result: WindowResult) -> None: ...

    def incumbent(self) -> Gains: ...


class BestObserved:
    """The incumbent rule of the peers: the lowest window RMSE seen."""

    def __init__(self) -> None:
        self._best: tuple[float, Gains] | None = None

    def note(self, gains: Gains, rmse_n: float) -> None:
        if self._best is None or rmse_n < self._best[0]:
            self._best = (rmse_n, gains)

    def incumbent(self) -> Gains:
        assert self._best is not None
        return self._best[1]


def parse_overrides(pairs: Sequence[str]) -> dict[str, Any]:
    """Tuner config overrides from ``KEY=JSON`` strings (a benchmark's ``--set``); a pair
    without ``=`` or with a value that is not JSON raises ValueError naming it."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"--set needs KEY=JSON pairs, got {pair!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            raise ValueError(f"--set {pair!r}: {value!r} is not JSON (a string needs"
                             " quotes: key='\"text\"')") from None
    return out


class FcpdMethod:
    """fcpd's Tuner, as the daemon drives it (its incumbent: ``Tuner.best()``)."""

    def __init__(self, cfg: FcpdConfig, seed: int, prior: list[PriorTrial] | None = None,
                 tuner_overrides: dict[str, Any] | None = None, traces: bool = False) -> None:
        tcfg = cfg.tuner.model_copy(update=tuner_overrides or {})
        self.tuner = Tuner(tcfg, seed, reference_n=cfg.control.reference_n, prior=prior or [])
        self._inc: Gains | None = None
        # Tell each window with its trace (the trace model, fcpd.tuner.tracemodel), as the
        # daemon does; without, the Tuner sees the costs alone, as a Python API caller.
        self.wants_trace = traces
        self._control = cfg.control

    def ask(self) -> Gains:
        g = self.tuner.ask()
        # After a GP step, the incumbent over everything told so far is already known.
        b = self.tuner.best(refit=False)
        if b is not None and self.tuner.incumbent_current:
            self._inc = b.gains
        return g

    def tell(self, gains: Gains, result: WindowResult) -> None:
        trace = None
        if self.wants_trace and result.trace is not None:
            assert result.feed_trace is not None and result.speed_trace is not None
            trace = WindowTrace.of(result.trace, result.feed_trace, result.speed_trace,
                                   result.score_from, self._control.reference_n,
                                   self._control)
        self.tuner.tell(gains, result.rmse_n, trace)
        self._inc = None

    def incumbent(self) -> Gains:
        if self._inc is None:
            b = self.tuner.best(refit=True)
            assert b is not None
            self._inc = b.gains
        return self._inc


class RandomSearch(BestObserved):
    def __init__(self, cfg: FcpdConfig, seed: int) -> None:
        super().__init__()
        self.space = SearchSpace(cfg.tuner.bounds, 0.0)
        self.rng = np.random.default_rng(seed)
        self.first: Gains | None = Gains(**cfg.tuner.first_gains().model_dump())

    def ask(self) -> Gains:
        if self.first is not None:
            g, self.first = self.first, None
            return g
        return self.space.from_unit(self.rng.random(self.space.dim))

    def tell(self, gains: Gains, result: WindowResult) -> None:
        self.note(gains, result.rmse_n)


class OptunaTpe(BestObserved):
    """Optuna's multivariate TPE through its ask/tell interface."""

    def __init__(self, cfg: FcpdConfig, seed: int) -> None:
        import optuna

        super().__init__()
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        self.bounds = cfg.tuner.bounds
        self.study = optuna.create_study(
            sampler=optuna.samplers.TPESampler(seed=seed, multivariate=True,
                                               n_startup_trials=N_DESIGN))
        self.study.enqueue_trial(cfg.tuner.first_gains().model_dump())
        self._trial: Any = None

    def ask(self) -> Gains:
        self._trial = self.study.ask()
        v = [self._trial.suggest_float(n, *getattr(self.bounds, n)) for n in GAIN_NAMES]
        return Gains(*v)

    def tell(self, gains: Gains, result: WindowResult) -> None:
        self.study.tell(self._trial, math.log(result.rmse_n))
        self.note(gains, result.rmse_n)


class Skopt(BestObserved):
    """scikit-optimize ``Optimizer(GP, EI)``, ask/tell (what ``gp_minimize`` runs)."""

    def __init__(self, cfg: FcpdConfig, seed: int) -> None:
        from skopt import Optimizer

        super().__init__()
        b = cfg.tuner.bounds
        # Telling it the manual window uses up one of its initial points (they fall from
        # N_DESIGN to N_DESIGN - 1), so with N_DESIGN its first GP step comes at window 6,
        # as the others' does (with N_DESIGN - 1 it came at window 5).
        self.opt = Optimizer([tuple(getattr(b, n)) for n in GAIN_NAMES], base_estimator="GP",
                             acq_func="EI", n_initial_points=N_DESIGN, random_state=seed)
        self.first: Gains | None = Gains(**cfg.tuner.first_gains().model_dump())

    def ask(self) -> Gains:
        if self.first is not None:
            g, self.first = self.first, None
            return g
        return Gains(*(float(v) for v in self.opt.ask()))

    def tell(self, gains: Gains, result: WindowResult) -> None:
        self.opt.tell(list(gains.as_tuple()), math.log(result.rmse_n))
        self.note(gains, result.rmse_n)


class BayesOpt(BestObserved):
    """bayesian-optimization's ``BayesianOptimization`` (its default UCB acquisition)."""

    def __init__(self, cfg: FcpdConfig, seed: int) -> None:
        from bayes_opt import BayesianOptimization

        super().__init__()
        b = cfg.tuner.bounds
        self.opt = BayesianOptimization(f=None, pbounds={n: tuple(getattr(b, n))
                                                         for n in GAIN_NAMES},
                                        random_state=seed, verbose=0,
                                        allow_duplicate_points=True)
        self.first: Gains | None = Gains(**cfg.tuner.first_gains().model_dump())
        self.n = 0

    def ask(self) -> Gains:
        if self.first is not None:
            g, self.first = self.first, None
            return g
        p = self.opt.random_sample(1)[0] if self.n < N_DESIGN else self.opt.suggest()
        return Gains(*(float(p[n]) for n in GAIN_NAMES))

    def tell(self, gains: Gains, result: WindowResult) -> None:
        self.opt.register(params=dict(zip(GAIN_NAMES, gains.as_tuple(), strict=True)),
                          target=-math.log(result.rmse_n))
        self.n += 1
        self.note(gains, result.rmse_n)


# The relay's defaults are the daemon's ([tuner.relay], fcpd.config.RelayConfig): the
# hysteresis band as a fraction of F_r, and the transient skipped before measuring.
RELAY_HYSTERESIS = RelayConfig().hysteresis_fraction
RELAY_SKIP_S = RelayConfig().skip_s


def relay_gains(trace_n: np.ndarray, period_s: float, reference_n: float, amp_mm3_s: float,
                hyst_n: float, rule: RelayRule, cfg: FcpdConfig,
                skip_s: float = RELAY_SKIP_S, fallback: Gains | None = None,
                integral_rule: bool = False) -> Gains:
    """Ultimate gain and period from a relay trace, mapped to (Kp, Ki, Kd, 0) by ``rule``:
    the daemon's own math (fcpd.tuner.relay) run over the recorded trace. No oscillation:
    ``fallback``, by default the config's first controller. ``integral_rule``: Ki raised to
    the tuner's integral rule, as the daemon's relay does (the relay–Ziegler–Nichols peer
    leaves it out: the rule is fcpd's)."""
    est = relay_estimate(trace_n[round(skip_s / period_s):], period_s, reference_n,
                         amp_mm3_s, hyst_n)
    if est is None:
        return fallback or Gains(**cfg.tuner.first_gains().model_dump())
    t = cfg.tuner
    return rule_gains(est.ultimate_gain, est.period_s, rule, t.bounds,
                      cfg.control.derivative_scale,
                      min_ki_fraction=t.min_ki_fraction if integral_rule else 0.0,
                      integral_time_max_s=t.integral_time_max_s if integral_rule else None)


def relay_swing(cfg: FcpdConfig, lane: Lane) -> tuple[float, float, float]:
    """The relay's bias (the feed level the warm-up's integral found, clamped), amplitude
    and hysteresis band, as the daemon's relay sets them."""
    u_max = cfg.control.u_max_mm3_s
    bias = min(max(lane.integral_mm3_s, 0.0), u_max)
    relay = cfg.tuner.relay
    amp = relay.amplitude_fraction * min(bias, u_max - bias)
    return bias, amp, max(relay.hysteresis_fraction * lane.reference_n,
                          relay.min_hysteresis_n)


class RelayAutotune:
    """A relay experiment in window 1 (bias ± the largest symmetric amplitude), then the
    rule's controller for every later window, as M303 / PID_CALIBRATE leave it."""

    def __init__(self, cfg: FcpdConfig, seed: int, rule: RelayRule = "zn") -> None:
        self.cfg = cfg
        self.rule: RelayRule = rule
        self.gains: Gains | None = None

    def relay_window(self, lane: Lane) -> WindowResult:
        bias, amp, hyst = relay_swing(self.cfg, lane)
        res = lane.relay_window(bias, amp, hyst)
        assert res.trace is not None
        self.gains = relay_gains(res.trace, lane.period_s, lane.reference_n, amp, hyst,
                                 self.rule, self.cfg, self.cfg.tuner.relay.skip_s)
        return res

    def ask(self) -> Gains:
        assert self.gains is not None
        return self.gains

    def tell(self, gains: Gains, result: WindowResult) -> None:
        pass

    def incumbent(self) -> Gains:
        assert self.gains is not None
        return self.gains


class FcpdRelay(FcpdMethod):
    """fcpd as the daemon runs ``initial = "relay"``: the warm-up on
    ``[tuner.relay] warmup_gains``, a relay autotune in window 1 (never told to the tuner),
    then the Tuner with the relay's controller at the head of its cold design
    (``Tuner.seed_first``), or with the warm-up gains there when the relay gave none."""

    def __init__(self, cfg: FcpdConfig, seed: int) -> None:
        super().__init__(cfg, seed, tuner_overrides={"initial": "relay"})
        self.cfg = cfg
        self.warmup_gains = Gains(**cfg.tuner.relay.warmup_gains.model_dump())
        # The PID window 1 ran instead of a relay (no room for a swing), if it did.
        self.window1_gains: Gains | None = None

    def relay_window(self, lane: Lane) -> WindowResult:
        bias, amp, hyst = relay_swing(self.cfg, lane)
        if amp <= 0.0:
            # No room for a swing: the daemon runs the warm-up gains as a PID window.
            self.tuner.seed_first(self.warmup_gains)
            res = lane.window(self.warmup_gains)
            self.tell(self.warmup_gains, res)
            self.window1_gains = self.warmup_gains
            return res
        res = lane.relay_window(bias, amp, hyst)
        assert res.trace is not None
        relay = self.cfg.tuner.relay
        seed = relay_gains(res.trace, lane.period_s, lane.reference_n, amp, hyst, relay.rule,
                           self.cfg, relay.skip_s, fallback=self.warmup_gains,
                           integral_rule=True)
        self.tuner.seed_first(seed)
        self._inc = seed  # what the daemon would run if tuning stopped after window 1
        return res

    def incumbent(self) -> Gains:
        if self._inc is None and self.tuner.n_observations == 0:
            raise RuntimeError("fcpd-relay: no incumbent before the relay window")
        return super().incumbent()


# fcpd without its epsilon-PF exploration steps: expected improvement on every GP step,
# as in the paper (docs/tuner.md).
PURE_EI = {"explore_probability": 0.0}
# fcpd without the drift model (no time input): what the default costs, or saves, on a
# plant whose windows do not drift, such as one a user brings through the Python API.
NO_DRIFT_MODEL = {"model_drift": False}
FACTORIES: dict[str, Callable[[FcpdConfig, int], Method | RelayAutotune | FcpdRelay]] = {
    "fcpd": FcpdMethod,
    "fcpd-pure-ei": lambda cfg, seed: FcpdMethod(cfg, seed, tuner_overrides=PURE_EI),
    "fcpd-no-drift-model": lambda cfg, seed: FcpdMethod(cfg, seed,
                                                        tuner_overrides=NO_DRIFT_MODEL),
    "fcpd-relay": FcpdRelay,
    # The trace model (docs/tuner.md, "The window's trace as a model"): each window told
    # with its force, feed and head-speed trace.
    "fcpd-trace": lambda cfg, seed: FcpdMethod(cfg, seed, traces=True),
    "random": RandomSearch,
    "optuna-tpe": OptunaTpe,
    "skopt-gp": Skopt,
    "bayes-opt": BayesOpt,
    "relay-zn": lambda cfg, seed: RelayAutotune(cfg, seed, "zn"),
    "relay-tl": lambda cfg, seed: RelayAutotune(cfg, seed, "tl"),
}
METHODS = tuple(FACTORIES)


def make(name: str, cfg: FcpdConfig, seed: int) -> Method | RelayAutotune | FcpdRelay:
    """The method ``name`` for one run at ``seed``."""
    if name not in FACTORIES:
        raise ValueError(f"unknown method {name!r}; known: {', '.join(METHODS)}")
    return FACTORIES[name](cfg, seed)


def run(method: Method | RelayAutotune | FcpdRelay, cfg: FcpdConfig, seed: int,
        windows: int, window: Callable[[Gains], WindowResult] | None = None,
        ) -> list[dict[str, Any]]:
    """One simulated print tuned by ``method``: a record per window. ``window``: what a
    window with given gains returns, instead of the simulated print (bench.noise_ceiling's
    synthetic costs; no relay window then)."""
    relay = isinstance(method, (RelayAutotune, FcpdRelay))
    lane: Lane | None = None
    if window is None:
        lane = Lane(cfg, seed)
        # fcpd's relay warms up on its gentle gains; the relay peers on the manual
        # controller, as their published rows were measured.
        lane.warmup(method.warmup_gains if isinstance(method, FcpdRelay) else None)
        window = lane.window
    out: list[dict[str, Any]] = []
    for w in range(windows):
        if relay and w == 0:
            assert isinstance(method, (RelayAutotune, FcpdRelay))
            if lane is None:
                raise ValueError("a relay window needs the simulated print")
            res = method.relay_window(lane)
            # A relay's record has zero gains, as the daemon's has; a PID run instead
            # records its own.
            ran = method.window1_gains if isinstance(method, FcpdRelay) else None
            g = ran or Gains(0, 0, 0, 0)
        else:
            g = method.ask()
            # The incumbent after the previous window, read after this ask: fcpd's ask has
            # just fitted the GP to everything told so far, so it costs no extra fit.
            if out:
                out[-1]["incumbent"] = list(method.incumbent().as_tuple())
            res = (lane.window(g, keep_trace=True)
                   if lane is not None and getattr(method, "wants_trace", False) else window(g))
            method.tell(g, res)
        out.append({"gains": list(g.as_tuple()), "rmse_n": res.rmse_n,
                    "max_abs_error_n": res.max_abs_error_n, "incumbent": None})
    out[-1]["incumbent"] = list(method.incumbent().as_tuple())
    return out
