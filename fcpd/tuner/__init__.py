"""The tuner: GP surrogate, expected improvement and the ask/tell API."""

from fcpd.tuner.bo import Incumbent, Tuner, suggest

__all__ = ["Incumbent", "Tuner", "suggest"]
