"""The virtual rig (issue 3): filters, quantiser, limits, full vs reduced model, convergence, cases."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import signal

from phajax import stability
from phajax.case import CaseError, case_file, default_window, load, paper_case, parse, read_case
from phajax.cli import main as cli_main
from phajax.rig import RigCase, RigConfig, simulate_rig
from phajax.rig import hydraulics, sensors
from phajax.rig.experiment import PAPER_TABLES, controller_cases
from phajax.rig.params import default_rig
from phajax.simulate import prepare, simulate

CASES = case_file("rig").parent  # the shipped cases (package data)
f = lambda x: jnp.asarray(x, dtype=float)  # noqa: E731


def ideal_rig():
    r = default_rig()
    return r._replace(sensors=r.sensors._replace(encoder_step=f(0.0), pressure_noise=f(0.0)),
                      actuator=r.actuator._replace(u_max=f(1e6), speed_max=f(1e6)),
                      hydraulics=r.hydraulics._replace(p0=f(5e6), p_charge=f(1e5), p_relief=f(1e9)))


# --- sensors ---------------------------------------------------------------------------------


def test_butterworth_is_scipys_design_and_matches_the_analogue_filter_at_low_frequency():
    Ts, fc = 1e-3, 20.0
    bq = sensors.butterworth2(f(fc), Ts)
    b, a = signal.butter(2, fc, fs=1 / Ts)
    np.testing.assert_allclose([bq.b0, bq.b1, bq.b2], b, rtol=1e-12)
    np.testing.assert_allclose([1.0, bq.a1, bq.a2], a, rtol=1e-12, atol=1e-15)
    ba, aa = signal.butter(2, 2 * np.pi * fc, analog=True)
    freqs = np.array([1.0, 5.0, 10.0, 20.0, 40.0])
    _, h_an = signal.freqs(ba, aa, worN=2 * np.pi * freqs)
    z = np.exp(-1j * 2 * np.pi * freqs * Ts)
    h_d = (float(bq.b0) + float(bq.b1) * z + float(bq.b2) * z**2) / (1 + float(bq.a1) * z + float(bq.a2) * z**2)
    # prewarped at fc: the same gain there (−3 dB); Tustin's warping stays small below fc
    np.testing.assert_allclose(abs(h_d[3]), 1 / np.sqrt(2), rtol=1e-9)
    np.testing.assert_allclose(abs(h_d[:4]), abs(h_an[:4]), rtol=2e-3)  # up to fc
    np.testing.assert_allclose(abs(h_d[4]), abs(h_an[4]), rtol=1e-2)  # an octave above: warping 0.7 %
    np.testing.assert_allclose(np.angle(h_d), np.angle(h_an), atol=np.deg2rad(3.0))
    assert np.degrees(np.angle(h_d[3])) == pytest.approx(-90.0, abs=4.0)

    # and filter_step realises that response: a 10 Hz sine comes out with |H| and the phase of H
    t = np.arange(3000) * Ts
    x = jnp.asarray(np.sin(2 * np.pi * 10.0 * t))
    _, y = jax.lax.scan(lambda st, xi: sensors.filter_step(bq, st, xi)[::-1], sensors.filter_init(bq, f(0.0)), x)
    y = np.asarray(y)[1000:]
    h10 = h_d[2]
    expect = abs(h10) * np.sin(2 * np.pi * 10.0 * t[1000:] + np.angle(h10))
    np.testing.assert_allclose(y, expect, atol=1e-6)


def test_filter_starts_at_rest_on_its_input():
    bq = sensors.butterworth2(f(20.0), 1e-3)
    st = sensors.filter_init(bq, f(3.5))
    for _ in range(5):
        y, st = sensors.filter_step(bq, st, f(3.5))
        assert float(y) == pytest.approx(3.5, rel=1e-12)


def test_quantiser_rounds_to_counts_and_passes_gradients_through():
    q = f(5e-6)
    y = jnp.linspace(-1e-3, 1e-3, 1001)
    yq = sensors.quantise(y, q)
    np.testing.assert_allclose(np.asarray(yq / q), np.round(np.asarray(yq / q)), atol=1e-9)
    assert float(jnp.max(jnp.abs(yq - y))) <= 0.5 * 5e-6 * (1 + 1e-9)
    assert float(jax.grad(lambda v: sensors.quantise(v, q))(f(1.23e-4))) == 1.0
    assert float(sensors.quantise(f(1.234567e-4), f(0.0))) == 1.234567e-4


def test_pressure_readings_are_clipped_to_the_range_and_seeded():
    s = default_rig().sensors._replace(pressure_noise=f(1e5))
    key = jax.random.PRNGKey(7)
    r1, r2 = sensors.pressure_readings(s, f(-5e5), f(2e7), key, 3)
    assert float(r1) == 0.0 and float(r2) == float(s.pressure_range)
    a = sensors.pressure_readings(s, f(1e6), f(1e6), key, 3)
    b = sensors.pressure_readings(s, f(1e6), f(1e6), key, 3)
    c = sensors.pressure_readings(s, f(1e6), f(1e6), key, 4)
    assert float(a[0]) == float(b[0]) and float(a[0]) != float(c[0])


# --- plant -------------------------------------------------------------------------------------


def test_full_model_reduces_to_eq10_when_the_valves_are_shut():
    p = paper_case("spc").case.plant
    rig = ideal_rig()
    rng = np.random.default_rng(0)
    for _ in range(20):
        y, v = rng.uniform(-0.03, 0.03), rng.uniform(-0.1, 0.1)
        p1, p2 = rng.uniform(2e6, 8e6, 2)
        u = rng.uniform(-3, 3)
        x = hydraulics.RigPlantState(f(y), f(v), f(p1), f(p2), f(0.0))
        full = hydraulics.rhs(p, rig, f(0.3), x, f(u), plant="full", motor=False)
        red = hydraulics.rhs(p, rig, f(0.3), x, f(u), plant="reduced", motor=False)
        np.testing.assert_allclose(float(full.p1 - full.p2), float(red.p1 - red.p2), rtol=1e-10)
        assert float(full.x2) == float(red.x2)
        # and (10) itself: ε·ẋ3 = b1·u − b2·x2 − b3·x3 with the core's coefficients
        from phajax.plant import PlantState, rhs as core_rhs

        core = core_rhs(p, f(0.3), PlantState(f(y), f(v), f(p1 - p2)), f(u))
        np.testing.assert_allclose(float(red.p1 - red.p2), float(core.x3), rtol=1e-10)
        np.testing.assert_allclose(float(red.x2), float(core.x2), rtol=1e-12)


def test_full_and_reduced_rigs_agree_in_closed_loop_with_limits_inactive():
    case = paper_case("spc").case
    cfg = RigConfig(T=1.0, dt=2.5e-4, window=(0.5, 1.0), filters=False)  # the paper's friction: |λ|·dt = 0.82
    a = simulate_rig(RigCase(case, ideal_rig()), cfg).trajectory
    b = simulate_rig(RigCase(case, ideal_rig()), dataclasses.replace(cfg, plant="reduced")).trajectory
    np.testing.assert_allclose(np.asarray(a.y), np.asarray(b.y), atol=1e-9)
    np.testing.assert_allclose(np.asarray(a.p1 - a.p2), np.asarray(b.p1 - b.p2), rtol=1e-6, atol=1.0)


def _open_loop(p, rig, u, T, spring=1e8, dt=2.5e-4):
    rig = rig._replace(load=rig.load._replace(spring_stiffness=f(spring), spring_compression0=f(0.0)))
    x0, unravel = jax.flatten_util.ravel_pytree(hydraulics.initial_state(p, rig, f(0.0), f(0.0), f(0.0)))

    def fn(t, xv, _):
        return jax.flatten_util.ravel_pytree(hydraulics.rhs(p, rig, t, unravel(xv), f(u), plant="full", motor=False))[0], None

    from phajax.skeleton import rk4_step

    def body(x, k):
        x, _ = rk4_step(fn, k * dt, x, dt, (None, None, None))
        return x, unravel(x)

    _, xs = jax.lax.scan(body, x0, jnp.arange(round(T / dt), dtype=float))
    return xs


def test_relief_valve_caps_the_pressure_and_the_charge_valve_feeds_the_low_side():
    import jax.flatten_util  # noqa: F401

    p = paper_case("spc").case.plant
    rig = default_rig()
    h = rig.hydraulics
    xs = _open_loop(p, rig, 5.0, 0.5)  # the pump pushes against a near-rigid spring (a wall)
    flow = float(p.D * p.Km * 5.0)
    cap = float(h.p_relief) + flow / float(h.relief_conductance)
    assert float(jnp.max(xs.p1)) <= cap * (1 + 1e-3)
    assert float(jnp.max(xs.p1)) > float(h.p_relief)  # it does reach the valve
    assert float(jnp.min(xs.p2)) >= float(h.p_charge) - flow / float(h.charge_conductance) * 1.001
    # without the valves the pressure would climb far above
    shut = rig._replace(hydraulics=h._replace(relief_conductance=f(0.0)))
    assert float(jnp.max(_open_loop(p, shut, 5.0, 0.5).p1)) > 3 * cap


def test_saturation_and_speed_limit_bound_what_the_drive_gets():
    case = paper_case("spc").case
    rig = default_rig()
    # limits that bind: this loop asks for at most 0.70 V (DOBs reading H(u)); K_m·0.5 V = 2.1 rev/s > 1.5
    rig = rig._replace(actuator=rig.actuator._replace(u_max=f(0.5), speed_max=f(1.5)))
    res = simulate_rig(RigCase(case, rig), RigConfig(T=1.0, dt=2.5e-4, window=(0.5, 1.0)))
    u = np.asarray(res.trajectory.signals.u)
    assert np.max(np.abs(u)) == pytest.approx(0.5)  # the limit is reached and never exceeded
    assert float(res.metrics.max_abs_u) <= 0.5
    omega = np.abs(np.asarray(res.trajectory.rig.omega))
    assert np.max(omega) == pytest.approx(1.5) and np.max(omega) <= 1.5 + 1e-12


# --- the sampled loop ---------------------------------------------------------------------------


def test_sampled_loop_converges_to_the_continuous_one_as_Ts_shrinks():
    lc = paper_case("spc", T=1.0, window=[0.5, 1.0])
    core = simulate(lc.case, lc.config).trajectory
    errs = []
    for Ts in (1e-3, 5e-4, 2.5e-4, 1.25e-4):
        cfg = RigConfig(T=1.0, Ts=Ts, dt=min(Ts, 2.5e-4), window=(0.5, 1.0), plant="reduced", filters=False)
        tr = simulate_rig(RigCase(lc.case, ideal_rig()), cfg).trajectory
        stride = round(1e-3 / Ts)
        errs.append(float(np.max(np.abs(np.asarray(tr.signals.e1)[::stride] - np.asarray(core.signals.e1)))))
    # first order in Ts (zero-order hold, backward differences): halving Ts about halves the gap
    ratios = np.array(errs[:-1]) / np.array(errs[1:])
    assert np.all(ratios > 1.6), (errs, ratios)
    assert errs[-1] < 0.2 * errs[0]


def test_why_the_rig_does_not_discretise_the_z_form():
    """The design argument of rig/loop.py's docstring, not a test of the rig's code (the rig's own
    DOB is tested in tests/test_rig_loop.py): discretising the core's z-auxiliary form exactly for
    held v and Δp scales the rate part of d̂1 by l1·Ts/(1 − e^{−l1·Ts}), 2.31 at l1·Ts = 2, where
    the difference form the rig uses is unbiased."""
    Ts, l1, a = 1e-3, 2000.0, 0.7  # samples of v(t) = a·t under Δp = 0: the true d1 is a
    e = np.exp(-l1 * Ts)
    d_hat, z = 0.0, 0.0
    for k in range(1, 200):
        v_prev, v = a * (k - 1) * Ts, a * k * Ts
        d_hat = e * d_hat + (1 - e) * (v - v_prev) / Ts
        z = e * z - (1 - e) * l1 * v_prev
        z_hat = z + l1 * v
    assert d_hat == pytest.approx(a, rel=1e-9)
    assert z_hat == pytest.approx(a * l1 * Ts / (1 - e), rel=1e-6) and z_hat > 2.3 * a


def test_same_seed_same_numbers_other_seed_other_numbers():
    lc = load(CASES / "rig_case1.toml")
    rc = RigCase(lc.case, lc.rig.params)
    cfg = dataclasses.replace(lc.rig.config, T=0.5, window=(0.25, 0.5))
    a = simulate_rig(rc, cfg, jax.random.PRNGKey(1), save=False).metrics
    b = simulate_rig(rc, cfg, jax.random.PRNGKey(1), save=False).metrics
    c = simulate_rig(rc, cfg, jax.random.PRNGKey(2), save=False).metrics
    assert float(a.ise) == float(b.ise) and float(a.max_abs_e1) == float(b.max_abs_e1)
    assert float(a.ise) != float(c.ise)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_each_rig_case_runs_on_a_short_horizon(n):
    lc = load(CASES / f"rig_case{n}.toml")
    cfg = dataclasses.replace(lc.rig.config, T=1.0, window=(0.5, 1.0))
    res = simulate_rig(RigCase(lc.case, lc.rig.params), cfg, jax.random.PRNGKey(lc.rig.seed), save=False)
    assert bool(res.metrics.finite)
    assert not bool(res.metrics.violated)
    assert 0 < float(res.metrics.max_abs_e1) < float(lc.case.kb)


def test_rig_cases_share_one_calibrated_rig():
    raws = [load(CASES / f"rig_case{n}.toml") for n in (1, 2, 3)]
    for lc in raws[1:]:
        assert lc.case.plant == raws[0].case.plant or jax.tree.all(
            jax.tree.map(lambda a, b: bool(a == b), lc.case.plant, raws[0].case.plant))
        assert float(lc.case.gains.h1) == float(raws[0].case.gains.h1)
        s0, s1 = raws[0].rig.params.sensors, lc.rig.params.sensors
        assert all(float(a) == float(b) for a, b in zip(s0, s1))


# --- CLI and bad input ---------------------------------------------------------------------------


def test_simulate_cli_runs_a_rig_case(tmp_path):
    case = tmp_path / "c.toml"
    case.write_text(f'include = "{CASES / "rig_case1.toml"}"\n[sim]\nT = 0.5\nwindow = [0.25, 0.5]\n')
    assert cli_main(["simulate", str(case), "--out", str(tmp_path / "o")]) == 0
    rep = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert rep["finite"] and rep["max_mm"] > 0
    z = np.load(tmp_path / "o" / "trajectory.npz")
    assert {"y_meas", "v_meas", "u_star", "p1", "p2", "e1_true"} <= set(z.files)


@pytest.mark.parametrize("rig, key", [
    ("filter_hz = 600.0", "rig.filter_hz"),
    ("Ts = 1.1e-3", "rig.Ts"),
    ("pressure_noise = -1.0", "rig.pressure_noise"),
    ("encoder_step = 0.01", "rig.encoder_step"),
    ("u_max = 0.0", "rig.u_max"),
    ("cylinder_leak_fraction = 1.5", "rig.cylinder_leak_fraction"),
    ("plant = \"half\"", "rig.plant"),
    ("bogus = 1", "rig.bogus"),
])
def test_bad_rig_input_is_one_line_exit_2_nothing_written(tmp_path, capsys, rig, key):
    case = tmp_path / "c.toml"
    case.write_text(f"[sim]\nT = 0.5\nwindow = [0.25, 0.5]\n[rig]\n{rig}\n")
    out = tmp_path / "o"
    assert cli_main(["simulate", str(case), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert key in err and len(err.splitlines()) == 1
    assert not out.exists()


@pytest.mark.slow  # a smoke run of a study or a second path (CI time; run with --runslow)
def test_rig_reproduction_smoke(tmp_path):
    from experiments import rig_reproduction

    res = rig_reproduction.main(tmp_path, repeats=2, T=0.3)
    for case in ("case1", "case2", "case3"):
        assert (tmp_path / f"{case}_errors.png").stat().st_size > 0
        rows = res[case]["rows"]
        assert set(rows) == {"spc", "rnc", "bdc"}
        assert all(r["finite"] for r in rows.values())
        # two noise seeds differ (SPC's measured error can be seed-independent: with its tiny
        # pressure gain k2 the noise rarely moves the quantised position by a count)
        assert max(r["ise_mm2s"]["sd"] for r in rows.values()) > 0
        # the paper's ordering, which docs/reproduction.md finds on the 20 s runs, holds already over
        # this short window, on every index the script checks
        claims = res[case]["claims"]
        assert claims["MAX ordering SPC < RNC < BDC"] and claims["ISE ordering SPC < RNC < BDC"], claims
        mx = [rows[n]["max_mm"]["mean"] for n in ("spc", "rnc", "bdc")]
        assert mx[0] < mx[1] < mx[2] and rows["spc"]["left_kb_runs"] == 0
        assert rows["spc"]["peak_mm"] < 1.2  # SPC inside kb in every case and seed
    # Case 1: BDC leaves kb in both seeds (as in the 20 s run), so "all three inside" is reported false
    r1 = res["case1"]["rows"]
    assert r1["bdc"]["left_kb_runs"] == 2 and r1["rnc"]["left_kb_runs"] == 0
    assert res["case1"]["claims"]["all three stay inside kb"] is False
    assert "Case 3" in (tmp_path / "tables.md").read_text()
    assert cli_main(["reproduce", "rig", "--out", str(tmp_path / "cli"), "--T", "0.3", "--repeats", "0"]) == 2


@pytest.mark.slow  # a smoke run of a study or a second path (CI time; run with --runslow)
def test_rig_calibration_smoke(tmp_path):
    from experiments import rig_calibration

    res = rig_calibration.run(rig_calibration.SMOKE_GRID, T=1.0, out=tmp_path)
    assert len(res["loss"]) == 2 and res["best"]["s_h"] in (10.0, 20.0)
    # the calibration it writes, loaded as a case file over rig_case1 and simulated directly, gives
    # the metrics and the loss the grid search reports for its best point
    case = tmp_path / "best.toml"
    toml = (tmp_path / "calibration.toml").read_text()
    friction, rest = toml.split("\n", 1)
    case.write_text(f'include = "{CASES / "rig_case1.toml"}"\n[plant]\n{friction}\n{rest}'
                    "[sim]\nT = 1.0\nwindow = [0.8, 1.0]\n")
    lc = load(case)
    assert float(lc.case.gains.h1) == res["best"]["h1"]
    loss = 0.0
    for name, rc in controller_cases(lc).items():
        m = simulate_rig(rc, lc.rig.config, jax.random.PRNGKey(lc.rig.seed), save=False).metrics
        got = res["best_metrics"][name]
        direct = (float(m.max_abs_e1) * 1e3, float(m.ise) * 1e6, float(m.itae) * 1e3)
        np.testing.assert_allclose([got["max_mm"], got["ise_mm2s"], got["itae"]], direct, rtol=1e-9, err_msg=name)
        loss += float(np.sum(np.log(np.array(direct) / np.array(PAPER_TABLES["case1"][name])) ** 2))
    assert res["best"]["loss"] == pytest.approx(loss, rel=1e-9)
    assert min(res["loss"]) == pytest.approx(loss, rel=1e-9)


def test_rig_gradient_check_smoke(tmp_path):
    from experiments import rig_gradient_check

    res = rig_gradient_check.run(T=0.2, steps=(3e-2, 1e-4))
    v = res["variants"]
    quiet = v["sampled loop, filters, full plant (no noise, quantiser, limits or valves)"]
    assert quiet["relative_gap"]["0.0001"] < 1e-3  # smooth: the exact derivative is the limit
    # the calibrated rig (noise dithers the quantiser): the straight-through derivative follows the
    # cost's trend over a 3 % change of k1
    assert v["the calibrated rig"]["relative_gap"]["0.03"] < 0.1


@pytest.mark.slow  # both gradients, held-out, unseen cases and the quarter-step check: 3–4 min on 2 shared cores
def test_rig_tuning_study_smoke(tmp_path):
    from experiments import rig_tuning

    res = rig_tuning.run(tmp_path, steps=1, samples=1, val_samples=1, n_held=8, T=0.5, repeats=1, chunk=8,
                         grad="fwd,secant", check=2)
    labels = ("paper", "tuned_fwd", "tuned_secant")
    assert (tmp_path / "results.md").exists()
    for label in labels:
        h = res["held_out"][label]
        assert h["n"] == 8 and h["finite"] and np.isfinite(h["robust_cost"])
        assert set(res["step_check"][label]) >= {"held_out", "case1", "case2", "case3", "worst"}
    assert set(res["unseen_cases"]) == {"case2", "case3"}
    for g in ("fwd", "secant"):
        tuned = load(CASES / "rig_case1.toml", gains=tmp_path / f"gains_{g}.toml")
        assert tuned.controller == "spc"
        assert ({k: float(v) for k, v in zip(tuned.case.gains._fields, tuned.case.gains)}
                == pytest.approx(res["gains"][f"tuned_{g}"]))
        # the evaluation count: a secant gradient runs 1 + 2·6 costs per plant, a forward one 1
        e = res["tuning"][g]["evaluations"]
        assert e["grad_calls"] >= 1 and e["grad_plant_runs"] == e["grad_plants"] * (13 if g == "secant" else 1)
        # the tuner's claim: the gains it returns have the lowest validation cost it saw, below the
        # start's whenever it moved
        hist = json.loads((tmp_path / f"history_{g}.json").read_text())
        vals = {e["step"]: e["val_cost"] for e in hist["history"] if "val_cost" in e}
        assert 0 in vals and vals[hist["best_step"]] == min(vals.values())
        if hist["best_step"] > 0:
            assert vals[hist["best_step"]] < vals[0] and res["gains"][f"tuned_{g}"] != res["gains"]["paper"]
        else:
            assert res["gains"][f"tuned_{g}"] == pytest.approx(res["gains"]["paper"])
    # the quarter-step check compares two different runs: at dt/4 with the paper's gains, a plain
    # simulate of the nominal case 1 gives the fine numbers the check reports
    lc = load(CASES / "rig_case1.toml")
    cfg = dataclasses.replace(lc.rig.config, T=0.5, window=default_window(0.5, lc.rig.config.window, start=0.5))
    fine = simulate_rig(controller_cases(lc, ("spc",))["spc"], dataclasses.replace(cfg, dt=cfg.dt / 4),
                        jax.random.PRNGKey(lc.rig.seed), save=False).metrics
    assert res["step_check"]["paper"]["case1"]["ise_mm2s"][1] == pytest.approx(float(fine.ise) * 1e6, rel=1e-12)


@pytest.mark.slow
def test_rig_dob_u_study_reads_the_shipped_case(tmp_path):
    """experiments/rig_dob_u.py: its H(u) row at the shipped DOB scale is a plain run of the shipped
    case, and the raw-u row is a different run."""
    from experiments import rig_dob_u

    res = rig_dob_u.run(T=0.5, cases=("case1",), scales=(5.0,), out=tmp_path)
    assert (tmp_path / "results.md").exists()
    lc = load(CASES / "rig_case1.toml")
    assert (float(lc.case.gains.h1), float(lc.case.gains.h2)) == (5 * rig_dob_u.H_SIM[0], 5 * rig_dob_u.H_SIM[1])
    cfg = dataclasses.replace(lc.rig.config, T=0.5, window=default_window(0.5, lc.rig.config.window, start=0.5))
    rows = {(r["law"], r["dob_u_filtered"]): r for r in res["rows"]}
    for law, rc in controller_cases(lc).items():
        m = simulate_rig(rc, cfg, jax.random.PRNGKey(lc.rig.seed), save=False).metrics
        assert rows[(law, True)]["max_mm"] == pytest.approx(float(m.max_abs_e1) * 1e3, rel=1e-12)
        assert rows[(law, True)]["ise_mm2s"] == pytest.approx(float(m.ise) * 1e6, rel=1e-12)
        assert rows[(law, False)]["ise_mm2s"] != rows[(law, True)]["ise_mm2s"]


# --- the step guard (phajax/stability.py, issue 17) ----------------------------------------------


def _rig_raw(dt, **plant):
    raw = read_case(CASES / "rig_case1.toml")
    raw["rig"] = {**raw["rig"], "dt": dt}
    raw["plant"] = {**raw["plant"], **plant}
    return raw


def test_step_guard_rig_accepts_inside_and_refuses_outside_rk4s_bound():
    # the calibrated friction: (500·120 + 2000·100 + 3000)/8 = 32,875 1/s; bound 2.785/32,875 = 8.47e-5 s
    assert stability.friction_rate([500, 150, 30, 2000, 100, 3000], 8.0) == pytest.approx(32875.0)
    parse(_rig_raw(6.25e-5))  # |λ|·dt = 2.05: accepted
    parse(_rig_raw(5e-5, m=4.8))  # 263,000/4.8·5e-5 = 2.74: accepted, just inside
    with pytest.raises(CaseError) as e:
        parse(_rig_raw(1e-4))  # 3.29: refused
    msg = str(e.value)
    assert len(msg.splitlines()) == 1 and "rig.dt" in msg and "plant.friction" in msg and "plant.m" in msg
    with pytest.raises(CaseError, match="rig.dt"):
        parse(_rig_raw(5e-5, m=4.6))  # 2.86: refused
    # the old default sub-step on this rig: |λ|·dt = 8.2, the integrator artefact
    with pytest.raises(CaseError, match="8.22 > 2.785"):
        parse(_rig_raw(2.5e-4))


def test_step_guard_takes_the_worst_plant_of_the_uncertainty():
    raw = _rig_raw(5e-5)
    raw["uncertainty"] = {"m": {"dist": "uniform", "low": 7.0, "high": 9.0}}
    parse(raw)  # 32,875·8/7·5e-5 = 1.88
    raw["uncertainty"]["m"]["low"] = 4.6  # 2.86
    with pytest.raises(CaseError, match="worst plant of \\[uncertainty\\]"):
        parse(raw)


def test_step_guard_core_each_side_and_the_papers_cases_pass():
    for name in ("spc", "rnc", "bdc"):
        paper_case(name)  # the shipped core cases: friction 0.82, l1 0.5 at 0.25 ms
    parse({"sim": {"dt": 8e-4, "sample_dt": 8e-4, "T": 0.8, "window": [0.4, 0.8]}})  # friction 3288 1/s: 2.63
    with pytest.raises(CaseError, match="sim.dt.*plant.friction"):
        parse({"sim": {"dt": 1e-3, "T": 1.0, "window": [0.5, 1.0]}})  # 3.29
    # the DOB rate l1 = beta_e/h1 (a fast observer): each side of the bound at dt = 0.25 ms
    l1 = float(prepare(paper_case("spc").case).l1)
    h1 = float(paper_case("spc").case.gains.h1)
    parse({"controller": {"kind": "spc", "h1": h1 * l1 / 1.0e4}})  # l1 = 1e4 1/s: 2.5
    with pytest.raises(CaseError, match="sim.dt.*controller.h1"):
        parse({"controller": {"kind": "spc", "h1": h1 * l1 / 1.2e4}})  # 3.0
    # BDC's filters 1/tau
    parse({"controller": {"kind": "bdc", "tau1": 1e-4}})  # 1e4 1/s: 2.5
    with pytest.raises(CaseError, match="controller.tau1"):
        parse({"controller": {"kind": "bdc", "tau1": 8e-5}})  # 3.1


def test_dob_u_filter_switch():
    lc = load(CASES / "rig_case1.toml")
    rc = RigCase(lc.case, lc.rig.params)
    cfg = dataclasses.replace(lc.rig.config, T=0.3, window=(0.1, 0.3))
    key = jax.random.PRNGKey(1)
    assert cfg.dob_u_filtered  # the rig's default since issue 17
    raw = simulate_rig(rc, dataclasses.replace(cfg, dob_u_filtered=False), key, save=False).metrics
    filt = simulate_rig(rc, cfg, key, save=False).metrics
    assert bool(filt.finite) and float(filt.ise) != float(raw.ise)
    # without filters there is nothing to filter u with: the switch does nothing
    off = dataclasses.replace(cfg, filters=False)
    a = simulate_rig(rc, off, key, save=False).metrics
    b = simulate_rig(rc, dataclasses.replace(off, dob_u_filtered=True), key, save=False).metrics
    assert float(a.ise) == float(b.ise)


def test_rig_convergence_smoke(tmp_path):
    from experiments import rig_convergence

    res = rig_convergence.run(dts=(1e-4, 5e-5, 2.5e-5), cases=("case1",), names=("spc",), T=0.2, log=lambda *_: None)
    r = res["cases"]["case1"]["spc"]
    assert res["reference_dt"] == 2.5e-5 and len(r["values"]) == 3
    # inside RK4's stability bound the position converges; at 1e-4 (|λ|·dt = 3.3) it does not
    assert r["y_gap_m"][1] < 1e-3 * r["y_gap_m"][0]
    assert "| 1 | SPC | MAX |" in rig_convergence.markdown(res)
