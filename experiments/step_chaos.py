"""Is the tuned loop's ISE a converged number? Step refinement against an invisible plant nudge.

For a gains file on the robustness uncertainty (``phajax/cases/paper_sim_uncertain.toml``): the
``--n`` pool plants nearest the constraints (the tuner's pool, seed + 1) are simulated at the case's
step and at halvings of it, and at the case's step with their mass scaled by 1 + ε for several ε.
If the loop were not chaotic, ISE would change by about ε under the nudge and by RK4's O(dt⁴) under
refinement. Prints JSON and writes it to ``--out``:

    python -m experiments.step_chaos GAINS.toml [--n 32] [--T 20] [--halvings 5] [--out FILE]

The measurement behind the step check's chaos floor (docs/scenario_tuning.md, "The step check and
chaos"; docs/decisions.md §16).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tomllib
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import phajax
from phajax import uncertainty as unc
from tuning import scenario as sc
from tuning.parameterisation import Parameterisation

CASE = "phajax/cases/paper_sim_uncertain.toml"
NUDGES = (1e-12, 1e-9, 1e-6)


def run(gains_file: str, n: int = 32, T: float = 20.0, halvings: int = 5, pool: int = 1000) -> dict:
    lc = phajax.load_case(CASE)
    spec = unc.parse(lc.uncertainty, lc.case)
    param = Parameterisation(lc.controller)
    cfg = dataclasses.replace(lc.config, T=T, window=(0.8 * T, T))
    g = tomllib.loads(Path(gains_file).read_text())["controller"]
    gains = type(lc.case.gains)(**{k: jnp.asarray(float(g[k])) for k in param.names})
    s = dataclasses.replace(sc.Settings(), stiffness=0.0)
    ev = sc.evaluator(lc.case, param, cfg, s)
    theta = np.asarray(param.from_gains(gains, ev.kb, ev.e1_0))
    plants = sc.plant_values(spec, sc.POOL_OFFSET, np.arange(pool))
    pm = ev.pool(theta, plants, min(250, pool))
    top = np.argsort(-pm["h"].max(axis=1), kind="stable")[:n]
    pl = sc._take(plants, top)
    ise = {}
    for k in range(halvings + 1):
        c = dataclasses.replace(cfg, dt=cfg.dt / 2**k)
        ise[c.dt] = sc.evaluator(lc.case, param, c, s).pool(theta, pl, n)["ise"] * 1e6
    dts = sorted(ise, reverse=True)
    ref = ise[dts[-1]]
    refine = [{"dt": d, "median_ise_mm2s": float(np.median(ise[d])),
               "median_rel_vs_finest": float(np.median(np.abs(ise[d] - ref) / ref)),
               "max_rel_vs_finest": float(np.max(np.abs(ise[d] - ref) / ref))} for d in dts]
    base = ise[dts[0]]
    nudge = []
    for eps in NUDGES:
        b = ev.pool(theta, sc.nudged(lc.case, pl, eps), n)["ise"] * 1e6
        r = np.abs(b - base) / base
        nudge.append({"eps": eps, "median_rel": float(np.median(r)), "max_rel": float(np.max(r))})
    return {"gains": {k: float(g[k]) for k in param.names}, "gains_file": str(gains_file), "n": int(n), "T": T,
            "dt": cfg.dt, "plants": top.tolist(), "refine": refine, "nudge": nudge}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("gains")
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--T", type=float, default=20.0)
    ap.add_argument("--halvings", type=int, default=5)
    ap.add_argument("--pool", type=int, default=1000)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    res = run(a.gains, a.n, a.T, a.halvings, a.pool)
    text = json.dumps(res, indent=1)
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(text)
    print(text)
    return res


if __name__ == "__main__":
    main()
