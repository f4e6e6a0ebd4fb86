"""The burst statistic (SimConfig(bursts=True), Metrics.burst) and the scenario tuner's bursts constraint.

The statistic is the smooth maximum over the window of a running finite-time Lyapunov exponent of the
closed loop (docs/scenario_tuning.md, "Roughness is bursts, and a constraint on them"). Checked against the cliff-indicator
study's own loop and tangent scan (an independent implementation), and its θ-Jacobian in the tuner
against central differences.
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

import phajax
from phajax import uncertainty as unc
from phajax.case import CaseError
from phajax.simulate import BURST_BETA, BURST_LEAD, BURST_TAU
from tuning import scenario as sc
from tuning.parameterisation import Parameterisation


@pytest.fixture(scope="module")
def lc():
    return phajax.load_case("phajax/cases/paper_sim_uncertain.toml")


def independent_burst(case, T, dt, window, sample_dt=1e-3):
    """The statistic from experiments.cliff_indicator's loop (its own RK4 of its own right-hand side)
    and its renormalised tangent scan, one sample per block, with the filter and smooth max in numpy."""
    from experiments import cliff_indicator as ci

    loop_rhs, initial_state, prepare, OBS = ci._loop_parts()
    obs = OBS["derivative"]
    prep = prepare(case)
    x0_tree = initial_state(case, obs)
    x0, unravel = ravel_pytree(x0_tree)
    n_sub = round(sample_dt / dt)

    def f(t, xv):
        return ravel_pytree(loop_rhs(case, obs, t, unravel(xv), None, prep)[0])[0]

    def step(i, xv):
        t0 = i.astype(xv.dtype) * sample_dt
        x = jax.lax.fori_loop(0, n_sub, lambda j, xx: ci.rk4(f, t0 + j.astype(xv.dtype) * dt, xx, dt), xv)
        return x, (jnp.zeros(()),)

    i0, i1 = round(window[0] / sample_dt), round(window[1] / sample_dt)
    n0 = max(0, i0 - round(BURST_LEAD / sample_dt))
    x_start = jax.jit(lambda x: jax.lax.fori_loop(0, n0, lambda i, xx: step(i, xx)[0], x))(x0)
    scale = ci.state_scale(case, x0_tree)
    g, _, _ = jax.jit(lambda x: ci.ftle_scan(lambda i, xx: step(i + n0, xx), x, scale, scale,
                                             round(T / sample_dt) - n0, 1, sample_dt))(x_start)
    rate, rates = 0.0, []
    for k, gk in enumerate(np.asarray(g)):
        rate += (gk / sample_dt - rate) * (sample_dt / BURST_TAU)
        if i0 <= n0 + k < i1:
            rates.append(rate)
    z = BURST_BETA * np.asarray(rates)
    return (z.max() + np.log(np.mean(np.exp(z - z.max())))) / BURST_BETA


def test_the_burst_statistic_matches_an_independent_tangent_scan(lc):
    cfg = phajax.SimConfig(T=3.0, window=(2.0, 3.0), bursts=True)
    b = float(phajax.simulate(lc.case, cfg, save=False).metrics.burst)
    ref = independent_burst(lc.case, cfg.T, cfg.dt, cfg.window)
    np.testing.assert_allclose(b, ref, rtol=1e-7)
    assert 0 < b < 50  # the paper's gains on the nominal plant expand a little over this window (measured: 10.8 1/s)


def test_measuring_bursts_leaves_the_metrics_and_is_off_by_default(lc):
    cfg = phajax.SimConfig(T=2.0, window=(1.6, 2.0))
    m0 = phajax.simulate(lc.case, cfg, save=False).metrics
    m1 = phajax.simulate(lc.case, dataclasses.replace(cfg, bursts=True), save=False).metrics
    assert m0.burst is None and np.isfinite(float(m1.burst))
    for k in ("ise", "max_abs_e1", "max_abs_u", "max_s_over_rho"):  # the jvp compiles the primal anew: last bits only
        np.testing.assert_allclose(float(getattr(m1, k)), float(getattr(m0, k)), rtol=1e-9)
    with pytest.raises(ValueError, match=r"sim\.bursts"):
        phajax.SimConfig(T=2.0, window=(1.6, 2.0), bursts=True, checkpoint=100)


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_a_bad_bursts_limit_is_refused_naming_the_key(value):
    with pytest.raises(CaseError, match=r"tuning\.bursts"):
        sc.Settings(bursts=value)


@pytest.mark.slow  # 36 s on the 2-core AVX2 machine, for an option measured defeated (docs/scenario_tuning.md): out of CI (passed at this commit)
def test_the_bursts_constraint_and_its_jacobian_on_contracting_plants(lc):
    """The constraint's row of the tuner's Jacobian against central differences, on plants whose loop
    contracts over the window (burst < 0: where the statistic is smooth)."""
    spec = unc.parse(lc.uncertainty, lc.case)
    param = Parameterisation(lc.controller)
    cfg = phajax.SimConfig(T=0.4, window=(0.2, 0.4))
    ev = sc.evaluator(lc.case, param, cfg, sc.Settings(bursts=0.0))
    assert ev.constraint_names[-1] == "bursts"
    plants = sc.plant_values(spec, sc.POOL_OFFSET, np.arange(4))
    theta = np.asarray(param.from_gains(lc.case.gains, ev.kb, ev.e1_0))
    v, j = ev.jacobian(theta, plants)
    np.testing.assert_allclose(v["h"][:, -1], v["burst"] / sc.BURST_SCALE, rtol=1e-12)
    keep = v["burst"] < 0
    assert keep.sum() >= 2, v["burst"]
    eps = 1e-5
    fd = np.stack([(ev.values(theta + e, plants)["h"][:, -1] - ev.values(theta - e, plants)["h"][:, -1]) / (2 * eps)
                   for e in eps * np.eye(theta.size)], axis=-1)
    # directions along which h hardly moves (ρ: 1e-9) sit at the differences' noise (2e-6): an absolute floor
    np.testing.assert_allclose(j["h"][keep, -1], fd[keep], rtol=1e-3, atol=1e-4 * np.abs(fd[keep]).max())
