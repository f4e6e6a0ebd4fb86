"""Gauss–Newton on the per-sample error against SLSQP, on the default run's round-0 problem.

    python -m experiments.gauss_newton [--T 20] [--out docs/scenario_tuning/gauss_newton]

Issue 12 asks for a Gauss–Newton / Levenberg–Marquardt method that uses what forward mode gives: the
Jacobian of every per-plant, per-sample residual. ``[tuning] solver = "gn"`` is that method
(tuning.scenario.phase2_gn). This script states round 0 of the README's main job (the paper's case
with the robustness uncertainty, its 8 training plants, from the paper's gains after phase I) and

1. runs phase II by SLSQP (the default) and by the Gauss–Newton trust-region SQP from the same
   point, counting Jacobians, cost passes and wall time;
2. compares, along the steepest-descent direction u at that point, the curvature of F that the
   Gauss–Newton model assumes with second differences of F itself at steps 0.01 … 0.3 in θ.

Writes ``gauss_newton.json`` in ``--out`` and prints it. ``--T`` shortens the runs (the window is
the last fifth), for the test.
"""

from __future__ import annotations

if __name__ == "__main__":  # one XLA host device per core (a count in XLA_FLAGS wins), before JAX starts
    from phajax import xla_flags

    xla_flags.host_devices()

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from phajax import uncertainty as unc
from phajax.case import case_file, load
from tuning import scenario as sc
from tuning.parameterisation import Parameterisation


def setup(T: float):
    lc = load(case_file("paper_sim_uncertain"))
    cfg = lc.config if T == lc.config.T else dataclasses.replace(lc.config, T=T, window=(0.8 * T, T))
    spec = unc.parse(lc.uncertainty, lc.case)
    param = Parameterisation(lc.controller)
    s = sc.Settings()
    plants = sc.plant_values(spec, sc.SET_OFFSET, np.arange(s.samples))
    ev = sc.evaluator(lc.case, param, cfg, s)
    theta0 = np.asarray(param.from_gains(lc.case.gains, ev.kb, ev.e1_0), float)
    return lc, cfg, param, s, plants, ev, theta0


def run(T: float = 20.0, out=None, say=print) -> dict:
    lc, cfg, param, s, plants, ev, theta0 = setup(T)
    lo, hi = theta0 - s.box, theta0 + s.box
    log: list = []
    th1 = sc.phase1(sc.SetProblem(ev, plants, s, sc.Counter(), n_obj=s.samples), theta0, lo, hi, s, log)
    lo2, hi2 = np.maximum(lo, th1 - s.step_box), np.minimum(hi, th1 + s.step_box)
    res = {"T": T, "phase1": log[-1], "solvers": {}}
    for solver in ("slsqp", "gn"):
        st = dataclasses.replace(s, solver=solver)
        cnt = sc.Counter()
        prob = sc.SetProblem(ev, plants, st, cnt, n_obj=s.samples)
        lg: list = []
        t0 = time.perf_counter()
        th = (sc.phase2 if solver == "slsqp" else sc.phase2_gn)(prob, th1, lo2, hi2, st, lg)
        res["solvers"][solver] = {**lg[-1], "wall": time.perf_counter() - t0, "jacobians": cnt.jac_calls,
                                  "cost_passes": cnt.value_calls, "theta": th.tolist()}
        say(f"[gn] {solver}: F {lg[-1]['f_start']:.4g} -> {lg[-1]['f_end']:.4g}, {cnt.jac_calls} Jacobians, "
            f"{cnt.value_calls} cost passes, {time.perf_counter() - t0:.0f} s")
    # the model's curvature along steepest descent against second differences of F
    prob = sc.SetProblem(ev, plants, dataclasses.replace(s, solver="gn"), sc.Counter(), n_obj=s.samples)
    c, b, ise = sc.gn_model(prob, th1)
    g = prob.df(th1)
    u = -g / np.linalg.norm(g)
    cu, bu = (c @ u) / ise, np.einsum("i,nij,j->n", u, b, u) / ise
    f0 = prob.f(th1)
    rows = []
    for t in (0.01, 0.03, 0.1, 0.3):
        fp, fm = prob.f(th1 + t * u), prob.f(th1 - t * u)
        rows.append({"t": t, "second_difference": (fp - 2 * f0 + fm) / t**2, "F(+t) - F": fp - f0,
                     "model(+t) - F": float(np.mean(np.log(1 + 2 * cu * t + bu * t * t)))})
    res["curvature"] = {"slope": float(g @ u), "model_curvature": float(np.mean(2 * bu - 4 * cu**2)), "rows": rows}
    diffs = ", ".join(format(r["second_difference"], ".3g") for r in rows)
    say(f"[gn] along steepest descent: model curvature {res['curvature']['model_curvature']:.4g}, second "
        f"differences of F {diffs}")
    if out:
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / "gauss_newton.json").write_text(json.dumps(res, indent=1))
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=float, default=20.0, help="run length [s] (default: the case's 20 s)")
    ap.add_argument("--out", default=None, help="folder for gauss_newton.json")
    a = ap.parse_args(argv)
    if not a.T > 0:
        raise SystemExit(f"--T = {a.T}: must be a positive number of seconds")
    return run(a.T, a.out)


if __name__ == "__main__":
    main()
