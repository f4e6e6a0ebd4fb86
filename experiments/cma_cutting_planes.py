"""One CMA-ES run with cutting planes on the tuner's own problem: does a population search that keeps
its distribution while the scenario set grows do better than SLSQP rounds?

Kept to reproduce the measurements it made (docs/scenario_tuning.md, "Against CMA-ES on the tuner's
own problem"). The tool built from it is ``phajax tune --set tuning.strategy='"population"'``
(tuning/population.py), which adds an archive (this script returns nothing when a late cut drops its
incumbent), resume, the re-run at the finer step and the floor's tie rule.

    python -m experiments.cma_cutting_planes [--gains START.toml] [--case CASE.toml] [--budget 11000]
        [--every 10] [--patience 30] [--popsize 16] [--sigma 1] [--seed 0] [--heldout 1000] --out DIR

The measured facts behind it (docs/scenario_tuning.md, "Against CMA-ES on the tuner's own problem"):
CMA-ES given the tuner's final scenario set reaches the tuner's F with fewer simulations, and a
CMA-ES restarted in every round lost what it had learned each time S grew. Here one CMA-ES run
(the ``cma`` package, population vmapped in one call per generation, feasible members ranked by F
ahead of infeasible ones by their violation) minimises the tuner's measure F on its 8 training
plants subject to the tuner's constraints on S, from the start, in the tuner's box, on the rounds'
horizon (``tuning.horizon``). Every ``--every`` generations, if the best feasible member (the
incumbent) changed, the 1,000-plant pool is run at it (cost only) and its ``add`` most violating
plants join S (:func:`tuning.scenario.cut`, the tuner's cutting plane); the incumbent is then judged
on the new S, and dropped if it breaches there; the search goes on with its distribution. It stops
when the pool is clean at the incumbent and F has not improved for ``--patience`` generations, or
when ``--budget`` simulation-equivalents (counted as the tuner counts, a 5 s run a quarter) are spent.

The incumbent is then checked as the tuner checks its result: the late check at the case's horizon
(:func:`tuning.scenario.late_check`, reported, not acted on), the quarter-step check and the
held-out check (start against tuned) at the case's 20 s. Writes ``result.json`` and ``gains.toml``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

if __name__ == "__main__":  # one XLA host device per core (a count in XLA_FLAGS wins), before JAX starts
    from phajax import xla_flags

    xla_flags.host_devices()

import numpy as np  # noqa: E402

from phajax import uncertainty as unc  # noqa: E402
from phajax import case as case_mod  # noqa: E402
from tuning import config as tcfg  # noqa: E402
from tuning import scenario as sc  # noqa: E402
from tuning.parameterisation import Parameterisation  # noqa: E402


def run(gains: str | None = None, case: str | None = None, budget: float = 11000.0, every: int = 10,
        patience: int = 30, popsize: int = 16, sigma: float = 1.0, seed: int = 0, heldout: int = 1000,
        out=None, say=print) -> dict:
    import cma

    t0 = time.time()
    raw = case_mod.read_case(case or case_mod.case_file("paper_sim_uncertain"))
    if gains:
        raw = case_mod.with_gains(raw, case_mod.read_toml(gains, "gains file"))
    lc = case_mod.parse(raw)
    s = tcfg.plan(raw.get("tuning"), lc.controller).settings  # the case's [tuning], as `phajax tune` reads it
    spec = unc.parse(lc.uncertainty, lc.case)
    param = Parameterisation(lc.controller)
    train = sc.training_config(lc.config, s)
    ev = sc.evaluator(lc.case, param, train, s, stiffness_dt=sc.step_of(lc.config))
    theta0 = np.asarray(param.from_gains(lc.case.gains, ev.kb, ev.e1_0), float)
    lo, hi = theta0 - s.box, theta0 + s.box
    base = sc.plant_values(spec, sc.SET_OFFSET, np.arange(s.samples))
    pool = sc.plant_values(spec, sc.POOL_OFFSET, np.arange(s.pool))
    counter = sc.Counter(weight=sc.horizon_of(train) / sc.horizon_of(lc.config))
    in_set = np.zeros(s.pool, bool)
    S = base
    es = cma.CMAEvolutionStrategy(theta0, sigma, {"bounds": [list(lo), list(hi)], "popsize": popsize,
                                                  "seed": 1 + seed, "verbose": -9, "tolfun": 0, "tolx": 0,
                                                  "tolstagnation": 10**9})
    inc, inc_f, checked = None, np.inf, None  # the incumbent, its F, the incumbent the pool last saw
    gen, last_gain, pool_clean, rows, cuts = 0, 0, False, [], []
    while counter.sim_equivalents() < budget:
        prob = sc.SetProblem(ev, S, s, counter, n_obj=s.samples)
        pop = np.asarray(es.ask())
        v, f, _ = prob.many(pop)
        es.tell(list(pop), np.where(v > 0, 1e3 + v, f).tolist())
        gen += 1
        ok = v == 0
        if ok.any() and f[ok].min() < inc_f - 0.01:
            last_gain = gen
        if ok.any() and f[ok].min() < inc_f:
            i = np.flatnonzero(ok)[np.argmin(f[ok])]
            inc, inc_f = pop[i].copy(), float(f[i])
        if inc is not None and gen % every == 0 and (checked is None or not np.array_equal(checked, inc)):
            pm, hmax, pick = sc.cut(ev, inc, pool, in_set, s, counter)
            checked, pool_clean = inc.copy(), bool(hmax.max() <= 0)
            cuts.append({"generation": gen, "pool_violating": int(np.sum(hmax > 0)), "added": pick,
                         "sim_equivalents": counter.sim_equivalents()})
            if pick:
                in_set[pick] = True
                S = sc._cat(S, sc._take(pool, np.asarray(pick)))
                pv, pf, _ = sc.SetProblem(ev, S, s, counter, n_obj=s.samples).many(inc[None])
                if pv[0] > 0:  # the incumbent breaches on a new plant: the search goes on without it
                    inc, inc_f, checked = None, np.inf, None
                else:
                    inc_f = float(pf[0])
        rows.append({"generation": gen, "sim_equivalents": counter.sim_equivalents(), "wall_s": time.time() - t0,
                     "best_f": inc_f, "set_size": sc._n(S), "sigma": float(es.sigma)})
        if gen % 20 == 0:
            say(f"[cma-cp] gen {gen}: F {inc_f:.4g}, |S| = {sc._n(S)}, pool clean {pool_clean}, "
                f"{counter.sim_equivalents():.0f} sim-eq, {time.time() - t0:.0f} s")
        if pool_clean and inc is not None and np.array_equal(checked, inc) and gen - last_gain >= patience:
            break
    if inc is None:
        raise SystemExit("no feasible incumbent within the budget")
    stop = "converged" if counter.sim_equivalents() < budget else "budget"
    search_wall = time.time() - t0
    ev_case = sc.evaluator(lc.case, param, lc.config, s)
    n_late, _, late_h = sc.late_check(ev_case, inc, pool, in_set, s, counter)
    chk_pm = ev.pool(inc, pool, s.chunk)
    top = np.argsort(-chk_pm["h"].max(axis=1), kind="stable")[: s.check_plants]
    chk = sc.step_check(lc.case, param, lc.config, s, inc, sc._cat(S, sc._take(pool, top)))
    held = {}
    if heldout:
        hp = sc.plant_values(spec, sc.HELDOUT_OFFSET, np.arange(heldout))
        held = sc.heldout(lc.case, param, lc.config, s, {"start": theta0, "tuned": inc}, hp,
                          stiffness_dt=sc.step_of(lc.config))
    g = param.to_gains(inc, ev.kb, ev.e1_0)
    res = {"start": str(gains or "case"), "generations": gen, "stop": stop, "f": inc_f, "set_size": sc._n(S),
           "search_wall_s": search_wall, "wall_s": time.time() - t0, "work": counter.as_dict(),
           "late_plants": n_late, "late_hmax": late_h, "step_check": chk, "heldout": held, "cuts": cuts,
           "theta0": theta0.tolist(), "theta": inc.tolist(),
           "gains": {k: float(x) for k, x in zip(param.names, g)}, "rows": rows}
    if out:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "result.json").write_text(json.dumps(res, indent=1, default=float))
        (out / "gains.toml").write_text(case_mod.gains_toml(lc.controller, g))
    med = {k: held[k]["median_ise_mm2s"] for k in held} if held else {}
    say(json.dumps({k: res[k] for k in ("generations", "stop", "f", "set_size", "search_wall_s", "wall_s", "late_plants")}
                   | {"sim_eq": counter.sim_equivalents(), "step_check_passed": chk["passed"],
                      "step_check_worst": chk["worst"], "median_ise_mm2s": med,
                      "breached": {k: held[k]["breached"] for k in held} if held else {},
                      "violated": {k: held[k]["violated"] for k in held} if held else {},
                      "gains": res["gains"]}, indent=1))
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", default=None, help="the start (a gains TOML); default the case's")
    ap.add_argument("--case", default=None, help="default: phajax/cases/paper_sim_uncertain.toml")
    ap.add_argument("--budget", type=float, default=11000.0, help="simulation-equivalents at most")
    ap.add_argument("--every", type=int, default=10, help="generations between pool checks")
    ap.add_argument("--patience", type=int, default=30, help="generations without a 0.01 gain in F before it stops")
    ap.add_argument("--popsize", type=int, default=16)
    ap.add_argument("--sigma", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--heldout", type=int, default=1000)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    return run(a.gains, a.case, a.budget, a.every, a.patience, a.popsize, a.sigma, a.seed, a.heldout, a.out)


if __name__ == "__main__":
    main()
