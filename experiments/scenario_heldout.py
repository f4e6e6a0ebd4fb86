"""Held-out summaries of the paper's gains and a gains file's, at the case's step and at a quarter of it.

    python -m experiments.scenario_heldout GAINS.toml [--n 1000] [--out OUT.json] [--T 20] [--steps 2] [--dt 6.25e-5]
        [--case paper_sim_uncertain|rig_case1_uncertain|PATH] [--which paper,tuned]

N unseen plants of the case's uncertainty (default phajax/cases/paper_sim_uncertain.toml) at seed +
100 (the tuner's held-out seed), cost only (tuning.scenario.heldout; on a [rig] case the virtual rig,
each plant with its own noise seed, and the step is the rig's plant sub-step): median and p99 ISE, the largest peak |e1| and
|s|/ρ, kb violations and barrier breaches with 95 % intervals, non-finite runs, the largest |λ|·dt and
|u|. Prints one JSON line per step (docs/scenario_tuning.md's held-out table).
"""

from __future__ import annotations

if __name__ == "__main__":  # one XLA host device per core (a count in XLA_FLAGS wins), before JAX starts:
    from phajax import xla_flags  # the chunks are dealt to the devices, every value that of one device

    xla_flags.host_devices()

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
    ap.add_argument("--dt", type=float, default=None,
                    help="the first step [s] (default: the case's); a result whose run refined its step is judged there")
    ap.add_argument("--case", default="paper_sim_uncertain", help="a shipped case's name or a case file with [uncertainty]")
    ap.add_argument("--which", default="paper,tuned", help="which gains to run: paper, tuned or both")
    a = ap.parse_args(argv)
    path = a.case if a.case.endswith(".toml") else case_file(a.case)
    lc = load(path)
    target = lc.rig if lc.rig is not None else lc.config
    if a.T is not None:
        win = {"T": a.T, "window": (0.8 * a.T, a.T)}
        target = (dataclasses.replace(target, config=dataclasses.replace(target.config, **win)) if lc.rig is not None
                  else dataclasses.replace(target, **win))
    if a.dt is not None:
        if not a.dt > 0:
            ap.error(f"--dt = {a.dt!r}: must be a step > 0 [s]")
        target = sc.at_step(target, a.dt)
    tuned = load(path, gains=a.gains).case.gains
    param = Parameterisation("spc")
    s = sc.Settings(stiffness=0.0) if lc.rig is not None else sc.Settings()
    ev = sc.evaluator(lc.case, param, target, s)
    th = {"paper": np.asarray(param.from_gains(lc.case.gains, ev.kb, ev.e1_0)),
          "tuned": np.asarray(param.from_gains(tuned, ev.kb, ev.e1_0))}
    th = {k: th[k] for k in a.which.split(",")}
    spec = unc.parse(lc.uncertainty, lc.case)
    plants = sc.plant_values(spec, sc.HELDOUT_OFFSET, np.arange(a.n), lc.rig)
    out = {}
    dt0 = sc.step_of(target)
    for dt in (dt0, dt0 / 4)[: a.steps]:
        out[str(dt)] = sc.heldout(lc.case, param, sc.at_step(target, dt), s, th, plants)
        print(dt, json.dumps(out[str(dt)]), flush=True)
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    main()
