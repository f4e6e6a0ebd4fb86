"""Every experiment script runs on a short horizon, plotting into a temporary folder."""

import dataclasses
import json
import math

import numpy as np
import pytest

from phajax.cli import main as cli_main


def _check_paper_sim_claims(summary, T, ordering=True):
    """The claims of section 5.1 that paper_simulation computes, on its horizon: all three inside kb
    (checked again by a direct simulation), Lemma 1's bounds along SPC's trajectory, and Theorem 1
    failing by eight orders of magnitude; with ``ordering``, SPC < RNC < BDC on every index."""
    from phajax import paper_case, simulate

    rows = summary["controllers"]
    assert set(rows) == {"spc", "rnc", "bdc"} and summary["T_s"] == T
    window = summary["window_s"]
    for name, r in rows.items():
        assert r["finite"] and not r["violated"], name
        res = simulate(*(lambda lc: (lc.case, lc.config))(paper_case(name, T=T, window=window)))
        direct = float(np.max(np.abs(np.asarray(res.trajectory.signals.e1)))) / 1.2e-3
        assert r["max_abs_e1_over_kb_all_t"] == pytest.approx(direct, rel=1e-12), name
        assert 0 < direct < 1.0, name
        assert r["max_mm"] == pytest.approx(float(res.metrics.max_abs_e1) * 1e3, rel=1e-12)
    chk = summary["spc_lemma1_theorem1"]
    assert chk["condition_38_holds"] and chk["rho_max_38"] == pytest.approx(0.06, rel=1e-12)
    for k in ("max_abs_s_over_rho", "max_abs_e1_over_kb", "max_abs_e2_over_bound"):
        assert 0 < chk[k] < 1.0, k
    assert chk["e2_bound_m_per_s"] == pytest.approx(50.0 * 2 * 1.2e-3, rel=1e-12)
    assert not chk["theorem1_holds"] and chk["theorem1_norm_P"] == pytest.approx(5.18e8, rel=1e-3)
    if ordering:
        for k in ("max_mm", "ise_mm2s", "itae"):
            assert rows["spc"][k] < rows["rnc"][k] < rows["bdc"][k], (k, {n: r[k] for n, r in rows.items()})


def test_paper_simulation_short(tmp_path):
    from experiments import paper_simulation

    summary = paper_simulation.main(tmp_path, T=1.0)
    for f in ("fig3_tracking.png", "fig4_errors.png", "fig5_spc_states.png", "fig6_dob.png", "fig7_input.png",
              "table.md", "table.json"):
        assert (tmp_path / f).stat().st_size > 0, f
    on_disk = json.loads((tmp_path / "table.json").read_text())
    _check_paper_sim_claims(on_disk, 1.0)
    from phajax.io import json_safe

    assert on_disk == json.loads(json.dumps(json_safe(summary)))  # what main returns is what it wrote


@pytest.mark.slow  # about a minute on 2 cores: the three 20 s runs of section 5.1
def test_paper_simulation_20s_claims(tmp_path):
    from experiments import paper_simulation

    summary = paper_simulation.main(tmp_path, T=20.0)
    assert summary["window_s"] == [16.0, 20.0]
    _check_paper_sim_claims(summary, 20.0)
    # the numbers docs/reproduction.md reports
    rows = summary["controllers"]
    assert [round(rows[n]["max_mm"], 3) for n in ("spc", "rnc", "bdc")] == [0.020, 0.057, 0.080]


def test_reproduce_paper_sim_cli_short(tmp_path):
    assert cli_main(["reproduce", "paper-sim", "--out", str(tmp_path), "--T", "0.5"]) == 0
    table = json.loads((tmp_path / "table.json").read_text())
    assert table["window_s"] == [0.4, 0.5]
    _check_paper_sim_claims(table, 0.5, ordering=False)
    md = (tmp_path / "table.md").read_text()
    for name in ("SPC", "RNC", "BDC"):
        r = table["controllers"][name.lower()]
        assert f"| {name} | {r['max_mm']:.4f} |" in md


@pytest.mark.slow  # a study's or benchmark's smoke run (10-28 s): out of CI for the suite's time
def test_convergence_study_short(tmp_path):
    from experiments import convergence_study

    res = convergence_study.main(tmp_path, T=0.2, substeps=(2, 4, 8))
    assert (tmp_path / "convergence.png").exists()
    for name, r in res.items():
        errs = [x["vs_radau_max_abs_diff_mm"] for x in r["runs"]]
        assert errs[-1] < 1e-3 * r["radau"]["max_abs_e1_mm"]


@pytest.mark.slow  # a smoke run of a study or a second path (CI time; run with --runslow)
def test_robustness_study_short(tmp_path):
    from experiments import robustness

    from phajax import uncertainty as unc
    from phajax.case import parse
    from phajax.simulate import simulate

    rows = robustness.run(tmp_path, samples=16, T=0.3, chunk=8)
    assert set(rows) == {"spc", "rnc", "bdc"}
    for name, s in rows.items():
        assert s["samples"] == 16 and (tmp_path / name / "violation_map.png").exists()
        z = np.load(tmp_path / name / "samples.npz")
        failed = z["violated"] | ~z["finite"]
        assert s["violations"] == int(failed.sum())
        assert s["peak_mm"]["max"] == float(np.max(z["peak_mm"]))
        # the worst sample, simulated again directly from its drawn plant, has the peak reported
        worst = s["worst"][0]
        lc = parse({"controller": {"kind": name}, "sim": {"T": 0.3, "window": [0.24, 0.3]},
                    "uncertainty": robustness.uncertainty()})
        spec = unc.parse(lc.uncertainty, lc.case, require=True)
        batch = unc.apply(lc.case, unc.draw(spec, np.array([worst["index"]]), 16))
        m = simulate(unc.index_case(batch, 0), lc.config, save=False).metrics
        assert worst["peak_mm"] == pytest.approx(float(m.peak_abs_e1) * 1e3, rel=1e-9)
        assert worst["params"]["m"] == float(batch.params["m"][0])
    md = (tmp_path / "robustness.md").read_text()
    assert all(f"| {n.upper()} | 16 | {rows[n]['violations']} |" in md for n in rows)


@pytest.mark.slow  # kept out of CI for the suite's time (docs: run with --runslow)
def test_tuning_tail_probes_breach_runs_and_tail_step(tmp_path):
    import jax.numpy as jnp

    from experiments import tuning_study as ts
    from experiments import tuning_tail_probes as tp
    import phajax.controllers.spc as spc

    gains = {"k1": 1e5, "k2": 5e-10, "h1": 5e5, "h2": 1e6, "rho": 0.01, "r": 50.0}
    # two plants that start outside the barrier (s(0) = v(0) > rho) and one inside
    values = {"initial.v": np.array([0.015, 0.0, 0.02])}
    rows = tp.breach_runs(gains, values, settings=((2.5e-4, None), (1.25e-4, 1e-6)), T=0.05)
    assert [r["breached"] for r in rows] == [2, 2]  # a breach at t = 0 is no matter of dt or clip
    assert rows[1]["barrier_clip"] == 1e-6 and spc.BARRIER_CLIP == rows[0]["barrier_clip"]  # restored
    assert all(r["first_breach_s"][0] == 0.0 and math.isinf(r["first_breach_s"][1]) for r in rows)
    # the secant step on a claim run's pick, at the smoke setting with a 4-plant screen
    cfg = dataclasses.replace(ts.SMOKE, T=0.1)
    g = {k: float(v) for k, v in zip(ts._loaded("spc", cfg).case.gains._fields, ts._loaded("spc", cfg).case.gains)}
    claim = tmp_path / "claim"
    claim.mkdir()
    (claim / "claim.json").write_text(json.dumps({"config": {**dataclasses.asdict(cfg), "screen": 4},
                                                  "heldout": {tp.PICK: {"gains": g}},
                                                  "run": {"tuner_history": []}}))
    out = tp.tail_step(claim, steps=1)
    assert isinstance(out["start"]["screen_breached"], int) and np.isfinite(out["secant_grad_norm"])
    assert len(out["steps"]) == 1 and ("cost" in out["steps"][0]) == out["steps"][0]["accepted"]
    assert jnp.isfinite(out["fwd_grad_norm"])


@pytest.mark.slow  # 28 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_batch_shape_short_is_bit_identical_where_nothing_is_chaotic():
    """experiments/batch_shape.py on 0.2 s: one batch of 16 and two of 8 give the same bits."""
    from experiments import batch_shape

    res = batch_shape.main(["--n", "16", "--T", "0.2"])
    assert res["bit_identical"] and res["max_rel_diff"] == 0.0 and res["n"] == 16


@pytest.mark.slow  # a short rig tune and nine rig runs (about 40 s): out of CI for the suite's time
def test_rig_scenario_tuning_short_tunes_on_the_rig_and_judges_on_all_three_cases(tmp_path):
    """experiments/rig_scenario_tuning.py on 0.3 s: the scenario tuner runs on the rig (cost only),
    and the paper's and the tuned gains are both run on rig Cases 1-3."""
    from experiments import rig_scenario_tuning as rst

    res = rst.main(["--out", str(tmp_path), "--short", "--pool", "3"])
    hist = json.loads((tmp_path / "tune" / "history.json").read_text())
    assert hist["rig"] and hist["work"]["jac_plants"] == 0
    assert res["settings"]["pool"] == 3 and hist["settings"]["pool"] == 3  # --pool reaches the tuner
    for which in ("paper", "tuned"):
        assert set(res["nominal"][which]) == {"case1", "case2", "case3"}
        for r in res["nominal"][which].values():
            assert r["finite_runs"] == r["repeats"] == 1 and r["ise_mm2s"] > 0
    assert res["nominal"]["paper"]["case2"]["ise_mm2s"] != res["nominal"]["tuned"]["case2"]["ise_mm2s"]
    assert (tmp_path / "results.md").read_text().count("(unseen)") == 4


def test_rig_scenario_tuning_refuses_a_pool_of_zero_before_running(tmp_path):
    from experiments import rig_scenario_tuning as rst

    with pytest.raises(SystemExit) as e:
        rst.main(["--out", str(tmp_path / "x"), "--pool", "0"])
    assert e.value.code == 2 and not (tmp_path / "x").exists()


@pytest.mark.slow  # three short tunes (about 50 s): out of CI for the suite's time
def test_controller_comparison_short_tunes_each_law_and_plots_a_readable_pareto(tmp_path):
    """experiments/controller_comparison.py on a 0.2 s case: every law is tuned through ``phajax
    tune``, the table has each law's paper and tuned rows, and the Pareto plot's text fits."""
    import matplotlib.pyplot as plt

    from experiments import controller_comparison as cc
    from phajax import plotstyle as ps

    res = cc.main(["--out", str(tmp_path), "--short"])
    assert set(res["laws"]) == {"spc", "rnc", "bdc"}
    for law, r in res["laws"].items():
        assert r["tuned_gains"]["kind"] == law and r["sim_equivalents"] > 0
        for which in ("start", "tuned"):
            assert r["heldout"][which]["n"] == 8 and r["heldout"][which]["median_effort_V2s"] > 0
        assert r["heldout"]["tuned"]["median_ise_mm2s"] < r["heldout"]["start"]["median_ise_mm2s"]
    assert json.loads((tmp_path / "comparison.json").read_text())["heldout_plants"] == 8
    assert (tmp_path / "comparison.md").read_text().count("| tuned |") == 3 and (tmp_path / "pareto.png").exists()
    fig = cc.figure(res)
    assert ps.text_outside(fig) == []
    plt.close(fig)


@pytest.mark.slow  # a study's or benchmark's smoke run (10-28 s): out of CI for the suite's time
def test_scenario_heldout_short_compares_the_paper_and_a_gains_file_at_two_steps(tmp_path):
    from experiments import scenario_heldout

    gains = tmp_path / "g.toml"
    gains.write_text('[controller]\nkind = "spc"\nk1 = 2e5\nk2 = 5e-10\nh1 = 5e5\nh2 = 1e6\nrho = 0.06\nr = 50.0\n')
    out = scenario_heldout.main([str(gains), "--n", "4", "--T", "0.2", "--out", str(tmp_path / "h.json")])
    assert set(out) == {"0.00025", "6.25e-05"}
    for d in out.values():
        assert d["paper"]["n"] == d["tuned"]["n"] == 4 and d["tuned"]["nonfinite"] == 0
        assert d["tuned"]["median_ise_mm2s"] != d["paper"]["median_ise_mm2s"]  # the file's gains were used
    assert json.loads((tmp_path / "h.json").read_text()) == json.loads(json.dumps(out))
    # on a [rig] case: the rig's plant sub-step, each plant its noise seed; one gain set only
    rig = scenario_heldout.main([str(gains), "--case", "rig_case1_uncertain", "--n", "2", "--T", "0.3", "--steps", "1",
                                 "--which", "tuned"])
    assert list(rig) == ["2.5e-05"] and set(rig["2.5e-05"]) == {"tuned"} and rig["2.5e-05"]["tuned"]["n"] == 2
    # --dt: a result whose run refined its step is judged from that step on; the same plants at the case's
    # second step give the same numbers as the two-step pass above
    fine = scenario_heldout.main([str(gains), "--n", "4", "--T", "0.2", "--dt", "6.25e-5", "--steps", "1"])
    assert list(fine) == ["6.25e-05"] and fine["6.25e-05"] == out["6.25e-05"]
    with pytest.raises(SystemExit):
        scenario_heldout.main([str(gains), "--dt", "0"])


@pytest.mark.slow  # a study's or benchmark's smoke run (10-28 s): out of CI for the suite's time
def test_step_chaos_short_a_short_run_is_not_chaotic_and_converges_in_the_step(tmp_path):
    """The short run is the control: on 0.2 s, no chaos has developed, so the nudge moves ISE by about
    ε and the step by RK4's error. (On 20 s the same script measures the chaos of docs/scenario_tuning.md.)"""
    from experiments import step_chaos

    gains = tmp_path / "g.toml"
    gains.write_text('[controller]\nkind = "spc"\nk1 = 1e5\nk2 = 5e-10\nh1 = 5e5\nh2 = 1e6\nrho = 0.06\nr = 50.0\n')
    out = step_chaos.main([str(gains), "--n", "4", "--T", "0.2", "--halvings", "2", "--pool", "8",
                           "--out", str(tmp_path / "c.json")])
    assert [r["dt"] for r in out["refine"]] == [2.5e-4, 1.25e-4, 6.25e-5]
    assert out["refine"][0]["max_rel_vs_finest"] < 1e-3
    for row in out["nudge"]:
        assert row["max_rel"] < 1e3 * row["eps"] + 1e-12, row  # linear response, no amplification
    assert json.loads((tmp_path / "c.json").read_text()) == json.loads(json.dumps(out))


@pytest.mark.slow  # a study's or benchmark's smoke run (10-28 s): out of CI for the suite's time
def test_scenario_vs_cma_short_compares_on_the_tuners_own_problem(tmp_path):
    from experiments import scenario_vs_cma

    case = tmp_path / "c.toml"
    case.write_text('[sim]\nT = 0.2\nwindow = [0.1, 0.2]\n[uncertainty]\nseed = 5\n'
                    'm = { dist = "uniform", low = 6.4, high = 9.6 }\n[tuning]\nsamples = 2\npool = 8\nrounds = 1\n'
                    'maxiter = 2\nchunk = 8\nheldout = 0\ncheck_plants = 0\nrefine = 0\nhorizon = 0.1\n')
    assert cli_main(["tune", str(case), "--out", str(tmp_path / "t"), "--quiet"]) == 0
    hist = json.loads((tmp_path / "t" / "history.json").read_text())
    assert hist["train_T"] == pytest.approx(0.1)
    # a cutting-plane run's result, drawn beside (its rows as experiments.cma_cutting_planes writes them)
    cp_rows = [{"generation": 1, "sim_equivalents": 5.0, "wall_s": 0.5, "best_f": float("inf"), "set_size": 2},
               {"generation": 2, "sim_equivalents": 10.0, "wall_s": 1.0, "best_f": -3.5, "set_size": 3}]
    (tmp_path / "cp.json").write_text(json.dumps({"rows": cp_rows, "f": -3.5, "set_size": 3,
                                                  "work": {"sim_equivalents": 10.0}}))
    res = scenario_vs_cma.main([str(tmp_path / "t"), "--case", str(case), "--budget", "2", "--popsize", "4",
                                "--adam", "--cp", str(tmp_path / "cp.json"), "--out", str(tmp_path / "cma")])
    assert res["cma_cp"]["f"] == -3.5 and res["cma_cp"]["rows"][1]["best_f"] == -3.5
    assert json.loads((tmp_path / "cma" / "cma.json").read_text())["cma_cp"]["sim_equivalents"] == 10.0
    rows = res["cma"]["rows"]
    assert rows[-1]["sims"] >= 2 * res["tuner"]["sims"] > 0
    assert all(a["best_f"] >= b["best_f"] for a, b in zip(rows, rows[1:]))  # best so far never worsens
    assert np.isfinite(res["tuner"]["f"]) and res["tuner"]["hmax"] <= 0  # the tuner's end point is feasible
    # the problem is the one the rounds solved, on their 0.1 s horizon, not the case's 0.2 s
    assert res["tuner"]["f"] == pytest.approx(hist["rounds"][-1]["set_f"], rel=1e-9, abs=1e-9)
    assert (tmp_path / "cma" / "vs_sims.png").exists() and (tmp_path / "cma" / "vs_wall.png").exists()
    # the old Adam tuner at the scenario tuner's budget, its iterates scored on the same problem
    adam = res["adam"]
    assert adam["rows"] and adam["stopped"] == "budget" and adam["vg_ratio"] > 0
    sims = [r["sims"] for r in adam["rows"]]
    assert sims == sorted(sims) and sims[-1] <= res["tuner"]["sims"] + adam["vg_ratio"] * adam["samples"]
    assert all(a["best_f"] >= b["best_f"] for a, b in zip(adam["rows"], adam["rows"][1:]))
    assert adam["rows"][0]["f"] == pytest.approx(scenario_vs_cma.problem(tmp_path / "t", str(case))[0].f(
        np.asarray(json.loads((tmp_path / "t" / "history.json").read_text())["theta0"])), rel=1e-6)


@pytest.mark.slow  # a study's or benchmark's smoke run (10-28 s): out of CI for the suite's time
def test_rig_grad_cost_short_times_both_gradients_and_they_agree(tmp_path):
    from experiments import rig_grad_cost

    res = rig_grad_cost.main(["--T", "0.1", "--reps", "1", "--out", str(tmp_path)])
    assert (tmp_path / "results.json").exists()
    assert res["cost_wall_s"] > 0 and res["fwd_grad_wall_s"] > 0 and res["secant_grad_wall_s"] > 0
    assert len(res["grad_fwd"]) == len(res["names"]) == 6 and np.all(np.isfinite(res["grad_fwd"]))
    # on 0.1 s the secant's finite step (0.03 in log gain) is 16 % off the exact slope (0.67 % at 20 s,
    # docs/tuning.md); both point the same way
    gf, gs = np.asarray(res["grad_fwd"]), np.asarray(res["grad_secant"])
    assert np.isfinite(res["relative_gap"]) and res["relative_gap"] < 0.5, res["relative_gap"]
    assert gf @ gs / (np.linalg.norm(gf) * np.linalg.norm(gs)) > 0.9


def test_stiffness_along_run_starts_at_an_independent_eigenanalysis_of_the_initial_state(tmp_path):
    """The study's first sample is the frozen Jacobian at x0: its largest |λ| equals numpy's eigenvalues of
    a central-difference Jacobian of the loop's rhs there (no jacfwd), and the tuner's smooth maximum
    (tuning.scenario.stiffest_mode) lies within 2 % above it."""
    import jax.numpy as jnp
    from jax.flatten_util import ravel_pytree

    import phajax
    from experiments import stiffness_along_run as sar
    from phajax import uncertainty as unc
    from phajax.simulate import canonical, init, prepare, rhs
    from tuning import scenario as sc

    out = sar.main(["paper", "--n", "2", "--T", "0.05", "--out", str(tmp_path / "s.json")])
    s = out["sets"]["paper"]
    lc = phajax.load_case(sar.CASE)
    spec = unc.parse(lc.uncertainty, lc.case)
    vals = unc.draw(spec, np.arange(2), 2)
    for i in range(2):
        case = canonical(unc.index_case(unc.apply(lc.case, vals), i))
        prep = prepare(case)
        x0, unravel = ravel_pytree(init(case))
        x0 = np.asarray(x0)
        f = lambda x: np.asarray(ravel_pytree(rhs(case, 0.0, unravel(jnp.asarray(x)), prep=prep)[0])[0])  # noqa: E731
        J = np.empty((x0.size, x0.size))
        for j in range(x0.size):
            h = 1e-6 * max(abs(x0[j]), 1e-3)
            e = np.zeros_like(x0)
            e[j] = h
            J[:, j] = (f(x0 + e) - f(x0 - e)) / (2 * h)
        lam_fd = np.max(np.abs(np.linalg.eigvals(J))) * lc.config.dt
        assert s["lam_dt_initial"][i] == pytest.approx(lam_fd, rel=1e-4)
        smooth = float(sc.stiffest_mode(case)) * lc.config.dt
        assert s["lam_dt_initial"][i] <= smooth * (1 + 1e-9) <= s["lam_dt_initial"][i] * 1.02 + 1e-12
        assert s["lam_dt_along"][i] >= s["lam_dt_initial"][i]
    from phajax.io import json_safe

    assert json.loads((tmp_path / "s.json").read_text()) == json.loads(json.dumps(json_safe(out)))


@pytest.mark.slow  # 123 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_step_recheck_reproduces_the_check_a_tune_run_recorded(tmp_path):
    """The script rebuilds the checked plants (the final scenario set and the most active pool plants)
    from history.json alone: its check equals the run's own, number for number."""
    from experiments import step_recheck

    case = tmp_path / "c.toml"
    case.write_text('[sim]\nT = 0.2\nwindow = [0.1, 0.2]\n[uncertainty]\nseed = 5\n'
                    'm = { dist = "uniform", low = 6.4, high = 9.6 }\n[tuning]\nsamples = 2\npool = 8\nrounds = 1\n'
                    'maxiter = 2\nchunk = 8\nheldout = 0\ncheck_plants = 3\nrefine = 0\nnudges = 3\n')
    assert cli_main(["tune", str(case), "--out", str(tmp_path / "t"), "--quiet"]) == 0
    rec = json.loads((tmp_path / "t" / "history.json").read_text())["step_checks"][0]
    out = step_recheck.main([str(tmp_path / "t"), "--case", str(case), "--out", str(tmp_path / "r.json"), "--rounds"])
    assert [r["round"] for r in out["rounds"]] == [0] and out["rounds"][0]["set_size"] == 2
    assert out["rounds"][0]["max_rel_change"]["ise"] < 1e-3  # 0.2 s: nothing chaotic, RK4's own error
    r0 = out["rounds"][0]
    assert r0["round_check"]["passed"] and r0["dt"] == 2.5e-4 and set(r0["hmax_by"]) == {"e1", "s", "effort"}
    assert r0["round_check"]["hmax_by"]["e1"] == r0["hmax_by"]["e1"][1]  # the check is the fine column
    assert out["n"] == rec["n"] and out["rel_change"] == rec["rel_change"] and out["chaos_floor"] == rec["chaos_floor"]
    assert out["passed"] == rec["passed"] and out["joint_statistic"] == rec["joint_statistic"]
    from phajax.io import json_safe

    assert json.loads((tmp_path / "r.json").read_text()) == json.loads(json.dumps(json_safe(out)))
    # the step ladder on held-out plants from the same run: the reference row is itself, and on a
    # 0.2 s run (nothing chaotic) each plant's ISE settles to RK4's own error
    from experiments import step_ladder

    lad = step_ladder.main([str(tmp_path / "t"), "--case", str(case), "--plants", "3", "--steps", "1,4",
                            "--out", str(tmp_path / "l.json")])
    for name in ("start", "tuned"):
        rows = lad["gains"][name]
        assert [r["q"] for r in rows] == [1, 4] and rows[0]["ratio_max"] == 1.0 and rows[0]["nonfinite"] == 0
        assert abs(rows[1]["ratio_max"] - 1.0) < 1e-3 and rows[1]["median_ise_mm2s"] > 0
        assert rows[1]["max_s_over_rho"] == pytest.approx(rows[0]["max_s_over_rho"], rel=1e-3)
        assert rows[0]["max_s_over_rho"] > 0 and rows[0]["max_peak_e1_mm"] > 0
    assert json.loads((tmp_path / "l.json").read_text())["plants"] == 3
    first, second = lad["gains"]["tuned"]
    assert first["ratio_median_previous"] is None and first["up_from_previous"] is None
    # the step before the second is the first: its ratio is the ratio to the reference step
    assert second["ratio_median_previous"] == pytest.approx(second["ratio_median"], rel=1e-12)
    assert 0.0 <= second["up_from_previous"] <= 1.0
    # the same ladder from the run's gains file: the same tuned rows (θ from gains.toml, not history.json)
    by_gains = step_ladder.ladder(tmp_path / "t" / "gains.toml", case_file=str(case), n=3, steps=(1, 4))
    for a_row, b_row in zip(lad["gains"]["tuned"], by_gains["gains"]["tuned"]):
        assert b_row["median_ise_mm2s"] == pytest.approx(a_row["median_ise_mm2s"], rel=1e-9)
    # the burst probe on one of those held-out plants: a 1e-12 nudge stays tiny on a 0.2 s run
    # (no burst yet), and the frozen abscissa is sampled along the run
    from experiments import burst_probe

    b = burst_probe.main([str(tmp_path / "t" / "history.json"), "--case", str(case), "--plant", "1", "--eps", "1e-12",
                          "--out", str(tmp_path / "b.json"), "--plot", str(tmp_path / "b.png")])
    assert (tmp_path / "b.png").stat().st_size > 0
    assert b["plant"] == 1 and b["ise_mm2s"] > 0 and len(b["nudges"]) == 1
    assert b["nudges"][0]["ise_rel_change"] < 1e-6 and max(b["nudges"][0]["max_dy_per_s_m"]) < 1e-9
    assert 0.0 <= b["abscissa"]["fraction_positive"] <= 1.0 and np.isfinite(b["abscissa"]["max"])


def test_rk4_amplification_is_what_one_rk4_step_does_to_an_oscillating_mode():
    """The study's R(z) against phajax's own RK4 step on x' = [[a, −b], [b, a]] x (eigenvalues a ± ib):
    one step scales |x| by |R((a + ib)·dt)|, not by |exp(λ·dt)|."""
    from experiments.stiffness_along_run import rk4_amplification
    from phajax.skeleton import rk4_step

    for a, b, dt in ((45.0, 3368.0, 2.5e-4), (-200.0, 5000.0, 2.5e-4), (10.0, 100.0, 1e-3)):
        A = np.array([[a, -b], [b, a]])
        x1, _ = rk4_step(lambda t, x, r: (A @ x, None), 0.0, np.array([1.0, 0.0]), dt, (None, None, None))
        assert np.linalg.norm(x1) == pytest.approx(abs(rk4_amplification(complex(a, b) * dt)), rel=1e-12)
    z = complex(45.0, 3368.0) * 2.5e-4  # the seed-2028 mode of docs/scenario_tuning.md: RK4 grows it less
    assert abs(rk4_amplification(z)) < abs(np.exp(z))


def test_roughness_auc_is_the_rank_probability():
    from experiments.roughness import auc

    s = np.array([0.9, 0.8, 0.3, 0.3, 0.1])
    lab = np.array([True, False, True, False, False])
    # pairs (pos, neg): 0.9 beats all 3; 0.3 beats 0.1, ties 0.3, loses to 0.8 -> (3 + 1.5) / 6
    assert auc(s, lab) == pytest.approx(4.5 / 6)
    assert auc(s, np.zeros(5, bool)) is None


@pytest.mark.slow  # a study's smoke run (about 40 s, mostly compiling): out of CI for the suite's time
def test_roughness_short_run_tangent_equals_central_differences(tmp_path):
    """On a short run nothing is chaotic: the tuner's forward-mode tangent of ln ISE agrees with central
    differences on every plant and the nominal one, and no plant counts as rough."""
    from experiments import roughness

    out = tmp_path / "r.json"
    res = roughness.main(["docs/scenario_tuning/paper_start_gains.toml", "--n", "3", "--T", "0.5", "--out", str(out)])
    r = res["gains"][0]
    assert r["finite"] == 3 and r["rough"] == 0
    assert max(r["plants"]["mismatch"]) < 1e-4 and r["nominal"]["mismatch"] < 1e-4
    assert min(r["plants"]["tangent_norm"]) > 0.1  # a real derivative, not a zero that trivially agrees
    assert json.loads(out.read_text())["gains"][0]["rough"] == 0


@pytest.mark.slow  # a study's smoke run (about 70 s, mostly compiling): out of CI for the suite's time
def test_roughness_ftle_short_run_reads_the_roughness_file_and_scores_every_plant(tmp_path):
    """The burst study on a short roughness file: every plant (the pool's and the nominal one) gets the
    four statistics, finite, and the simulator's own statistic equals a direct run on the nominal plant."""
    import tomllib
    from pathlib import Path

    import jax.numpy as jnp

    import phajax
    from experiments import roughness, roughness_ftle

    rfile = tmp_path / "r.json"
    roughness.main(["docs/scenario_tuning/paper_start_gains.toml", "--n", "3", "--T", "0.5", "--out", str(rfile)])
    res = roughness_ftle.main(["--roughness", str(rfile), "--out", str(tmp_path / "f.json")])
    (row,) = res["gains"]
    assert row["n"] == 4 and row["rough"] == 0
    for k in roughness_ftle.STATS:
        assert len(row["plants"][k]) == 4 and np.all(np.isfinite(row["plants"][k]))
    lc = phajax.load_case(roughness_ftle.CASE)
    g = tomllib.loads(Path("docs/scenario_tuning/paper_start_gains.toml").read_text())["controller"]
    gains = type(lc.case.gains)(**{k: jnp.asarray(float(g[k])) for k in lc.case.gains._fields})
    cfg = phajax.SimConfig(T=0.5, window=(0.4, 0.5), bursts=True)
    direct = float(phajax.simulate(dataclasses.replace(lc.case, gains=gains), cfg, save=False).metrics.burst)
    assert row["nominal"]["burst"] == pytest.approx(direct, rel=1e-6)
    assert json.loads((tmp_path / "f.json").read_text())["n_per_set"] == 4


@pytest.mark.slow  # a study's smoke run (phase I, two phase IIs and the curvature probe at 0.2 s): out of CI for the suite's time
def test_gauss_newton_short_compares_both_solvers_from_one_point(tmp_path):
    from experiments import gauss_newton

    res = gauss_newton.main(["--T", "0.2", "--out", str(tmp_path)])
    assert (tmp_path / "gauss_newton.json").exists()
    sl, gn = res["solvers"]["slsqp"], res["solvers"]["gn"]
    assert sl["f_start"] == gn["f_start"]  # one start for both
    for r in (sl, gn):
        assert r["f_end"] <= r["f_start"] and r["h_end"] <= 0 and r["jacobians"] >= 1
    assert gn["jacobians"] == gn["nit"]  # one Jacobian per Gauss–Newton iteration, none at rejected trials
    cur = res["curvature"]  # the model's curvature of ln ISE is not sign-definite (its −g·gᵀ part): finite
    assert np.isfinite(cur["model_curvature"]) and cur["slope"] < 0 and len(cur["rows"]) == 4
    assert all(np.isfinite(r["second_difference"]) and np.isfinite(r["model(+t) - F"]) for r in cur["rows"])
    with pytest.raises(SystemExit):
        gauss_newton.main(["--T", "0"])


@pytest.mark.slow  # a study's smoke run (about 80 s): out of CI for the suite's time
def test_cma_cutting_planes_ends_on_a_point_feasible_on_its_final_set(tmp_path):
    from experiments import cma_cutting_planes as cp
    from phajax import case as case_mod
    from phajax import uncertainty as unc
    from tuning import config as tcfg
    from tuning import scenario as sc
    from tuning.parameterisation import Parameterisation

    case = tmp_path / "c.toml"
    case.write_text('[sim]\nT = 0.4\nwindow = [0.2, 0.4]\n[uncertainty]\nseed = 5\n'
                    'm = { dist = "uniform", low = 6.4, high = 9.6 }\n'
                    '"friction.1" = { dist = "uniform", low = 35.0, high = 65.0 }\n'
                    '[tuning]\nsamples = 2\npool = 16\nchunk = 8\nheldout = 8\ncheck_plants = 2\nhorizon = 0.2\nnudges = 3\n')
    res = cp.main(["--case", str(case), "--budget", "60", "--every", "2", "--patience", "4", "--popsize", "4",
                   "--heldout", "8", "--out", str(tmp_path / "cp")])
    assert res["stop"] in ("budget", "converged") and res["generations"] == len(res["rows"])
    assert res["stop"] == "converged" or res["work"]["sim_equivalents"] >= 60
    # the final scenario set: the training plants and every pool plant a cut added; the incumbent is
    # feasible there (with the tuner's slack) and its F is the one reported
    lc = case_mod.parse(case_mod.read_case(case))
    s = tcfg.plan(case_mod.read_case(case).get("tuning"), "spc").settings
    spec = unc.parse(lc.uncertainty, lc.case)
    added = [i for c in res["cuts"] for i in c["added"]]
    S = sc.plant_values(spec, sc.SET_OFFSET, np.arange(s.samples))
    if added:
        S = sc._cat(S, sc._take(sc.plant_values(spec, sc.POOL_OFFSET, np.arange(s.pool)), np.asarray(added)))
    assert sc._n(S) == res["set_size"]
    ev = sc.evaluator(lc.case, Parameterisation("spc"), sc.training_config(lc.config, s), s,
                      stiffness_dt=sc.step_of(lc.config))
    v, f, _ = sc.SetProblem(ev, S, s, sc.Counter(), n_obj=s.samples).many(np.asarray(res["theta"])[None])
    assert v[0] == 0 and f[0] == pytest.approx(res["f"], rel=1e-9)
    assert np.all(np.abs(np.asarray(res["theta"]) - np.asarray(res["theta0"])) <= s.box + 1e-12)
    assert set(res["heldout"]) == {"start", "tuned"} and "passed" in res["step_check"]
    assert (tmp_path / "cp" / "result.json").exists() and (tmp_path / "cp" / "gains.toml").exists()
