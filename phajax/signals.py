"""The signals that pass between plant, observers and controllers.

Keeping them as small named tuples makes the closed loop read as measure → observe → control →
integrate, and lets a new sensor model (the virtual rig) change what is measured without touching
the control laws.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax.numpy as jnp


class Measurement(NamedTuple):
    """What the controller sees. In the core simulator: the plant state itself."""

    y: jnp.ndarray  # position [m]
    v: jnp.ndarray  # velocity [m/s]
    dp: jnp.ndarray  # load pressure p1 − p2 [Pa]


class Estimates(NamedTuple):
    """Disturbance-observer outputs."""

    d1_hat: jnp.ndarray  # [m/s²]
    d2_hat: jnp.ndarray  # [1/s] (the ε-scaled pressure equation's units)


class ControlOutput(NamedTuple):
    """What a control law returns at one instant.

    ``parts`` holds named internal signals for the trajectory (e.g. SPC's s, u_s, u_f, η1);
    ``barrier_ratio`` is |s|/ρ for a law with a barrier, ``None`` otherwise;
    ``state_dot`` is the time derivative of the law's own state (``()`` when it has none).
    """

    u: jnp.ndarray
    parts: dict
    barrier_ratio: Optional[jnp.ndarray]
    state_dot: object
