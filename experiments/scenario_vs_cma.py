"""The scenario tuner against CMA-ES on the same constrained problem, by simulation-equivalents.

    python -m experiments.scenario_vs_cma TUNE_DIR [--case CASE.toml] [--budget 10] [--popsize 16] [--seed 0] [--out DIR]

TUNE_DIR is a finished ``phajax tune`` run of CASE (default: the README's main job,
``phajax/cases/paper_sim_uncertain.toml``); its ``history.json`` names the start, the result and the
scenario set it ended on. CMA-ES (the ``cma`` package) minimises the same measure F on the same random training plants,
subject to the same constraints on the same final scenario set, from the same start, ranking feasible
candidates by F ahead of every infeasible one (by its violation Σ max(h + slack, 0)²); a population
is one vmapped call. The problem is posed at the run's training horizon and step (``train_T``,
``train_dt`` in its history: the rounds' 5 s by default, not the case's 20 s), and a candidate on n
plants counts n simulation-equivalents times that run's cost in case runs (T/T_case · dt_case/dt), as
the tuner counts its own. The tuner's count is read from its history (its Jacobian passes at their measured ratio). CMA-ES gets ``--budget``
times the tuner's simulation-equivalents. Writes ``cma.json`` (best feasible F after each generation,
with sim-eq and wall time), ``vs_sims.png`` and ``vs_wall.png`` (log axes), and prints the summary.
Issue 12's target: the tuner within 1 % of CMA-ES's final F using ≤ 1/10 of its budget.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from phajax import uncertainty as unc
from phajax.case import case_file, load
from tuning import scenario as sc
from tuning.parameterisation import Parameterisation


def problem(tune_dir: Path, case: str | None = None):
    hist = json.loads((tune_dir / "history.json").read_text())
    if hist.get("method") != "scenario":
        raise SystemExit(f"{tune_dir}/history.json: not a scenario run (method {hist.get('method')!r})")
    st = dict(hist)
    st.setdefault("added", [i for r in hist["rounds"] for i in r.get("added", [])])  # a run written before 'added'
    st.setdefault("found", {})
    s = sc.Settings(**{k: v for k, v in hist["settings"].items() if k in sc.Settings.keys()})
    lc = load(case or case_file("paper_sim_uncertain"))
    spec = unc.parse(lc.uncertainty, lc.case)
    param = Parameterisation(lc.controller)
    base = sc.plant_values(spec, sc.SET_OFFSET, np.arange(s.samples))
    pool = sc.plant_values(spec, sc.POOL_OFFSET, np.arange(s.pool))
    plants = sc._cat(base, sc._take(pool, np.asarray(st["added"], int))) if st["added"] else base
    if st["found"]:
        plants = sc._cat(plants, {k: np.asarray(st["found"][k]) for k in plants})
    # the problem the rounds solved: the training horizon (tuning.horizon, or where the late check took it)
    # and the training step (the case's, or finer where a round check refined it)
    run_cfg = sc.training_config(lc.config, s, hist.get("train_T") or None)
    if hist.get("train_dt") and hist["train_dt"] != sc.step_of(run_cfg):
        run_cfg = sc.at_step(run_cfg, hist["train_dt"])
    ev = sc.evaluator(lc.case, param, run_cfg, s, stiffness_dt=sc.step_of(lc.config))
    weight = sc.horizon_of(run_cfg) / sc.horizon_of(lc.config) * sc.step_of(lc.config) / sc.step_of(run_cfg)
    prob = sc.SetProblem(ev, plants, s, sc.Counter(), n_obj=s.samples)
    if "theta" not in st:  # a run written before θ was: from the start (the case's gains) and the last gains
        g = type(lc.case.gains)(**{k: np.asarray(v) for k, v in hist["rounds"][-1]["gains"].items()})
        st["theta0"] = param.from_gains(lc.case.gains, ev.kb, ev.e1_0)
        st["theta"] = param.from_gains(g, ev.kb, ev.e1_0)
    return prob, np.asarray(st["theta0"], float), np.asarray(st["theta"], float), s, hist, weight


def run(tune_dir, budget: float = 10.0, popsize: int = 16, seed: int = 0, sigma: float = 1.0, out=None, say=print,
        case: str | None = None):
    import cma

    tune_dir = Path(tune_dir)
    prob, theta0, theta_t, s, hist, weight = problem(tune_dir, case)
    tuner_sims = float(hist["work"]["sim_equivalents"])
    tuner_f, tuner_h = prob.f(theta_t), prob.hmax(theta_t)
    limit = budget * tuner_sims
    lo, hi = theta0 - s.box, theta0 + s.box
    es = cma.CMAEvolutionStrategy(theta0, sigma, {"bounds": [list(lo), list(hi)], "popsize": popsize,
                                                  "seed": 1 + seed, "verbose": -9, "tolfun": 0, "tolx": 0,
                                                  "tolstagnation": 10**9})
    rows, best_f, best_th, sims, t0 = [], np.inf, None, 0.0, time.perf_counter()
    while sims < limit:
        pop = np.asarray(es.ask())
        v, f, _ = prob.many(pop)
        sims += prob.n * len(pop) * weight  # a run of the training horizon and step, in case runs
        rank = np.where(v > 0, 1e3 + v, f)
        es.tell(list(pop), rank.tolist())
        ok = v == 0
        if ok.any() and f[ok].min() < best_f:
            i = np.flatnonzero(ok)[np.argmin(f[ok])]
            best_f, best_th = float(f[i]), pop[i].copy()
        rows.append({"sims": sims, "wall_s": time.perf_counter() - t0, "best_f": best_f})
        if len(rows) % 20 == 0:
            say(f"[cma] {sims:.0f} / {limit:.0f} sim-eq, best feasible F {best_f:.4g} (tuner {tuner_f:.4g})")
            if out:
                Path(out).mkdir(parents=True, exist_ok=True)
                (Path(out) / "cma_partial.json").write_text(json.dumps({"tuner_f": tuner_f, "rows": rows}))
    res = {"tuner": {"sims": tuner_sims, "f": tuner_f, "hmax": tuner_h, "wall_s": hist["rounds"][-1]["wall_s"],
                     "set_size": prob.n},
           "cma": {"budget_x": budget, "popsize": popsize, "seed": seed, "sigma": sigma, "rows": rows,
                   "best_f": best_f, "best_theta": None if best_th is None else best_th.tolist()}}
    cma_at = lambda n: min((r["best_f"] for r in rows if r["sims"] <= n), default=np.inf)  # noqa: E731
    res["cma_at_tuner_budget"] = cma_at(tuner_sims)
    res["gap_to_cma_final"] = tuner_f - best_f  # F is a mean log ISE: a gap of 0.01 is 1 % in ISE
    res["cma_sims_to_match_tuner"] = next((r["sims"] for r in rows if r["best_f"] <= tuner_f), None)
    if out:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "cma.json").write_text(json.dumps(res, indent=1))
        plot(res, out)
    say(json.dumps({k: v for k, v in res.items() if k != "cma"} | {"cma_best_f": best_f}, indent=1))
    return res


def plot(res, out: Path):
    from matplotlib.ticker import NullFormatter

    from phajax import plotstyle as ps

    rows = [r for r in res["cma"]["rows"] if np.isfinite(r["best_f"])]
    for key, label, name in (("sims", "simulation-equivalents", "vs_sims.png"), ("wall_s", "wall time [s]", "vs_wall.png")):
        fig, ax = ps.figure()
        if rows:
            ax.plot([r[key] for r in rows], [np.exp(r["best_f"]) for r in rows], label="CMA-ES (best feasible)")
        t = res["tuner"]
        ax.plot([t["sims" if key == "sims" else "wall_s"]], [np.exp(t["f"])], "o", label="scenario tuner (end)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.xaxis.set_minor_formatter(NullFormatter())
        ps.label(ax, x=label if "[" in label else f"{label} [runs]", y="training ISE, geo. mean [mm²·s]",
                 title="best feasible F on the tuner's final scenario set")
        ps.legend(ax)
        ps.save(fig, out / name)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tune_dir")
    ap.add_argument("--case", default=None, help="the case the run tuned (default: paper_sim_uncertain)")
    ap.add_argument("--budget", type=float, default=10.0, help="CMA-ES's budget, in multiples of the tuner's sim-eq")
    ap.add_argument("--popsize", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--sigma", type=float, default=1.0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    return run(a.tune_dir, a.budget, a.popsize, a.seed, a.sigma, a.out, case=a.case)


if __name__ == "__main__":
    main()
