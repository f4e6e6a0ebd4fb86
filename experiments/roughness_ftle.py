"""Is roughness chaos? The closed loop's Lyapunov exponent over the ISE window against the roughness study.

``experiments.roughness`` found plants where the exact tangent of ln ISE does not describe the
function at any optimiser's step (mismatch with central differences > 0.1), and that those are the
plants whose ISE moves with the step. This script asks what they are: for the same gain sets and
the same plants (read from its JSON), it integrates the closed loop at the case's step over the full
20 s with a forward tangent of the state, renormalised every 1 ms (the cliff-indicator study's
``indicator_run``), and takes the finite-time Lyapunov exponent (FTLE) over the ISE window
[16 s, 20 s] and over [1 s, 20 s]. A loop that is chaotic on the window (FTLE > 0) amplifies any
change, of θ, of the plant's last bit or of the step, without bound in relative terms, which is what
the roughness study saw; a contracting loop (FTLE < 0) forgets it. Scores: AUC of each FTLE for the
study's two labels (rough; ISE moved > 1 % at a quarter step), per gain set and pooled.

    python -m experiments.roughness_ftle [--roughness docs/scenario_tuning/roughness.json] [--n 64] [--out FILE]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import phajax
from phajax import uncertainty as unc
from phajax.io import write_json
from experiments.cliff_indicator import BLOCK, indicator_run, with_gains
from experiments.roughness import CASE, ROUGH, STEP_MOVED, auc
from tuning import scenario as sc

ROUGHNESS = "docs/scenario_tuning/roughness.json"
BLOCK_S = BLOCK * 1e-3  # the indicator run keeps the log growth per 10 ms block
BURN = 1.0  # [s] the start of the whole-run FTLE (the tangent aligns with the leading direction)
# the indicator run's FTLE over the window and over [BURN, T], its largest 0.2 s trailing value in the window,
# and the simulator's own statistic (SimConfig(bursts=True): the smooth max of a 0.2 s running FTLE)
STATS = ("ftle_window", "ftle_run", "ftle_max_0p2s", "burst", "restart_max")
RESTART = 0.05  # [s] restart_max: the tangent restarts from the same direction every RESTART seconds in the window


def restart_growth(case, states, t_starts, dt: float, sample_dt: float = 1e-3):
    """Growth rate [1/s] of a tangent restarted at each of ``states`` (times ``t_starts``) from the scaled
    all-ones direction and carried over RESTART seconds: log ‖Φ v0‖/‖v0‖ / RESTART per restart. Unlike the
    renormalised tangent it cannot stay aligned with one slow mode, so a burst in any direction shows."""
    from jax.flatten_util import ravel_pytree

    from experiments.cliff_indicator import _loop_parts, rk4, state_scale

    loop_rhs, initial_state, prepare, OBS = _loop_parts()
    obs = OBS["derivative"]
    prep = prepare(case)
    x0_tree = initial_state(case, obs)
    _, unravel = ravel_pytree(x0_tree)
    scale = state_scale(case, x0_tree)
    n_sub, n_samp = max(1, round(sample_dt / dt)), round(RESTART / sample_dt)

    def f(t, xv):
        return ravel_pytree(loop_rhs(case, obs, t, unravel(xv), None, prep)[0])[0]

    def flow(x, t0):
        def one(i, xx):
            ts = t0 + i.astype(xx.dtype) * sample_dt
            return jax.lax.fori_loop(0, n_sub, lambda j, y: rk4(f, ts + j.astype(y.dtype) * dt, y, dt), xx)
        return jax.lax.fori_loop(0, n_samp, one, x)

    def growth(x, t0):
        v0 = scale / jnp.linalg.norm(jnp.ones_like(scale))
        _, v = jax.jvp(lambda xx: flow(xx, t0), (x,), (v0,))
        return jnp.log(jnp.linalg.norm(v / scale) / jnp.linalg.norm(v0 / scale)) / RESTART

    return jax.vmap(growth)(states, t_starts)


def ftle_of(case_batch, axes, cfg, window) -> dict:
    """Per plant: the FTLE over ``window`` (the ISE's) and over [BURN, T], and the largest 0.2 s running
    FTLE in the window, from one vmapped indicator run at the case's step."""
    t0, t1 = window
    a, b = round(t0 / BLOCK_S), round(t1 / BLOCK_S)
    every = round(RESTART / BLOCK_S)
    starts = np.arange(a, b - every + 1, every)  # the restarts' blocks, inside the window

    def one(c):
        ind = indicator_run(c, T=cfg.T, dt=cfg.dt)
        return ind.log_growth, jnp.max(restart_growth(c, ind.states[starts], jnp.asarray(starts * BLOCK_S), cfg.dt))

    run = jax.jit(jax.vmap(one, in_axes=(axes,)))
    g, rmax = run(case_batch)
    g = np.asarray(g)  # (n, blocks)
    burn = min(round(BURN / BLOCK_S), a)  # a short run (the tests'): from the window's start
    w = min(round(0.2 / BLOCK_S), b - a)
    cs = np.concatenate([np.zeros((g.shape[0], 1)), np.cumsum(g, axis=1)], axis=1)
    trailing = (cs[:, a + w:b + 1] - cs[:, a:b + 1 - w]) / (w * BLOCK_S)
    sim = jax.jit(jax.vmap(lambda c: phajax.simulate(c, dataclasses.replace(cfg, bursts=True), save=False).metrics.burst,
                           in_axes=(axes,)))
    return {"ftle_window": (cs[:, b] - cs[:, a]) / (t1 - t0), "ftle_run": (cs[:, -1] - cs[:, burn]) / (cfg.T - burn * BLOCK_S),
            "ftle_max_0p2s": trailing.max(axis=1), "burst": np.asarray(sim(case_batch)), "restart_max": np.asarray(rmax),
            "finite": np.all(np.isfinite(g), axis=1)}


def run(roughness_file: str = ROUGHNESS, n: int | None = None) -> dict:
    rough_res = json.loads(Path(roughness_file).read_text())
    lc = phajax.load_case(CASE)
    spec = unc.parse(lc.uncertainty, lc.case)
    # the roughness file's horizon and step (a result tuned at a refined step is judged there)
    cfg = dataclasses.replace(lc.config, T=rough_res["T"], window=(0.8 * rough_res["T"], rough_res["T"]), dt=rough_res["dt"])
    n = n or rough_res["gains"][0]["n"]
    plants = sc.plant_values(spec, sc.POOL_OFFSET, np.arange(n))
    plants = {k: v for k, v in plants.items() if not k.startswith("_")}
    nominal = {k: np.array([unc.nominal_value(lc.case, k)]) for k in plants}
    both = {k: np.r_[plants[k], nominal[k]] for k in plants}  # the n pool plants, then the nominal one
    out, pooled = [], {k: [] for k in STATS + ("rough", "moved")}
    for r in rough_res["gains"]:
        gains = type(lc.case.gains)(**{k: jnp.asarray(float(v)) for k, v in r["gains"].items()})
        c, axes = with_gains(lc.case, both, gains)
        f = ftle_of(c, axes, cfg, cfg.window)
        p = r["plants"]
        mism = np.r_[np.asarray(p["mismatch"], float)[:n], r["nominal"]["mismatch"]]
        moved_v = np.r_[np.asarray(p["step_change"], float)[:n], r["nominal"]["step_change"]]
        ok = f["finite"] & np.isfinite(mism) & np.isfinite(moved_v)
        rough, moved = mism > ROUGH, moved_v > STEP_MOVED
        row = {"gains_file": r["gains_file"], "n": int(ok.sum()), "rough": int((rough & ok).sum()),
               "moved": int((moved & ok).sum()),
               "nominal": {k: float(f[k][-1]) for k in STATS}
               | {"mismatch": float(mism[-1]), "step_change": float(moved_v[-1])}}
        for k in STATS:
            v = f[k][ok]
            row[k] = {"auc_rough": auc(v, rough[ok]), "auc_moved": auc(v, moved[ok]),
                      "median_rough": float(np.median(v[rough[ok]])) if rough[ok].any() else None,
                      "median_smooth": float(np.median(v[~rough[ok]])) if (~rough[ok]).any() else None,
                      "positive_rough": int((v[rough[ok]] > 0).sum()), "positive_smooth": int((v[~rough[ok]] > 0).sum())}
            pooled[k].append(v)
        pooled["rough"].append(rough[ok])
        pooled["moved"].append(moved[ok])
        row["plants"] = {k: np.asarray(f[k]).tolist() for k in STATS}
        out.append(row)
    lab = {k: np.concatenate(pooled[k]) for k in ("rough", "moved")}
    summ = {}
    for k in STATS:
        v = np.concatenate(pooled[k])
        summ[k] = {"auc_rough": auc(v, lab["rough"]), "auc_moved": auc(v, lab["moved"]),
                   "rough_positive": int((v[lab["rough"]] > 0).sum()), "rough": int(lab["rough"].sum()),
                   "smooth_positive": int((v[~lab["rough"]] > 0).sum()), "smooth": int((~lab["rough"]).sum()),
                   "rough_range": [float(v[lab["rough"]].min()), float(v[lab["rough"]].max())] if lab["rough"].any() else None,
                   "smooth_range": [float(v[~lab["rough"]].min()), float(v[~lab["rough"]].max())] if (~lab["rough"]).any() else None,
                   # below the smallest value on a rough plant, every plant is smooth: how many smooth ones lie above it
                   "smooth_at_or_above_least_rough": int((v[~lab["rough"]] >= v[lab["rough"]].min()).sum()) if lab["rough"].any() else None,
                   "moved_below_least_rough": int((v[lab["moved"]] < v[lab["rough"]].min()).sum()) if lab["rough"].any() else None}
    return {"roughness_file": roughness_file, "case": CASE, "T": cfg.T, "dt": cfg.dt, "window": list(cfg.window),
            "n_per_set": n + 1, "gains": out, "pooled": summ}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--roughness", default=ROUGHNESS)
    ap.add_argument("--n", type=int, default=None, help="pool plants per gain set (default: the roughness file's)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    res = run(a.roughness, a.n)
    for r in res["gains"]:
        fw = r["ftle_window"]
        print(f"{r['gains_file']}: rough {r['rough']}/{r['n']}; FTLE on the window: AUC rough {fw['auc_rough']}, "
              f"median rough {fw['median_rough']}, smooth {fw['median_smooth']}; nominal {r['nominal']}")
    for k, v in res["pooled"].items():
        print(f"pooled {k}: {v}")
    if a.out:  # atomic, NaN as null (a plant without a finite label)
        write_json(a.out, res)
    return res


if __name__ == "__main__":
    main()
