"""The extruder plant: "compress, then flow out".

The drive gear, the filament, the sensor's flexure and the melt form a spring that the feed
charges and the nozzle drains::

    A_f/k(F) · dF/dt = q_in − q_out(F, V) − dV_slow/dt

* outflow, a power law squeezed by the head speed V (bead width w = q / (V_eff·h)):
  ``q_out = Q_ref·((F − F_fric)₊/C)^(1/(n+m))·(V_eff/V_ref)^(m/(n+m))``, V_eff = √(V² + V0²);
* stiffness that rises with force: ``k(F) = k_ref·((F + F_k0)/F_ref)^γ``;
* a slow viscoelastic compliance in series, ``dV_slow/dt = (c_slow·F − V_slow)/τ_slow``,
  which leaves the static map alone but makes the force creep for about a second;
* the actuator: the command clamped to [0, u_max], slew-limited, delayed by T_act, then
  modulated by gear-tooth and eccentricity ripple whose phases advance with filament fed.

Explicit Euler with ``substeps`` steps per control period. All state is plain floats: this
runs once per tick in pure Python and must stay cheap.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Protocol

from fcpd.config import ActuatorConfig, PlantConfig


class SpeedProfile(Protocol):
    """Head speed over print time (the tower, a G-code plan, a constant for tests)."""

    def speed_at(self, t_s: float) -> float: ...


def filament_area_mm2(diameter_mm: float) -> float:
    return math.pi * (diameter_mm / 2) ** 2


class ExtruderPlant:
    """Force dynamics of the extruder under a feed command and a head-speed profile."""

    def __init__(
        self,
        plant: PlantConfig,
        actuator: ActuatorConfig,
        motion: SpeedProfile,
        period_s: float,
        ripple_phases: tuple[float, float] = (0.0, 0.0),
        initial_force_n: float = 0.0,
    ) -> None:
        self.p = plant
        self.act = actuator
        self.motion = motion
        self.period_s = period_s
        self.area_mm2 = filament_area_mm2(plant.filament_diameter_mm)
        self._h = period_s / plant.substeps
        self._inv_nm = 1.0 / (plant.n + plant.m)
        self._v_exp = plant.m / (plant.n + plant.m)
        delay_ticks = round(actuator.delay_s / period_s)
        self._cmd_delay: deque[float] = deque([0.0] * delay_ticks)
        self._phi_tooth, self._phi_ecc = ripple_phases
        self.t_s = 0.0
        self.force_n = initial_force_n
        self.v_slow_mm3 = plant.slow_compliance_mm3_n * initial_force_n
        self.u_act_mm3_s = 0.0
        self.fed_mm = 0.0
        self.q_out_mm3_s = 0.0

    # -- static map ---------------------------------------------------------------------
    def outflow_mm3_s(self, force_n: float, head_speed_mm_s: float) -> float:
        """Nozzle outflow at a force and head speed (the inverted static map)."""
        p = self.p
        excess = force_n - p.f_fric_n
        if excess <= 0.0:
            return 0.0
        v_eff = math.sqrt(head_speed_mm_s * head_speed_mm_s + p.v0_mm_s * p.v0_mm_s)
        # Annotated local: float ** float is typed Any (it may be complex); here it is not.
        q: float = (
            p.q_ref_mm3_s * (excess / p.c_n) ** self._inv_nm * (v_eff / p.v_ref_mm_s) ** self._v_exp
        )
        return q

    def static_force_n(self, q_mm3_s: float, head_speed_mm_s: float) -> float:
        """Steady-state force for a constant flow and head speed (the static map)."""
        p = self.p
        v_eff = math.sqrt(head_speed_mm_s**2 + p.v0_mm_s**2)
        w_ratio = (q_mm3_s / (v_eff * p.layer_height_mm)) / (
            p.q_ref_mm3_s / (p.v_ref_mm_s * p.layer_height_mm)
        )
        f: float = p.f_fric_n + p.c_n * (q_mm3_s / p.q_ref_mm3_s) ** p.n * w_ratio**p.m
        return f

    def stiffness_n_mm(self, force_n: float) -> float:
        p = self.p
        k: float = p.k_ref_n_mm * ((force_n + p.f_k0_n) / p.f_ref_n) ** p.gamma
        return k

    # -- dynamics -----------------------------------------------------------------------
    def step(self, u_cmd_mm3_s: float) -> float:
        """Advance one control period with the command just sent; return the true force."""
        p, act = self.p, self.act
        # Actuator: delay line, then clamp and slew on the drive itself.
        if self._cmd_delay:
            self._cmd_delay.append(u_cmd_mm3_s)
            u = self._cmd_delay.popleft()
        else:
            u = u_cmd_mm3_s
        u = min(max(u, 0.0), act.u_max_mm3_s)
        dmax = act.slew_mm3_s2 * self.period_s
        u_act = self.u_act_mm3_s
        u_act += min(max(u - u_act, -dmax), dmax)
        self.u_act_mm3_s = u_act

        # The hot loop: constants hoisted, the outflow and stiffness laws inlined (the
        # same formulas as outflow_mm3_s and stiffness_n_mm, which the tests compare).
        h = self._h
        f = self.force_n
        v_slow = self.v_slow_mm3
        fed = self.fed_mm
        t = self.t_s
        c_slow = p.slow_compliance_mm3_n
        inv_tau_slow = 1.0 / p.slow_tau_s
        f_fric, inv_c, v0_sq = p.f_fric_n, 1.0 / p.c_n, p.v0_mm_s * p.v0_mm_s
        inv_nm = self._inv_nm
        half_v_exp = 0.5 * self._v_exp  # (V² + V0²)^(e/2) = V_eff^e, without the sqrt
        q_scale = p.q_ref_mm3_s * p.v_ref_mm_s ** -self._v_exp
        k_gain = h / self.area_mm2 * p.k_ref_n_mm
        f_k0, inv_f_ref, gamma = p.f_k0_n, 1.0 / p.f_ref_n, p.gamma
        fed_per_q = h / self.area_mm2
        w_tooth = 2.0 * math.pi / act.ripple_tooth_mm
        w_ecc = 2.0 * math.pi / act.ripple_ecc_mm
        a_tooth, a_ecc = act.ripple_tooth_frac, act.ripple_ecc_frac
        phi_tooth, phi_ecc = self._phi_tooth, self._phi_ecc
        speed_at = self.motion.speed_at
        sin = math.sin
        q_out = 0.0
        for _ in range(p.substeps):
            q_in = u_act * (1.0 + a_tooth * sin(w_tooth * fed + phi_tooth)
                            + a_ecc * sin(w_ecc * fed + phi_ecc))
            excess = f - f_fric
            if excess > 0.0:
                v = speed_at(t)
                q_out = q_scale * (excess * inv_c) ** inv_nm * (v * v + v0_sq) ** half_v_exp
            else:
                q_out = 0.0
            dv_slow = (c_slow * f - v_slow) * inv_tau_slow
            f += k_gain * ((f + f_k0) * inv_f_ref) ** gamma * (q_in - q_out - dv_slow)
            f = max(f, 0.0)
            v_slow += h * dv_slow
            fed += fed_per_q * q_in
            t += h
        self.force_n = f
        self.v_slow_mm3 = v_slow
        self.fed_mm = fed
        self.q_out_mm3_s = q_out
        self.t_s = t
        return f
