"""Gradients through the closed loop against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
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


# rnc and bdc: 45 s and 38 s on the 2-core AVX2 machine, out of CI for the suite's time (passed in the full suite at a94f616)
@pytest.mark.parametrize("controller", ["spc", pytest.param("rnc", marks=pytest.mark.slow), pytest.param("bdc", marks=pytest.mark.slow)])
def test_check_grads_of_ise_wrt_each_laws_gains_short_horizon(controller):
    # forward and reverse mode against central differences in every gain direction (check_grads
    # also compares directional derivatives, so a gain the law ignored would show as a mismatch
    # only if its finite difference were not zero too: the scale check below covers that)
    lc = paper_case(controller, T=0.1, window=[0.0, 0.1])
    f = _ise_of_log_gains(lc)
    theta = jnp.log(jnp.stack(list(lc.case.gains)))
    check_grads(f, (theta,), order=1, modes=("fwd", "rev"), eps=1e-4, atol=1e-6, rtol=1e-4)
    # every gain moves ISE, by a central difference (independent of autodiff)
    h = 1e-3
    for i, name in enumerate(lc.case.gains._fields):
        e = jnp.zeros_like(theta).at[i].set(h)
        fd = (float(f(theta + e)) - float(f(theta - e))) / (2 * h)
        assert abs(fd) > 1e-9 * abs(float(f(theta))), (controller, name, fd)


def _metrics_and_trajectory_objective(lc, adjoint, checkpoint):
    """ISE plus a function of the saved trajectory (so output cotangents reach the adjoint too)."""
    import dataclasses

    base = lc.case
    cfg = dataclasses.replace(lc.config, checkpoint=checkpoint, adjoint=adjoint)

    def f(theta):
        g = base.gains.__class__(*jnp.exp(theta))
        case = base.__class__(**{**base.__dict__, "gains": g})
        r = simulate(case, cfg, save=True)
        return r.metrics.ise * 1e12 + r.metrics.soft_e1_ratio + jnp.sum(r.trajectory.signals.u ** 2) * 1e-3

    return f


# bdc: 76 s on the 2-core AVX2 machine, out of CI for the suite's time (passed in the full suite at a94f616)
@pytest.mark.parametrize("controller", ["spc", pytest.param("bdc", marks=pytest.mark.slow), pytest.param("rnc", marks=pytest.mark.slow)])
def test_fused_adjoint_agrees_with_forward_mode_central_differences_and_jax_remat(controller):
    # the fused discrete adjoint (phajax.skeleton.fused_scan) is an independent implementation of
    # reverse mode: it must equal forward mode to 1e-8 relative and central differences, and (with
    # --runslow, the suite's time: RNC, the simplest law) JAX's own checkpointed transpose; the
    # trajectory term checks the output cotangents
    lc = paper_case(controller, T=0.1, window=[0.0, 0.1])
    theta = jnp.log(jnp.stack(list(lc.case.gains)))
    fused = _metrics_and_trajectory_objective(lc, "fused", 10)
    g_fused = np.asarray(jax.grad(fused)(theta))
    g_fwd = np.asarray(jax.jacfwd(_metrics_and_trajectory_objective(lc, "fused", 0))(theta))
    np.testing.assert_allclose(g_fused, g_fwd, rtol=1e-8, atol=1e-12 * np.max(np.abs(g_fwd)))
    if controller == "rnc":  # JAX's own checkpointed transpose too (its compilation is the slow part)
        g_remat = np.asarray(jax.grad(_metrics_and_trajectory_objective(lc, "remat", 10))(theta))
        np.testing.assert_allclose(g_fused, g_remat, rtol=1e-8, atol=1e-12 * np.max(np.abs(g_fwd)))
    h = 1e-4
    for i in range(theta.size):
        e = jnp.zeros_like(theta).at[i].set(h)
        fd = (float(fused(theta + e)) - float(fused(theta - e))) / (2 * h)
        assert abs(g_fused[i] - fd) <= 1e-4 * max(abs(fd), 1e-6 * np.max(np.abs(g_fwd))), (i, g_fused[i], fd)
    # the primal value is the plain scan's
    np.testing.assert_allclose(float(fused(theta)), float(_metrics_and_trajectory_objective(lc, "fused", 0)(theta)),
                               rtol=1e-13)


@pytest.mark.slow  # 99 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_fused_adjoint_under_vmap_with_shared_gains_matches_a_loop_over_plants():
    # gains shared by the batch (in_axes None), plant mass batched: the adjoint's cotangent for the
    # shared gains is the sum over plants, as a Python loop of single-plant gradients gives
    import dataclasses

    lc = paper_case("spc", T=0.05, window=[0.0, 0.05])
    cfg = dataclasses.replace(lc.config, checkpoint=5, adjoint="fused")
    masses = jnp.array([6.5, 9.5])
    base = lc.case

    def one(theta, m):
        g = base.gains.__class__(*jnp.exp(theta))
        case = dataclasses.replace(base, gains=g, plant=base.plant._replace(m=m))
        return simulate(case, cfg, save=False).metrics.ise * 1e12

    theta = jnp.log(jnp.stack(list(base.gains)))
    g_batch = jax.grad(lambda th: jnp.sum(jax.vmap(one, in_axes=(None, 0))(th, masses)))(theta)
    grad_one = jax.jit(jax.grad(one))
    g_loop = sum(grad_one(theta, m) for m in masses)
    np.testing.assert_allclose(np.asarray(g_batch), np.asarray(g_loop), rtol=1e-10)


def test_unknown_adjoint_is_refused_by_name():
    from phajax.simulate import SimConfig

    with pytest.raises(ValueError, match="sim.adjoint = 'magic'.*fused, remat"):
        SimConfig(adjoint="magic")


@pytest.mark.slow
def test_bench_grad_runs_the_fused_adjoint_column_alone():
    from benchmarks import bench_grad

    out = bench_grad.main(["--plants", "2", "--T", "0.02", "--variants", "rev_fused"])
    row = out["rows"][0]
    assert row["plants"] == 2 and row["checkpoint_segment_samples"] > 0
    assert row["rev_fused"]["ratio_to_forward"] > 0 and row["rev_fused"]["memory_mib"] is not None
    assert "rev_checkpointed" not in row and "fwd_jacfwd" not in row
