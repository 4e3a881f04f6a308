"""Which controllers a 10 s window can judge: the tuner's rule on integral action.

A gain swap is bumpless, so a new controller starts with the integral term its predecessor
built. One with weak integral action (a long integral time Ti = Kp / Ki) then rides on that
term for the whole window and scores as well as any, although on its own it recovers from a
disturbance, or finds the feed level at the start of a print, slowly or never. Measured on
the simulated tower at 0.3 N (Kp 22.9, Kd 32.6): Ki = 0 scores 0.98 × the optimum right
after a good controller and 5.3 × once it has to find the feed level itself; at the end of
one 60-window run the tuner's favourite, Ki = 5 (Ti ≈ 4.3 s), scored 0.80 × in the print and
1.43 × when deployed. Such windows teach the model the wrong lesson, so the tuner neither
proposes nor deploys them:

    Ki ≥ max(min_ki_fraction × (range of Ki), Kp / integral_time_max_s)

The default Ti limit, 2 s, is a fifth of the default window: a controller that obeys it
has settled its integral well inside the window that judges it. The optima found on the
default simulated plant at 0.1–0.4 N have Ti of 1.6–2.1 s, where the cost is flat in Ki:
the one just outside the rule is 0.05 % better than the nearest point inside
(docs/tuner.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

KP_COLUMN, KI_COLUMN = 0, 1  # (kp, ki, kd, kdd) in the unit cube
ROUNDING_TOL = 1e-6  # in unit coordinates


@dataclass(frozen=True)
class IntegralRule:
    """Ki's lower limit as a function of Kp, on unit-cube coordinates (plain data, so it can
    cross a process boundary with a ``suggest`` call)."""

    kp_low: float
    kp_high: float
    ki_low: float
    ki_high: float
    min_ki_fraction: float = 0.1
    integral_time_max_s: float | None = 2.0

    def ki_floor_unit(self, kp_unit: np.ndarray) -> np.ndarray:
        """The smallest allowed Ki (unit coordinates) for each Kp (unit coordinates)."""
        floor = np.full(np.shape(kp_unit), self.min_ki_fraction)
        if self.integral_time_max_s is not None:
            kp = self.kp_low + np.asarray(kp_unit) * (self.kp_high - self.kp_low)
            need = (kp / self.integral_time_max_s - self.ki_low) / (self.ki_high - self.ki_low)
            floor = np.maximum(floor, need)
        out: np.ndarray = np.minimum(floor, 1.0)
        return out

    def ki_floor(self, kp: float) -> float:
        """The smallest allowed Ki for ``kp``, both in the gains' own units (at most the
        box's top, as :meth:`ki_floor_unit`)."""
        kp_unit = (kp - self.kp_low) / (self.kp_high - self.kp_low)
        floor_unit = float(self.ki_floor_unit(np.array([kp_unit]))[0])
        return self.ki_low + floor_unit * (self.ki_high - self.ki_low)

    def unmet(self) -> str | None:
        """Why the rule allows no Ki at all within the box (the least Kp already needs
        more than Ki's upper bound), or None. Where it fails only for the larger Kp, the
        rule asks for the most Ki the box allows there."""
        if self.integral_time_max_s is None:
            return None
        need = self.kp_low / self.integral_time_max_s
        if need <= self.ki_high + 1e-12 * max(1.0, abs(self.ki_high)):
            return None
        return (f"the integral rule needs Ki >= Kp / integral_time_max_s = {need:g} at the"
                f" least Kp ({self.kp_low:g}), above Ki's upper bound {self.ki_high:g}:"
                " raise [tuner.bounds] ki, lower kp, raise integral_time_max_s, or set it to 0"
                " to turn this floor off")

    def ok(self, X: np.ndarray) -> np.ndarray:
        """Which rows of ``X`` (gains first, in unit coordinates) obey the rule."""
        X = np.atleast_2d(X)
        # The tolerance covers SearchSpace.from_unit's rounding (6 decimals of a gain, 1e-8
        # of a 0-50 range): a point lifted onto the floor and rounded landed 1e-8 below it
        # and was then no deployable incumbent (the trace model lifts many onto it).
        ok: np.ndarray = X[:, KI_COLUMN] >= self.ki_floor_unit(X[:, KP_COLUMN]) - ROUNDING_TOL
        return ok

    def lift(self, X: np.ndarray) -> np.ndarray:
        """``X`` with Ki raised to the floor where it is below (the nearest allowed point
        with the same Kp, Kd and Kdd)."""
        X = np.array(X, dtype=float, copy=True)
        flat = X.ndim == 1
        X2 = np.atleast_2d(X)
        X2[:, KI_COLUMN] = np.maximum(X2[:, KI_COLUMN], self.ki_floor_unit(X2[:, KP_COLUMN]))
        return X2[0] if flat else X2


NO_RULE = IntegralRule(0.0, 1.0, 0.0, 1.0, min_ki_fraction=0.0, integral_time_max_s=None)
