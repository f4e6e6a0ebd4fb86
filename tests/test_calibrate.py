"""phajax calibrate (issue 13): run files, the least-squares machinery, recovery of known parameters.

Data are made by the rig itself with known values (pressure noise and the 5 µm encoder on), then
calibrated from another start: the known values must come back within a few reported standard
errors, and keys the data cannot identify must be reported so, not returned as confident numbers.
Short horizons (0.5 s) keep the fast tests fast; the closed-loop recovery is marked slow.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from phajax.case import case_file, load, read_case, to_toml
from phajax.cli import main
from phajax.errors import CaseError
from phajax.rig import RigCase, simulate_rig
from phajax.runs import read_run, rig_run_columns, write_run
from tuning import calibrate as cal
from tuning import lsq

TRUE = {"friction.4": 2000.0, "friction.6": 3000.0, "rig.motor_tau": 1e-3}  # rig.toml's values


def _case(path, T=0.5, friction=None, rig=None):
    lines = [f'include = "{case_file("rig_case1")}"', "[sim]", f"T = {T}", f"window = [{T / 2}, {T}]"]
    if friction is not None:
        lines += ["[plant]", f"friction = {list(map(float, friction))}"]
    lines += ["[rig]"] + [f"{k} = {v!r}" for k, v in (rig or {}).items()]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def _make_run(case_path, csv_path):
    """A rig run of the case as a data logger records it (noise and quantiser as the case says)."""
    loaded = load(case_path)
    key = jax.random.PRNGKey(loaded.rig.seed)
    res = simulate_rig(RigCase(loaded.case, loaded.rig.params), loaded.rig.config, key)
    write_run(csv_path, **rig_run_columns(res.trajectory, loaded.rig.params, key))
    return str(csv_path)


# --- run files -------------------------------------------------------------------------------------


def test_run_file_round_trip_and_bad_input(tmp_path):
    t = np.arange(11) * 1e-3
    y = 1e-3 * np.sin(t)
    p = tmp_path / "r.csv"
    write_run(p, t, y, 0.5 * np.cos(t), p1=1e6 + 0 * t, p2=1.1e6 + 0 * t)
    r = read_run(p)
    assert np.array_equal(r.t, t) and np.array_equal(r.y, y) and r.yd is None and r.channels == ("y", "p1", "p2")

    def bad(text, *words):
        q = tmp_path / "bad.csv"
        q.write_text(text)
        with pytest.raises(CaseError) as e:
            read_run(q)
        msg = str(e.value)
        assert "\n" not in msg and "bad.csv" in msg
        for w in words:
            assert w in msg, (w, msg)

    rows = "\n".join(f"{i * 1e-3!r},0.0,0.0" for i in range(5))
    bad("t,y\n0,0\n0.001,0\n0.002,0\n", "missing column 'u'")
    bad("t,y,u,q\n0,0,0,0\n", "unknown column 'q'")
    bad("t,y,u\n0,0,0\n0.001,0,0\n0.0025,0,0\n0.0035,0,0\n", "row 4", "uniform")
    bad("t,y,u\n0,0,0\n0.002,0,0\n0.001,0,0\n", "row 4", "must increase")
    bad("t,y,u\n0,0,0\n0.001,nan,0\n0.002,0,0\n", "row 3", "'y'", "finite")
    bad("t,y,u\n0,0,0\n0.001,x,0\n0.002,0,0\n", "row 3", "not a number")
    bad("t,y,u\n0,0,0\n0.001,30.0,0\n0.002,0,0\n", "row 3", "metres")
    bad("t,y,u,p1\n0,0,0,10\n0.001,0,0,10\n0.002,0,0,11\n", "'p1'", "in Pa")
    bad("t,y,u\n" + rows + "\n0.005,0.0\n", "row 7", "cells")


def test_cli_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    case = _case(tmp_path / "c.toml")
    good = tmp_path / "g.csv"
    write_run(good, np.arange(501) * 1e-3, np.zeros(501), np.zeros(501))
    nonuni = tmp_path / "n.csv"
    nonuni.write_text("t,y,u\n0,0,0\n0.001,0,0\n0.003,0,0\n0.004,0,0\n")
    noU = tmp_path / "m.csv"
    noU.write_text("t,y\n0,0\n0.001,0\n0.002,0\n")
    ms = tmp_path / "ms.csv"
    write_run(ms, np.arange(5) * 1.0, np.zeros(5), np.zeros(5))
    bigu = tmp_path / "u.csv"
    write_run(bigu, np.arange(5) * 1e-3, np.zeros(5), np.array([0, 0, 12.0, 0, 0]))
    cases = [
        (["--data", str(good), "--fit", "friction.9"], "friction.9: unknown key"),
        (["--data", str(good), "--fit", "rig.plant"], "rig.plant: not a number"),
        (["--data", str(good), "--fit", "controller.kind"], "not a number"),
        (["--data", str(good), "--fit", "rig.pressure_noise"], "noise level"),
        (["--data", str(good), "--fit", "m,m"], "named twice"),
        (["--data", str(nonuni), "--fit", "m"], "uniform"),
        (["--data", str(noU), "--fit", "m"], "missing column 'u'"),
        (["--data", str(ms), "--fit", "m"], "rig.Ts"),
        (["--data", str(bigu), "--fit", "m"], "drive's range"),
        (["--fit", "m"], "--data"),
        (["--data", str(good), "--fit", "m", "--set", "plant.m=-1"], "plant.m"),
        (["--data", str(good), "--fit", "m", "--set", "rig.nope=1"], "nope"),
    ]
    assert_each_exits_2(case, cases, tmp_path, capsys)


def assert_each_exits_2(case, cases, tmp_path, capsys):
    """Each (argv, words) of ``calibrate CASE argv``: exit 2, one line on stderr holding ``words``,
    no output folder (also used by tests/test_calibrate_table.py)."""
    for i, (argv, words) in enumerate(cases):
        out = tmp_path / f"out{i}"
        rc = main(["calibrate", case, *argv, "--out", str(out)])
        err = capsys.readouterr().err.strip()
        assert rc == 2, (argv, err)
        assert len(err.splitlines()) == 1 and words in err, (argv, err)
        assert not out.exists()


def test_set_and_gains_are_fitted_and_written_into_calibrated_toml(tmp_path):
    """``calibrate --set/--gains`` fits the case as the command line changed it, and calibrated.toml
    is that case: it carries the changes beside the fitted value, and loads to the same numbers."""
    run = _make_run(_case(tmp_path / "truth.toml"), tmp_path / "run.csv")
    start = _case(tmp_path / "start.toml")
    gains = tmp_path / "g.toml"  # the case's own gains, through a gains file
    gains.write_text(to_toml({"controller": read_case(start)["controller"]}))
    out = tmp_path / "cal"
    argv = ["calibrate", start, "--data", run, "--fit", "friction.4", "--out", str(out), "--open-loop", "--quiet",
            "--set", "rig.motor_tau=1.5e-3", "--set", "plant.friction=[500.0, 150.0, 30.0, 3000.0, 100.0, 3000.0]",
            "--gains", str(gains), "--max-evals", "8"]
    assert main(argv) == 0
    text = (out / "calibrated.toml").read_text()
    assert "motor_tau = 0.0015" in text and "command line" in text and "[controller]" in text
    fitted = load(out / "calibrated.toml")
    rc = RigCase(fitted.case, fitted.rig.params)
    fj = json.loads((out / "fit.json").read_text())
    assert float(fitted.rig.params.actuator.motor_tau) == 1.5e-3
    fr = [float(x) for x in rc.core.plant.friction]
    assert fr[:3] == [500.0, 150.0, 30.0] and fr[4:] == [100.0, 3000.0]  # --set's, kept
    assert fr[3] == pytest.approx(fj["values"]["friction.4"], rel=1e-12)  # the fitted one over it
    assert fj["values"]["friction.4"] != 3000.0


# --- the least-squares machinery ----------------------------------------------------------------------


def test_lsq_product_and_dead_parameters_are_reported_unidentifiable():
    t = jnp.linspace(0.0, 1.0, 400)
    rng = np.random.default_rng(3)
    data = 2.0 * np.exp(-3.0 * np.asarray(t)) + 0.01 * rng.standard_normal(t.size)

    def res(v):
        a, b, k, dead = v
        return (a * b * jnp.exp(-k * t) + 0.0 * dead - data) / 0.01

    ps = [lsq.Param("a", 1.0, 1e-3, 1e3), lsq.Param("b", 1.0, 1e-3, 1e3), lsq.Param("k", 1.0, 1e-3, 1e3),
          lsq.Param("dead", 1.0, 1e-3, 1e3)]
    f = lsq.fit(res, ps, ["y"] * t.size)
    keys = f.identifiability["keys"]
    assert keys["k"]["identifiable"] and abs(f.values["k"] - 3.0) < 4 * f.stderr["k"]
    assert abs(f.values["a"] * f.values["b"] - 2.0) < 0.02  # the product is determined
    for n in ("a", "b"):
        assert not keys[n]["identifiable"] and f.stderr[n] is None
    assert "b" in keys["a"]["why"] and "a" in keys["b"]["why"]
    assert not keys["dead"]["identifiable"] and "no effect" in keys["dead"]["why"]


def test_lsq_falls_back_to_the_secant_where_the_exact_tangent_is_not_finite():
    """A residual whose value is finite but whose tangent is NaN (0·∞ from √|x| at 0): "auto" takes the
    secant Jacobian there and still fits."""
    t = jnp.linspace(0.0, 1.0, 50)
    data = 3.0 * np.asarray(t)

    def res(v):
        a, c = v
        return a * t - data + 0.0 * jnp.sqrt(jnp.abs(c - 1.0))  # c starts at 1: d/dc is 0·∞

    ps = [lsq.Param("a", 1.0, 1e-3, 1e3), lsq.Param("c", 1.0, 1e-3, 1e3)]
    f = lsq.fit(res, ps, ["y"] * t.size)
    assert f.jacobian["secant"] >= 1 and "non-finite" in f.jacobian["fallback_reasons"][0]
    assert f.values["a"] == pytest.approx(3.0, rel=1e-6)


def test_jacobian_matches_central_differences(tmp_path):
    """jacfwd of the closed-loop residual against central differences in ln(value), on a smooth rig
    (ideal encoder, no noise), 0.2 s: second-order agreement. The data do not enter a Jacobian, so
    the run is a flat one (no data simulation to compile)."""
    case = _case(tmp_path / "c.toml", T=0.2, rig={"encoder_step": 0.0, "pressure_noise": 0.0})
    n = 201
    run = tmp_path / "r.csv"
    write_run(run, np.arange(n) * 1e-3, np.zeros(n), np.zeros(n), p1=np.full(n, 1e6), p2=np.full(n, 1e6))
    prob = cal.problem(case, [str(run)], "friction.4,rig.motor_tau,controller.h1")
    x0 = jnp.log(jnp.asarray([2200.0, 1.2e-3, 2.5e6]))
    rx = lambda x: prob.residual(jnp.exp(x))  # noqa: E731
    jr = jax.jit(jax.jacfwd(lambda x: (rx(x), rx(x)), has_aux=True))  # one compile: Jacobian and value
    J, _ = jr(x0)
    J = np.asarray(J)
    h = 1e-4
    for j in range(3):
        e = jnp.zeros(3).at[j].set(h)
        cd = (np.asarray(jr(x0 + e)[1]) - np.asarray(jr(x0 - e)[1])) / (2 * h)
        gap = np.linalg.norm(J[:, j] - cd) / np.linalg.norm(J[:, j])
        assert np.linalg.norm(J[:, j]) > 0 and gap < 1e-5, (j, gap)


# --- recovery -----------------------------------------------------------------------------------------


@pytest.mark.slow
def test_open_loop_recovery_on_the_full_rig(tmp_path):
    """The rig (5 µm encoder, 0.05 bar pressure noise, motor lag, valves) runs Case 1 with the known
    values; calibrate --open-loop from friction ×1.5 / ×0.67 and τ_m ×2 gets them back."""
    truth = _case(tmp_path / "truth.toml")
    run = _make_run(truth, tmp_path / "run.csv")
    start = _case(tmp_path / "start.toml", friction=[500, 150, 30, 3000, 100, 2000], rig={"motor_tau": 2e-3})
    out = tmp_path / "cal"
    assert main(["calibrate", start, "--data", run, "--fit", ",".join(TRUE), "--out", str(out), "--open-loop"]) == 0
    fj = json.loads((out / "fit.json").read_text())
    for k, v in TRUE.items():
        se = fj["stderr"][k]
        assert se is not None and se < 0.05 * v, (k, se)
        assert abs(fj["values"][k] - v) < 4 * se, (k, fj["values"][k], v, se)
        assert fj["identifiability"]["keys"][k]["identifiable"] and fj["identifiability"]["keys"][k]["reliable"]
    assert fj["iterations"] >= 1 and fj["simulations"] > fj["iterations"]
    assert set(fj["residual_rms"][0]) >= {"rms_y", "rms_p1", "rms_p2"}
    # the pressure channels' residual is the sensors' noise (0.05 bar), the position's the encoder's rounding
    assert 0.8 * 5e3 < fj["residual_rms"][0]["rms_p1"] < 1.2 * 5e3
    assert fj["residual_rms"][0]["rms_y"] < 5e-6
    assert (out / "run1_fit.png").exists()
    # calibrated.toml is a case: it loads and carries the fitted values
    fitted = load(out / "calibrated.toml")
    rc = RigCase(fitted.case, fitted.rig.params)
    for k in cal.keys_of(",".join(TRUE), fitted):
        assert cal.value_of(rc, k) == pytest.approx(fj["values"][k.name], rel=1e-12)


def test_keys_the_runs_cannot_identify_are_reported(tmp_path):
    """D and Km enter the plant only as the product D·Km (below the speed limit), the relief valve
    never opens in this run: all three are reported unidentifiable, friction.4 beside them is not."""
    truth = _case(tmp_path / "truth.toml")
    run = _make_run(truth, tmp_path / "run.csv")
    prob = cal.problem(truth, [run], "D,Km,rig.relief_conductance,friction.4", open_loop=True)
    f, _ = cal.calibrate(prob)
    keys = f.identifiability["keys"]
    assert not keys["D"]["identifiable"] and "Km" in keys["D"]["why"] and f.stderr["D"] is None
    assert not keys["Km"]["identifiable"] and "D" in keys["Km"]["why"] and f.stderr["Km"] is None
    assert not keys["rig.relief_conductance"]["identifiable"] and "no effect" in keys["rig.relief_conductance"]["why"]
    assert keys["friction.4"]["identifiable"] and f.identifiability["tangent_check"]["smooth"]
    assert abs(f.values["friction.4"] - 2000.0) < 4 * f.stderr["friction.4"]
    assert f.values["D"] * f.values["Km"] == pytest.approx(6e-6 * 4.17, rel=1e-3)


@pytest.mark.slow
def test_closed_loop_recovery_with_noise(tmp_path):
    """Closed loop (the controller replayed), ideal encoder, pressure noise on, 1 s: the known values
    come back within a few standard errors (the Newey–West ones: the closed loop's response to the
    noise is correlated in time)."""
    truth = _case(tmp_path / "truth.toml", T=1.0, rig={"encoder_step": 0.0})
    run = _make_run(truth, tmp_path / "run.csv")
    start = _case(tmp_path / "start.toml", T=1.0, friction=[500, 150, 30, 3000, 100, 2000],
                  rig={"motor_tau": 2e-3, "encoder_step": 0.0})
    prob = cal.problem(start, [run], ",".join(TRUE))
    f, _ = cal.calibrate(prob, max_evals=60)
    for k, v in TRUE.items():
        assert f.stderr[k] is not None and abs(f.values[k] - v) < 4 * f.stderr[k], (k, f.values[k], f.stderr[k])


@pytest.mark.slow
def test_calibration_demo_smoke_and_determinism(tmp_path):
    """experiments/calibration_demo.py on a short horizon; the same inputs give the same numbers."""
    from experiments import calibration_demo

    argv = ["--T", "0.3", "--only", "open", "--max-evals", "5"]
    a = calibration_demo.main(["--out", str(tmp_path / "a"), *argv])["open"]
    b = calibration_demo.main(["--out", str(tmp_path / "b"), *argv])["open"]
    assert set(a["keys"]) == {"friction.1", "friction.4", "friction.6", "rig.motor_tau"}
    for k in a["keys"]:
        assert a["keys"][k]["fitted"] == b["keys"][k]["fitted"] and a["keys"][k]["stderr"] == b["keys"][k]["stderr"]
    assert (tmp_path / "a" / "open" / "fit" / "calibrated.toml").exists()
