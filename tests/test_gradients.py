"""Gradients through the closed loop against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
from jax.test_util import check_grads

from phajax.case import paper_case
from phajax.simulate import simulate


def _ise_of_log_gains(lc):
    base = lc.case

    def f(theta):
        g = base.gains.__class__(*jnp.exp(theta))
        case = base.__class__(**{**base.__dict__, "gains": g})
        return simulate(case, lc.config, save=False).metrics.ise * 1e12  # um²·s: order one

    return f


def test_check_grads_of_ise_wrt_spc_gains_short_horizon():
    lc = paper_case("spc", T=0.1, window=[0.0, 0.1])
    f = _ise_of_log_gains(lc)
    theta = jnp.log(jnp.stack(list(lc.case.gains)))
    check_grads(f, (theta,), order=1, modes=("fwd", "rev"), eps=1e-4, atol=1e-6, rtol=1e-4)


def test_grad_is_finite_and_not_zero_for_each_gain():
    lc = paper_case("spc", T=0.1, window=[0.0, 0.1])
    f = _ise_of_log_gains(lc)
    theta = jnp.log(jnp.stack(list(lc.case.gains)))
    g = np.asarray(jax.grad(f)(theta))
    assert np.all(np.isfinite(g))
    # k1, r and the observers move ISE; a law that ignored a gain would give an exact zero
    names = lc.case.gains._fields
    for name in ("k1", "h1", "h2", "r"):
        assert abs(g[names.index(name)]) > 1e-8, (name, g)
