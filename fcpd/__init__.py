"""fcpd: the force-controlled printing daemon.

A PID holds the extrusion force of an FFF printer at a reference while a Bayesian optimiser
tunes its four gains during the print, one 10 s window per controller.
"""

__version__ = "0.1.0"
