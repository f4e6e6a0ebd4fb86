"""Calibrate, then tune: the loop a user runs on a rig whose true parameters the tuner never sees (issue 13, item 4).

    python -m experiments.calibrate_then_tune --out out/calibrate_then_tune            # the measurement (≈ 18 min on 2 shared cores)
    python -m experiments.calibrate_then_tune --out out/ctt_short --short              # tiny, for the tests

1. **The true rig** (``OUT/true_rig.toml``): rig Case 1 (``phajax/cases/rig_case1.toml``) with hidden
   changes, friction γ1, γ4, γ6 × 1.6 (``TRUE_FRICTION_FACTOR``) and the drive's lag τ_m = 2.5 ms
   (``TRUE_MOTOR_TAU``; the model says 1 ms), at the 25 µs sub-step of ``rig_case1_uncertain.toml``.
   Only its recorded runs leave it; the tuner never reads this file.
2. **Record**: SPC with the paper's gains (the rig's h1, h2) on the true rig, seed 1 for 4 s and
   seed 2 for 3 s (``RECORD``), written as run files by ``phajax simulate --export-csv``.
3. **Calibrate** (``phajax calibrate --open-loop``): from the uncalibrated model (``rig.toml``'s
   nominal values, ``OUT/start.toml``), fit friction.1, friction.4, friction.6 and rig.motor_tau
   jointly on both runs (y, p1, p2). ``--stages 2`` (default): first on the runs' first ``PREFIX``
   seconds (``OUT/calibrate_prefix``), then on the whole runs from that fit (``OUT/calibrate``);
   ``--stages 1``: the whole runs from the start at once.
4. **Two tuning cases**: (a) *calibrated* (``OUT/calibrated_uncertain.toml``): the calibrated case
   with ``rig_case1_uncertain.toml``'s spreads, except friction.1, .4, .6, which get uniform ±
   max(``K_SE`` · s.e., ``FLOOR`` · value) around their fitted values; rig.motor_tau is not an
   ``[uncertainty]`` key (phajax/uncertainty.py KEYS), so it stays at its fitted value. (b)
   *uncalibrated*: ``phajax/cases/rig_case1_uncertain.toml`` as shipped (nominal values, ±30 %
   friction, τ_m = 1 ms).
5. **Tune** SPC on each with the same small scenario budget (``BUDGET``; the rig study's
   ``RIG_SETTINGS`` took 19 min with a 250-plant pool, 13 min on both cores with 1,000) and read ``OUT/tune_*/gains.toml``.
6. **Judge** the paper's, the uncalibrated-tuned and the calibrated-tuned gains on the true rig:
   nominal Case 1 over ``--repeats`` noise seeds (MAX, ISE, ITAE, runs outside kb), and on
   ``--plants`` plants drawn around the true rig (``OUT/true_rig_uncertain.toml``: ±``JUDGE_SPREAD``
   on m, β_e, C_t and every friction coefficient, its own seed, each plant its own noise seed):
   median and p99 ISE, kb violations and barrier breaches.
7. **Step**: every judged number again at a quarter of the rig's plant sub-step, with the relative
   change; the tuners' own quarter-step checks (``history.json`` ``step_checks``) are reported too.

Writes ``results.json`` and ``results.md`` (SI inside, mm at the edges).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from phajax import uncertainty as unc
from phajax.case import case_file, load, read_toml
from phajax.cli import main as phajax_main
from phajax.io import write_json, write_text
from phajax.reproduce.rig import run_case
from phajax.runs import read_run, write_run
from tuning import scenario as sc
from tuning.parameterisation import Parameterisation

NOMINAL = {"friction.1": 500.0, "friction.4": 2000.0, "friction.6": 3000.0, "rig.motor_tau": 1e-3}  # rig.toml
TRUE_FRICTION_FACTOR = 1.6
TRUE_MOTOR_TAU = 2.5e-3  # s
TRUE = {**{k: TRUE_FRICTION_FACTOR * NOMINAL[k] for k in ("friction.1", "friction.4", "friction.6")},
        "rig.motor_tau": TRUE_MOTOR_TAU}
FIT = ("friction.1", "friction.4", "friction.6", "rig.motor_tau")
RIG_DT = 2.5e-5  # s: rig_case1_uncertain.toml's sub-step (the step guard refuses 5e-5 for stiff plants)
RECORD = ((1, 4.0), (2, 3.0))  # (seed, length in s)
SHORT_RECORD = ((1, 0.4), (2, 0.3))
PREFIX = 1.0  # s: the two-stage calibration's first stage fits the runs' first second
SHORT_PREFIX = 0.2
K_SE = 3.0  # the calibrated case's friction spread: ± K_SE standard errors ...
FLOOR = 0.05  # ... but at least ± 5 % of the fitted value
JUDGE_SPREAD = 0.10  # the plants around the true rig: ± 10 % on m, beta_e, Ct, friction.1..6
JUDGE_SEED = 9091  # independent of the tuners' 2027 (and its held-out offsets)
JUDGE_KEYS = ("m", "beta_e", "Ct", *(f"friction.{i}" for i in range(1, 7)))
BUDGET = {"method": '"scenario"', "samples": 6, "pool": 80, "heldout": 200, "rounds": 1, "generations": 8,
          "maxiter": 8, "check_plants": 8}
SHORT = {"method": '"scenario"', "samples": 2, "pool": 4, "heldout": 4, "rounds": 1, "generations": 2, "maxiter": 2,
         "popsize": 4, "chunk": 8, "check_plants": 2, "refine": 0, "nudges": 0}
SHORT_T = 0.3  # s: the short mode's tuning and judging horizon (window its last two thirds)
GAINS = ("paper", "uncalibrated", "calibrated")
MM = 1e3


def _rel(path: Path, start: Path) -> str:
    return os.path.relpath(path, start).replace(os.sep, "/")


def write_true_rig(out: Path) -> Path:
    """The true rig: rig Case 1 with the hidden changes (the tuner never reads this file)."""
    fr = [TRUE["friction.1"], 150.0, 30.0, TRUE["friction.4"], 100.0, TRUE["friction.6"]]
    p = out / "true_rig.toml"
    write_text(p, "\n".join([
        "# The TRUE rig of experiments/calibrate_then_tune.py: rig Case 1 with hidden changes the tuner never sees.",
        f'include = "{_rel(Path(case_file("rig_case1")), out)}"',
        "[plant]", f"friction = {fr!r}   # gamma1, gamma4, gamma6 x {TRUE_FRICTION_FACTOR} (rig.toml: 500, 2000, 3000)",
        "[rig]", f"motor_tau = {TRUE_MOTOR_TAU!r}   # s (rig.toml: 1e-3)", f"dt = {RIG_DT!r}", ""]))
    return p


def write_true_rig_uncertain(out: Path, true_rig: Path) -> Path:
    """Plants around the true rig, for the judgement: ± JUDGE_SPREAD on JUDGE_KEYS, its own seed."""
    lc = load(true_rig)
    lines = ["# Plants around the true rig (experiments/calibrate_then_tune.py's judgement).",
             f'include = "{true_rig.name}"', "[uncertainty]", f"seed = {JUDGE_SEED}", 'method = "random"']
    for k in JUDGE_KEYS:
        v = unc.nominal_value(lc.case, k)
        lines.append(f'"{k}" = {{ dist = "uniform", low = {v * (1 - JUDGE_SPREAD)!r}, high = {v * (1 + JUDGE_SPREAD)!r} }}')
    p = out / "true_rig_uncertain.toml"
    write_text(p, "\n".join(lines) + "\n")
    return p


def write_quarter_step(path: Path) -> Path:
    """The same case at a quarter of its rig sub-step."""
    dt = load(path).rig.config.dt
    q = path.with_name(path.stem + "_quarter_step.toml")
    write_text(q, f'include = "{path.name}"\n[rig]\ndt = {dt / 4!r}\n')
    return q


def record(out: Path, true_rig: Path, plan) -> list:
    """The true rig's runs (SPC, the paper's gains), as run files."""
    runs = []
    for seed, length in plan:
        csv = out / "record" / f"run_seed{seed}.csv"
        rc = phajax_main(["simulate", str(true_rig), "--quiet", "--out", str(out / "record" / f"seed{seed}"),
                          "--set", f"sim.T={length}", "--set", f"sim.window=[{length / 2}, {length}]",
                          "--set", f"rig.seed={seed}", "--export-csv", str(csv)])
        if rc != 0:
            raise RuntimeError(f"phajax simulate of the true rig (seed {seed}) exited {rc}")
        runs.append(csv)
    return runs


def write_start(out: Path, T: float) -> Path:
    """The uncalibrated model: rig Case 1 as shipped (rig.toml's nominal values), at the true rig's sub-step."""
    p = out / "start.toml"
    write_text(p, "\n".join(["# The uncalibrated model: rig Case 1 with rig.toml's nominal values.",
                             f'include = "{_rel(Path(case_file("rig_case1")), out)}"',
                             "[sim]", f"T = {T!r}", f"window = [{T / 2!r}, {T!r}]",
                             "[rig]", f"dt = {RIG_DT!r}", ""]))
    return p


def truncate_run(src: Path, dst: Path, T: float) -> Path:
    """The first ``T`` seconds of a run file (the same rows, bit for bit)."""
    r = read_run(src)
    n = int(round(T / r.dt)) + 1
    cols = {c: getattr(r, c) for c in ("yd", "p1", "p2") if getattr(r, c) is not None}
    return write_run(dst, r.t[:n], r.y[:n], r.u[:n], **{c: v[:n] for c, v in cols.items()})


def _fit(case: Path, runs: list, out: Path, max_evals: int) -> dict:
    rc = phajax_main(["calibrate", str(case), *sum((["--data", str(r)] for r in runs), []), "--fit", ",".join(FIT),
                      "--out", str(out), "--open-loop", "--max-evals", str(max_evals), "--quiet"])
    if rc != 0:
        raise RuntimeError(f"phajax calibrate exited {rc}")
    return json.loads((out / "fit.json").read_text())


def calibrate(out: Path, runs: list, T: float, max_evals: int, prefix) -> tuple:
    """Open-loop fit of FIT from the uncalibrated model. With ``prefix`` (s), two stages: first on the
    runs' first ``prefix`` seconds, then on the whole runs from that fit (a continuation: over 4 s the
    open-loop position drifts so far from the model's start that the one-stage fit stops in a local
    minimum; docs/calibration.md, "Calibrate, then tune"). Returns (the final fit, the first stage's or None)."""
    start = write_start(out, T)
    first = None
    if prefix:
        cut = [truncate_run(r, out / "record" / f"{Path(r).stem}_first{prefix:g}s.csv", prefix) for r in runs]
        first = _fit(start, cut, out / "calibrate_prefix", max_evals)
        start = out / "calibrate_prefix" / "calibrated.toml"
    return _fit(start, runs, out / "calibrate", max_evals), first


def spread(value: float, stderr) -> tuple | None:
    """The calibrated case's uniform interval: ± max(K_SE·s.e., FLOOR·value); None without a standard error."""
    if stderr is None:
        return None
    w = max(K_SE * float(stderr), FLOOR * abs(value))
    return max(value - w, 0.0), value + w


def write_calibrated_uncertain(out: Path, fit: dict) -> tuple:
    """The calibrated tuning case: the calibrated values with rig_case1_uncertain's spreads, except the
    fitted friction coefficients (± K_SE standard errors, floored at FLOOR); rig.motor_tau stays at its
    fitted value (not an [uncertainty] key)."""
    shipped = read_toml(case_file("rig_case1_uncertain"), "case")["uncertainty"]
    table, widths = dict(shipped), {}
    for k in ("friction.1", "friction.4", "friction.6"):
        iv = spread(fit["values"][k], fit["stderr"][k])
        if iv is not None:  # undetermined: the shipped ±30 % stays
            table[k] = {"dist": "uniform", "low": iv[0], "high": iv[1]}
        widths[k] = None if iv is None else (iv[1] - iv[0]) / 2
    lines = ["# Rig Case 1 on the CALIBRATED model (experiments/calibrate_then_tune.py): the fitted values, with",
             f"# rig_case1_uncertain.toml's spreads except the fitted friction (+- max({K_SE:g} s.e., {FLOOR:.0%})).",
             "# rig.motor_tau is not an [uncertainty] key: it stays at its fitted value.",
             'include = "calibrate/calibrated.toml"', "[sim]", "T = 20.0", "window = [16.0, 20.0]", "[uncertainty]"]
    for k, d in table.items():
        if isinstance(d, dict):
            body = ", ".join(f"{a} = {b!r}" if not isinstance(b, str) else f'{a} = "{b}"' for a, b in d.items())
            lines.append(f'"{k}" = {{ {body} }}')
        else:
            lines.append(f"{k} = {d!r}" if not isinstance(d, str) else f'{k} = "{d}"')
    lines += ["[rig]", f"dt = {RIG_DT!r}", ""]
    p = out / "calibrated_uncertain.toml"
    write_text(p, "\n".join(lines))
    return p, widths


def sets(settings: dict, short: bool) -> list:
    out = []
    for k, v in settings.items():
        out += ["--set", f"tuning.{k}={v}"]
    if short:
        out += ["--set", f"sim.T={SHORT_T}", "--set", f"sim.window=[{SHORT_T / 3}, {SHORT_T}]"]
    return out


def tune(case: Path, out: Path, settings: dict, short: bool) -> dict:
    t0 = time.time()
    rc = phajax_main(["tune", str(case), "--out", str(out), "--quiet", *sets(settings, short)])
    if rc != 0:
        raise RuntimeError(f"phajax tune {case} exited {rc}")
    hist = json.loads((out / "history.json").read_text())
    held = json.loads((out / "heldout.json").read_text()) if (out / "heldout.json").exists() else {}
    ctl = read_toml(out / "gains.toml", "gains file")["controller"]
    return {"case": str(case), "wall_s": time.time() - t0, "sim_equivalents": hist["work"]["sim_equivalents"],
            "step_checks": hist["step_checks"], "gains": {k: float(v) for k, v in ctl.items() if k != "kind"},
            "own_heldout": {k: held[k] for k in ("start", "tuned") if k in held}}


def _nominal_row(m, repeats: int) -> dict:
    return {"max_mm": float(np.mean(m["max_mm"])), "ise_mm2s": float(np.mean(m["ise_mm2s"])),
            "itae": float(np.mean(m["itae"])), "left_kb_runs": int(np.sum(m["violated"])),
            "max_peak_mm": float(np.max(m["peak_mm"])), "finite_runs": int(np.sum(m["finite"])), "repeats": repeats}


def judge(true_rig: Path, true_unc: Path, gains_files: dict, repeats: int, plants: int, T) -> dict:
    """Each gain set on the true rig (nominal, ``repeats`` noise seeds) and on ``plants`` plants around it,
    at the rig's sub-step and at a quarter of it."""
    quarter = write_quarter_step(true_rig)
    gains = {name: load(true_rig, gains=f).case.gains if f is not None else load(true_rig).case.gains
             for name, f in gains_files.items()}
    res = {"nominal": {}, "nominal_quarter_step": {}, "plants": {}, "plants_quarter_step": {}}
    for key, path in (("nominal", true_rig), ("nominal_quarter_step", quarter)):
        for name, g in gains.items():
            _, _, runs = run_case(path, repeats, T, names=("spc",), gains={"spc": g})
            res[key][name] = _nominal_row(runs["spc"]["metrics"], repeats)
    lc = load(true_unc)
    target = lc.rig
    if T is not None:
        import dataclasses
        target = dataclasses.replace(target, config=dataclasses.replace(target.config, T=T, window=(T / 3, T)))
    param = Parameterisation("spc")
    s = sc.Settings(stiffness=0.0)
    ev = sc.evaluator(lc.case, param, target, s)
    th = {name: np.asarray(param.from_gains(g, ev.kb, ev.e1_0)) for name, g in gains.items()}
    spec = unc.parse(lc.uncertainty, lc.case)
    values = sc.plant_values(spec, 0, np.arange(plants), lc.rig)
    dt = sc.step_of(target)
    res["plants"] = sc.heldout(lc.case, param, target, s, th, values)
    res["plants_quarter_step"] = sc.heldout(lc.case, param, sc.at_step(target, dt / 4), s, th, values)
    res["dt"], res["dt_quarter"] = dt, dt / 4
    res["step_change"] = {
        "nominal": {n: {k: _relchange(res["nominal"][n][k], res["nominal_quarter_step"][n][k])
                        for k in ("max_mm", "ise_mm2s", "itae")} for n in gains},
        "plants": {n: {k: _relchange(res["plants"][n][k], res["plants_quarter_step"][n][k]) for k in sc.STEP_METRICS}
                   for n in gains}}
    return res


def _relchange(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


def fmt_se(v):
    return "undetermined" if v is None else f"{v:.3g}"


def report(res: dict) -> str:
    f, fs = res["fit"], res["first_stage"]
    scale = {"rig.motor_tau": (MM, "ms")}
    rows = [f"**Calibration** (open loop, {f['iterations']} iterations, {f['simulations']} simulations, "
            f"{res['calibrate_wall_s']:.0f} s; condition number {f['condition_number']:.3g}):", "",
            "| key | uncalibrated | true (hidden) | fitted ± s.e. | (fitted − true)/s.e. | tuning spread (±) |",
            "|---|---|---|---|---|---|"]
    for k in FIT:
        c, unit = scale.get(k, (1.0, "N" if k != "friction.6" else "N·s/m"))
        se = f["stderr"][k]
        z = "—" if se is None else f"{(f['values'][k] - TRUE[k]) / se:+.2f}"
        w = res["tuning_spread"].get(k)
        rows.append(f"| {k} [{unit}] | {NOMINAL[k] * c:.4g} | {TRUE[k] * c:.4g} | {f['values'][k] * c:.5g} ± "
                    f"{'undetermined' if se is None else f'{se * c:.3g}'} | {z} | "
                    f"{'fixed (not an uncertainty key)' if k == 'rig.motor_tau' else ('shipped ±30 %' if w is None else f'{w * c:.4g}')} |")
    rows += ["", f"Stages: {res['stages']}" + ("" if fs is None else
             f" (first on the runs' first {res['prefix_s']:g} s, {fs['iterations']} iterations: "
             + ", ".join(f"{k} {fs['values'][k] * scale.get(k, (1.0,))[0]:.5g}" for k in FIT) + ")")
             + ". Residual RMS (y in µm, pressures in kPa): "
             + "; ".join(f"run {i + 1} {r['rms_y'] * 1e6:.3g}, {r['rms_p1'] / 1e3:.3g}, {r['rms_p2'] / 1e3:.3g}"
                         for i, r in enumerate(f["residual_rms"]))
             + (f". Tangent check: {f['tangent_check_warning']}" if f["tangent_check_warning"] else ". Tangent check smooth.")]
    j = res["judge"]
    rows += ["", f"**Nominal true rig** (rig Case 1, mean over {res['repeats']} noise seeds; Δ: relative change at a "
             f"quarter of the {j['dt'] * 1e6:g} µs sub-step):", "",
             "| gains | MAX (mm) | ISE (mm²·s) | ITAE (mm·s²) | runs outside kb | Δ MAX | Δ ISE |", "|---|---|---|---|---|---|---|"]
    for n in GAINS:
        r, d = j["nominal"][n], j["step_change"]["nominal"][n]
        rows.append(f"| {n} | {r['max_mm']:.4g} | {r['ise_mm2s']:.4g} | {r['itae']:.4g} | {r['left_kb_runs']} / "
                    f"{r['repeats']} | {d['max_mm']:.2%} | {d['ise_mm2s']:.2%} |")
    n_pl = j["plants"]["paper"]["n"]
    rows += ["", f"**{n_pl} plants around the true rig** (±{JUDGE_SPREAD:.0%} on m, β_e, C_t, γ1…γ6; seed {JUDGE_SEED}; "
             "each its own noise seed):", "",
             "| gains | median ISE (mm²·s) | p99 ISE | max peak abs(e1) (mm) | kb violations | barrier breaches | non-finite | "
             "Δ median | Δ p99 |", "|---|---|---|---|---|---|---|---|---|"]
    for n in GAINS:
        d, c = j["plants"][n], j["step_change"]["plants"][n]
        rows.append(f"| {n} | {d['median_ise_mm2s']:.4g} | {d['p99_ise_mm2s']:.4g} | {d['max_peak_e1_mm']:.4g} | "
                    f"{d['violated']} [{d['violated_ci95'][0]:.2g}, {d['violated_ci95'][1]:.2g}] | "
                    f"{d['breached']} [{d['breached_ci95'][0]:.2g}, {d['breached_ci95'][1]:.2g}] | {d['nonfinite']} | "
                    f"{c['median_ise_mm2s']:.2%} | {c['p99_ise_mm2s']:.2%} |")
    b = res["buys"]
    rows += ["", "**What calibration buys** (uncalibrated-tuned / calibrated-tuned, on the true rig): "
             f"nominal ISE × {b['nominal_ise_ratio']:.3g}, median ISE × {b['median_ise_ratio']:.3g}, "
             f"p99 ISE × {b['p99_ise_ratio']:.3g}; kb violations {b['violations']['uncalibrated']} → "
             f"{b['violations']['calibrated']}, barrier breaches {b['breaches']['uncalibrated']} → "
             f"{b['breaches']['calibrated']} of {n_pl}.", "",
             "**Tunes** (same budget each):", "", "| tuning case | wall (s) | rig run-equivalents | tuner's step checks |",
             "|---|---|---|---|"]
    for n in ("uncalibrated", "calibrated"):
        t = res["tunes"][n]
        chk = "; ".join(f"{c.get('dt', 0) * 1e6:g}→{c.get('dt_fine', 0) * 1e6:g} µs worst {c.get('worst', float('nan')):.2%} "
                        f"{'passed' if c.get('passed') else 'FAILED'}" for c in t["step_checks"]) or "none"
        rows.append(f"| {n} | {t['wall_s']:.0f} | {t['sim_equivalents']:.0f} | {chk} |")
    return "\n".join(rows) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--short", action="store_true", help="tiny horizons and budgets, for the tests")
    ap.add_argument("--repeats", type=int, default=3, help="noise seeds on the nominal true rig (default 3)")
    ap.add_argument("--plants", type=int, default=250, help="plants drawn around the true rig (default 250)")
    ap.add_argument("--max-evals", type=int, default=40, help="the calibration's residual-evaluation budget (each stage)")
    ap.add_argument("--stages", type=int, choices=(1, 2), default=2,
                    help="2 (default): calibrate on the runs' first PREFIX seconds, then on the whole runs; 1: the whole runs only")
    a = ap.parse_args(argv)
    if a.repeats < 1 or a.plants < 1 or a.max_evals < 1:
        ap.error("--repeats, --plants and --max-evals must be >= 1")
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.time()
    plan = SHORT_RECORD if a.short else RECORD
    true_rig = write_true_rig(out)
    true_unc = write_true_rig_uncertain(out, true_rig)
    runs = record(out, true_rig, plan)
    t0 = time.time()
    fit, first = calibrate(out, runs, plan[0][1], 8 if a.short else a.max_evals,
                           None if a.stages == 1 else (SHORT_PREFIX if a.short else PREFIX))
    cal_s = time.time() - t0
    cal_case, widths = write_calibrated_uncertain(out, fit)
    settings = SHORT if a.short else BUDGET
    tunes = {"uncalibrated": tune(Path(case_file("rig_case1_uncertain")), out / "tune_uncalibrated", settings, a.short),
             "calibrated": tune(cal_case, out / "tune_calibrated", settings, a.short)}
    t0 = time.time()
    T = SHORT_T if a.short else None
    j = judge(true_rig, true_unc, {"paper": None, "uncalibrated": out / "tune_uncalibrated" / "gains.toml",
                                   "calibrated": out / "tune_calibrated" / "gains.toml"},
              1 if a.short else a.repeats, 8 if a.short else a.plants, T)
    judge_s = time.time() - t0
    pl = j["plants"]
    ratio = lambda k: pl["uncalibrated"][k] / pl["calibrated"][k]  # noqa: E731
    res = {"short": a.short, "true": TRUE, "nominal_model": NOMINAL, "record": [list(r) for r in plan],
           "fit": {"values": fit["values"], "stderr": fit["stderr"], "iterations": fit["iterations"],
                   "simulations": fit["simulations"], "message": fit["message"],
                   "condition_number": fit["identifiability"]["condition_number"],
                   "identifiability": fit["identifiability"]["keys"],
                   "error_in_stderr": {k: None if fit["stderr"][k] is None else (fit["values"][k] - TRUE[k]) / fit["stderr"][k]
                                       for k in FIT},
                   "tangent_check_warning": fit["identifiability"].get("warning"),
                   "residual_rms": fit["residual_rms"]},
           "stages": a.stages, "prefix_s": None if first is None else (SHORT_PREFIX if a.short else PREFIX),
           "first_stage": None if first is None else {"values": first["values"], "stderr": first["stderr"],
                                                      "iterations": first["iterations"],
                                                      "tangent_check_warning": first["identifiability"].get("warning")},
           "tuning_spread": widths, "k_se": K_SE, "floor": FLOOR, "budget": settings, "tunes": tunes,
           "repeats": 1 if a.short else a.repeats, "judge_spread": JUDGE_SPREAD, "judge_seed": JUDGE_SEED, "judge": j,
           "buys": {"nominal_ise_ratio": j["nominal"]["uncalibrated"]["ise_mm2s"] / j["nominal"]["calibrated"]["ise_mm2s"],
                    "median_ise_ratio": ratio("median_ise_mm2s"), "p99_ise_ratio": ratio("p99_ise_mm2s"),
                    "violations": {n: pl[n]["violated"] for n in GAINS}, "breaches": {n: pl[n]["breached"] for n in GAINS}},
           "calibrate_wall_s": cal_s, "judge_wall_s": judge_s, "wall_s": time.time() - t_all}
    write_json(out / "results.json", res)
    write_text(out / "results.md", report(res))
    print(report(res))
    return res


if __name__ == "__main__":
    main()
