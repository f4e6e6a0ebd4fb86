"""phajax calibrate --table (issue 13, item 3): fit a rig case to a table of summary metrics.

A table is made by the rig itself at known values (noise on, the case's seed), then calibrated
from another start: the known values must come back. Bad tables are one line, exit 2, nothing
written. The shipped Table 1 file must say what the paper's Table 1 says.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phajax.case import case_file, load
from phajax.cli import main
from phajax.rig.experiment import PAPER_TABLES
from tuning import table_fit as tf

from test_calibrate import assert_each_exits_2  # noqa: E402  (tests/ is on sys.path under pytest)


def _case(path, T=1.0, friction=None):
    lines = [f'include = "{case_file("rig_case1")}"', "[sim]", f"T = {T}", f"window = [{T / 2}, {T}]"]
    if friction is not None:
        lines += ["[plant]", f"friction = {list(map(float, friction))}"]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def _table_of(case, path, controllers=("spc", "rnc", "bdc"), inside_kb=False):
    """The rig's own MAX, ISE, ITAE for ``case`` written as a table file."""
    probe = path.parent / "probe.toml"
    text = "".join(f"[{c}]\nmax_mm = 1.0\n" for c in controllers)
    probe.write_text(text)
    p = tf.problem(case, str(probe), "friction.4")
    ms = jax.jit(p.metrics)(jnp.asarray([q.start for q in p.params()]))
    lines = []
    for c in controllers:
        m = ms[c]
        lines += [f"[{c}]", f"max_mm = {float(m.max_abs_e1) * 1e3!r}", f"ise_mm2s = {float(m.ise) * 1e6!r}",
                  f"itae = {float(m.itae) * 1e3!r}"]
        if inside_kb and float(m.peak_abs_e1) < float(p.loaded.case.kb):  # a claim that holds at the truth
            lines.append("inside_kb = true")
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def test_shipped_table1_is_the_papers_table():
    rows = tf.read_table(case_file("paper_table1"))
    got = {}
    for r in rows:
        got.setdefault(r.controller, {})[r.metric] = r.target
    for c, (mx, ise, itae) in PAPER_TABLES["case1"].items():
        assert got[c] == {"max_mm": mx, "ise_mm2s": ise, "itae": itae, "inside_kb": 1.0}


def test_bad_tables_exit_2_and_write_nothing(tmp_path, capsys):
    case = _case(tmp_path / "c.toml", T=0.2)
    run = tmp_path / "r.csv"
    run.write_text("t,y,u\n0,0,0\n0.001,0,0\n")
    good = tmp_path / "good.toml"
    good.write_text("[spc]\nmax_mm = 0.3\n")
    bad = {
        "empty": ("", "no controller"),
        "unknown": ("[pid]\nmax_mm = 0.3\n", "[pid]: unknown controller"),
        "nometric": ("[spc]\ninside_kb = true\n", "[spc]: no metric"),
        "negative": ("[spc]\nmax_mm = -0.3\n", "max_mm = -0.3"),
        "entry": ("[spc]\nmax_mm = 0.3\nmse = 2\n", "unknown entry 'mse'"),
        "kbflag": ("[spc]\nmax_mm = 0.3\ninside_kb = 1\n", "inside_kb = 1"),
        "notoml": ("[spc\n", "not a TOML file"),
        "flat": ("spc = 0.3\n", "must be a table"),
    }
    cases = [(["--table", str(tmp_path / "missing.toml"), "--fit", "m"], "no such file")]
    for name, (text, words) in bad.items():
        p = tmp_path / f"{name}.toml"
        p.write_text(text)
        cases.append((["--table", str(p), "--fit", "m"], words))
    cases += [
        (["--table", str(good), "--fit", "m", "--data", str(run)], "not both"),
        (["--table", str(good), "--fit", "m", "--open-loop"], "--open-loop"),
        (["--table", str(good), "--fit", "friction.9"], "friction.9: unknown key"),
    ]
    assert_each_exits_2(case, cases, tmp_path, capsys)


@pytest.mark.slow  # 76 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_a_table_made_by_the_rig_gives_its_values_back(tmp_path):
    """The rig's own Table (three laws × MAX, ISE, ITAE, 1 s) at γ4 = 2000 N, γ6 = 3000 N·s/m; calibrated
    from γ4 × 1.6 and γ6 × 0.6: both come back within 3 % and within two of their reported standard
    errors, the rows fit, and the outputs are written. (On this 1 s horizon BDC leaves kb at the truth, so the table
    claims "inside kb" only for SPC and RNC.)"""
    truth = _case(tmp_path / "truth.toml")
    table = _table_of(truth, tmp_path / "table.toml", inside_kb=True)
    start = tmp_path / "start.toml"
    start.write_text(f'include = "{truth}"\n[plant]\nfriction = [500.0, 150.0, 30.0, 3200.0, 100.0, 1800.0]\n')
    out = tmp_path / "cal"
    assert main(["calibrate", str(start), "--table", table, "--fit", "friction.4,friction.6", "--out", str(out),
                 "--quiet", "--max-evals", "30"]) == 0
    fj = json.loads((out / "fit.json").read_text())
    for k, true in (("friction.4", 2000.0), ("friction.6", 3000.0)):
        v, se = fj["values"][k], fj["stderr"][k]
        assert abs(v / true - 1) < 0.03 and se is not None and abs(v - true) <= 2 * se, (k, v, se)
        assert fj["identifiability"]["keys"][k]["identifiable"]
    start_worst = max(abs(np.log(r["ratio"])) for r in fj["rows_start"] if "ratio" in r)
    end_worst = max(abs(np.log(r["ratio"])) for r in fj["rows_fitted"] if "ratio" in r)
    assert start_worst > 0.05 and end_worst < 0.02, (start_worst, end_worst)
    assert fj["all_within_tolerance"] and fj["kb_claims"] == {"spc": True, "rnc": True}
    assert (out / "table_fit.png").stat().st_size > 10_000
    fitted = load(out / "calibrated.toml")  # a case that runs, carrying the fitted values
    assert float(fitted.case.plant.friction.g4) == pytest.approx(fj["values"]["friction.4"], rel=1e-12)
    assert float(fitted.case.plant.friction.g6) == pytest.approx(fj["values"]["friction.6"], rel=1e-12)
    assert fj["step_check"]["converged"] and fj["step_check"]["dt_check"] == pytest.approx(fj["step_check"]["dt"] / 4)


@pytest.mark.slow
def test_rig_table_calibration_smoke(tmp_path):
    """experiments/rig_table_calibration.py on a 1 s horizon: the fit, the three fitted case files
    (each the shipped case with the fitted tables) and the evaluation against Tables 1–3."""
    from experiments import rig_table_calibration as rtc

    res = rtc.main(["--out", str(tmp_path), "--short"])
    assert set(res["cases"]) == {"case1", "case2", "case3"}
    fitted = load(tmp_path / "case2.toml")
    assert float(fitted.case.plant.friction.g4) == pytest.approx(res["values"]["friction.4"], rel=1e-12)
    assert float(fitted.rig.params.load.spring_stiffness) == float(load(case_file("rig_case2")).rig.params.load.spring_stiffness)
    for name in ("case1", "case2", "case3"):
        rows = res["cases"][name]["rows"]
        assert set(rows) == {"spc", "rnc", "bdc"} and all(np.isfinite(rows[c]["max_mm"]["mean"]) for c in rows)
    assert (tmp_path / "results.md").exists() and (tmp_path / "fit" / "fit.json").exists()


def test_the_fits_step_guard_is_the_loaders(tmp_path):
    """The rate the fit guards (jnp, at the candidate values) is the stiffest mode the case loader
    checks (phajax.stability.rig_modes), on the shipped rig and on a stiffer friction."""
    from phajax import stability

    table = tmp_path / "t.toml"
    table.write_text("[spc]\nmax_mm = 0.3\n")
    for fr in (None, [500.0, 150.0, 30.0, 2000.0, 100.0, 9000.0]):
        case = _case(tmp_path / "c.toml", T=0.2, friction=fr)
        p = tf.problem(case, str(table), "friction.6,rig.motor_tau,beta_e")
        c, rp = p.loaded.case, p.loaded.rig.params
        modes = stability.rig_modes(c.plant.friction, c.plant.m, motor_tau=rp.actuator.motor_tau,
                                    beta_e=c.plant.beta_e, V0=min(float(c.plant.V01), float(c.plant.V02)),
                                    charge_conductance=rp.hydraulics.charge_conductance,
                                    relief_conductance=rp.hydraulics.relief_conductance)
        want = max(rate for rate, _ in modes.values())
        got = float(p.stiffest_rate(jnp.asarray([q.start for q in p.params()])))
        assert got == pytest.approx(want, rel=1e-12)


@pytest.mark.slow
def test_bench_calibrate_reports_the_iteration_ratio_for_runs_and_for_a_table():
    """benchmarks/bench_calibrate.py on a 0.1 s horizon, run files and --table: JSON ratios > 1."""
    from benchmarks import bench_calibrate

    for extra in ([], ["--table"]):
        out = bench_calibrate.main(["--T", "0.1", "--repeats", "1", "--keys", "friction.4,friction.6", *extra])
        assert out["mode"] == ("table (three laws)" if extra else "closed loop")
        assert out["iteration_over_simulation"] > 1 and out["secant_iteration_over_simulation"] > 1
