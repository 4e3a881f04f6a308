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
        return " ".join(f"{name}={_shown(v)}" for name, v in
                        zip(("Kp", "Ki", "Kd", "Kdd"), self.as_tuple(), strict=True))


def _shown(v: float) -> str:
    """Two decimals, as the window lines show gains; a gain under 0.01 (a box in other
    units) in three significant digits, which "0.00" hid (found by review)."""
    return f"{v:.2f}" if v == 0 or abs(v) >= 0.01 else f"{v:.3g}"
