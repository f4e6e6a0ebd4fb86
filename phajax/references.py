"""Reference trajectories y_d(t) and their derivatives up to third order (Assumption 1).

Derivatives come from JAX autodiff of the one formula, so a new reference kind is one function.
The kind is static (part of the pytree's structure); amplitude [m] and omega [rad/s] are arrays
and so can be vmapped or differentiated.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

_PI_OVER_4_PAPER = 0.7854  # the paper divides by 0.7854 (≈ π/4) so that max y_d ≈ amplitude


def _arctan_sine(t, amplitude, omega):
    return amplitude * jnp.arctan(jnp.sin(omega * t)) * (1.0 - jnp.exp(-t)) / _PI_OVER_4_PAPER


def _sine(t, amplitude, omega):
    return amplitude * jnp.sin(omega * t) * (1.0 - jnp.exp(-t))


KINDS: dict[str, Callable] = {"arctan-sine": _arctan_sine, "sine": _sine}


class RefSample(NamedTuple):
    """y_d and its first three time derivatives at one instant [m, m/s, m/s², m/s³]."""

    yd: jnp.ndarray
    yd1: jnp.ndarray
    yd2: jnp.ndarray
    yd3: jnp.ndarray


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Reference:
    """A reference trajectory: ``kind`` (static) in :data:`KINDS`, ``amplitude`` [m], ``omega`` [rad/s]."""

    amplitude: jnp.ndarray
    omega: jnp.ndarray
    kind: str = dataclasses.field(default="arctan-sine", metadata=dict(static=True))

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ValueError(
                f"reference.kind = {self.kind!r} is not known; allowed: {', '.join(sorted(KINDS))}"
            )

    def __call__(self, t) -> RefSample:
        """y_d, ẏ_d, ÿ_d, y⃛_d at time ``t`` [s] by nested forward-mode autodiff."""
        f = lambda tt: KINDS[self.kind](tt, self.amplitude, self.omega)  # noqa: E731
        one = jnp.ones_like(t)
        d1 = lambda tt: jax.jvp(f, (tt,), (one,))[1]  # noqa: E731
        d2 = lambda tt: jax.jvp(d1, (tt,), (one,))[1]  # noqa: E731
        y0, y1 = jax.jvp(f, (t,), (one,))
        _, y2 = jax.jvp(d1, (t,), (one,))
        _, y3 = jax.jvp(d2, (t,), (one,))
        return RefSample(y0, y1, y2, y3)


def paper_reference() -> Reference:
    """y_d = 30·atan(sin(πt/2))·(1 − e^(−t))/0.7854 mm of section 5.1."""
    return Reference(jnp.asarray(0.030), jnp.asarray(jnp.pi / 2), "arctan-sine")
