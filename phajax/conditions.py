"""The paper's conditions on the SPC gains as functions: Lemma 1, condition (38), Theorem 1.

All are plain jnp functions, so they jit, vmap and differentiate like the simulator.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .controllers.spc import Gains as SPCGains
from .params import Coefficients

# relative slack allowed on (38): the paper's own gains sit exactly on its boundary in SI units
# (ρ = 0.06 = r·kb = 50·1.2e-3), where Lemma 1's proof still holds (docs/decisions.md)
COND38_RTOL = 1e-9


class Lemma1Bounds(NamedTuple):
    e1: jnp.ndarray  # |e1| < kb [m]
    e2: jnp.ndarray  # |e2| < r·(2kb − |e1(0)|) [m/s]
    s: jnp.ndarray  # the premise |s| < ρ [m/s]


def lemma1_bounds(g: SPCGains, kb, e1_0) -> Lemma1Bounds:
    """Eq. (39): the bounds on e1 and e2 that hold while |s| < ρ, given (38)."""
    return Lemma1Bounds(e1=jnp.asarray(kb), e2=g.r * (2.0 * kb - jnp.abs(e1_0)), s=g.rho)


def rho_max(g: SPCGains, kb, e1_0):
    """The right-hand side of (38): ρ must not exceed r·(kb − |e1(0)|) [m/s]."""
    return g.r * (kb - jnp.abs(e1_0))


def condition_38(g: SPCGains, kb, e1_0):
    """(38) 0 < ρ ≤ r·(kb − |e1(0)|), boundary included (within COND38_RTOL)."""
    rmax = rho_max(g, kb, e1_0)
    return (g.rho > 0) & (g.rho <= rmax * (1.0 + COND38_RTOL))


def a_eta(g: SPCGains, c: Coefficients):
    """A_η of eq. (49), with the controller's model b3 at the position the coefficients were taken."""
    return jnp.diag(jnp.stack([-(g.k2 + c.b3), -1.0 / g.h1, -1.0 / g.h2]))


B_ETA = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])  # numpy: no JAX backend at import


def lyapunov(a, q):
    """P with P·A + Aᵀ·P = −q, by the Kronecker form (small matrices only)."""
    n = a.shape[0]
    eye = jnp.eye(n, dtype=a.dtype)
    # vec(P·A) = (Aᵀ ⊗ I)·vec(P), vec(Aᵀ·P) = (I ⊗ Aᵀ)·vec(P), column-major vec
    big = jnp.kron(a.T, eye) + jnp.kron(eye, a.T)
    p = jnp.linalg.solve(big, -q.T.reshape(-1)).reshape(n, n).T
    return 0.5 * (p + p.T)


class Theorem1(NamedTuple):
    A: jnp.ndarray
    P: jnp.ndarray
    norm_P: jnp.ndarray  # ‖P_η‖₂
    margin: jnp.ndarray  # 1 − ‖P_η‖₂; Theorem 1 asks for > 0
    holds: jnp.ndarray
    eig_max: jnp.ndarray  # largest real part of eig(A_η + B_η), the boundary layer's true rate


def theorem1(g: SPCGains, c: Coefficients) -> Theorem1:
    """Theorem 1: solve P·A_η + A_ηᵀ·P = −2I and test 1 − ‖P_η‖₂ > 0."""
    a = a_eta(g, c)
    p = lyapunov(a, 2.0 * jnp.eye(3, dtype=a.dtype))
    norm = jnp.linalg.norm(p, 2)
    # A_η + B_η is upper triangular: its eigenvalues are the diagonal of A_η
    eig_max = jnp.max(jnp.diag(a))
    return Theorem1(A=a, P=p, norm_P=norm, margin=1.0 - norm, holds=1.0 - norm > 0, eig_max=eig_max)
