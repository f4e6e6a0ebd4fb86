"""The quarter-step check of a finished `phajax tune` run, computed again with the current rule.

A run's ``history.json`` keeps each check's summary, not every nudge's changes. This script rebuilds
the plants that the run checked and runs :func:`tuning.scenario.step_check` again at the tuned
gains. Those plants are the final scenario set (the training plants and the pool plants it added)
and the ``check_plants`` most active pool plants at those gains. It prints the per-metric rule next
to the joint rank test (docs/scenario_tuning.md, "The step check and chaos"):

    python -m experiments.step_recheck OUT_DIR [--set KEY=VALUE ...] [--rounds] [--out FILE]

``--rounds`` also takes each round's result on the scenario set that round solved on, at the step
it was solved at and at a quarter of it: the largest per-plant change of peak |e1|, peak |u| and
ISE, the set's peak |u| and its largest h per constraint at both steps, and the tuner's own round
check (:func:`tuning.scenario.round_check`). Would the check inside the loop refine there?

``--set`` repeats what the run was given (for example ``--set uncertainty.seed=2027``). The case is the
default one, ``phajax/cases/paper_sim_uncertain.toml``, or ``--case``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from phajax import case as case_mod
from phajax import uncertainty as unc
from phajax.io import json_safe, write_json
from tuning import scenario as sc
from tuning.config import plan as tuning_plan

CASE = "phajax/cases/paper_sim_uncertain.toml"


def recheck(out_dir: Path, sets=(), case_file: str = CASE, with_rounds: bool = False) -> dict:
    raw = case_mod.override(case_mod.read_case(case_file), list(sets))
    loaded = case_mod.parse(raw)
    plan = tuning_plan(raw.get("tuning"), loaded.controller, rig=False, case=loaded.case)
    s = plan.settings
    hist = json.loads((Path(out_dir) / "history.json").read_text())
    spec = unc.parse(loaded.uncertainty, loaded.case)
    theta = np.asarray(hist["theta"])
    base = sc.plant_values(spec, sc.SET_OFFSET, np.arange(s.samples))
    pool = sc.plant_values(spec, sc.POOL_OFFSET, np.arange(s.pool))
    st = sc.State(theta0=hist["theta0"], theta=hist["theta"], added=hist["added"], found=hist["found"])
    plants = sc._scenarios(base, pool, st)  # the final scenario set, as the run built it
    ev = sc.evaluator(loaded.case, plan.param, loaded.config, s)
    pm = ev.pool(theta, pool, s.chunk)
    top = np.argsort(-pm["h"].max(axis=1), kind="stable")[: s.check_plants]
    chk = sc.step_check(loaded.case, plan.param, loaded.config, s, theta, sc._cat(plants, sc._take(pool, top)))
    rounds = []
    if with_rounds:
        s0 = dataclasses.replace(s, stiffness=0.0)
        for r in hist["rounds"]:
            dt = r.get("dt", loaded.config.dt)  # the step the round was solved at
            coarse = sc.evaluator(loaded.case, plan.param, sc.at_step(loaded.config, dt), s0)
            fine = sc.evaluator(loaded.case, plan.param, sc.at_step(loaded.config, dt / 4), s0)
            before = sum(len(x.get("added", [])) for x in hist["rounds"][: r["round"]])
            solved_on = sc._scenarios(base, pool, dataclasses.replace(st, added=hist["added"][:before]))
            th = np.asarray(plan.param.from_gains(type(loaded.case.gains)(**{k: r["gains"][k] for k in loaded.case.gains._fields}),
                                                  loaded.case.kb, 0.0))
            a, b = coarse.values(th, solved_on), fine.values(th, solved_on)
            rel = {k: float(np.max(np.abs(a[k] - b[k]) / np.abs(b[k]))) for k in ("peak_e1", "max_abs_u", "ise")}
            names = coarse.constraint_names
            rounds.append({"round": r["round"], "dt": dt, "set_size": sc._n(solved_on), "max_rel_change": rel,
                           "max_abs_u_V": [float(a["max_abs_u"].max()), float(b["max_abs_u"].max())],
                           "hmax_by": {k: [float(x), float(y)] for k, x, y in
                                       zip(names, a["h"].max(axis=0), b["h"].max(axis=0))},
                           "round_check": sc.round_check(loaded.case, plan.param, sc.at_step(loaded.config, dt), s, th,
                                                         solved_on)})
    return {"out_dir": str(out_dir), "rounds": rounds, "set": list(sets), "n": chk["n"], "dt": chk["dt"], "dt_fine": chk["dt_fine"],
            "rel_change": chk["rel_change"], "chaos_floor": chk["chaos_floor"],
            "per_metric_passed": chk["per_metric_passed"], "joint_statistic": chk["joint_statistic"],
            "joint_nudge_max": chk["joint_nudge_max"], "counts_same": chk["counts_coarse"] == chk["counts_fine"],
            "passed": chk["passed"],
            "recorded_first_check_passed": hist["step_checks"][0]["passed"]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--case", default=CASE)
    ap.add_argument("--rounds", action="store_true", help="also each round's result at dt and dt/4 on its set")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    res = recheck(a.out_dir, a.set, a.case, a.rounds)
    print(json.dumps(json_safe(res), indent=1))
    if a.out is not None:
        write_json(a.out, res)  # atomic; a non-finite number becomes null
    return res


if __name__ == "__main__":
    main()
