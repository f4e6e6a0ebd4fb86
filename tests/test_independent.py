"""The closed loop away from the paper's parameter point, against independent references.

At the paper's point the true plant equals the controller's nominal model (only the b-mismatch
differs), so a loop that handed the controller the *true* plant would still pass the other
right-hand-side and observer tests. Here the plant differs from the model in every constant.
Also: vmap against a Python loop and jit against no jit for each law.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from phajax import paper_case, simulate

CONTROLLERS = ["spc", "rnc", "bdc"]
f = lambda x: jnp.asarray(x, dtype=float)  # noqa: E731


def _scalar_model():
    """The independent scalar transcription of the paper (shares no code with phajax)."""
    from phajax.testing import scalar_model

    return scalar_model


def _other_plant(case):
    """The true plant differs from the controller's nominal model in every constant (a few to 20 %)."""
    p = case.plant
    plant = p._replace(m=f(9.1), A=f(6.1e-4), D=f(6.4e-6), Km=f(3.9), V01=f(5.0e-4), V02=f(4.8e-4),
                       beta_e=f(8.5e8), Ct=f(6.5e-13))
    n = case.model.nominal
    for k in ("m", "A", "D", "Km", "V01", "V02", "beta_e", "Ct"):
        assert float(getattr(plant, k)) != float(getattr(n, k)), k
    return dataclasses.replace(case, plant=plant)


STATE_SCALE = np.array([1e-2, 1e-2, 1e5, 1e2, 1e-1, 1e-2, 1e5])


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_plant_unlike_the_model_agrees_with_radau_on_the_scalar_model(controller):
    sm = _scalar_model()
    T = 1.0
    lc = paper_case(controller, T=T, window=[0.0, T])
    case = _other_plant(lc.case)
    res = simulate(case, lc.config)
    p = sm.pack(case, controller)
    kind = sm.KIND[controller]
    x0 = sm.initial_state(p, kind)

    def rhs(t, x):
        dx = np.empty_like(x)
        sm.rhs(t, x, p, kind, dx)
        return dx

    t_eval = np.asarray(res.trajectory.t)
    sol = solve_ivp(rhs, (0.0, T), x0, method="Radau", rtol=1e-9, atol=1e-9 * STATE_SCALE[: x0.size], t_eval=t_eval)
    assert sol.success
    e1_ref = sol.y[0] - np.array([sm.reference(t, p)[0] for t in t_eval])
    e1 = np.asarray(res.trajectory.signals.e1)
    scale = np.max(np.abs(e1_ref))
    assert scale > 1e-6
    assert np.max(np.abs(e1 - e1_ref)) < 1e-5 * scale
    np.testing.assert_allclose(np.asarray(res.trajectory.x3), sol.y[2], rtol=0, atol=1e-6 * np.max(np.abs(sol.y[2])))
    # the controller's DOB estimates: d̂1 = z1 + l1·x2, l1 from the *model's* ε (eq. 19)
    eps = 1.0 / float(lc.case.model.nominal.beta_e)
    h1 = float(lc.case.gains.h1)
    d1h_ref = sol.y[3] + sol.y[1] / (eps * h1)
    np.testing.assert_allclose(np.asarray(res.trajectory.signals.d1_hat), d1h_ref, rtol=0,
                               atol=1e-5 * np.max(np.abs(d1h_ref)))
    # and the plant is far enough from the model to matter: the nominal plant's error differs
    e1_nominal = np.asarray(simulate(lc.case, lc.config).trajectory.signals.e1)
    assert np.max(np.abs(e1_nominal - e1_ref)) > 100 * np.max(np.abs(e1 - e1_ref))


# rnc: 14 s on the 2-core AVX2 machine, out of CI for the suite's time (passed in the full suite at a94f616)
@pytest.mark.parametrize("controller", ["spc", pytest.param("rnc", marks=pytest.mark.slow)])
def test_jit_equals_no_jit(controller):
    lc = paper_case(controller, T=0.01, window=[0.0, 0.01])
    case = _other_plant(lc.case)
    r1 = simulate(case, lc.config)
    with jax.disable_jit():
        r2 = simulate(case, lc.config)
    np.testing.assert_allclose(np.asarray(r1.trajectory.signals.e1), np.asarray(r2.trajectory.signals.e1),
                               rtol=1e-12, atol=1e-18)
    np.testing.assert_allclose(np.asarray(r1.trajectory.signals.u), np.asarray(r2.trajectory.signals.u),
                               rtol=1e-11, atol=1e-15)


# bdc: 16 s on the 2-core AVX2 machine, out of CI for the suite's time (passed in the full suite at a94f616)
@pytest.mark.parametrize("controller", ["rnc", pytest.param("bdc", marks=pytest.mark.slow)])
def test_vmap_over_plants_equals_a_loop(controller):
    lc = paper_case(controller, T=0.3, window=[0.0, 0.3])
    cases = [lc.case, _other_plant(lc.case),
             dataclasses.replace(lc.case, plant=lc.case.plant._replace(m=f(7.0), Ct=f(9e-13)))]
    batch = jax.tree.map(lambda *xs: jnp.stack(xs), *cases)
    rb = jax.vmap(lambda c: simulate(c, lc.config))(batch)
    for i, c in enumerate(cases):
        r = simulate(c, lc.config)
        np.testing.assert_allclose(np.asarray(rb.trajectory.signals.e1[i]), np.asarray(r.trajectory.signals.e1),
                                   rtol=1e-10, atol=1e-16)
        np.testing.assert_allclose(float(rb.metrics.ise[i]), float(r.metrics.ise), rtol=1e-10)
    assert len({float(x) for x in rb.metrics.ise}) == 3


def test_a_recompiled_run_gives_bit_identical_numbers():
    """Determinism across compilations, not one cached function called twice: the caches are
    cleared between the runs, so the second run traces and compiles again."""
    lc = paper_case("spc", T=0.5, window=[0.0, 0.5])
    case = _other_plant(lc.case)
    a = jax.tree.map(np.asarray, simulate(case, lc.config))
    jax.clear_caches()
    b = jax.tree.map(np.asarray, simulate(case, lc.config))
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        assert np.array_equal(x, y)
    # a run with save=False compiles another program: the same metrics, bit for bit
    c = simulate(case, lc.config, save=False).metrics
    assert float(c.ise) == float(a.metrics.ise) and float(c.max_abs_e1) == float(a.metrics.max_abs_e1)
