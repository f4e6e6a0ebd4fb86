"""BDC: backstepping with dynamic surface control, eqs. (75)–(79).

    z1 = y − y_d,  α1 = −γ1·z1 + ẏ_d,         τ1·α̇1d + α1d = α1
    z2 = ẏ − α1d,  α2 = (−γ2·z2 − z1 − d̂1 + α̇1d)/a1,   τ2·α̇2d + α2d = α2
    z3 = x3 − α2d
    u = (−γ3·z3 − a1·z2 + b2·β_e·x2 + b3·β_e·x3 − β_e·d̂2 + α̇2d)/(β_e·b1)

The filter outputs α1d [m/s] and α2d [Pa] are states integrated with the plant, starting at
α1d(0) = α1(0), α2d(0) = α2(0) (so that α̇1d(0) = α̇2d(0) = 0).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..signals import ControlOutput
from ._base import Controller


class Gains(NamedTuple):
    gamma1: jnp.ndarray  # [1/s]
    gamma2: jnp.ndarray  # [1/s]
    gamma3: jnp.ndarray  # [1/s]
    tau1: jnp.ndarray  # filter time constant [s]
    tau2: jnp.ndarray  # [s]
    h1: jnp.ndarray  # DOB parameters, as SPC's
    h2: jnp.ndarray


class State(NamedTuple):
    alpha1d: jnp.ndarray  # [m/s]
    alpha2d: jnp.ndarray  # [Pa]


def paper_gains() -> Gains:
    f = lambda x: jnp.asarray(x, dtype=float)  # noqa: E731
    return Gains(gamma1=f(50.0), gamma2=f(1000.0), gamma3=f(30.0), tau1=f(0.015), tau2=f(0.015),
                 h1=f(5e5), h2=f(1e6))


def _virtual(g: Gains, c, st: State, meas, ref, est):
    z1 = meas.y - ref.yd
    alpha1 = -g.gamma1 * z1 + ref.yd1
    alpha1d_dot = (alpha1 - st.alpha1d) / g.tau1
    z2 = meas.v - st.alpha1d
    alpha2 = (-g.gamma2 * z2 - z1 - est.d1_hat + alpha1d_dot) * c.inv_a1
    alpha2d_dot = (alpha2 - st.alpha2d) / g.tau2
    return z1, z2, alpha1, alpha2, alpha1d_dot, alpha2d_dot


def init(g: Gains, c, meas, ref, est) -> State:
    z1 = meas.y - ref.yd
    alpha1 = -g.gamma1 * z1 + ref.yd1
    # with α1d(0) = α1(0), α̇1d(0) = 0, so α2(0) needs no filter derivative
    _, _, _, alpha2, _, _ = _virtual(g, c, State(alpha1, jnp.zeros_like(alpha1)), meas, ref, est)
    return State(alpha1d=alpha1, alpha2d=alpha2)


def law(g: Gains, c, st: State, meas, ref, est) -> ControlOutput:
    z1, z2, _, _, alpha1d_dot, alpha2d_dot = _virtual(g, c, st, meas, ref, est)
    z3 = meas.dp - st.alpha2d
    u = (
        c.eps * (-g.gamma3 * z3 - c.a1 * z2 + alpha2d_dot)
        + c.b2 * meas.v + c.b3 * meas.dp - est.d2_hat
    ) * c.inv_b1
    parts = dict(z2=z2, z3=z3, alpha1d=st.alpha1d, alpha2d=st.alpha2d)
    return ControlOutput(u=u, parts=parts, barrier_ratio=None,
                         state_dot=State(alpha1d=alpha1d_dot, alpha2d=alpha2d_dot))


def decay(g: Gains) -> State:
    """The filters' rates 1/τ1, 1/τ2 (for the rig's exact discretisation of the filters)."""
    return State(alpha1d=1.0 / g.tau1, alpha2d=1.0 / g.tau2)


CONTROLLER = Controller(
    name="bdc",
    gains_type=Gains,
    init=init,
    law=law,
    preset=paper_gains,
    description="backstepping with dynamic surface control (eqs. 75-79)",
    decay=decay,
)
