"""The simulated printer: plant, tower motion and sensor behind the HAL interfaces."""

from fcpd.hal.sim.motion import TowerMotion
from fcpd.hal.sim.plant import ExtruderPlant
from fcpd.hal.sim.printer import SimulatedPrinter
from fcpd.hal.sim.sensor import SensorModel

__all__ = ["ExtruderPlant", "SensorModel", "SimulatedPrinter", "TowerMotion"]
