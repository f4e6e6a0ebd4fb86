"""Lemma 1, condition (38) and Theorem 1."""

import jax.numpy as jnp
import numpy as np
import scipy.linalg

from phajax.case import paper_case
from phajax.conditions import condition_38, lemma1_bounds, lyapunov, rho_max, theorem1
from phajax.controllers.spc import Gains
from phajax.params import Coefficients, model_coefficients
from phajax.simulate import simulate


def _g(**kw):
    base = dict(k1=1e5, k2=5e-10, h1=5e5, h2=1e6, rho=0.06, r=50.0)
    base.update(kw)
    return Gains(**{k: jnp.asarray(v) for k, v in base.items()})


def _c(b3):
    one = jnp.asarray(1.0)
    return Coefficients(a1=one, eps=one, b1=one, b2=one, b3=jnp.asarray(b3), inv_a1=one, beta_e=one, inv_b1=one,
                        inv_b3=1.0 / jnp.asarray(b3))


def test_theorem1_hand_computed_case_that_holds():
    # A = diag(-(k2 + b3), -1/h1, -1/h2) = diag(-2, -2, -4): P = diag(1/2, 1/2, 1/4), ||P|| = 1/2
    th = theorem1(_g(k2=1.5, h1=0.5, h2=0.25), _c(0.5))
    np.testing.assert_allclose(np.asarray(th.P), np.diag([0.5, 0.5, 0.25]), atol=1e-14)
    np.testing.assert_allclose(float(th.norm_P), 0.5, rtol=1e-14)
    assert bool(th.holds) and abs(float(th.margin) - 0.5) < 1e-14


def test_theorem1_hand_computed_case_that_fails():
    # h2 = 2 gives P33 = 2 > 1
    th = theorem1(_g(k2=1.5, h1=0.5, h2=2.0), _c(0.5))
    np.testing.assert_allclose(float(th.norm_P), 2.0, rtol=1e-14)
    assert not bool(th.holds)


def test_lyapunov_solver_against_scipy_on_a_full_matrix():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(4, 4)) - 4 * np.eye(4)
    q = np.eye(4) * 2.0
    p = np.asarray(lyapunov(jnp.asarray(a), jnp.asarray(q)))
    np.testing.assert_allclose(p @ a + a.T @ p, -q, atol=1e-12)
    np.testing.assert_allclose(p, scipy.linalg.solve_continuous_lyapunov(a.T, -q), atol=1e-12)


def test_theorem1_on_the_papers_gains_fails_by_eight_orders():
    lc = paper_case("spc")
    c = model_coefficients(lc.case.model, 0.0)
    th = theorem1(lc.case.gains, c)
    expected = 1.0 / (5e-10 + float(c.b3))  # the (1,1) entry dominates: 1/(k2 + b3) ~ 5e8
    np.testing.assert_allclose(float(th.norm_P), expected, rtol=1e-9)
    assert not bool(th.holds)


def test_condition_38_boundary_and_beyond():
    g = _g()
    assert bool(condition_38(g, 1.2e-3, 0.0))  # the paper's gains: on the boundary, rho = r*kb
    assert not bool(condition_38(_g(rho=0.0601), 1.2e-3, 0.0))
    assert not bool(condition_38(g, 1.2e-3, 0.1e-3))  # an initial error shrinks the allowed rho
    np.testing.assert_allclose(float(rho_max(g, 1.2e-3, 0.2e-3)), 50 * 1.0e-3)


def test_lemma1_holds_along_an_spc_trajectory_including_the_sharper_bound_42():
    # start with an initial error and velocity so that the bounds are exercised, not trivially met
    lc = paper_case("spc", T=3.0, window=[0.0, 3.0])
    e1_0 = 0.4e-3
    g = lc.case.gains._replace(rho=jnp.asarray(50.0 * (1.2e-3 - e1_0)))
    x0 = lc.case.x0._replace(x1=jnp.asarray(e1_0), x2=jnp.asarray(0.01))  # s(0) = 0.03 < rho = 0.04
    case = lc.case.__class__(**{**lc.case.__dict__, "gains": g, "x0": x0})
    tr = simulate(case, lc.config).trajectory
    s = np.asarray(tr.signals.parts["s"])
    e1, e2 = np.asarray(tr.signals.e1), np.asarray(tr.signals.e2)
    b = lemma1_bounds(g, 1.2e-3, e1_0)
    assert np.max(np.abs(s)) < float(b.s)  # the premise holds along the run
    assert np.max(np.abs(e1)) < float(b.e1)
    assert np.max(np.abs(e2)) < float(b.e2)
    # (42): |e1(t)| <= |e1(0)|·e^(-rt)... bounded by |e1(0)| + sup|s|/r·(1 - e^(-rt))
    t = np.asarray(tr.t)
    run_max_s = np.maximum.accumulate(np.abs(s))
    bound42 = e1_0 + run_max_s / 50.0 * (1 - np.exp(-50.0 * t))
    assert np.all(np.abs(e1) <= bound42 + 1e-12)
    # the bound is not vacuous: early on the error uses a good part of it
    assert np.max(np.abs(e1[:200]) / bound42[:200]) > 0.5
