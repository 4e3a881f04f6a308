"""The plants the tuner benchmarks run on: fcpd's default and perturbed ones.

The perturbed plants are there so that no figure depends on the default plant's constants:
a stiffer, slower, higher-gain extruder moves the optimum (Kp in particular) well away
from where it is on the default plant.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from fcpd.config import FcpdConfig, load_default_config

PLANTS: dict[str, dict[str, Any]] = {
    "default": {},
    # 1.5× the spring stiffness, a 40 % longer actuator delay and a more viscous melt
    # (C = 0.30 N instead of 0.23 N): more loop gain, less phase margin.
    "stiff": {"sim": {"plant": {"k_ref_n_mm": 30.0, "c_n": 0.30},
                      "actuator": {"delay_s": 0.007}}},
    # The default plant with a steady sensor zero (no drift): isolates the tuner from the
    # non-stationarity the drift adds to a print.
    "nodrift": {"sim": {"sensor": {"drift_per_10s_n": 0.0}}},
    # Half the stiffness, a slower sensor and more noise: the optimum wants more gain.
    "soft": {"sim": {"plant": {"k_ref_n_mm": 10.0, "c_n": 0.18},
                     "sensor": {"delay_s": 0.004, "noise_rms_n": 0.005}}},
}


# A family of random plants, "family-1", "family-2", ...: each constant of the plant drawn
# log-uniformly (the drift uniformly) within a range around fcpd's default, independently,
# so that a figure over the family does not rest on one plant's constants. The ranges are
# those a real extruder's could plausibly span (docs/plant-model.md: stiffness and actuator
# delay move the optimum most); the draws are fixed by the plant's number.
FAMILY_PREFIX = "family-"
FAMILY_SEED = 20261218
# (section, key, low, high): drawn log-uniformly in [low, high].
FAMILY_RANGES: tuple[tuple[str, str, float, float], ...] = (
    ("plant", "k_ref_n_mm", 12.0, 32.0),
    ("plant", "c_n", 0.17, 0.32),
    ("plant", "n", 0.30, 0.50),
    ("plant", "gamma", 0.20, 0.50),
    ("plant", "slow_compliance_mm3_n", 0.03, 0.12),
    ("plant", "slow_tau_s", 0.5, 2.0),
    ("actuator", "delay_s", 0.003, 0.008),
    ("actuator", "ripple_tooth_frac", 0.01, 0.04),
    ("actuator", "ripple_ecc_frac", 0.015, 0.06),
    ("sensor", "delay_s", 0.001, 0.004),
    ("sensor", "noise_rms_n", 0.0015, 0.006),
)
# The sensor's zero drift, uniform: a sensor whose zero holds (0) is as plausible as one
# that drifts twice as fast as the default's 5 mN per window.
FAMILY_DRIFT_N = (0.0, 0.010)


def family_plant(index: int) -> dict[str, Any]:
    """The config overrides of plant ``family-<index>`` (index >= 1)."""
    if index < 1:
        raise ValueError(f"family plants are numbered from 1, got {index}")
    rng = np.random.default_rng([FAMILY_SEED, index])
    sim: dict[str, dict[str, float]] = {"plant": {}, "actuator": {}, "sensor": {}}
    for section, key, low, high in FAMILY_RANGES:
        value = math.exp(rng.uniform(math.log(low), math.log(high)))
        sim[section][key] = float(f"{value:.4g}")
    sim["sensor"]["drift_per_10s_n"] = float(f"{rng.uniform(*FAMILY_DRIFT_N):.4g}")
    return {"sim": sim}


def plant_overrides(name: str) -> dict[str, Any]:
    """The config overrides of plant ``name``: one of ``PLANTS`` or ``family-<n>``."""
    if name in PLANTS:
        return PLANTS[name]
    if name.startswith(FAMILY_PREFIX):
        suffix = name[len(FAMILY_PREFIX):]
        if suffix.isdigit() and int(suffix) >= 1:
            return family_plant(int(suffix))
    raise ValueError(f"unknown plant {name!r}; known: {', '.join(PLANTS)},"
                     f" or {FAMILY_PREFIX}N (N >= 1) for the random family")


def plant_config(name: str, reference_n: float) -> FcpdConfig:
    """The default config with plant ``name`` (:func:`plant_overrides`) and the reference
    force ``reference_n``."""
    over = plant_overrides(name)
    base = load_default_config()
    data = base.model_dump()
    _merge(data, over)
    data["control"]["reference_n"] = reference_n
    return FcpdConfig.model_validate(data)


def _merge(into: dict[str, Any], over: dict[str, Any]) -> None:
    for k, v in over.items():
        if isinstance(v, dict):
            _merge(into[k], v)
        else:
            into[k] = v
