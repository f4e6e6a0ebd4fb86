"""The scenario tuner against CMA-ES on the same constrained problem, by simulation-equivalents.

    python -m experiments.scenario_vs_cma TUNE_DIR [--case CASE.toml] [--budget 10] [--popsize 16] [--seed 0] [--adam] [--cp RESULT.json] [--out DIR]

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
``--adam`` adds the old Adam tuner (:func:`adam_leg`) at the scenario tuner's budget, its iterates
scored on the same problem. ``--cp RESULT.json`` draws a finished ``experiments.cma_cutting_planes`` run
beside (it finds its own scenario set, so its F is on that set, not on the tuner's).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from phajax import uncertainty as unc
from phajax.case import case_file, load
from tuning import config as tcfg
from tuning import scenario as sc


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
    param = tcfg.scenario_param(lc.controller, s, lc.case)  # history.json's θ are in the run's coordinates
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
        case: str | None = None, adam: bool = False, cp=None):
    import cma

    tune_dir = Path(tune_dir)
    prob, theta0, theta_t, s, hist, weight = problem(tune_dir, case)
    tuner_sims = float(hist["work"]["sim_equivalents"])
    tuner_f, tuner_h = prob.f(theta_t), prob.hmax(theta_t)
    limit = budget * tuner_sims
    res_adam = adam_leg(prob, theta0, tuner_sims, case, say=say) if adam else None  # first: short, and kept if CMA-ES is cut off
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
                (Path(out) / "cma_partial.json").write_text(json.dumps({"tuner_f": tuner_f, "rows": rows,
                                                                         "adam": res_adam}))
    res = {"tuner": {"sims": tuner_sims, "f": tuner_f, "hmax": tuner_h, "wall_s": hist["rounds"][-1]["wall_s"],
                     "set_size": prob.n,
                     # each round's F on its own set then (not the final one), where the history has it
                     "rounds": [{"sims": r["sim_equivalents"], "wall_s": r["wall_s"], "f": r["set_f"]}
                                for r in hist["rounds"] if "sim_equivalents" in r]},
           "cma": {"budget_x": budget, "popsize": popsize, "seed": seed, "sigma": sigma, "rows": rows,
                   "best_f": best_f, "best_theta": None if best_th is None else best_th.tolist()}}
    cma_at = lambda n: min((r["best_f"] for r in rows if r["sims"] <= n), default=np.inf)  # noqa: E731
    res["cma_at_tuner_budget"] = cma_at(tuner_sims)
    res["gap_to_cma_final"] = tuner_f - best_f  # F is a mean log ISE: a gap of 0.01 is 1 % in ISE
    res["cma_sims_to_match_tuner"] = next((r["sims"] for r in rows if r["best_f"] <= tuner_f), None)
    if res_adam is not None:  # the old tuner at the scenario tuner's own budget
        res["adam"] = res_adam
    if cp:  # a finished experiments.cma_cutting_planes run, drawn beside (its own set and count)
        c = json.loads(Path(cp).read_text())
        res["cma_cp"] = {"file": str(cp), "rows": c["rows"], "f": c["f"], "set_size": c["set_size"],
                         "sim_equivalents": c["work"]["sim_equivalents"]}
    if out:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "cma.json").write_text(json.dumps(res, indent=1))
        plot(res, out)
    say(json.dumps({k: v for k, v in res.items() if k != "cma"} | {"cma_best_f": best_f}, indent=1))
    return res


class _Spent(Exception):
    """The Adam leg's budget is spent (raised from its evaluation callback to stop the run)."""


def adam_leg(prob, theta0, budget: float, case: str | None = None, steps: int = 10_000, say=print) -> dict:
    """The old Adam tuner (:mod:`tuning.optimize`, its defaults: 4 training plants, 20 s runs, its own
    penalised objective) from the same start, stopped when its simulation-equivalents reach ``budget``.
    Each iterate it takes a gradient at is then scored on the scenario problem ``prob`` (F and the
    constraints on the same final set; the scoring is not counted). A cost pass on n plants counts n
    sim-eq, a value + gradient n times its measured cost ratio (as the scenario tuner counts its
    Jacobians); ``steps`` and ``patience`` are set so that the budget, not the schedule, ends it."""
    import tempfile

    import jax
    import jax.numpy as jnp

    from tuning import config as tcfg
    from tuning import optimize

    lc = load(case or case_file("paper_sim_uncertain"))
    param, obj, st = tcfg.parse({"steps": steps, "patience": steps}, lc.controller)
    train0 = optimize.Problem(lc, param, obj, st.samples, 0, st.grad)
    gains0 = param.to_gains(jnp.asarray(theta0), train0.kb, train0.e1_0)
    lc = dataclasses.replace(lc, case=dataclasses.replace(lc.case, gains=gains0))
    problems = optimize.Problems()
    train = problems.get(lc, param, obj, st.samples, 0, st.grad, st.secant_h)
    train.set_scale(jnp.asarray(theta0))
    th = jnp.asarray(theta0)
    best = {}
    for kind in ("cost", "vg"):  # compiled, then timed: best of 3
        fn = train.cost if kind == "cost" else train.value_and_grad
        jax.block_until_ready(fn(th))
        ts = []
        for _ in range(3):
            t = time.perf_counter()
            jax.block_until_ready(fn(th))
            ts.append(time.perf_counter() - t)
        best[kind] = min(ts)
    ratio = best["vg"] / best["cost"]
    log = {"sims": 0.0, "iterates": []}
    t0 = time.perf_counter()

    def on_eval(problem, kind, theta, out):
        log["sims"] += problem.n * (ratio if kind == "vg" else 1.0)
        if kind == "vg" and problem.role == 0:
            log["iterates"].append((log["sims"], time.perf_counter() - t0, np.asarray(theta, float)))
        if log["sims"] >= budget:
            raise _Spent

    with tempfile.TemporaryDirectory() as tmp:
        try:  # it ends by itself only when stuck (every halving of a step breached a training plant)
            stopped = optimize.tune(lc, param, obj, st, Path(tmp), on_eval=on_eval, problems=problems)["stopped"] \
                or "steps"
        except _Spent:
            stopped = "budget"
    rows, best_f = [], np.inf
    for sims, wall, theta in log["iterates"]:
        f, h = prob.f(theta), prob.hmax(theta)
        if h <= 0 and f < best_f:
            best_f = float(f)
        rows.append({"sims": sims, "wall_s": wall, "f": float(f), "hmax": float(h), "best_f": best_f})
    say(f"[adam] {len(rows)} iterates, {log['sims']:.0f} sim-eq (value+gradient {ratio:.2f}x a cost pass), "
        f"best feasible F {best_f:.4g}, stopped: {stopped}")
    return {"rows": rows, "best_f": best_f, "vg_ratio": ratio, "stopped": stopped, "samples": st.samples,
            "T": float(lc.config.T)}


def plot(res, out: Path):
    from matplotlib.ticker import NullFormatter

    from phajax import plotstyle as ps

    rows = [r for r in res["cma"]["rows"] if np.isfinite(r["best_f"])]
    for key, label, name in (("sims", "simulation-equivalents", "vs_sims.png"), ("wall_s", "wall time [s]", "vs_wall.png")):
        fig, ax = ps.figure()
        if rows:
            ax.plot([r[key] for r in rows], [np.exp(r["best_f"]) for r in rows], label="CMA-ES (best feasible)")
        arows = [r for r in res.get("adam", {}).get("rows", []) if np.isfinite(r["best_f"])]
        if arows:
            ax.plot([r[key] for r in arows], [np.exp(r["best_f"]) for r in arows], label="Adam (best feasible)")
        elif res.get("adam"):  # said in the legend rather than left out silently
            ax.plot([], [], " ", label=f"Adam: no feasible iterate in {len(res['adam']['rows'])} "
                                       f"(stopped: {res['adam']['stopped']})")
        # experiments.cma_cutting_planes's rows, where given: a whole run that finds its own set
        crow = [r for r in res.get("cma_cp", {}).get("rows", []) if np.isfinite(r["best_f"])]
        if crow:
            ax.plot([r["sim_equivalents" if key == "sims" else "wall_s"] for r in crow],
                    [np.exp(r["best_f"]) for r in crow], label="CMA-ES + cutting planes (whole run, its own set)")
        t = res["tuner"]
        if t.get("rounds"):
            ax.plot([r[key] for r in t["rounds"]], [np.exp(r["f"]) for r in t["rounds"]], "s--", ms=4,
                    label="scenario tuner (each round, on its set then)")
        ax.plot([t["sims" if key == "sims" else "wall_s"]], [np.exp(t["f"])], "o", label="scenario tuner (end, final set)")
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
    ap.add_argument("--adam", action="store_true", help="also the old Adam tuner at the scenario tuner's budget")
    ap.add_argument("--cp", default=None, help="an experiments.cma_cutting_planes result.json to draw beside")
    a = ap.parse_args(argv)
    return run(a.tune_dir, a.budget, a.popsize, a.seed, a.sigma, a.out, case=a.case, adam=a.adam, cp=a.cp)


if __name__ == "__main__":
    main()
