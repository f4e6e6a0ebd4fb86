"""A finished `phajax tune` run's start and tuned gains on held-out plants at a ladder of steps.

The tuner's final check compares the result at the training step and at a quarter of it on the
scenario and check plants. This script asks the wider question: on ``--plants`` independent plants
(the held-out sample's seed offset, 100), do the ISE quantiles and each plant's ISE settle as the
step goes to dt/4, dt/16, dt/64? Printed per gain set and step: the median, p90 and p99 ISE
[mm²·s], the median and largest per-plant ratio ISE(dt/q)/ISE(dt), the median plant's ratio to the
step before and the share of plants whose ISE rose from it (a drift keeps the ratio away from 1 at
every step; RK4's own error shrinks it toward 1 by 256x per quarter step, and moves nearly every
plant the same way, so the share alone does not tell a drift), the 5 held-out indices that
moved most (for :mod:`experiments.burst_probe`), the peak |u| [V], and the largest peak |e1| [mm] and
|s|/ρ (the step check's other two metrics):

    python -m experiments.step_ladder OUT_DIR [--set KEY=VALUE ...] [--plants 256] [--steps 1,4,16,64] [--out FILE]

OUT_DIR is the run's output folder or its ``history.json`` itself (a published copy, for example
``docs/scenario_tuning/paper_start_history.json``), or a gains file (``.toml``: its gains against
the case's own, as "tuned" and "start").

``--set`` repeats what the run was given; the case is the default one or ``--case``. The runs are
cost-only passes of the tuner's own evaluator (:func:`tuning.scenario.evaluator`, the stiffness
constraint off since only the metrics are read).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from phajax import case as case_mod
from phajax import uncertainty as unc
from phajax.io import json_safe, write_json
from tuning import scenario as sc
from tuning.config import plan as tuning_plan

CASE = "phajax/cases/paper_sim_uncertain.toml"
HELDOUT_OFFSET = 100  # the held-out sample's seed offset (tuning.scenario.heldout)


def load_run(out_dir: Path, sets=(), case_file: str = CASE):
    """(loaded case, tuning plan, history) of a finished run: ``out_dir`` its folder or its history.json."""
    raw = case_mod.override(case_mod.read_case(case_file), list(sets))
    loaded = case_mod.parse(raw)
    plan = tuning_plan(raw.get("tuning"), loaded.controller, rig=False, case=loaded.case)
    path = Path(out_dir)
    if path.suffix == ".toml":  # a gains file: the case's own gains against it
        ev = sc.evaluator(loaded.case, plan.param, loaded.config, plan.settings)
        tuned = case_mod.load(case_file, gains=str(path)).case.gains
        hist = {"theta0": plan.param.from_gains(loaded.case.gains, ev.kb, ev.e1_0),
                "theta": plan.param.from_gains(tuned, ev.kb, ev.e1_0)}
        return loaded, plan, {k: np.asarray(v, float).tolist() for k, v in hist.items()}
    hist = json.loads((path if path.is_file() else path / "history.json").read_text())
    return loaded, plan, hist


def run_arguments(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The arguments that name a finished run: OUT_DIR, ``--set``, ``--case``, and ``--out``."""
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--case", default=CASE)
    ap.add_argument("--out", type=Path, default=None)
    return ap


def ladder(out_dir: Path, sets=(), case_file: str = CASE, n: int = 256, steps=(1, 4, 16, 64)) -> dict:
    loaded, plan, hist = load_run(out_dir, sets, case_file)
    s = dataclasses.replace(plan.settings, stiffness=0.0)
    spec = unc.parse(loaded.uncertainty, loaded.case)
    plants = sc.plant_values(spec, HELDOUT_OFFSET, np.arange(n))
    dt = loaded.config.dt
    res = {"out_dir": str(out_dir), "set": list(sets), "plants": n, "dt": dt, "steps": list(steps), "gains": {}}
    for name, key in (("start", "theta0"), ("tuned", "theta")):
        theta = np.asarray(hist[key])
        rows, ise = [], {}
        for q in steps:
            t0 = time.perf_counter()
            v = sc.evaluator(loaded.case, plan.param, sc.at_step(loaded.config, dt / q), s).pool(theta, plants, min(s.chunk, n))
            ise[q] = np.asarray(v["ise"]) * 1e6
            fin = np.asarray(v["finite"], bool)
            ratio = ise[q] / ise[steps[0]]
            prev = ise[steps[max(0, len(rows) - 1)]]  # the step before this one (itself for the first)
            rows.append({"q": q, "dt": dt / q, "median_ise_mm2s": float(np.median(ise[q])),
                         "p90_ise_mm2s": float(np.percentile(ise[q], 90)), "p99_ise_mm2s": float(np.percentile(ise[q], 99)),
                         "ratio_median": float(np.median(ratio)), "ratio_p90": float(np.percentile(ratio, 90)),
                         "ratio_max": float(np.max(ratio)),
                         # drift, scatter or convergence: the median plant's ISE ratio to the step before
                         # (a drift: away from 1 at every step; RK4's own error: toward 1, 4⁴ = 256x per
                         # quarter step; chaotic scatter: 1, with a wide p90) and the share that rose
                         "ratio_median_previous": float(np.median(ise[q] / prev)) if rows else None,
                         "up_from_previous": float(np.mean(ise[q] > prev)) if rows else None,
                         "most_moved": [int(i) for i in np.argsort(-np.abs(np.log(ratio)))[:5]],
                         "max_abs_u_V": float(np.max(v["max_abs_u"])),
                         # the reported peaks, over the finite runs (tuning.scenario.summary)
                         "max_peak_e1_mm": float(np.max(np.where(fin, v["peak_e1"], 0.0))) * 1e3,
                         "max_s_over_rho": float(np.max(np.where(fin, v["s_ratio"], 0.0))),
                         "nonfinite": int(np.sum(~np.asarray(v["finite"]))), "wall_s": time.perf_counter() - t0})
            print(name, json.dumps(rows[-1]), flush=True)
        res["gains"][name] = rows
    return res


def main(argv=None) -> dict:
    ap = run_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--plants", type=int, default=256)
    ap.add_argument("--steps", default="1,4,16,64", help="divisors of the case's step, the first the reference")
    a = ap.parse_args(argv)
    steps = tuple(int(x) for x in a.steps.split(","))
    if a.plants < 1 or any(q < 1 for q in steps):
        ap.error(f"--plants {a.plants} and --steps {a.steps}: need at least one plant and whole divisors >= 1")
    res = ladder(a.out_dir, a.set, a.case, a.plants, steps)
    if a.out is not None:
        write_json(a.out, res)  # atomic; a non-finite number becomes null
    print(json.dumps(json_safe(res), indent=1))
    return res


if __name__ == "__main__":
    main()
