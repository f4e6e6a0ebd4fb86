"""The plant: the reduced PHA model, eq. (10), with smooth friction (14) and disturbance (73).

    ẋ1 = x2
    ẋ2 = a1·x3 + d1,                 d1 = (−F_f(x2) − F_l + F_d(t, x2)) / m
    ε·ẋ3 = b1·u − b2·x2 − b3·x3 + d2

x1 = y [m], x2 = ẏ [m/s], x3 = p1 − p2 [Pa], u [V]. The load force F_l and the physical matched
uncertainty d2 are zero in the paper's simulation and here. The plant always uses its true
coefficients; the controller's (mismatched) view is in :func:`phajax.params.model_coefficients`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from .params import Coefficients, Disturbance, Friction, PlantParams, coefficients


class PlantState(NamedTuple):
    x1: jnp.ndarray  # position y [m]
    x2: jnp.ndarray  # velocity [m/s]
    x3: jnp.ndarray  # load pressure p1 − p2 [Pa]


def friction_force(f: Friction, v) -> jnp.ndarray:
    """Eq. (14) [N]."""
    return f.g1 * (jnp.tanh(f.g2 * v) - jnp.tanh(f.g3 * v)) + f.g4 * jnp.tanh(f.g5 * v) + f.g6 * v


def disturbance_force(d: Disturbance, t, v) -> jnp.ndarray:
    """Eq. (73) [N]."""
    return d.amplitude * jnp.tanh(d.sharpness * v) * jnp.sin(2.0 * jnp.pi * d.frequency * t)


def mismatched_uncertainty(p: PlantParams, t, x: PlantState) -> jnp.ndarray:
    """d1 of eq. (10) [m/s²]."""
    return (-friction_force(p.friction, x.x2) + disturbance_force(p.disturbance, t, x.x2)) / p.m


def rhs(p: PlantParams, t, x: PlantState, u, c: Coefficients | None = None) -> PlantState:
    """Time derivative of the plant state under input ``u`` [V].

    ``c`` are the plant's true coefficients at ``x.x1``, computed here if not given.
    """
    if c is None:
        c = coefficients(p, x.x1)
    d1 = mismatched_uncertainty(p, t, x)
    return PlantState(
        x1=x.x2,
        x2=c.a1 * x.x3 + d1,
        x3=(c.b1 * u - c.b2 * x.x2 - c.b3 * x.x3) * c.beta_e,
    )
