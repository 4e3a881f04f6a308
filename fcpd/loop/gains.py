"""The gain set: the one value type the loop and the tuner share."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True, slots=True)
class Gains:
    """Four PID gains.

    Units: ``kp`` (mm³/s)/N, ``ki`` (mm³/s)/(N·s), ``kd`` and ``kdd`` (mm³/s)/(N/ms), i.e.
    they multiply the force derivative in N/ms (see ``ControlConfig.derivative_scale``).
    """

    kp: float
    ki: float
    kd: float
    kdd: float

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.kp, self.ki, self.kd, self.kdd)

    def as_dict(self) -> dict[str, float]:
        return asdict(self)

    def __str__(self) -> str:
        return f"Kp={self.kp:.2f} Ki={self.ki:.2f} Kd={self.kd:.2f} Kdd={self.kdd:.2f}"
