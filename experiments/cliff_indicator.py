"""See the cliff before the fall (issue 12, item 4): early indicators of SPC's loss of stability.

    python -m experiments.cliff_indicator --out out/cliff            # the study (docs/cliff_indicator.md)
    python -m experiments.cliff_indicator --short --out out/cliff_s  # < 60 s, for the test suite

Gain sets: the paper's SPC gains, the published tuned gains (docs/tuning_study.md §1) and
geometric interpolations in log-gain between them (α = 0 paper … α = 1 tuned, α > 1 a little
further along the same direction, where the study's 64-plant run ended). Plants: drawn from
``phajax/cases/paper_sim_uncertain.toml``'s [uncertainty] (seed ``--seed``).

For every (gain set, plant) pair:

- **label**: the plant breaches (|e1| ≥ kb or |s| ≥ ρ, or goes non-finite) on the full run
  (``phajax.simulate``), at dt and at dt/q (``--q``, 8); the dt/q label is the one scored, and it is
  rechecked at dt/``--q-check`` on the first ``--check`` plants;
- **indicators**, on the early window [0, ``--early``] s of one run at dt/``--ind-q`` (4) (this
  module's scan of the closed loop with a forward tangent, :func:`indicator_run`):
  - ``ftle``: finite-time Lyapunov exponent, mean log growth rate of a forward tangent of the loop
    state (``jax.jvp`` through each 1 ms sample interval, renormalised every sample), after a
    burn-in; ``ftle_max``: the largest trailing-window FTLE (window ``--ftle-window``);
  - ``abscissa``: spectral abscissa (max Re λ) of the frozen Jacobian of the loop's right-hand side
    at states sampled every 10 ms, the maximum over the window; ``abscissa0``: the same at t = 0
    only (no simulation);
  - ``barrier_margin0``: −x*, x* the |s|/ρ at which the frozen loop at rest loses stability
    (:func:`barrier_margin`, no simulation); ``s_over_xstar``: peak |s|/ρ / x*;
  - ``rk4_margin``: max |λ|·dt over the sampled states (RK4 is unstable on the real axis past 2.79);
  - naive: peak |s|/ρ and peak |e1|/kb over the same window.

Scores: ROC curve and AUC of each indicator against the label, over all pairs; lead time of the
running FTLE and of the running |s|/ρ at a threshold, against the first breach; the derivative of
the FTLE in the gains by ``jax.jvp`` against central differences; a fine α sweep on a few plants.
Writes ``results.json``, ``roc.png`` and ``sweep.png`` into ``--out`` (``--sweep-only``: the sweep
alone, ``sweep.json`` and ``sweep.png``).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import phajax
from phajax import uncertainty as unc
from phajax.case import case_file

CASE_FILE = case_file("paper_sim_uncertain")

# docs/tuning_study.md §1, the tuner's pick from the naive start. ρ is printed as 8.56e-5 there, which
# lies above r·kb = 8.5556e-5 by its rounding; it is taken on (38)'s edge, ρ = (1 − 1e-6)·r·kb (the
# issue's 8.55e-5), as the tuner's parameterisation puts it.
TUNED = dict(k1=6.08e3, k2=3.93e-11, h1=7.59e6, h2=1.53e7, rho=None, r=0.0713)


def _loop_parts():
    """The simulator internals this study integrates itself, in one place (repoint here after a rename).

    Returns (loop_rhs, initial_state, prepare, observers): the closed loop's right-hand side
    ``loop_rhs(case, observer, t, x, ref, prep) -> (dx, signals)``, its initial state, the run's
    constants, and the observer registry.
    """
    from phajax.observers import OBSERVERS
    from phajax.simulate import init, prepare, rhs

    def loop_rhs(case, observer, t, x, ref=None, prep=None):
        return rhs(case, t, x, observer=observer, ref=ref, prep=prep)

    def initial_state(case, observer):
        return init(case, observer=observer)

    return loop_rhs, initial_state, prepare, OBSERVERS


def _f(x):
    return jnp.asarray(x, dtype=jnp.result_type(float))


def _canonical(case):
    return jax.tree.map(_f, case)


# --- gain sets ------------------------------------------------------------------------------------


def tuned_gains(paper):
    kb = 1.2e-3
    g = dict(TUNED)
    g["rho"] = (1.0 - 1e-6) * g["r"] * kb
    return paper.__class__(**{k: _f(v) for k, v in g.items()})


def interpolate(paper, tuned, alpha: float):
    """exp((1 − α)·ln g_paper + α·ln g_tuned) for every gain (ρ/r stays on (38)'s edge for both)."""
    return paper.__class__(*[_f(np.exp((1 - alpha) * np.log(float(a)) + alpha * np.log(float(b))))
                             for a, b in zip(paper, tuned)])


def gain_sets(alphas) -> dict:
    lc = phajax.paper_case("spc")
    paper = lc.case.gains
    tuned = tuned_gains(paper)
    return {f"alpha={a:g}": interpolate(paper, tuned, a) for a in alphas}


# --- plants ---------------------------------------------------------------------------------------


def plants(n: int, seed: int, *, T: float, dt: float):
    """(loaded case, batch) of ``n`` plants of the case file's [uncertainty] under ``seed``."""
    lc = phajax.load_case(CASE_FILE)
    cfg = phajax.SimConfig(T=T, dt=dt, window=(0.8 * T, T))
    spec = unc.parse(lc.uncertainty, lc.case)
    spec = unc.Spec(spec.dists, seed, spec.method)
    values = unc.draw(spec, np.arange(n), n)
    return lc.case, cfg, values


def with_gains(case, values: dict, gains):
    b = unc.apply(case, values)
    c = b.case
    c = phajax.Case(c.plant, c.model, c.reference, gains, c.kb, c.x0)
    axes = jax.tree.map(lambda leaf: 0 if jnp.ndim(leaf) == 1 else None, c)
    return c, axes


_COMPILED: dict = {}


def _cached(key, build):
    """One jitted function per (kind, config, batch structure): gain sets reuse the compiled program."""
    if key not in _COMPILED:
        _COMPILED[key] = build()
    return _COMPILED[key]


def labels(case, values, gains, cfg, chunk: int = 256) -> dict:
    """Full-run metrics of every plant (``phajax.simulate``): breach label and first breach time."""
    c, axes = with_gains(case, values, gains)
    run = _cached(("labels", cfg, str(axes)), lambda: jax.jit(jax.vmap(
        lambda cc: phajax.simulate(cc, cfg, save=False).metrics, in_axes=(axes,))))
    n = len(next(iter(values.values())))
    outs = []
    for i in range(0, n, chunk):
        sl = jax.tree.map(lambda leaf, ax: leaf if ax is None else leaf[i:i + chunk], c, axes)
        outs.append(jax.tree.map(np.asarray, run(sl)))
    m = jax.tree.map(lambda *xs: np.concatenate(xs), *outs)
    fv, fb = m.first_violation_s, m.first_breach_s
    first = np.minimum(fv, fb)
    bad = m.violated | m.barrier_breached | ~m.finite
    first = np.where(~m.finite & np.isinf(first), np.nan, first)
    return {"breach": bad, "left_kb": m.violated, "barrier": m.barrier_breached, "finite": m.finite,
            "first_s": first, "max_s_over_rho": m.max_s_over_rho, "peak_e1_over_kb": m.peak_abs_e1 / 1.2e-3}


# --- the indicator scan ---------------------------------------------------------------------------


def rk4(f, t, x, dt):
    k1 = f(t, x)
    k2 = f(t + 0.5 * dt, x + 0.5 * dt * k1)
    k3 = f(t + 0.5 * dt, x + 0.5 * dt * k2)
    k4 = f(t + dt, x + dt * k3)
    return x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def ftle_scan(step, x0, v0, scale, n_blocks: int, block: int, t_interval: float):
    """Forward tangent along x_{i+1} = step(i, x_i), renormalised after every step.

    ``step(i, x)`` maps the state over one interval of ``t_interval`` seconds; ``scale`` weights the
    norm (||v/scale||). Returns per-block (of ``block`` steps) sums of log growth (divide by
    block·t_interval for a rate), the state at each block's start, and per-block extras from
    ``step``'s second output (max over the block). The FTLE over steps a…b is
    Σ log growth / ((b − a)·t_interval), norm-independent once the tangent has aligned.
    """

    def one(carry, i):
        x, v = carry
        (x1, aux), (v1, _) = jax.jvp(lambda xx: step(i, xx), (x,), (v,))
        ok = jnp.all(jnp.isfinite(x1)) & jnp.all(jnp.isfinite(v1))
        nv = jnp.linalg.norm(v1 / scale)
        good = ok & (nv > 0)
        g = jnp.where(good, jnp.log(jnp.where(good, nv, 1.0)), 0.0)
        v1 = jnp.where(good, v1 / jnp.where(good, nv, 1.0), v)
        x1 = jnp.where(ok, x1, x)
        return (x1, v1), (g, aux)

    def blk(carry, j):
        x_start = carry[0]
        carry, (g, aux) = jax.lax.scan(one, carry, j * block + jnp.arange(block))
        return carry, (jnp.sum(g), x_start, jax.tree.map(lambda a: jnp.max(a, axis=0), aux))

    v0 = v0 / jnp.linalg.norm(v0 / scale)
    _, (g, xs, aux) = jax.lax.scan(blk, (x0, v0), jnp.arange(n_blocks))
    return g, xs, aux


class Indicators(NamedTuple):
    log_growth: jnp.ndarray  # (n_blocks,) Σ log tangent growth per block of 10 ms
    states: jnp.ndarray  # (n_blocks, n_state) the loop state at each block's start
    s_ratio: jnp.ndarray  # (n_blocks,) max |s|/ρ over the block
    e1_ratio: jnp.ndarray  # (n_blocks,) max |e1|/kb over the block


BLOCK = 10  # samples (of 1 ms) per block: states are kept and FTLE resolved every 10 ms


def indicator_run(case, *, T: float, dt: float, sample_dt: float = 1e-3, observer: str = "derivative"):
    """One closed loop at RK4 step ``dt`` over [0, T] with a forward tangent: :class:`Indicators`."""
    loop_rhs, initial_state, prepare, OBS = _loop_parts()
    obs = OBS[observer]
    prep = prepare(case)
    x0_tree = initial_state(case, obs)
    x0, unravel = ravel_pytree(x0_tree)
    n_sub = max(1, round(sample_dt / dt))

    def f(t, xv):
        return ravel_pytree(loop_rhs(case, obs, t, unravel(xv), None, prep)[0])[0]

    def step(i, xv):
        t0 = i.astype(xv.dtype) * sample_dt
        _, sig = loop_rhs(case, obs, t0, unravel(xv), None, prep)
        x = jax.lax.fori_loop(0, n_sub, lambda j, xx: rk4(f, t0 + j.astype(xv.dtype) * dt, xx, dt), xv)
        return x, (sig.barrier_ratio, jnp.abs(sig.e1) / case.kb)

    scale = state_scale(case, x0_tree)
    v0 = scale  # every component at its own scale
    n_blocks = round(T / sample_dt) // BLOCK
    g, xs, (sr, er) = ftle_scan(step, x0, v0, scale, n_blocks, BLOCK, sample_dt)
    return Indicators(g, xs, sr, er)


def state_scale(case, x0_tree):
    """Typical magnitude of each loop-state component, for the tangent's norm (SPC: x1, x2, x3, z1, z2).

    Position kb, velocity 10 kb/s, pressure 1 MPa; the observer states z1 = d̂1 − l1·x2 and
    z2 = d̂2 − l2·ε·x3 at l1·(velocity scale) and l2·ε·(pressure scale): the simulator's own
    :func:`phajax.simulate.tangent_scale` (its burst statistic uses the same norm).
    """
    from phajax.simulate import tangent_scale

    _, _, prepare, _ = _loop_parts()
    flat, _ = ravel_pytree(x0_tree)
    return tangent_scale(case, prepare(case), flat)


def frozen_jacobian(case, t, xv, observer: str = "derivative"):
    """∂(loop RHS)/∂x at (t, x), x the flat loop state (jax.jacfwd)."""
    loop_rhs, initial_state, prepare, OBS = _loop_parts()
    obs = OBS[observer]
    prep = prepare(case)
    _, unravel = ravel_pytree(initial_state(case, obs))
    f = lambda xx: ravel_pytree(loop_rhs(case, obs, t, unravel(xx), None, prep)[0])[0]  # noqa: E731
    return jax.jacfwd(f)(xv)


MARGIN_GRID = np.linspace(0.0, 0.995, 41)


def barrier_margin(case, t=0.0, grid=MARGIN_GRID, observer: str = "derivative"):
    """x* = the smallest |s|/ρ on ``grid`` at which the frozen loop at the initial state, with its
    velocity moved so that s = x·ρ (and d̂1 held), has a Jacobian eigenvalue with Re λ > 0
    (grid[-1] if none): how far the barrier's growing gain s·(a1² + 1)/(4(ρ² − s²)) can be pushed
    before the frozen loop is unstable. Also returns the abscissa on the grid."""
    _, initial_state, prepare, OBS = _loop_parts()
    obs = OBS[observer]
    prep = prepare(case)
    x0, _ = ravel_pytree(initial_state(case, obs))
    g = case.gains
    ref = case.reference(jnp.asarray(t, x0.dtype))
    s0 = g.r * (x0[0] - ref.yd) + (x0[1] - ref.yd1)
    gr = jnp.asarray(grid, x0.dtype)

    def at(xr):
        dv = xr * g.rho - s0
        xv = x0.at[1].add(dv).at[3].add(-prep.l1 * dv)  # z1 = d̂1 − l1·x2: d̂1 unchanged
        return jnp.max(jnp.real(jnp.linalg.eigvals(frozen_jacobian(case, t, xv, observer))))

    ab = jax.vmap(at)(gr)
    unstable = ab > 0
    xstar = jnp.where(jnp.any(unstable), gr[jnp.argmax(unstable)], gr[-1])
    return xstar, ab


# --- scores ---------------------------------------------------------------------------------------


def roc(score, label):
    """(fpr, tpr, auc) of ``score`` (higher = more likely positive) against boolean ``label``; ties count ½."""
    score = np.asarray(score, float)
    label = np.asarray(label, bool)
    score = np.where(np.isnan(score), np.inf, score)  # a run that went non-finite: maximal alarm
    pos, neg = score[label], score[~label]
    if pos.size == 0 or neg.size == 0:
        return np.array([0.0, 1.0]), np.array([0.0, 1.0]), float("nan")
    # AUC = P(score_pos > score_neg) + ½ P(=), by ranks
    allv = np.concatenate([pos, neg])
    order = np.argsort(allv, kind="mergesort")
    ranks = np.empty(allv.size)
    sv = allv[order]
    i = 0
    while i < sv.size:
        j = i
        while j + 1 < sv.size and sv[j + 1] == sv[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    auc = (ranks[: pos.size].sum() - pos.size * (pos.size + 1) / 2) / (pos.size * neg.size)
    thr = np.unique(allv)[::-1]
    tpr = np.array([0.0] + [(pos >= t).mean() for t in thr])
    fpr = np.array([0.0] + [(neg >= t).mean() for t in thr])
    return fpr, tpr, float(auc)


def smooth_ftle(log_growth, burn_blocks: int, window_blocks: int, block_s: float):
    """Running FTLE over a trailing window (per block, NaN before a full window after burn-in) and its max."""
    g = np.asarray(log_growth, float)
    n = g.shape[-1]
    c = np.concatenate([np.zeros(g.shape[:-1] + (1,)), np.cumsum(g, axis=-1)], axis=-1)
    run = np.full(g.shape, np.nan)
    for j in range(burn_blocks + window_blocks - 1, n):
        run[..., j] = (c[..., j + 1] - c[..., j + 1 - window_blocks]) / (window_blocks * block_s)
    return run


LSE_BETA = 0.5  # [s]: temperature of the smooth maximum of the running FTLE (1/β = 2 1/s)


def lse(x, beta: float = LSE_BETA):
    """Smooth maximum (1/β)·log mean exp(β·x) over the last axis (numpy or jax)."""
    xp = jnp if isinstance(x, jax.Array) else np
    m = xp.max(x, axis=-1, keepdims=True)
    return (m[..., 0] + xp.log(xp.mean(xp.exp(beta * (x - m)), axis=-1)) / beta)


def spectral(case_batch, axes, states, *, chunk: int = 64):
    """(abscissa, radius) per pair and block: max Re λ and max |λ| of the frozen Jacobian at the
    block-start states (n_pairs, n_blocks, n_state); eigenvalues with numpy."""
    n, nb, _ = states.shape
    t = jnp.arange(nb, dtype=jnp.result_type(float)) * (BLOCK * 1e-3)
    jac = _cached(("jac", nb, str(axes)), lambda: jax.jit(jax.vmap(
        lambda c, xs: jax.vmap(lambda tt, x: frozen_jacobian(c, tt, x))(t, xs), in_axes=(axes, 0))))
    ab, rad = [], []
    for i in range(0, n, chunk):
        sl = jax.tree.map(lambda leaf, ax: leaf if ax is None else leaf[i:i + chunk], case_batch, axes)
        J = np.asarray(jac(sl, jnp.asarray(states[i:i + chunk])))
        J = np.where(np.isfinite(J), J, 0.0)
        lam = np.linalg.eigvals(J)
        ab.append(lam.real.max(-1))
        rad.append(np.abs(lam).max(-1))
    return np.concatenate(ab), np.concatenate(rad)


def crossing_time(curve, thr, block_s: float):
    """First block time at which ``curve`` (n, n_blocks) reaches ``thr`` (inf if never)."""
    hit = np.asarray(curve) >= thr
    j = np.where(hit.any(-1), hit.argmax(-1), -1)
    return np.where(j >= 0, (j + 1) * block_s, np.inf)  # the block's end: the instant it is known


def evaluate_set(case, values, gains, *, T, dt, early, q, q_check, burn, fwin, check_n, ind_q=1):
    """Labels and indicators of one gain set on every plant (see the module docstring)."""
    t0 = time.time()
    cfg = phajax.SimConfig(T=T, dt=dt, window=(0.8 * T, T))
    lab = labels(case, values, gains, cfg)
    cfg_q = phajax.SimConfig(T=T, dt=dt / q, window=(0.8 * T, T))
    lab_q = labels(case, values, gains, cfg_q)
    sub = {k: v[:check_n] for k, v in values.items()}
    cfg_c = phajax.SimConfig(T=T, dt=dt / q_check, window=(0.8 * T, T))
    lab_c = labels(case, sub, gains, cfg_c)
    t_lab = time.time() - t0
    c, axes = with_gains(case, values, gains)
    run = _cached(("ind", early, dt / ind_q, str(axes)), lambda: jax.jit(jax.vmap(
        lambda cc: indicator_run(cc, T=early, dt=dt / ind_q), in_axes=(axes,))))
    ind = jax.tree.map(np.asarray, run(c))
    ab, rad = spectral(c, axes, ind.states)
    bm = _cached(("margin", str(axes)), lambda: jax.jit(jax.vmap(lambda cc: barrier_margin(cc)[0], in_axes=(axes,))))
    xstar = np.asarray(bm(c))
    t_ind = time.time() - t0 - t_lab
    return {"lab": lab, "lab_q": lab_q, "lab_check": lab_c, "log_growth": ind.log_growth,
            "s_ratio": ind.s_ratio, "e1_ratio": ind.e1_ratio, "abscissa": ab, "radius": rad, "xstar": xstar,
            "seconds_labels": t_lab, "seconds_indicators": t_ind}


def scores(sets: dict, *, dt, windows, burn, fwin, label_key="lab_q"):
    """Pool every (gain set, plant) pair and score each indicator on each early window."""
    bs = BLOCK * 1e-3
    burn_b, win_b = round(burn / bs), round(fwin / bs)
    cat = lambda f: np.concatenate([f(r) for r in sets.values()])  # noqa: E731
    y = cat(lambda r: r[label_key]["breach"])
    first = cat(lambda r: r[label_key]["first_s"])
    first = np.where(np.isnan(first), 0.0, first)
    g = cat(lambda r: r["log_growth"])
    sr, er = cat(lambda r: r["s_ratio"]), cat(lambda r: r["e1_ratio"])
    ab, rad = cat(lambda r: r["abscissa"]), cat(lambda r: r["radius"])
    xstar = cat(lambda r: r["xstar"])
    run_ftle = smooth_ftle(g, burn_b, win_b, bs)
    out = {"pairs": int(y.size), "positives": int(y.sum()), "windows": {}}
    curves = {}
    for w in windows:
        nb = round(w / bs)
        ind = {
            "ftle": g[:, burn_b:nb].sum(-1) / ((nb - burn_b) * bs),
            "ftle_max": np.nanmax(run_ftle[:, :nb], axis=-1),
            "ftle_lse": lse(run_ftle[:, burn_b + win_b - 1:nb]),
            "abscissa": ab[:, burn_b:nb].max(-1),
            "abscissa0": ab[:, 0],
            "rk4_margin": rad[:, :nb].max(-1) * dt,
            "peak_s_over_rho": sr[:, :nb].max(-1),
            "peak_e1_over_kb": er[:, :nb].max(-1),
            "barrier_margin0": -xstar,  # no simulation: the frozen loop at t = 0
            "s_over_xstar": sr[:, :nb].max(-1) / xstar,
        }
        res = {}
        for mode, keep in (("all", np.ones_like(y)), ("future", ~(y & (first <= w)))):
            keep = keep.astype(bool)
            res[mode] = {"pairs": int(keep.sum()), "positives": int((y & keep).sum()),
                         "auc": {k: roc(v[keep], y[keep])[2] for k, v in ind.items()}}
            if w == max(windows):
                curves[mode] = {k: roc(v[keep], y[keep])[:2] for k, v in ind.items()}
        sid = np.concatenate([np.full(r[label_key]["breach"].size, k) for k, r in enumerate(sets.values())])
        per = {}
        for k, name in enumerate(sets):
            sel = sid == k
            fut = sel & ~(y & (first <= w))
            per[name] = {"positives": int(y[sel].sum()), "future_positives": int(y[fut].sum()),
                         "auc": {kk: roc(v[sel], y[sel])[2] for kk, v in ind.items()},
                         "auc_future": {kk: roc(v[fut], y[fut])[2] for kk, v in ind.items()}}
        res["per_set"] = per
        out["windows"][f"{w:g}"] = res
    # lead times on the longest window: running FTLE ≥ 0 (growth), and at the threshold that
    # alarms on 5 % of the negatives; the same for the running |s|/ρ (0.8 = the tuner's margin)
    nb = round(max(windows) / bs)
    pos = y & (first > burn)
    lead = {}
    for name, curve, fixed in (("ftle", run_ftle[:, :nb], 0.0), ("s_over_rho", sr[:, :nb], 0.8),
                               ("abscissa", np.where(np.arange(nb) >= burn_b, ab[:, :nb], -np.inf), 0.0)):
        peak = np.nanmax(np.where(np.isnan(curve), -np.inf, curve), axis=-1)
        thr95 = float(np.quantile(peak[~y], 0.95)) if (~y).any() else float("nan")
        for tag, thr in (("fixed", fixed), ("fpr5", thr95)):
            tc = crossing_time(np.where(np.isnan(curve), -np.inf, curve), thr, bs)
            lt = first[pos] - tc[pos]
            det = np.isfinite(lt)
            lead[f"{name}_{tag}"] = {
                "threshold": thr, "false_alarm_rate": float((peak[~y] >= thr).mean()) if (~y).any() else None,
                "positives": int(pos.sum()), "alarm_before_breach": int((lt > 0).sum()),
                "alarm_after_breach": int((det & (lt <= 0)).sum()), "no_alarm_in_window": int((~det).sum()),
                "lead_s_median": float(np.median(lt[lt > 0])) if (lt > 0).any() else None,
                "lead_s_p10_p90": [float(np.quantile(lt[lt > 0], 0.1)), float(np.quantile(lt[lt > 0], 0.9))]
                if (lt > 0).any() else None}
    out["lead"] = lead
    return out, curves


def ftle_of_gains(case, theta, *, T, dt, burn, fwin):
    """(FTLE over [burn, T], smooth max of the running FTLE) of one plant as functions of θ = ln(gains)."""
    g = case.gains.__class__(*jnp.exp(theta))
    c = phajax.Case(case.plant, case.model, case.reference, g, case.kb, case.x0)
    ind = indicator_run(c, T=T, dt=dt)
    bs = BLOCK * 1e-3
    b, w = round(burn / bs), round(fwin / bs)
    cs = jnp.cumsum(ind.log_growth)
    run = (cs[b + w - 1:] - jnp.concatenate([jnp.zeros(1), cs])[b:cs.shape[0] - w + 1]) / (w * bs)
    return jnp.stack([jnp.sum(ind.log_growth[b:]) / (T - burn), lse(run)])


def smoothness(case, values, gains_by_name: dict, picks, *, T, dt, burn, fwin, hs=(1e-2, 1e-3, 1e-4)):
    """d(FTLE, ftle_lse) / d ln(k1) and d ln(r) by jax.jvp against central differences, at a few
    (set, plant) points."""
    out = []
    fn = lambda c, th: ftle_of_gains(c, th, T=T, dt=dt, burn=burn, fwin=fwin)  # noqa: E731
    f = jax.jit(fn)
    df = jax.jit(lambda c, th, d: jax.jvp(lambda tt: fn(c, tt), (th,), (d,)))
    for name, i in picks:
        one = {k: v[i:i + 1] for k, v in values.items()}
        c, axes = with_gains(case, one, gains_by_name[name])
        c = jax.tree.map(lambda leaf, ax: leaf if ax is None else leaf[0], c, axes)
        th = jnp.log(jnp.stack(list(gains_by_name[name])))
        for gi, gname in ((0, "k1"), (5, "r")):
            d = jnp.zeros_like(th).at[gi].set(1.0)
            val, der = df(c, th, d)
            fds = {f"{h:g}": np.asarray((f(c, th + h * d) - f(c, th - h * d)) / (2 * h)) for h in hs}
            for k, ind in enumerate(("ftle", "ftle_lse")):
                out.append({"set": name, "plant": int(i), "gain": gname, "indicator": ind, "value": float(val[k]),
                            "jvp": float(der[k]), "central_differences": {h: float(v[k]) for h, v in fds.items()}})
    return out


def sweep(case, values, idx, alphas, *, T, dt, early, q, ind_q, burn, fwin):
    """Gains along the paper → tuned line, finely, for the plants ``idx``: is the breach a cliff in
    peak |s|/ρ and a slope in the FTLE? Per (α, plant): label at dt/q on [0, T] and the early indicators."""
    sub = {k: v[np.asarray(idx)] for k, v in values.items()}
    gs = gain_sets(alphas)
    cfg = phajax.SimConfig(T=T, dt=dt / q, window=(0.8 * T, T))
    bs = BLOCK * 1e-3
    b, w, nb = round(burn / bs), round(fwin / bs), round(early / bs)
    rows = []
    for name, g in gs.items():
        lab = labels(case, sub, g, cfg)
        c, axes = with_gains(case, sub, g)
        run = _cached(("ind", early, dt / ind_q, str(axes)), lambda: jax.jit(jax.vmap(
            lambda cc: indicator_run(cc, T=early, dt=dt / ind_q), in_axes=(axes,))))
        ind = jax.tree.map(np.asarray, run(c))
        rf = smooth_ftle(ind.log_growth, b, w, bs)
        rows.append({"set": name, "breach": lab["breach"].tolist(), "first_s": lab["first_s"].tolist(),
                     "max_s_over_rho_full": lab["max_s_over_rho"].tolist(),
                     "peak_s_over_rho_early": ind.s_ratio[:, :nb].max(-1).tolist(),
                     "ftle": (ind.log_growth[:, b:nb].sum(-1) / ((nb - b) * bs)).tolist(),
                     "ftle_lse": lse(rf[:, b + w - 1:nb]).tolist()})
    return {"plants": [int(i) for i in idx], "alphas": list(alphas), "rows": rows}


def plot_sweep(sw, path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    al = np.array(sw["alphas"])
    get = lambda k: np.array([r[k] for r in sw["rows"]], float)  # noqa: E731  (n_alpha, n_plants)
    fig, axs = plt.subplots(1, 3, figsize=(14, 4))
    br = get("breach").astype(bool)
    for j, p in enumerate(sw["plants"]):
        for ax, k in zip(axs, ("peak_s_over_rho_early", "ftle_lse", "max_s_over_rho_full")):
            v = get(k)[:, j]
            line, = ax.plot(al, v, lw=1, label=f"plant {p}")
            ax.plot(al[br[:, j]], v[br[:, j]], "x", color=line.get_color())
    for ax, t in zip(axs, ("peak |s|/ρ on the early window", "smooth max of the running FTLE [1/s]",
                           "peak |s|/ρ over the full run")):
        ax.set_xlabel("α (0 paper, 1 tuned)")
        ax.set_title(t, fontsize=9)
        ax.set_yscale("symlog" if "FTLE" in t else "log")
    axs[0].legend(fontsize=7)
    fig.suptitle("x: the plant breaches on the full run (converged label)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_roc(curves, path: Path, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, len(curves), figsize=(5.2 * len(curves), 4.6), squeeze=False)
    for ax, (mode, cv) in zip(axs[0], curves.items()):
        for k, (fpr, tpr) in cv.items():
            ax.plot(fpr, tpr, label=k, lw=1.4, ls="--" if k.startswith("peak") else "-")
        ax.plot([0, 1], [0, 1], color="0.7", lw=0.8)
        ax.set_xlabel("false-alarm rate")
        ax.set_ylabel("detection rate")
        ax.set_title({"all": "all pairs", "future": "pairs not yet breached in the window"}[mode])
        ax.legend(fontsize=7, loc="lower right")
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    return x


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--short", action="store_true", help="a < 60 s version for the test suite")
    ap.add_argument("--plants", type=int, default=256)
    ap.add_argument("--seed", type=int, default=2126, help="uncertainty seed (2126: the study's held-out seed)")
    ap.add_argument("--alphas", default="0,0.25,0.5,0.75,0.9,1,1.05",
                    help="interpolation points, 0 = paper gains, 1 = tuned gains")
    ap.add_argument("--T", type=float, default=20.0, help="labelling horizon [s]")
    ap.add_argument("--dt", type=float, default=2.5e-4)
    ap.add_argument("--q", type=int, default=8, help="labels scored at dt/q")
    ap.add_argument("--q-check", type=int, default=16, help="labels rechecked at dt/q_check on --check plants")
    ap.add_argument("--ind-q", type=int, default=4, help="indicators computed at dt/ind_q")
    ap.add_argument("--check", type=int, default=32)
    ap.add_argument("--early", type=float, default=3.0, help="indicator horizon [s]")
    ap.add_argument("--windows", default="0.5,1,2,3", help="early windows [s] the indicators are scored on")
    ap.add_argument("--burn", type=float, default=0.05, help="FTLE burn-in [s]")
    ap.add_argument("--ftle-window", type=float, default=0.2, help="trailing window of the running FTLE [s]")
    ap.add_argument("--sweep", default="0.7:1.05:15", help="fine α sweep low:high:n for a few plants ('' = none)")
    ap.add_argument("--sweep-plants", default="", help="plant indices for the sweep (default: picked from the labels)")
    ap.add_argument("--sweep-only", action="store_true", help="only the α sweep on --sweep-plants (sweep.json, sweep.png)")
    a = ap.parse_args(argv)
    if a.short:
        a.plants, a.alphas, a.T, a.early, a.windows, a.check = 12, "0,0.5", 1.0, 0.6, "0.3,0.6", 4
        a.sweep = "0.3:0.6:3"
    alphas = [float(x) for x in a.alphas.split(",")]
    windows = [float(x) for x in a.windows.split(",")]
    if max(windows) > a.early:
        raise SystemExit(f"--windows: {max(windows)} exceeds --early {a.early}")
    t0 = time.time()
    case, _, values = plants(a.plants, a.seed, T=a.T, dt=a.dt)
    if a.sweep_only:
        if not a.sweep_plants:
            raise SystemExit("--sweep-only needs --sweep-plants")
        lo, hi, n = a.sweep.split(":")
        sw = sweep(case, values, [int(x) for x in a.sweep_plants.split(",")], list(np.linspace(float(lo), float(hi), int(n))),
                   T=a.T, dt=a.dt, early=a.early, q=a.q, ind_q=a.ind_q, burn=a.burn, fwin=a.ftle_window)
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "sweep.json").write_text(json.dumps(_jsonable(sw), indent=1))
        plot_sweep(sw, a.out / "sweep.png")
        return {"sweep": sw}
    gsets = gain_sets(alphas)
    sets = {}
    for name, g in gsets.items():
        r = evaluate_set(case, values, g, T=a.T, dt=a.dt, early=a.early, q=a.q, q_check=a.q_check,
                         burn=a.burn, fwin=a.ftle_window, check_n=a.check, ind_q=a.ind_q)
        sets[name] = r
        lq, ld, lc = r["lab_q"]["breach"], r["lab"]["breach"], r["lab_check"]["breach"]
        print(f"{name}: breaches dt {int(ld.sum())}, dt/{a.q} {int(lq.sum())} of {lq.size}; "
              f"dt/{a.q} vs dt/{a.q_check} disagree on {int((lq[:lc.size] != lc).sum())} of {lc.size}; "
              f"{r['seconds_labels']:.0f} s labels, {r['seconds_indicators']:.0f} s indicators", flush=True)
    sc, curves = scores(sets, dt=a.dt / a.ind_q, windows=windows, burn=a.burn, fwin=a.ftle_window)
    sc_dt, _ = scores(sets, dt=a.dt / a.ind_q, windows=windows, burn=a.burn, fwin=a.ftle_window, label_key="lab")
    # smoothness: a pair that stays inside and one that breaches, on the middle gain set
    # smoothness: on the middle gain set, a plant that stays inside, the breaching plant whose
    # FTLE on [burn, 1 s] is nearest 0 (near the constraint's edge), and the most unstable one
    mid = list(gsets)[len(gsets) // 2]
    r = sets[mid]
    yb = r["lab_q"]["breach"]
    bs = BLOCK * 1e-3
    nb1 = round(min(1.0, a.early) / bs)
    b0 = round(a.burn / bs)
    f1 = r["log_growth"][:, b0:nb1].sum(-1) / ((nb1 - b0) * bs)
    picks = [(mid, int(np.argmin(np.where(yb, np.inf, np.abs(f1)))))]
    if yb.any():
        picks += [(mid, int(np.argmin(np.where(yb, np.abs(f1), np.inf)))), (mid, int(np.argmax(np.where(yb, f1, -np.inf))))]
    smooth = smoothness(case, values, gsets, picks, T=min(1.0, a.early), dt=a.dt / a.ind_q, burn=a.burn,
                        fwin=a.ftle_window)
    sw = None
    if a.sweep:
        lo, hi, n = a.sweep.split(":")
        if a.sweep_plants:
            idx = [int(x) for x in a.sweep_plants.split(",")]
        else:  # up to 4 plants that breach on the set nearest the tuned gains, and 2 that do not
            near = min(sets, key=lambda k: abs(float(k.split("=")[1]) - 1.0))
            yb = sets[near]["lab_q"]["breach"]
            idx = list(np.where(yb)[0][:4]) + list(np.where(~yb)[0][:2])
        sw = sweep(case, values, idx, list(np.linspace(float(lo), float(hi), int(n))), T=a.T, dt=a.dt,
                   early=a.early, q=a.q, ind_q=a.ind_q, burn=a.burn, fwin=a.ftle_window)
        a.out.mkdir(parents=True, exist_ok=True)
        plot_sweep(sw, a.out / "sweep.png")
    per_set = {}
    for name, r in sets.items():
        lq, ld, lc = r["lab_q"], r["lab"], r["lab_check"]["breach"]
        per_set[name] = {
            "gains": {k: float(v) for k, v in zip(gsets[name]._fields, gsets[name])},
            "breaches_dt": int(ld["breach"].sum()), "left_kb_dt": int(ld["left_kb"].sum()),
            f"breaches_dt/{a.q}": int(lq["breach"].sum()), f"left_kb_dt/{a.q}": int(lq["left_kb"].sum()),
            "label_disagreements_dt_vs_q": int((ld["breach"] != lq["breach"]).sum()),
            "check_plants": int(lc.size),
            "label_disagreements_q_vs_check": int((lq["breach"][:lc.size] != lc).sum()),
            "first_breach_s_q": sorted(float(x) for x in lq["first_s"][lq["breach"]]),
            "seconds": r["seconds_labels"] + r["seconds_indicators"],
        }
    res = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
           "labels": f"breach on the full {a.T:g} s run at dt/{a.q} = {a.dt / a.q:g} s",
           "per_set": per_set, "scores": sc, "scores_with_labels_at_dt": sc_dt,
           "smoothness": smooth, "sweep": sw, "seconds": time.time() - t0}
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "results.json").write_text(json.dumps(_jsonable(res), indent=1))
    w = f"{max(windows):g}"
    plot_roc(curves, a.out / "roc.png",
             f"{sc['pairs']} (gain set, plant) pairs, {sc['positives']} breach (dt/{a.q}, {a.T:g} s); "
             f"indicators on [0, {w}] s at dt/{a.ind_q}")
    print(json.dumps(_jsonable({k: sc["windows"][w][k]["auc"] for k in ("all", "future")}), indent=1))
    print(json.dumps(_jsonable(sc["lead"]), indent=1))
    print(json.dumps(_jsonable(smooth), indent=1))
    print(f"{res['seconds']:.0f} s")
    return res


if __name__ == "__main__":
    main()
