"""Gradient health: does the gradient the tuner follows agree with the cost it minimises?

:func:`fd_check` compares ``Problem.value_and_grad`` with central finite differences of
``Problem.cost`` at two step sizes (h and 10·h: where those two disagree, the cost itself is
rough at that scale and no gradient can agree with it), and reports the gradient across the
batch: each plant's own gradient, its norm and its cosine with the batch gradient.
"""

from __future__ import annotations

import weakref

import jax
import jax.numpy as jnp
import numpy as np

from .objective import per_plant_cost, terms
from .optimize import Problem

_PER_PLANT = weakref.WeakKeyDictionary()


def _per_plant_jacobian(pr: Problem):
    if pr not in _PER_PLANT:
        def f(theta, scale):
            return per_plant_cost(terms(pr._metrics(theta), pr.obj.margin), pr.obj, scale)

        _PER_PLANT[pr] = jax.jit(jax.jacfwd(f))
    return _PER_PLANT[pr]


def _rel(a, b, floor):
    return np.abs(a - b) / np.maximum(np.abs(b), floor)


def fd_check(pr: Problem, theta, h: float = 1e-4, *, per_plant: bool = True) -> dict:
    """Gradient against central differences (steps h and 10·h) at ``theta``; per-plant gradients.

    ``rel_err[i] = |g_i − fd_i| / max(|fd_i|, 1e-3·max|fd|)`` (the floor keeps a component that is
    zero up to noise from dominating). Needs ``pr.scale`` set (``Problem.set_scale``).
    """
    theta = jnp.asarray(theta, dtype=float)
    (val, _), g = pr.value_and_grad(theta)
    g = np.asarray(g, dtype=float)
    f = lambda x: float(pr.cost(x)[0])  # noqa: E731

    def fd(step):
        out = np.empty(theta.size)
        for i in range(theta.size):
            e = jnp.zeros_like(theta).at[i].set(step)
            out[i] = (f(theta + e) - f(theta - e)) / (2 * step)
        return out

    fd1, fd10 = fd(h), fd(10 * h)
    floor = 1e-3 * max(float(np.max(np.abs(fd1))), 1e-300)
    out = {
        "names": list(pr.param.names), "h": h, "cost": float(val), "grad": g.tolist(), "fd": fd1.tolist(),
        "fd_10h": fd10.tolist(), "rel_err": _rel(g, fd1, floor).tolist(),
        "rel_err_fd_h_vs_10h": _rel(fd10, fd1, floor).tolist(),
        "max_rel_err": float(np.max(_rel(g, fd1, floor))), "grad_norm": float(np.linalg.norm(g)),
        "cosine_grad_fd": float(g @ fd1 / max(np.linalg.norm(g) * np.linalg.norm(fd1), 1e-300)),
    }
    if per_plant:
        J = np.asarray(_per_plant_jacobian(pr)(theta, pr.scale), dtype=float)  # (plants, params)
        norms = np.linalg.norm(J, axis=1)
        cos = J @ g / np.maximum(norms * np.linalg.norm(g), 1e-300)
        out.update({"per_plant_grad_norm": norms.tolist(), "per_plant_cosine_with_batch": cos.tolist(),
                    "per_plant_finite": bool(np.all(np.isfinite(J)))})
    return out
