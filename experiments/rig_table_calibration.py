"""The virtual rig fitted to the paper's Table 1 by least squares, then Cases 2 and 3 unchanged (issue 13).

    python -m experiments.rig_table_calibration --out out/rig-table1          # ≈ 5 min on 2 cores
    python -m experiments.rig_table_calibration --out out/t --short           # tiny, for the tests

1. ``phajax calibrate phajax/cases/rig_case1.toml --table phajax/cases/paper_table1.toml --fit KEYS``
   (tuning/table_fit.py): the nine numbers of Table 1 and the paper's claim that all three laws stay
   inside kb, fitted over ``KEYS`` (default :data:`KEYS`: all six friction coefficients, the shared
   DOB parameters h1, h2, the drive's lag and the bulk modulus, against the grid calibration's three
   scale factors), secant Jacobians, the step guard and the quarter-step check. trf is a local
   method, so the fit is started from the shipped rig and from each law's own optimum: first each
   law's row of Table 1 alone is fitted (from the shipped rig), then the whole table from each of
   those; the joint fit of lowest cost is the result. The per-law fits are also the evidence of
   what one rig can and cannot match: each law alone fits its own row.
2. The fitted values on rig Cases 2 and 3, their files otherwise unchanged (``include`` of
   phajax/cases/rig_case2|3.toml and the fitted tables), and on Case 1 again: every law's MAX, ISE
   and ITAE beside Tables 1–3, and the paper's claims (:func:`phajax.reproduce.rig.summarise`), over
   ``--repeats`` noise seeds.

Writes ``OUT/fit/`` (the calibration's own files), ``OUT/case{1,2,3}.toml`` (the fitted rig cases),
``results.json`` and ``results.md``. The shipped rig (phajax/cases/rig.toml, the grid calibration
of experiments/rig_calibration.py) is not changed by this script.
"""

from __future__ import annotations

import argparse
import json
import os
import time
import tomllib
from pathlib import Path

from phajax.case import case_file, to_toml
from phajax.cli import main as phajax_main
from phajax.io import write_json, write_text
from phajax.reproduce.rig import CASES, run_case, summarise, table_markdown

KEYS = ("friction.1,friction.2,friction.3,friction.4,friction.5,friction.6,controller.h1,controller.h2,"
        "rig.motor_tau,beta_e")
SHORT_KEYS = "friction.4,friction.6"
TABLE = case_file("paper_table1")


def fitted_cases(calibrated: Path, out: Path) -> dict:
    """Case 1–3 files carrying the fitted tables of ``calibrated`` (its include replaced by each case)."""
    raw = tomllib.loads(Path(calibrated).read_text(encoding="utf-8"))
    raw.pop("include", None)
    paths = {}
    for name, path in CASES.items():
        p = out / f"{name}.toml"
        write_text(p, f"# rig {name} with the Table 1 fit of {calibrated} (experiments/rig_table_calibration.py)\n"
                      f"include = {json.dumps(os.path.relpath(Path(path).resolve(), out.resolve()))}\n\n" + to_toml(raw))
        paths[name] = p
    return paths


def _calibrate(case, table, keys, out: Path, max_evals: int, short: bool) -> dict:
    argv = ["calibrate", str(case), "--table", str(table), "--fit", keys, "--out", str(out),
            "--max-evals", str(max_evals), "--quiet"]
    if short:
        argv += ["--set", "sim.T=1.0", "--set", "sim.window=[0.5, 1.0]"]
    rc = phajax_main(argv)
    if rc not in (0, 1):  # 1: the quarter-step check failed (recorded in fit.json)
        raise RuntimeError(f"phajax calibrate exited {rc}")
    return json.loads((out / "fit.json").read_text())


def _summary(fj: dict) -> dict:
    return {"cost": fj["cost"], "rows": fj["rows_fitted"], "values": fj["values"], "worst_row": fj["worst_row"],
            "step_check_converged": fj["step_check"]["converged"], "iterations": fj["iterations"],
            "simulations": fj["simulations"]}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("out/rig-table1"))
    ap.add_argument("--fit", default=None, help=f"the keys (default: {KEYS})")
    ap.add_argument("--repeats", type=int, default=3, help="noise seeds per case in the evaluation")
    ap.add_argument("--max-evals", type=int, default=60)
    ap.add_argument("--short", action="store_true", help="1 s horizon, two keys, 1 seed (for the tests)")
    a = ap.parse_args(argv)
    out = a.out
    keys = a.fit or (SHORT_KEYS if a.short else KEYS)
    evals = 6 if a.short else a.max_evals
    t0 = time.perf_counter()
    table = tomllib.loads(Path(TABLE).read_text(encoding="utf-8"))
    per_law, joint = {}, {}
    starts = {"shipped rig": CASES["case1"]}
    for law in table:  # each law's row alone, from the shipped rig
        write_text(out / "per_law" / f"{law}.toml", to_toml({law: table[law]}))
        per_law[law] = _summary(_calibrate(CASES["case1"], out / "per_law" / f"{law}.toml", keys,
                                           out / "per_law" / law, evals, a.short))
        starts[f"{law} alone"] = out / "per_law" / law / "calibrated.toml"
    for i, (name, case) in enumerate(starts.items()):  # the whole table from each start
        joint[name] = _summary(_calibrate(case, TABLE, keys, out / f"joint{i}", evals, a.short))
        joint[name]["dir"] = f"joint{i}"
    best = min(joint, key=lambda n: joint[n]["cost"])
    (out / "fit").mkdir(parents=True, exist_ok=True)
    for f in ("fit.json", "calibrated.toml", "table_fit.png"):
        src = out / joint[best]["dir"] / f
        (out / "fit" / f).write_bytes(src.read_bytes())
    fit_s = time.perf_counter() - t0
    fj = json.loads((out / "fit" / "fit.json").read_text())
    cases = fitted_cases(out / joint[best]["dir"] / "calibrated.toml", out)
    T, repeats = (1.0, 1) if a.short else (None, a.repeats)
    res = {"keys": keys.split(","), "per_law": per_law, "joint": joint, "best_start": best, "values": fj["values"], "stderr": fj["stderr"],
           "identifiability": {k: v["identifiable"] for k, v in fj["identifiability"]["keys"].items()},
           "condition_number": fj["identifiability"]["condition_number"],
           "fit_rows": fj["rows_fitted"], "start_rows": fj["rows_start"], "step_check": fj["step_check"],
           "simulations": sum(d["simulations"] for d in (*per_law.values(), *joint.values())), "iterations": fj["iterations"], "fit_wall_s": fit_s,
           "all_within_tolerance": fj["all_within_tolerance"], "worst_row": fj["worst_row"], "cases": {}}
    md = [f"# The virtual rig fitted to Table 1 ({', '.join(res['keys'])})", "",
          "| fit | start | cost | worst number (ratio) | BDC inside kb |", "|---|---|---|---|---|"]
    for kind, d in (("law alone", per_law), ("whole table", joint)):
        for name, r in d.items():
            w = r["worst_row"]
            kbs = [x["holds"] for x in r["rows"] if x["metric"] == "inside_kb" and x["controller"] == "bdc"]
            md.append(f"| {kind}: {name} | {'shipped rig' if kind == 'law alone' else name} | {r['cost']:.4g} | "
                      f"{w['controller'].upper()} {w['metric']} {w['ratio']:.2f} | {kbs[0] if kbs else '—'} |")
    md += ["", f"Result: the whole-table fit from **{best}**.", ""]
    for name, path in cases.items():
        _, config, runs = run_case(path, repeats, T)
        s = summarise(name, runs, repeats)
        res["cases"][name] = s
        md.append(table_markdown(name, s, config.window))
    res["wall_s"] = time.perf_counter() - t0
    write_json(out / "results.json", res)
    write_text(out / "results.md", "\n".join(md))
    print("\n".join(md))
    print(f"fits: {res['simulations']} rig runs, {fit_s:.0f} s; best whole-table fit from {best}; "
          f"step check: {fj['step_check']['max_relative_change']:.2%}; total {res['wall_s']:.0f} s -> {out}")
    return res


if __name__ == "__main__":
    main()
