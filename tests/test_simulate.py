"""The scan against independent references: RK4 order, solve_ivp Radau, jit, vmap, determinism."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from phajax.testing import scalar_model as sm
from phajax.case import paper_case
from phajax.controllers import spc
from phajax.metrics import from_trajectory
from phajax.simulate import SimConfig, _simulate, simulate

CONTROLLERS = ["spc", "rnc", "bdc"]


def _e1(loaded, **cfg):
    config = SimConfig(**{**loaded.config.__dict__, **cfg})
    r = simulate(loaded.case, config)
    return np.asarray(r.trajectory.signals.e1), r


# rnc, bdc: 19 s and 18 s on the 2-core AVX2 machine, out of CI for the suite's time (passed in the full suite at a94f616)
@pytest.mark.parametrize("controller", ["spc", pytest.param("rnc", marks=pytest.mark.slow), pytest.param("bdc", marks=pytest.mark.slow)])
def test_rk4_is_fourth_order(controller):
    lc = paper_case(controller, T=0.5)
    sols = {n: _e1(lc, dt=1e-3 / n)[0] for n in (4, 8, 16, 128)}
    err = np.array([np.max(np.abs(sols[n] - sols[128])) for n in (4, 8, 16)])
    slopes = np.log2(err[:-1] / err[1:])
    assert np.all((slopes > 3.6) & (slopes < 4.8)), (err, slopes)


STATE_SCALE = np.array([1e-2, 1e-2, 1e5, 1e2, 1e-1, 1e-2, 1e5])


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_agrees_with_solve_ivp_radau_on_independent_rhs(controller):
    T = 1.5
    lc = paper_case(controller, T=T)
    e1, res = _e1(lc)
    p = sm.pack(lc.case, controller)
    kind = sm.KIND[controller]
    x0 = sm.initial_state(p, kind)

    def f(t, x):
        dx = np.empty_like(x)
        sm.rhs(t, x, p, kind, dx)
        return dx

    t_eval = np.asarray(res.trajectory.t)
    sol = solve_ivp(f, (0.0, T), x0, method="Radau", rtol=1e-9, atol=1e-9 * STATE_SCALE[: x0.size], t_eval=t_eval)
    assert sol.success
    e1_ref = sol.y[0] - np.array([sm.reference(t, p)[0] for t in t_eval])
    scale = np.max(np.abs(e1_ref))
    assert scale > 1e-6  # a real tracking error to compare (tens of micrometres)
    assert np.max(np.abs(e1 - e1_ref)) < 1e-5 * scale
    np.testing.assert_allclose(np.asarray(res.trajectory.x3), sol.y[2], rtol=0, atol=1e-6 * np.max(np.abs(sol.y[2])))


@pytest.mark.slow  # 31 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_jit_equals_no_jit():
    lc = paper_case("bdc", T=0.01, window=[0.0, 0.01])
    r1 = simulate(lc.case, lc.config)
    with jax.disable_jit():
        r2 = simulate(lc.case, lc.config)
    np.testing.assert_allclose(np.asarray(r1.trajectory.signals.e1), np.asarray(r2.trajectory.signals.e1),
                               rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(float(r1.metrics.ise), float(r2.metrics.ise), rtol=1e-12)


def test_vmap_over_two_plants_equals_two_runs():
    lc = paper_case("spc", T=0.3, window=[0.0, 0.3])
    c1 = lc.case
    c2 = c1.__class__(**{**c1.__dict__, "plant": c1.plant._replace(m=jnp.asarray(9.5), beta_e=jnp.asarray(7e8))})
    batch = jax.tree.map(lambda a, b: jnp.stack([a, b]), c1, c2)
    rb = jax.vmap(lambda c: simulate(c, lc.config))(batch)
    for i, c in enumerate((c1, c2)):
        r = simulate(c, lc.config)
        np.testing.assert_allclose(np.asarray(rb.trajectory.signals.e1[i]), np.asarray(r.trajectory.signals.e1),
                                   rtol=1e-10, atol=1e-16)
        np.testing.assert_allclose(float(rb.metrics.ise[i]), float(r.metrics.ise), rtol=1e-10)
    assert float(rb.metrics.ise[0]) != float(rb.metrics.ise[1])


# determinism across recompilation: tests/test_independent.py::test_a_recompiled_run_gives_bit_identical_numbers


def test_in_scan_metrics_equal_metrics_recomputed_from_trajectory():
    lc = paper_case("rnc", T=2.0, window=[0.5, 1.75])
    r = simulate(lc.case, lc.config)
    m = from_trajectory(r.trajectory, lc.config)
    np.testing.assert_allclose(float(r.metrics.max_abs_e1), m["max_abs_e1"], rtol=1e-13)
    np.testing.assert_allclose(float(r.metrics.ise), m["ise"], rtol=1e-10)
    np.testing.assert_allclose(float(r.metrics.itae), m["itae"], rtol=1e-10)
    assert abs(float(r.metrics.max_abs_u) - float(np.max(np.abs(r.trajectory.signals.u)))) < 1e-12
    # save=False gives the same metrics
    r2 = simulate(lc.case, lc.config, save=False)
    assert r2.trajectory is None
    np.testing.assert_allclose(float(r2.metrics.ise), float(r.metrics.ise), rtol=1e-13)


def test_new_gain_values_do_not_retrace():
    lc = paper_case("spc", T=0.05, window=[0.0, 0.05])
    simulate(lc.case, lc.config)
    n = _simulate._cache_size()
    g = lc.case.gains._replace(k1=2e5)  # a Python float, even
    c = lc.case.__class__(**{**lc.case.__dict__, "gains": g})
    simulate(c, lc.config)
    assert _simulate._cache_size() == n


def test_violation_is_reported_with_its_first_time():
    # RNC has no barrier: with kb below the error it reaches (about 55 um), |e1| crosses kb
    lc = paper_case("rnc", T=1.0, window=[0.0, 1.0])
    kb = 1e-5
    c = lc.case.__class__(**{**lc.case.__dict__, "kb": jnp.asarray(kb)})
    r = simulate(c, lc.config)
    assert bool(r.metrics.violated)
    e1 = np.abs(np.asarray(r.trajectory.signals.e1))
    t_first_sample = float(r.trajectory.t[np.argmax(e1 >= kb)])
    t_first = float(r.metrics.first_violation_s)
    # detected at RK4-step resolution: no later than the first 1 ms sample over kb, at most 1 ms earlier
    assert 0.0 < t_first <= t_first_sample + 1e-12 and t_first > t_first_sample - 1e-3
    assert not bool(simulate(lc.case, lc.config).metrics.violated)


def test_a_tight_barrier_keeps_spc_inside_a_tight_bound():
    # the BLF at work: with kb = 5 um and rho = r*kb, SPC stays inside where RNC (above) does not
    lc = paper_case("spc", T=1.0, window=[0.0, 1.0])
    kb = 5e-6
    g = lc.case.gains._replace(rho=jnp.asarray(50.0 * kb))
    c = lc.case.__class__(**{**lc.case.__dict__, "kb": jnp.asarray(kb), "gains": g})
    r = simulate(c, lc.config)
    assert not bool(r.metrics.violated) and not bool(r.metrics.barrier_breached)
    assert float(r.metrics.max_s_over_rho) < 1.0


def test_barrier_breach_is_flagged_and_nothing_goes_nan():
    # starting outside the barrier domain: s(0) = e2(0) = 0.01 m/s = 2*rho
    lc = paper_case("spc", T=2.0, window=[0.0, 2.0])
    g = lc.case.gains._replace(rho=jnp.asarray(0.005))
    c = lc.case.__class__(**{**lc.case.__dict__, "gains": g, "x0": lc.case.x0._replace(x2=jnp.asarray(0.01))})
    r = simulate(c, lc.config)
    assert bool(r.metrics.barrier_breached)
    assert float(r.metrics.max_s_over_rho) >= 2.0 - 1e-9
    assert float(r.metrics.first_breach_s) == 0.0
    s_traj = np.abs(np.asarray(r.trajectory.signals.parts["s"]))
    assert s_traj[0] > 0.005 and s_traj[-1] < 0.005  # the clipped law brings s back inside
    assert bool(r.metrics.finite)
    for leaf in jax.tree.leaves(r.trajectory):
        assert np.all(np.isfinite(np.asarray(leaf)))
    # the barrier term itself stays finite for any s, and grows as |s| -> rho
    s = jnp.linspace(-3.0, 3.0, 601)
    term = spc.barrier_term(s, jnp.asarray(1.0), jnp.asarray(8e-5))
    assert bool(jnp.all(jnp.isfinite(term)))
    assert float(spc.barrier_term(jnp.asarray(0.99), 1.0, 8e-5)) > 20 * float(spc.barrier_term(jnp.asarray(0.5), 1.0, 8e-5))


def test_leaving_the_models_domain_is_flagged():
    # the printed reading of eq. (16) destabilises BDC: the rod runs past the chamber volumes
    lc = paper_case("bdc", T=20.0)
    r = simulate(lc.case, SimConfig(**{**lc.config.__dict__, "observer": "printed"}))
    assert not bool(r.metrics.finite) and bool(r.metrics.violated)
    y = np.asarray(r.trajectory.y)
    assert np.all(np.isfinite(y)) and np.all(4.7e-4 + 6.4e-4 * y > 0) and np.all(5.1e-4 - 6.4e-4 * y > 0)


def test_an_unstable_step_is_flagged_not_leaked_as_nan():
    lc = paper_case("spc", T=2.0, window=[0.0, 2.0])
    g = lc.case.gains._replace(h1=jnp.asarray(5.0))  # l1 = 2e8 1/s: RK4 at 0.25 ms cannot hold it
    c = lc.case.__class__(**{**lc.case.__dict__, "gains": g})
    r = simulate(c, lc.config)
    assert not bool(r.metrics.finite)
    assert np.all(np.isfinite(np.asarray(r.trajectory.y)))
    assert np.all(np.isfinite(np.asarray(r.trajectory.x3)))
