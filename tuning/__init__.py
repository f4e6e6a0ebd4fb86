"""Automatic gain tuning: gradients through the closed loop replace the manual tuning of Remark 7.

* :mod:`tuning.parameterisation` — unconstrained θ ↔ valid gains ((38) by construction)
* :mod:`tuning.objective` — the weighted, robust, NaN-free cost
* :mod:`tuning.optimize` — the optax loop with backtracking, validation, checkpoints
* :mod:`tuning.config` — the case file's ``[tuning]`` section
"""

from .objective import Objective
from .optimize import Settings, tune
from .parameterisation import Parameterisation

__all__ = ["Objective", "Parameterisation", "Settings", "tune"]
