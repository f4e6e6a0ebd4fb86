"""Unconstrained parameters θ ↔ gains that are valid by construction.

* every positive gain is exp(θ) (gains span 1e-10 … 1e6, so log space);
* a gain that its law bounds by the others (``Controller.bounded``; SPC's ρ, condition (38)) is
  σ(θ)·bound, e.g. ρ = σ(θ_ρ)·r·(kb − |e1(0)|), so the condition holds for every θ;
* an optional box [low, high] on a gain maps it as low·(high/low)^σ(θ) instead;
* an optional offset c > 0 on a gain maps it as exp(θ) − c, i.e. θ = ln(gain + c): for a gain that
  acts only through gain + c (SPC's k2 in the fast loop's rate k2 + b3, A_η of eq. (49)), so that θ
  moves what the loop feels. Below c the plain log scale is flat (k2 ≪ b3 changes nothing) and a
  search cannot tell where to go; :meth:`Parameterisation.theta_floor` keeps the gain ≥ 1e-6·c.

The paper's SPC preset sits on the boundary of (38) (σ = 1); it is mapped to σ = 1 − 1e-6.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp

from phajax.case import CaseError
from phajax.controllers import get

SIGMA_EDGE = 1e-6
OFFSET_FLOOR = 1e-6  # an offset gain is kept at ≥ this × its offset


def _logit(p):
    p = jnp.clip(p, SIGMA_EDGE, 1.0 - SIGMA_EDGE)
    return jnp.log(p) - jnp.log1p(-p)


@dataclass(frozen=True)
class Parameterisation:
    controller: str
    bounds: dict = field(default_factory=dict)  # gain name -> (low, high)
    offsets: dict = field(default_factory=dict)  # gain name -> c > 0: θ = ln(gain + c)

    def __post_init__(self):
        fields = get(self.controller).gains_type._fields
        for k, b in self.bounds.items():
            if k not in fields:
                raise CaseError(f"tuning.bounds.{k}: not a gain of {self.controller}; allowed: {', '.join(fields)}")
            if k in get(self.controller).bounded:
                raise CaseError(f"tuning.bounds.{k}: {k} is bounded by its law's condition through the "
                                "parameterisation; bound the gains it depends on instead")
            lo, hi = b
            if not (0 < lo < hi):
                raise CaseError(f"tuning.bounds.{k} = {list(b)!r}: must be [low, high] with 0 < low < high")
        for k, c in self.offsets.items():
            if k not in fields or k in get(self.controller).bounded or k in self.bounds:
                raise CaseError(f"an offset on {k}: must be a free, unbounded gain of {self.controller}")
            if not float(c) > 0:
                raise CaseError(f"the offset on {k} = {c!r}: must be > 0")

    @property
    def names(self) -> tuple:
        return get(self.controller).gains_type._fields

    def theta_floor(self):
        """The least θ of each coordinate (−∞ but where an offset c keeps the gain ≥ 1e-6·c): the
        search boxes start here at the lowest."""
        return [math.log1p(OFFSET_FLOOR) + math.log(self.offsets[k]) if k in self.offsets else -math.inf
                for k in self.names]

    def to_gains(self, theta, kb, e1_0):
        """Gains for the unconstrained vector θ."""
        law = get(self.controller)
        g = {}
        for i, k in enumerate(self.names):
            if k in law.bounded:
                continue
            if k in self.bounds:
                lo, hi = self.bounds[k]
                g[k] = lo * (hi / lo) ** jax.nn.sigmoid(theta[i])
            elif k in self.offsets:
                g[k] = jnp.exp(theta[i]) - self.offsets[k]
            else:
                g[k] = jnp.exp(theta[i])
        if law.bounded:
            frac = {k: jax.nn.sigmoid(theta[self.names.index(k)]) for k in law.bounded}
            g.update(law.scale_bounded(g, kb, e1_0, frac))
        return law.gains_type(**{k: g[k] for k in self.names})

    def from_gains(self, gains, kb, e1_0):
        """θ for the gains (inverse of :meth:`to_gains`); refuses gains outside their bounds or (38)."""
        law = get(self.controller)
        if law.bounded:
            free = {k: float(getattr(gains, k)) for k in self.names}
            ub = law.scale_bounded(free, float(kb), float(e1_0), {k: 1.0 for k in law.bounded})
        th = []
        for k in self.names:
            v = float(getattr(gains, k))
            if v <= 0:
                raise CaseError(f"controller.{k} = {v!r}: a starting gain must be > 0")
            if k in law.bounded:
                rmax = float(ub[k])
                if v > rmax * (1 + 1e-9):
                    raise CaseError(f"controller.{k} = {v!r}: the starting {k} violates its law's condition, "
                                    f"{k} <= {rmax:.6g}")
                th.append(_logit(jnp.asarray(v / rmax)))
            elif k in self.bounds:
                lo, hi = self.bounds[k]
                if not lo <= v <= hi:
                    raise CaseError(f"controller.{k} = {v!r}: outside tuning.bounds.{k} = [{lo!r}, {hi!r}]")
                th.append(_logit(jnp.log(v / lo) / jnp.log(hi / lo)))
            elif k in self.offsets:
                th.append(jnp.log(jnp.asarray(v + self.offsets[k])))
            else:
                th.append(jnp.log(jnp.asarray(v)))
        return jnp.stack([jnp.asarray(t, dtype=float) for t in th])
