"""Calibrate a rig case to a table of summary metrics: ``phajax calibrate CASE --table TABLE.toml``.

    phajax calibrate phajax/cases/rig_case1.toml --table phajax/cases/paper_table1.toml \
        --fit friction.1,friction.4,friction.6,controller.h1,controller.h2,rig.motor_tau --out out/table1

The paper reports its rig by Tables 1–3 (MAX, ISE, ITAE of SPC, RNC and BDC over a window), not
by traces. A table file gives such numbers for one rig case; the fit moves the case's keys so that
the rig, running each controller of the table with the paper's gains (the case's own controller
with the case's gains; the others with their presets and the case's shared DOB parameters, as
``phajax reproduce rig`` runs them), reproduces them. Residual rows: ln(simulated / table) per
number (a ratio, so every number counts alike whatever its unit), and for a controller marked
``inside_kb = true`` the hinge max(0, ln(peak abs(e1) / kb)) over the whole run (the transient
included, as "left kb" is judged). A run that does not finish gives every row of it 10 (a wall,
as the grid calibration does). A last row is the step guard: the stiffest real rate of the plant
between samples (:func:`phajax.stability.rig_modes`'s modes) times ``rig.dt`` may not pass 0.75 of
RK4's real-axis bound (a slope of 10 per unit of ln past it), and past the bound itself every row
is the wall: the fit cannot move to a rig that its own sub-step cannot integrate. The fitted rows
are then re-simulated at a quarter of ``rig.dt`` and must move by less than 1 % (``step_check`` in
fit.json; exit status 1 when not).

The runs keep the rig's sensor noise at the case's seed (the table's numbers were measured with
noise; a fixed seed is a common random number, so the residual is a deterministic function of the
keys). The Jacobian is lsq.fit's default: exact (forward mode), the secant where it is unhealthy,
and the tangent check at the optimum. On Table 1 at the shipped rig the exact Jacobian of the 20 s
runs is finite and its column norms agree with the secant's (step 0.05 in ln) within 0.4–6 % on
eight of ten keys (the two smallest columns, h2 and τ_m at about 1 % of the largest, by 38 % and
14 %), and it costs 7.4 simulations
of the table against 13 for the secant with ten keys (`python -m benchmarks.bench_calibrate --table`).
The secant's default step here is 0.05, not the runs' 0.01: MAX is read through the 5 µm encoder,
so a 1 % step can move it by less than one count (0.190 mm is 38 counts). The generic machinery, standard errors
and identifiability report are :func:`tuning.lsq.fit`'s, with one channel ("table") and no
time-series correction (the rows are not a time series).
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from phajax import controllers
from phajax.case import LoadedCase, load, parse
from phajax.errors import CaseError
from phajax.rig import RigCase, simulate_rig
from phajax.rig.experiment import controller_cases
from phajax.stability import RK4_REAL_BOUND

from . import calibrate as cal
from . import lsq

METRICS = {"max_mm": ("max_abs_e1", 1e3, "MAX [mm] over the case's window"),
           "ise_mm2s": ("ise", 1e6, "ISE [mm²·s] over the window"),
           "itae": ("itae", 1e3, "ITAE [mm·s², the paper's 'm·s' at Ts = 1 ms] over the window")}
WALL = 10.0  # the residual row of a run that does not finish (ln ratio; e^10 = 2.2e4)
DEFAULT_SECANT_STEP = 0.05
GUARD_Z = 0.75 * RK4_REAL_BOUND  # the largest |λ|·rig.dt the fit may move to (the quarter-step check judges the rest)
GUARD_WEIGHT = 10.0  # residual per unit of ln(|λ|·dt / GUARD_Z) past it
# The resolution of a table's number, in ln: the paper prints three decimals (±0.0005 on ISE 0.029
# is 1.7 %) and MAX is read through the 5 µm encoder (one count is 2.6 % of 0.19 mm). A fit that
# matches a number exactly knows the keys no better than this (lsq.fit's residual_floor).
TABLE_RESOLUTION = 0.02
STEP_CHECK_RTOL = 0.01  # a fitted number may move by at most 1 % at a quarter of the sub-step


@dataclasses.dataclass(frozen=True)
class Row:
    controller: str
    metric: str  # a METRICS key, or "inside_kb"
    target: float  # the table's number in its unit (1.0 for inside_kb)


def read_table(path) -> list:
    """The rows of a table file; a bad file raises :class:`CaseError` naming the file and the entry."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CaseError(f"--table {str(p)!r}: no such file") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise CaseError(f"--table {str(p)!r}: not a TOML file ({str(err).splitlines()[0]})") from None
    known = list(controllers.REGISTRY)
    if not raw:
        raise CaseError(f"--table {str(p)!r}: no controller; give one table per controller, e.g. [spc] max_mm = 0.374")
    rows = []
    for name, entries in raw.items():
        where = f"--table {str(p)!r}, [{name}]"
        if name not in known:
            raise CaseError(f"{where}: unknown controller; allowed: {', '.join(known)}")
        if not isinstance(entries, dict):
            raise CaseError(f"{where}: must be a table of metrics ({', '.join(METRICS)}, inside_kb)")
        if not any(m in entries for m in METRICS):
            raise CaseError(f"{where}: no metric; give one or more of {', '.join(METRICS)}")
        for key, v in entries.items():
            if key == "inside_kb":
                if not isinstance(v, bool):
                    raise CaseError(f"{where} inside_kb = {v!r}: must be true or false")
                if v:
                    rows.append(Row(name, "inside_kb", 1.0))
                continue
            if key not in METRICS:
                raise CaseError(f"{where}: unknown entry {key!r}; allowed: {', '.join(METRICS)}, inside_kb")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise CaseError(f"{where} {key} = {v!r}: must be a finite number > 0 ({METRICS[key][2]})")
            rows.append(Row(name, key, float(v)))
    return rows


@dataclasses.dataclass
class TableProblem:
    """A calibration to a table: the case, the keys, the rows, and the residual r(values)."""

    loaded: LoadedCase
    keys: list
    rows: list
    path: str
    cases: dict  # controller -> RigCase at the start

    mode = "table"

    @property
    def source(self) -> str:
        return f"Table: {self.path} (summary metrics of {', '.join(c.upper() for c in self.cases)}, closed loop)"

    def metrics(self, values):
        """Per controller, the rig's metrics at the key values (noise at the case's seed)."""
        key = jax.random.PRNGKey(self.loaded.rig.seed)
        vals = [values[i] for i in range(len(self.keys))]
        out = {}
        for name, rc in self.cases.items():  # a gain key moves the laws that have that gain
            kv = [(k, v) for k, v in zip(self.keys, vals) if k.kind != "gain" or k.field in rc.core.gains._fields]
            rc = cal.with_values(rc, [k for k, _ in kv], [v for _, v in kv])
            out[name] = simulate_rig(rc, self.loaded.rig.config, key, save=False).metrics
        return out

    def stiffest_rate(self, values):
        """The stiffest real rate [1/s] the rig's RK4 sub-step integrates at the key values: the same
        modes as :func:`phajax.stability.rig_modes` (friction slope at v = 0 over m, 1/τ_m, the valves'
        K·β_e/V0), in jnp so that the fit can see it (the loader checks only the case it starts from)."""
        rc = cal.with_values(next(iter(self.cases.values())), [k for k in self.keys if k.kind != "gain"],
                             [values[i] for i, k in enumerate(self.keys) if k.kind != "gain"])
        p, rig, cfg = rc.core.plant, rc.rig, self.loaded.rig.config
        g1, g2, g3, g4, g5, g6 = p.friction
        rates = [jnp.maximum(0.0, g1 * (g2 - g3) + g4 * g5 + g6) / p.m]
        if cfg.motor_dynamics:
            rates.append(1.0 / rig.actuator.motor_tau)
        if cfg.plant == "full":
            k = jnp.maximum(rig.hydraulics.charge_conductance, rig.hydraulics.relief_conductance)
            rates.append(k * p.beta_e / jnp.minimum(p.V01, p.V02))
        return jnp.max(jnp.stack([jnp.asarray(r, dtype=jnp.float64) for r in rates]))

    def residual(self, values):
        ms = self.metrics(values)
        kb = self.loaded.case.kb
        r = []
        for row in self.rows:
            m = ms[row.controller]
            if row.metric == "inside_kb":
                ratio = m.peak_abs_e1 / kb
                v = jnp.maximum(jnp.log(jnp.maximum(ratio, 1e-300)), 0.0)
            else:
                field, unit, _ = METRICS[row.metric]
                ratio = getattr(m, field) * unit / row.target
                v = jnp.log(jnp.maximum(ratio, 1e-300))
            r.append(jnp.where(m.finite & jnp.isfinite(ratio) & (ratio > 0), v, WALL))
        # the step guard: a slope past GUARD_Z, and a wall (every row WALL) where the loader would
        # refuse the case, since a run outside RK4's stability region says nothing about the rig
        z = self.stiffest_rate(values) * self.loaded.rig.config.dt
        r.append(GUARD_WEIGHT * jnp.maximum(jnp.log(z / GUARD_Z), 0.0))
        r = jnp.stack(r)
        return jnp.where(z < RK4_REAL_BOUND, r, jnp.maximum(r, WALL))

    def groups(self) -> list:
        return ["table"] * len(self.rows) + ["step guard"]

    def params(self) -> list:
        return cal.params_of(self.loaded, self.keys)


def problem(case: str, table: str, fit: str, *, raw: dict | None = None) -> TableProblem:
    """Read and check the case, the table and the keys before any simulation (CaseError on bad input)."""
    loaded = load(case) if raw is None else parse(raw)
    if loaded.rig is None:
        raise CaseError(f"case {case!r}: calibrate --table needs a [rig] case (the table's numbers are the rig's)")
    rows = read_table(table)
    keys = cal.keys_of(fit, loaded)
    # the laws as `phajax reproduce rig` runs them; the case's own law with the case's gains (--gains, --set)
    cases = controller_cases(loaded, tuple(dict.fromkeys(r.controller for r in rows)))
    if loaded.controller in cases:
        cases[loaded.controller] = RigCase(loaded.case, loaded.rig.params)
    for k in keys:
        if k.kind == "gain" and not any(k.field in rc.core.gains._fields for rc in cases.values()):
            raise CaseError(f"--fit {k.name}: no controller of the table has the gain {k.field!r}")
    return TableProblem(loaded, keys, rows, str(table), cases)


def comparison(prob: TableProblem, ms: dict) -> list:
    """Per row: the table's number, the simulated one and their ratio (inside_kb: the peak over kb)."""
    kb = float(prob.loaded.case.kb)
    out = []
    for row in prob.rows:
        m = ms[row.controller]
        if row.metric == "inside_kb":
            peak = float(m.peak_abs_e1)
            out.append({"controller": row.controller, "metric": "inside_kb", "peak_mm": peak * 1e3, "kb_mm": kb * 1e3,
                        "holds": bool(np.isfinite(peak) and peak < kb)})
        else:
            field, unit, _ = METRICS[row.metric]
            v = float(getattr(m, field)) * unit
            out.append({"controller": row.controller, "metric": row.metric, "table": row.target, "simulated": v,
                        "ratio": v / row.target})
    return out


def calibrate(prob: TableProblem, *, jacobian: str = "auto", max_evals: int = 30,
              secant_step: float = DEFAULT_SECANT_STEP, verbose=None):
    """Fit; returns (:class:`tuning.lsq.Fit`, the comparison at the start, the comparison at the optimum)."""
    params = prob.params()
    run = jax.jit(prob.metrics)
    start = comparison(prob, run(jnp.asarray([q.start for q in params])))
    try:
        f = lsq.fit(prob.residual, params, prob.groups(), jacobian=jacobian, max_nfev=max_evals,
                    secant_step=secant_step, hac=False, residual_floor=TABLE_RESOLUTION, verbose=verbose)
    except ValueError as err:
        raise CaseError(f"calibrate --table: {err} (the start case does not run the table's controllers)") from None
    xf = jnp.asarray([f.values[k.name] for k in prob.keys])
    end = comparison(prob, run(xf))
    return f, start, end, step_check(prob, xf, end)


def step_check(prob: TableProblem, values, end: list) -> dict:
    """The fitted rows again at a quarter of the sub-step: a fit that moves more than 1 % is an
    integrator artefact (the standard every optimised result here is held to)."""
    cfg = prob.loaded.rig.config
    fine = dataclasses.replace(prob, loaded=dataclasses.replace(
        prob.loaded, rig=dataclasses.replace(prob.loaded.rig, config=dataclasses.replace(cfg, dt=cfg.dt / 4))))
    again = comparison(fine, jax.jit(fine.metrics)(values))
    per_row, worst = [], 0.0
    for a, b in zip(end, again):
        if "simulated" in a:
            ch = abs(b["simulated"] / a["simulated"] - 1.0) if a["simulated"] else math.inf
            worst = max(worst, ch)
            per_row.append({"controller": a["controller"], "metric": a["metric"], "relative_change": ch})
        else:
            per_row.append({"controller": a["controller"], "metric": a["metric"], "holds": a["holds"],
                            "holds_at_quarter_step": b["holds"]})
    z = float(prob.stiffest_rate(values)) * cfg.dt
    kb_same = all(r.get("holds") == r.get("holds_at_quarter_step") for r in per_row if "holds" in r)
    return {"dt": cfg.dt, "dt_check": cfg.dt / 4, "abs_lambda_dt": z, "max_relative_change": worst,
            "kb_claims_unchanged": kb_same, "rows": per_row,
            "converged": bool(worst <= STEP_CHECK_RTOL and kb_same)}


def fit_json(prob: TableProblem, f: lsq.Fit, start: list, end: list, tolerance: float, check: dict) -> dict:
    params = prob.params()
    within = [r for r in end if "ratio" in r]
    return {
        "mode": "table",
        "table": prob.path,
        "controllers": list(prob.cases),
        **cal.fitted_values(f, params),
        "rows_start": start,
        "rows_fitted": end,
        "tolerance": tolerance,
        "all_within_tolerance": all(abs(math.log(r["ratio"])) <= math.log(1 + tolerance) for r in within),
        "worst_row": max(within, key=lambda r: abs(math.log(r["ratio"]))) if within else None,
        "kb_claims": {r["controller"]: r["holds"] for r in end if r["metric"] == "inside_kb"},
        "step_check": check,
        "cost": f.cost,
        "covariance": {"form": "White sandwich over the rows (not a time series), each row's residual counted as at "
                                f"least the table's resolution {TABLE_RESOLUTION} in ln"},
        "iterations": f.iterations,
        "residual_evaluations": f.nfev,
        "simulations": f.simulations * len(prob.cases),
        "simulations_units": "rig runs (one per controller per residual evaluation)",
        "jacobian": f.jacobian,
        "identifiability": f.identifiability,
        "success": f.success,
        "status": f.status,
        "message": f.message,
    }


def plot(prob: TableProblem, start: list, end: list, tolerance: float, out: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from phajax import plotstyle
    from phajax.io import save_figure

    rows = [(a, b) for a, b in zip(start, end) if "ratio" in a]
    labels = [f"{a['controller'].upper()} {a['metric'].split('_')[0].upper()}" for a, _ in rows]
    x = np.arange(len(rows))
    fig, ax = plotstyle.figure(figsize=(max(6.0, 0.7 * len(rows) + 2), 3.8))
    ax.axhspan(1 / (1 + tolerance), 1 + tolerance, color="0.85", label=f"within {tolerance:.0%}")
    ax.bar(x - 0.2, [a["ratio"] for a, _ in rows], 0.4, color="C7", label="start")
    ax.bar(x + 0.2, [b["ratio"] for _, b in rows], 0.4, color="C0", label="fitted")
    ax.axhline(1.0, color="k", lw=1)
    ax.set_yscale("log")
    ax.set_xticks(x, labels, rotation=45, ha="right")
    ax.set(ylabel="simulated / table", title=f"{Path(prob.path).name}: the rig against the table")
    ax.legend(loc="upper right")
    path = save_figure(fig, out / "table_fit.png")
    plt.close(fig)
    return path


def run_cli(args, raw: dict | None = None, changed: dict | None = None) -> int:
    """``phajax calibrate CASE --table TABLE.toml --fit ... --out DIR`` (phajax/cli.py picks it for --table)."""
    import time

    from phajax.io import write_json, write_text

    cal.check_args(args)
    if args.data:
        raise CaseError("--table with --data: fit either to a table of summary metrics or to run files, not both")
    if args.open_loop:
        raise CaseError("--table with --open-loop: a table's numbers come from closed-loop runs")

    prob = problem(args.case, args.table, args.fit, raw=raw)
    t0 = time.perf_counter()
    bar = cal.progress_bar(args, args.max_evals or 30)
    f, start, end, check = calibrate(prob, jacobian=args.jacobian or "auto", max_evals=args.max_evals or 30,
                                     secant_step=args.secant_step or DEFAULT_SECANT_STEP, verbose=bar.step)
    bar.close()
    wall = time.perf_counter() - t0
    out = Path(args.out)
    tol = 0.15
    fj = fit_json(prob, f, start, end, tol, check)
    write_json(out / "fit.json", fj)
    write_text(out / "calibrated.toml", cal.calibrated_toml(prob, f.values, args.case, out, f.stderr,
                                                            reliable=f.identifiability["tangent_check"]["smooth"],
                                                            changed=changed))
    plot(prob, start, end, tol, out)
    if getattr(args, "quiet", False):
        return 0 if check["converged"] else 1
    for k in f.names:
        se = f.stderr[k]
        v = f.identifiability["keys"][k]
        print(f"  {k} = {f.values[k]:.6g}" + (f" ± {se:.3g}" if se is not None else " (undetermined)")
              + ("" if v["identifiable"] else f"   NOT IDENTIFIABLE: {v['why']}"))
    print("  controller  metric     table   simulated  ratio")
    for a, b in zip(start, end):
        if "ratio" in b:
            print(f"  {b['controller'].upper():10s}  {b['metric']:9s} {b['table']:7.4g}  {b['simulated']:9.4g}  "
                  f"{b['ratio']:5.2f}   (start {a['ratio']:.2f})")
        else:
            print(f"  {b['controller'].upper():10s}  inside kb: {'holds' if b['holds'] else 'DOES NOT HOLD'} "
                  f"(peak {b['peak_mm']:.3f} mm, kb {b['kb_mm']:.3f} mm)")
    w = fj["worst_row"]
    print(f"calibrate (table, {len(prob.rows)} rows): {f.iterations} iterations, {fj['simulations']} rig runs; "
          + ("every number within 15 %" if fj["all_within_tolerance"] else
             f"NOT every number within 15 % (worst: {w['controller'].upper()} {w['metric']} {w['ratio']:.2f}×)")
          + f"; {f.message}; {wall:.1f} s -> {out}")
    print(f"step check at rig.dt / 4 = {check['dt_check']:g} s: the numbers move by at most "
          f"{check['max_relative_change']:.2%}" + ("" if check["kb_claims_unchanged"] else ", a kb claim changes")
          + ("" if check["converged"] else "; NOT CONVERGED: the fit is an integrator artefact at this rig.dt "
                                            "(refit with a smaller rig.dt)"))
    return 0 if check["converged"] else 1
