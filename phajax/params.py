"""Parameter pytrees: the physical plant, the controller's model of it, and the constraint.

Everything is SI: metres, seconds, pascals, newtons, volts. The paper's mm appear only at the
edges (case-file comments, reports, plots).

Physical constants live here; controller gains live beside each controller in
:mod:`phajax.controllers`; evolving state lives in :mod:`phajax.simulate`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp


class Friction(NamedTuple):
    """Smooth friction model, eq. (14) of the paper.

    F_f(v) = g1·[tanh(g2·v) − tanh(g3·v)] + g4·tanh(g5·v) + g6·v   [N], v in m/s.
    """

    g1: jnp.ndarray  # Stribeck amplitude f_s − f_c [N]
    g2: jnp.ndarray  # Stribeck sharpness [s/m]
    g3: jnp.ndarray  # 1 / Stribeck velocity [s/m]
    g4: jnp.ndarray  # Coulomb level f_c [N]
    g5: jnp.ndarray  # Coulomb sharpness [s/m]
    g6: jnp.ndarray  # viscous coefficient f_v [N·s/m]


class Disturbance(NamedTuple):
    """External force, eq. (73): F_d = amplitude·tanh(sharpness·v)·sin(2π·frequency·t) [N].

    The case-file kind ``"none"`` is this with ``amplitude = 0``.
    """

    amplitude: jnp.ndarray  # [N]
    sharpness: jnp.ndarray  # [s/m]
    frequency: jnp.ndarray  # [Hz]


class PlantParams(NamedTuple):
    """The pump-controlled actuator, eq. (10), with the constants of section 5.1 as defaults."""

    m: jnp.ndarray  # moving mass [kg]
    A: jnp.ndarray  # ram area [m²]
    D: jnp.ndarray  # pump displacement [m³/rev]
    Km: jnp.ndarray  # motor speed per volt [rev/(s·V)]
    V01: jnp.ndarray  # chamber-1 volume at y = 0, pipes included [m³]
    V02: jnp.ndarray  # chamber-2 volume at y = 0, pipes included [m³]
    beta_e: jnp.ndarray  # effective bulk modulus [Pa]; ε = 1/β_e
    Ct: jnp.ndarray  # total leakage coefficient C_tlc + C_tlp [m³/(s·Pa)]
    friction: Friction
    disturbance: Disturbance


class Mismatch(NamedTuple):
    """Factors by which the controller's b1, b2, b3 differ from the plant's (paper: 0.85, 0.80, 0.70)."""

    b1: jnp.ndarray
    b2: jnp.ndarray
    b3: jnp.ndarray


class ModelParams(NamedTuple):
    """What the controller and the observers believe: nominal plant constants and the b-mismatch.

    Friction and disturbance inside ``nominal`` are never read by a controller.
    """

    nominal: PlantParams
    mismatch: Mismatch


class Coefficients(NamedTuple):
    """The coefficients of eq. (10) at one position x1."""

    a1: jnp.ndarray  # A/m [m²/kg]
    eps: jnp.ndarray  # 1/β_e [1/Pa]
    b1: jnp.ndarray  # D·Km·(1/V1 + 1/V2) [1/(s·V)]
    b2: jnp.ndarray  # A·(1/V1 + 1/V2) [1/m]
    b3: jnp.ndarray  # Ct·(1/V1 + 1/V2) [1/(s·Pa)]


def _f(x) -> jnp.ndarray:
    return jnp.asarray(x, dtype=float)


def paper_friction() -> Friction:
    """γ1…γ6 of section 5.1."""
    return Friction(_f(50.0), _f(150.0), _f(30.0), _f(200.0), _f(100.0), _f(300.0))


def paper_disturbance() -> Disturbance:
    """F_d = 50·tanh(500·ẏ)·sin(2πt) N, eq. (73)."""
    return Disturbance(_f(50.0), _f(500.0), _f(1.0))


def no_disturbance() -> Disturbance:
    return Disturbance(_f(0.0), _f(500.0), _f(1.0))


def paper_plant() -> PlantParams:
    """The nominal plant of section 5.1 (after ref. [46])."""
    return PlantParams(
        m=_f(8.0),
        A=_f(6.4e-4),
        D=_f(6e-6),
        Km=_f(4.17),
        V01=_f(4.7e-4),
        V02=_f(5.1e-4),
        beta_e=_f(1e9),
        Ct=_f(5e-13),
        friction=paper_friction(),
        disturbance=paper_disturbance(),
    )


def paper_mismatch() -> Mismatch:
    return Mismatch(_f(0.85), _f(0.80), _f(0.70))


def no_mismatch() -> Mismatch:
    return Mismatch(_f(1.0), _f(1.0), _f(1.0))


def coefficients(p: PlantParams, x1) -> Coefficients:
    """a1, ε, b1, b2, b3 of eq. (10) at position ``x1`` [m] for the constants ``p``."""
    inv_vol = 1.0 / (p.V01 + p.A * x1) + 1.0 / (p.V02 - p.A * x1)
    return Coefficients(
        a1=p.A / p.m,
        eps=1.0 / p.beta_e,
        b1=p.D * p.Km * inv_vol,
        b2=p.A * inv_vol,
        b3=p.Ct * inv_vol,
    )


def model_coefficients(model: ModelParams, x1) -> Coefficients:
    """The coefficients the controller uses: nominal ones with b1, b2, b3 scaled by the mismatch."""
    c = coefficients(model.nominal, x1)
    mm = model.mismatch
    return c._replace(b1=c.b1 * mm.b1, b2=c.b2 * mm.b2, b3=c.b3 * mm.b3)
