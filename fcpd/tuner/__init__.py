"""The tuner: GP surrogate, expected improvement and the ask/tell API.

``Tuner``, ``PriorTrial``, ``Incumbent`` and ``suggest`` load the GP stack (scipy,
scikit-learn: 1-2 s) on first use, so ``fcpd.tuner.store`` and ``fcpd trials`` start
without it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from fcpd.tuner.bo import Incumbent, PriorTrial, Tuner, suggest

__all__ = ["Incumbent", "PriorTrial", "Tuner", "suggest"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        from fcpd.tuner import bo

        return getattr(bo, name)
    raise AttributeError(f"module 'fcpd.tuner' has no attribute {name!r}")
