"""Held-out summaries of the paper's gains and a gains file's, at the case's step and at a quarter of it.

    python -m experiments.scenario_heldout GAINS.toml [--n 1000] [--out OUT.json] [--T 20] [--steps 2]

N unseen plants of phajax/cases/paper_sim_uncertain.toml's uncertainty at seed + 100 (the tuner's
held-out seed), cost only (tuning.scenario.heldout): median and p99 ISE, the largest peak |e1| and
|s|/ρ, kb violations and barrier breaches with 95 % intervals, non-finite runs, the largest |λ|·dt and
|u|. Prints one JSON line per step (docs/scenario_tuning.md's held-out table).
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

from phajax import uncertainty as unc
from phajax.case import case_file, load
from tuning import scenario as sc
from tuning.parameterisation import Parameterisation


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("gains", help="a gains file (phajax tune's gains.toml)")
    ap.add_argument("--n", type=int, default=1000, help="held-out plants")
    ap.add_argument("--out", default=None, help="write the summaries here (JSON)")
    ap.add_argument("--T", type=float, default=None, help="horizon [s], window its last fifth (default: the case's)")
    ap.add_argument("--steps", type=int, choices=(1, 2), default=2,
                    help="2: the case's step and a quarter of it; 1: the case's step only")
    a = ap.parse_args(argv)
    lc = load(case_file("paper_sim_uncertain"))
    if a.T is not None:
        lc = dataclasses.replace(lc, config=dataclasses.replace(lc.config, T=a.T, window=(0.8 * a.T, a.T)))
    tuned = load(case_file("paper_sim_uncertain"), gains=a.gains).case.gains
    param = Parameterisation("spc")
    s = sc.Settings()
    ev = sc.evaluator(lc.case, param, lc.config, s)
    th = {"paper": np.asarray(param.from_gains(lc.case.gains, ev.kb, ev.e1_0)),
          "tuned": np.asarray(param.from_gains(tuned, ev.kb, ev.e1_0))}
    spec = unc.parse(lc.uncertainty, lc.case)
    plants = sc.plant_values(spec, sc.HELDOUT_OFFSET, np.arange(a.n))
    out = {}
    for dt in (lc.config.dt, lc.config.dt / 4)[: a.steps]:
        cfg = dataclasses.replace(lc.config, dt=dt)
        out[str(dt)] = sc.heldout(lc.case, param, cfg, s, th, plants)
        print(dt, json.dumps(out[str(dt)]), flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
