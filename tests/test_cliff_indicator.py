"""experiments/cliff_indicator.py: the FTLE machinery on known cases, and the script's short mode."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import cliff_indicator as ci


def _linear_ftle(A, T=10.0, h=1e-3, burn=1.0, scale=(1.0, 1e3)):
    A = jnp.asarray(A, dtype=float)
    step = lambda i, x: (ci.rk4(lambda t, xx: A @ xx, 0.0, x, h), jnp.zeros(()))  # noqa: E731
    n_blocks = round(T / h) // ci.BLOCK
    g, _, _ = ci.ftle_scan(step, jnp.array([1.0, 1.0]), jnp.array([1.0, 1.0]), jnp.asarray(scale),
                           n_blocks, ci.BLOCK, h)
    b = round(burn / (ci.BLOCK * h))
    return float(jnp.sum(g[b:]) / (T - burn))


def test_ftle_of_a_stable_linear_system_is_its_slowest_eigenvalue():
    # non-normal (transient growth) and badly scaled norm: the FTLE must still settle on max Re λ = −0.7
    A = [[-0.7, 50.0], [0.0, -3.0]]
    f = _linear_ftle(A, T=20.0, burn=4.0)
    assert f < 0
    assert f == pytest.approx(-0.7, abs=2e-3)


def test_ftle_of_an_unstable_linear_system_is_positive_and_matches():
    # a lightly unstable oscillator, λ = 0.3 ± 2i: the renormalised tangent grows at 0.3 on average
    A = [[0.3, 2.0], [-2.0, 0.3]]
    assert _linear_ftle(A, T=12.6, burn=0.0, scale=(1.0, 1.0)) == pytest.approx(0.3, abs=0.01)


def test_roc_auc_counts_ties_as_half_and_orders_perfectly():
    y = np.array([0, 0, 1, 1], bool)
    assert ci.roc([0.1, 0.2, 0.3, 0.4], y)[2] == 1.0
    assert ci.roc([0.4, 0.3, 0.2, 0.1], y)[2] == 0.0
    assert ci.roc([1.0, 1.0, 1.0, 1.0], y)[2] == 0.5
    assert ci.roc([0.1, 0.5, 0.5, 0.9], y)[2] == pytest.approx(0.875)


def _one_plant(alpha, index=None, **params):
    """Plant ``index`` of the study's draw (seed 2126), or the nominal plant with ``params`` changed."""
    case, _, values = ci.plants(32, 2126, T=1.0, dt=2.5e-4)
    if index is not None:
        values = {k: v[index:index + 1] for k, v in values.items()}
    else:
        values = {k: np.array([v]) for k, v in params.items()}
    g = ci.gain_sets([alpha])[f"alpha={alpha:g}"]
    c, axes = ci.with_gains(case, values, g)
    return jax.tree.map(lambda leaf, ax: leaf if ax is None else leaf[0], c, axes)


def test_the_indicator_scan_follows_phajax_simulate_and_separates_an_unstable_plant():
    """Halfway from the paper's gains to the tuned ones, plant 13 of the draw (soft oil, β_e = 0.52 GPa)
    loses stability and breaches within 0.4 s; plant 3 (β_e = 1.05 GPa) stays inside. The FTLE over
    the first second says so by its sign."""
    import phajax

    out = {}
    for name, i in (("soft", 13), ("stiff", 3)):
        c = _one_plant(0.5, index=i)
        ind = ci.indicator_run(c, T=1.0, dt=2.5e-4)
        m = phajax.simulate(c, phajax.SimConfig(T=1.0, window=(0.8, 1.0)), save=False).metrics
        out[name] = (float(jnp.sum(ind.log_growth[5:]) / 0.95), bool(m.barrier_breached),
                     float(jnp.max(ind.s_ratio)), float(m.max_s_over_rho))
    soft, stiff = out["soft"], out["stiff"]
    assert soft[0] > 0 > stiff[0]
    assert soft[1] and not stiff[1]
    # the study's own scan of the loop is the simulator's loop: same peak |s|/ρ where nothing breaches
    assert stiff[2] == pytest.approx(stiff[3], rel=1e-6)


def test_frozen_jacobian_matches_central_differences():
    c = _one_plant(1.0)
    loop_rhs, initial_state, prepare, obs = ci._loop_parts()
    from jax.flatten_util import ravel_pytree

    x0, unravel = ravel_pytree(initial_state(c, obs["derivative"]))
    x = x0 + jnp.array([1e-5, 1e-3, 1e4, 0.0, 0.0])
    J = np.asarray(ci.frozen_jacobian(c, 0.3, x))
    f = lambda xx: ravel_pytree(loop_rhs(c, obs["derivative"], 0.3, unravel(xx), None, prepare(c))[0])[0]  # noqa: E731
    scale = np.asarray(ci.state_scale(c, initial_state(c, obs["derivative"])))
    for j in range(x.shape[0]):
        h = 1e-4 * scale[j]
        e = jnp.zeros_like(x).at[j].set(h)
        fd = (np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h)
        np.testing.assert_allclose(J[:, j], fd, rtol=1e-4, atol=1e-8 * np.abs(J[:, j]).max())


@pytest.mark.slow  # a study's or benchmark's smoke run (10-28 s): out of CI for the suite's time
def test_short_mode_writes_results_and_roc(tmp_path):
    res = ci.main(["--short", "--out", str(tmp_path)])
    assert (tmp_path / "roc.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved["scores"]["pairs"] == res["scores"]["pairs"] > 0
    w = saved["scores"]["windows"]
    auc = w[max(w, key=float)]["all"]["auc"]
    assert set(auc) >= {"ftle", "abscissa", "peak_s_over_rho", "peak_e1_over_kb"}
    assert all(a is None or 0.0 <= a <= 1.0 for a in auc.values())
    # the jvp derivative of the FTLE equals central differences where the loop stays inside
    inside = saved["smoothness"][0]
    assert inside["jvp"] == pytest.approx(inside["central_differences"]["0.0001"], rel=1e-4, abs=1e-6)
