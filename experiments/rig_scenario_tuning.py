"""SPC tuned by the scenario tuner on the virtual rig's Case 1 with plant uncertainty; Cases 2 and 3 unseen (issue 12).

    python -m experiments.rig_scenario_tuning --out out/rig_scenario            # the measurement (≈ 15 min on 2 cores)
    python -m experiments.rig_scenario_tuning --out out/rig_scenario_short --short   # tiny, for the tests
    python -m experiments.rig_scenario_tuning --out out/rig_pool250 --pool 250 --rounds 2   # the first run's budget

1. ``phajax tune phajax/cases/rig_case1_uncertain.toml --set tuning.method="scenario" …``: Case 1 on
   the virtual rig (sampled controller at 1 ms, 20 Hz filters, motor lag, encoder quantiser and
   pressure noise, two-chamber plant) with the robustness study's spreads around the rig's own
   plant values; each plant its own noise seed. On the rig the tuner is cost-only (CMA-ES in both
   phases: the rig's tangents explode, docs/rig.md) and has no stiffness constraint (its controller
   is sampled); the rest is the default problem (kb and the barrier with a 5 % margin, ≤ 10 V),
   with a smaller budget per solve than the simulation's default because a rig run costs about 0.1 s
   (``RIG_SETTINGS``, below; the pool is the simulation's 1,000 since a 250-plant pool left 3 breaches
   in 10,000 held-out plants, docs/scenario_tuning.md). Its own held-out check: 1,000 unseen plants.
2. The tuned gains and the paper's (Case 1's h1, h2 for both starts) on the nominal rig Cases 1, 2
   and 3 over ``--repeats`` noise seeds, as the paper's Tables 1–3 report them: MAX, ISE, ITAE and
   whether each run stays inside kb. Cases 2 (a spring load) and 3 are never seen by the tuner.

Writes ``results.json`` and ``results.md``; the tuner's own files are in ``OUT/tune``.
"""

from __future__ import annotations

if __name__ == "__main__":  # one XLA host device per core (a count in XLA_FLAGS wins), before JAX starts
    from phajax import xla_flags

    xla_flags.host_devices()

import argparse
import json
import time
from pathlib import Path

import numpy as np

from phajax.case import case_file, read_toml
from phajax.cli import main as phajax_main
from phajax.controllers import get as get_controller
from phajax.io import write_json, write_text
from phajax.reproduce.rig import CASES, run_case

CASE = case_file("rig_case1_uncertain")
RIG_SETTINGS = {"method": '"scenario"', "samples": 8, "pool": 1000, "heldout": 1000, "rounds": 4, "generations": 15,
                "maxiter": 15, "check_plants": 16}
SHORT = {"method": '"scenario"', "samples": 2, "pool": 4, "heldout": 4, "rounds": 1, "generations": 2, "maxiter": 2,
         "popsize": 4, "chunk": 8, "check_plants": 2, "refine": 0, "nudges": 0}


def _sets(settings: dict, short: bool) -> list:
    out = []
    for k, v in settings.items():
        out += ["--set", f"tuning.{k}={v}"]
    if short:
        out += ["--set", "sim.T=0.3", "--set", "sim.window=[0.1, 0.3]"]
    return out


def evaluate(gains, repeats: int, T=None) -> dict:
    """Per rig case: MAX, ISE, ITAE (mean over the noise seeds) and runs that left kb, for ``gains``
    (None: the paper's SPC gains with the case's h1, h2)."""
    out = {}
    for name in ("case1", "case2", "case3"):
        _, _, runs = run_case(CASES[name], repeats, T, names=("spc",), gains=None if gains is None else {"spc": gains})
        m = runs["spc"]["metrics"]
        out[name] = {"max_mm": float(np.mean(m["max_mm"])), "ise_mm2s": float(np.mean(m["ise_mm2s"])),
                     "itae": float(np.mean(m["itae"])), "left_kb_runs": int(np.sum(m["violated"])),
                     "max_peak_mm": float(np.max(m["peak_mm"])), "max_s_over_rho": float(np.max(m["max_s_over_rho"])),
                     "finite_runs": int(np.sum(m["finite"])), "repeats": repeats}
    return out


def table(res: dict) -> str:
    rows = ["| rig case | gains | MAX (mm) | ISE (mm²·s) | ITAE (mm·s²) | runs outside kb | max abs(s)/ρ |",
            "|---|---|---|---|---|---|---|"]
    for name in ("case1", "case2", "case3"):
        for which in ("paper", "tuned"):
            r = res["nominal"][which][name]
            rows.append(f"| {name[-1]}{' (unseen)' if name != 'case1' else ''} | {which} | {r['max_mm']:.4g} | "
                        f"{r['ise_mm2s']:.4g} | {r['itae']:.4g} | {r['left_kb_runs']} / {r['repeats']} | "
                        f"{r['max_s_over_rho']:.3g} |")
    h = res["heldout"]
    rows += ["", f"Held-out on {h['tuned']['n']} unseen plants of Case 1's uncertainty (the tuner's check):", "",
             "| gains | median ISE (mm²·s) | p99 ISE | max peak abs(e1) (mm) | kb violations | barrier breaches |",
             "|---|---|---|---|---|---|"]
    for which in ("start", "tuned"):
        d = h[which]
        rows.append(f"| {'paper' if which == 'start' else 'tuned'} | {d['median_ise_mm2s']:.4g} | {d['p99_ise_mm2s']:.4g} | "
                    f"{d['max_peak_e1_mm']:.4g} | {d['violated']} [{d['violated_ci95'][0]:.2g}, {d['violated_ci95'][1]:.2g}] | "
                    f"{d['breached']} [{d['breached_ci95'][0]:.2g}, {d['breached_ci95'][1]:.2g}] |")
    return "\n".join(rows) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--short", action="store_true", help="a tiny run (0.3 s horizon) for the tests")
    ap.add_argument("--repeats", type=int, default=5, help="noise seeds per rig case in the nominal evaluation")
    ap.add_argument("--pool", type=int, default=None,
                    help=f"pool plants the cutting planes search (default {RIG_SETTINGS['pool']})")
    ap.add_argument("--rounds", type=int, default=None, help=f"at most this many rounds (default {RIG_SETTINGS['rounds']})")
    a = ap.parse_args(argv)
    settings = dict(SHORT if a.short else RIG_SETTINGS)
    for key in ("pool", "rounds"):
        value = getattr(a, key)
        if value is not None:
            if value < 1:
                ap.error(f"--{key} = {value}: must be a whole number >= 1")
            settings[key] = value
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    rc = phajax_main(["tune", str(CASE), "--out", str(out / "tune"), "--quiet",
                      *_sets(settings, a.short)])
    if rc != 0:
        raise RuntimeError(f"phajax tune exited {rc}")
    tune_s = time.time() - t0
    ctl = read_toml(out / "tune" / "gains.toml", "gains file")["controller"]
    cls = type(get_controller("spc").preset())
    tuned = cls(**{k: float(ctl[k]) for k in cls._fields})
    T = 0.3 if a.short else None
    repeats = 1 if a.short else a.repeats
    hist = json.loads((out / "tune" / "history.json").read_text())
    held = json.loads((out / "tune" / "heldout.json").read_text())
    res = {"case": "rig_case1_uncertain", "settings": settings, "tune_wall_s": tune_s,
           "sim_equivalents": hist["work"]["sim_equivalents"], "step_checks": hist["step_checks"],
           "tuned_gains": {k: float(ctl[k]) for k in cls._fields},
           "heldout": {"start": held["start"], "tuned": held["tuned"]},
           "nominal": {"paper": evaluate(None, repeats, T), "tuned": evaluate(tuned, repeats, T)}}
    write_json(out / "results.json", res)
    write_text(out / "results.md", table(res))
    print(table(res))
    return res


if __name__ == "__main__":
    main()
