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
    """The coefficients of eq. (10) at one position x1, with the reciprocals the laws need.

    The reciprocals let the plant, observers and laws multiply where the paper divides: under
    XLA:CPU every division with several users ends a fusion, and the loop's speed is set by the
    number of fusions per step (docs/performance.md).
    """

    a1: jnp.ndarray  # A/m [m²/kg]
    eps: jnp.ndarray  # 1/β_e [1/Pa]
    b1: jnp.ndarray  # D·Km·(1/V1 + 1/V2) [1/(s·V)]
    b2: jnp.ndarray  # A·(1/V1 + 1/V2) [1/m]
    b3: jnp.ndarray  # Ct·(1/V1 + 1/V2) [1/(s·Pa)]
    inv_a1: jnp.ndarray  # 1/a1
    beta_e: jnp.ndarray  # 1/ε [Pa]
    inv_b1: jnp.ndarray  # 1/b1
    inv_b3: jnp.ndarray  # 1/b3


class Constants(NamedTuple):
    """The position-independent parts of the coefficients, computed once per run (outside the scan)."""

    a1: jnp.ndarray
    inv_a1: jnp.ndarray
    eps: jnp.ndarray
    beta_e: jnp.ndarray
    DKm: jnp.ndarray  # D·Km, times any b1 mismatch
    inv_DKm: jnp.ndarray
    A2: jnp.ndarray  # A in b2, times any b2 mismatch
    Ct: jnp.ndarray  # times any b3 mismatch
    inv_Ct: jnp.ndarray
    A: jnp.ndarray  # A in the chamber volumes
    V01: jnp.ndarray
    V02: jnp.ndarray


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


def constants(p: PlantParams, mismatch: Mismatch | None = None) -> Constants:
    """Position-independent coefficient parts of ``p``, b1, b2, b3 scaled by ``mismatch`` if given."""
    f1, f2, f3 = (1.0, 1.0, 1.0) if mismatch is None else mismatch
    dkm = p.D * p.Km * f1
    ct = p.Ct * f3
    return Constants(
        a1=p.A / p.m, inv_a1=p.m / p.A, eps=1.0 / p.beta_e, beta_e=p.beta_e,
        DKm=dkm, inv_DKm=1.0 / dkm, A2=p.A * f2, Ct=ct, inv_Ct=1.0 / ct, A=p.A, V01=p.V01, V02=p.V02,
    )


def coefficients_at(k: Constants, x1) -> Coefficients:
    """a1, ε, b1, b2, b3 (and reciprocals) at position ``x1`` [m]."""
    v1 = k.V01 + k.A * x1  # chamber volumes [m³]
    v2 = k.V02 - k.A * x1
    inv_vol = (v1 + v2) / (v1 * v2)  # 1/V1 + 1/V2 [1/m³]
    vol = (v1 * v2) / (v1 + v2)  # its reciprocal [m³]
    return Coefficients(
        a1=k.a1, eps=k.eps, b1=k.DKm * inv_vol, b2=k.A2 * inv_vol, b3=k.Ct * inv_vol,
        inv_a1=k.inv_a1, beta_e=k.beta_e, inv_b1=k.inv_DKm * vol, inv_b3=k.inv_Ct * vol,
    )


def coefficients(p: PlantParams, x1) -> Coefficients:
    """a1, ε, b1, b2, b3 of eq. (10) at position ``x1`` [m] for the constants ``p``."""
    return coefficients_at(constants(p), x1)


def model_coefficients(model: ModelParams, x1) -> Coefficients:
    """The coefficients the controller uses: nominal ones with b1, b2, b3 scaled by the mismatch."""
    return coefficients_at(constants(model.nominal, model.mismatch), x1)
