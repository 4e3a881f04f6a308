"""The plants the tuner benchmarks run on: fcpd's default and perturbed ones.

The perturbed plants are there so that no figure depends on the default plant's constants:
a stiffer, slower, higher-gain extruder moves the optimum (Kp in particular) well away
from where it is on the default plant.
"""

from __future__ import annotations

from typing import Any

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


def plant_config(name: str, reference_n: float) -> FcpdConfig:
    """The default config with plant ``name`` and the reference force ``reference_n``."""
    if name not in PLANTS:
        raise ValueError(f"unknown plant {name!r}; known: {', '.join(PLANTS)}")
    base = load_default_config()
    data = base.model_dump()
    _merge(data, PLANTS[name])
    data["control"]["reference_n"] = reference_n
    return FcpdConfig.model_validate(data)


def _merge(into: dict[str, Any], over: dict[str, Any]) -> None:
    for k, v in over.items():
        if isinstance(v, dict):
            _merge(into[k], v)
        else:
            into[k] = v
