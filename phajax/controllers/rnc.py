"""RNC: the reduced-order-model nonlinear controller of ref. [23], eq. (74).

    u = b3/(a1·b1)·(−L1·e1 − L2·e2 + a1·b2/b3·x2 + ÿ_d − d̂1 − a1/b3·d̂2)
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..signals import ControlOutput
from ._base import Controller, no_state_init


class Gains(NamedTuple):
    L1: jnp.ndarray  # position gain [1/s²]
    L2: jnp.ndarray  # velocity gain [1/s]
    h1: jnp.ndarray  # DOB parameters, as SPC's
    h2: jnp.ndarray


def paper_gains() -> Gains:
    f = lambda x: jnp.asarray(x, dtype=float)  # noqa: E731
    return Gains(L1=f(2e6), L2=f(1.5e5), h1=f(5e5), h2=f(1e6))


def law(g: Gains, c, state, meas, ref, est) -> ControlOutput:
    e1 = meas.y - ref.yd
    e2 = meas.v - ref.yd1
    # divisions by a1, b1, b3 written as products with their reciprocals
    bracket = (
        -g.L1 * e1 - g.L2 * e2 + c.a1 * c.b2 * c.inv_b3 * meas.v + ref.yd2 - est.d1_hat
        - c.a1 * c.inv_b3 * est.d2_hat
    )
    u = c.b3 * c.inv_a1 * c.inv_b1 * bracket
    return ControlOutput(u=u, parts={}, barrier_ratio=None, state_dot=())


CONTROLLER = Controller(
    name="rnc",
    gains_type=Gains,
    init=no_state_init,
    law=law,
    preset=paper_gains,
    description="reduced-order nonlinear controller (eq. 74)",
)
