"""The analysis notebooks (issue 6) on their short settings: each runs top to bottom, writes its
figures, and the numbers its conclusion rests on hold."""

import json

import numpy as np
import pytest

from experiments.notebooks._common import jsonable


def _figures_written(r, tmp_path):
    for path in r["figures"].values():
        assert path is not None and (tmp_path / path.split("/")[-1]).stat().st_size > 0, path
    json.dumps(jsonable(r), allow_nan=False)  # what the CLI writes as results.json


@pytest.mark.slow  # 38 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_sensitivities_forward_mode_matches_finite_differences(tmp_path):
    from experiments.notebooks import sensitivities as nb

    r = nb.run(short=True, out=tmp_path)
    _figures_written(r, tmp_path)
    for label in ("paper", "tuned"):
        for met in nb.METRICS:
            b = r[label][met]
            for name in b["ranked_gains"][:3] + b["ranked_plant"][:3]:
                assert b["fd_rel_err"][name] <= 1e-4, (label, met, name, b["fd_rel_err"][name])
    # the in-scan metrics and the ones recomputed from the saved samples are the same function
    assert r["scan_vs_trajectory_metrics"] < 1e-9
    # the tracking error is a high-gain effect of the slow loop: MAX ~ 1/k1, ISE ~ 1/k1²
    e = r["paper"]["MAX"]["elasticity"]
    assert r["paper"]["MAX"]["ranked_gains"][0] in ("k1", "r")
    assert -1.2 < e["k1"] < -0.8 and -1.2 < e["r"] < -0.6
    assert -2.4 < r["paper"]["ISE"]["elasticity"]["k1"] < -1.6
    assert abs(e["h1"]) < 0.05 and abs(e["h2"]) < 0.05
    # and ∂e1/∂log k1 is nearly −e1(t) along the window
    prof = r["profile"]["per_param"]
    assert "k1" in prof and -1.1 < prof["k1"]["c_vs_e1"] < -0.9 and prof["k1"]["unexplained"] < 0.1


@pytest.mark.slow  # 57 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_stability_conditions_theorem1_fails_where_the_loop_is_stable(tmp_path):
    from experiments.notebooks import stability_conditions as nb

    r = nb.run(short=True, out=tmp_path)
    _figures_written(r, tmp_path)
    p = r["paper"]
    assert not p["holds"] and p["margin"] < -1e8
    b3 = 0.7 * 5e-13 * (1 / 4.7e-4 + 1 / 5.1e-4)  # by hand: ‖P‖₂ = 1/(k2 + b3) (docs/decisions.md §4)
    assert np.isclose(p["margin"], 1 - 1 / (5e-10 + b3), rtol=1e-9)
    assert p["sim"]["inside"] and p["sim"]["max_s_over_rho"] < 0.1
    # the paper point's simulated numbers, by a plain simulate of the paper's case (not the notebook's grid code)
    import dataclasses

    from phajax import paper_case, simulate

    lc = paper_case("spc", T=r["setting"]["T"])
    m = simulate(lc.case, dataclasses.replace(lc.config, dt=r["setting"]["grid_dt"]), save=False).metrics
    assert not bool(m.barrier_breached) and not bool(m.violated)
    assert np.isclose(float(m.max_s_over_rho), p["sim"]["max_s_over_rho"], rtol=1e-9)
    # the verdict depends on the pressure unit only
    assert not p["units"]["Pa"]["holds"] and p["units"]["GPa"]["holds"]
    assert np.isclose(p["units"]["Pa"]["norm_P"], p["norm_P"])
    g, soft = r["grid"]["nominal"], r["grid"]["soft oil"]
    assert g["theorem1_holds"] == 0 and g["inside"] == r["setting"]["n_points"]
    # on soft oil the simulated loop separates the grid into inside and breached; Theorem 1 cannot
    assert soft["theorem1_holds"] == 0 and 0 < soft["inside"] < r["setting"]["n_points"]
    assert not soft["paper_point"]["inside"]
    # the soft-oil paper point, by a plain simulate (true β_e 0.5 GPa, the controller's model at 1 GPa)
    soft_case = dataclasses.replace(lc.case, plant=lc.case.plant._replace(beta_e=0.5e9))
    ms = simulate(soft_case, dataclasses.replace(lc.config, dt=r["setting"]["grid_dt"]), save=False).metrics
    assert bool(ms.barrier_breached)
    # the frozen-time linearisation is unstable at some instants of the paper's run, stable on average
    assert p["sim"]["eig_max_re"] > 0 > p["sim"]["eig_mean_max_re"]
    # without friction the same gains lose the barrier and kb
    nf = r["friction"]["no friction (γ1 = γ4 = γ6 = 0)"]
    assert nf["breached"] and (nf["violated"] or not nf["finite"])
    assert not r["friction"]["paper friction"]["breached"]
    assert max(e[0] for e in r["no_friction_eig_at_rest"]) > 0 > max(e[0] for e in p["eig_at_rest"])


@pytest.mark.slow  # a smoke run of a study or a second path (CI time; run with --runslow)
def test_time_scales_reduced_model_closes_in_as_beta_grows(tmp_path):
    from experiments.notebooks import time_scales as nb

    r = nb.run(short=True, out=tmp_path)
    _figures_written(r, tmp_path)
    rows = r["model_follows"]
    diffs = [x["reduced"]["max_abs_diff_e1_mm"] for x in rows]
    assert all(a > b for a, b in zip(diffs, diffs[1:])), diffs  # (not the notebook's own flag)
    assert -1.5 < r["diff_slope_vs_beta"] < -0.5  # an O(ε) gap
    # the reduced model predicts far less error than the full loop has
    assert all(x["reduced"]["peak_mm"] < 0.05 * x["peak_mm"] for x in rows)
    n = r["nominal"]
    assert n["separation_eta1_over_s"] < 1e-3  # the design's "fast" η1 is slower than its "slow" s
    assert abs(n["modes"]["pair_abs_median"] / n["rates"]["hydraulic_omega"] - 1) < 0.2
    k2 = r["k2_at_nominal"]
    assert k2[-1]["k2_factor"] > k2[0]["k2_factor"] and k2[-1]["max_abs_diff_e1_mm"] < 0.2 * k2[0]["max_abs_diff_e1_mm"]


@pytest.mark.slow  # 42 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_remark6_gradient_signs_match_the_sweeps(tmp_path):
    from experiments.notebooks import remark6 as nb

    r = nb.run(short=True, out=tmp_path)
    _figures_written(r, tmp_path)
    assert r["noise_free_copy_rel_err"] < 1e-9
    sa = r["sign_agreement"]
    for met in ("MAX", "ISE", "ITAE", "peak"):
        assert sa["rho"]["smooth"][met] and all(sa["rho"]["smooth"][met]), (met, sa["rho"])
    assert sa["r"]["smooth"]["ISE"] and all(sa["r"]["smooth"]["ISE"]), sa["r"]
    assert r["local_fd_worst"]["rho"]["smooth"] < 1e-4 and r["local_fd_worst"]["r"]["smooth"] < 1e-4
    p_r, p_rho = r["r_sweep"][0], r["rho_sweep"][0]
    assert p_r["dMAX/dlogr"] < 0 < p_rho["dMAX/dlogrho"]  # the claim, locally at the paper's point
    # decreasing ρ improves the clean error a lot ...
    assert r["rho_sweep"][-1]["MAX"] < 0.2 * p_rho["MAX"]
    # ... but with measurement noise the control signal pays for it
    assert max(x["rms_du_V"] for x in r["rho_sweep"]) > 10 * p_rho["rms_du_V"]
    assert all(x["peak_over_bound"] < 1 for x in r["r_sweep"] + r["rho_sweep"] if not x["breached"])


@pytest.mark.slow  # a smoke run of a study or a second path (CI time; run with --runslow)
def test_gradient_health_good_on_short_horizons_rough_after_a_breach(tmp_path):
    from experiments.notebooks import gradient_health as nb

    r = nb.run(short=True, out=tmp_path)
    _figures_written(r, tmp_path)
    paper = r["loops"]["paper"]
    assert max(paper["fd_best_rel_err"]) < 1e-6
    # truncation error of central differences: 100× smaller for a 10× smaller step
    e2, e3 = np.array(paper["fd_rel_err"]["0.01"]), np.array(paper["fd_rel_err"]["0.001"])
    assert np.all((e2 / e3 > 30) & (e2 / e3 < 300))
    assert r["summary"]["paper"]["first_T_breached"] is None and not any(paper["fd_err_grows_as_h_shrinks"])
    for name in ("soft oil", "r = 150"):
        lp, sm = r["loops"][name], r["summary"][name]
        assert lp["fd_best_rel_err"][0] < 1e-6  # 0.1 s: fine
        assert sm["max_fd_best_rel_err_up_to_1s"] < 1e-3
        assert lp["fd_best_rel_err"][-1] > 1e-2  # after the oscillation grows: unreliable
        assert lp["fd_err_grows_as_h_shrinks"][-1]
        # the same, from the errors themselves: at the longest horizon the smallest step is worse
        errs = {float(h): v[-1] for h, v in lp["fd_rel_err"].items()}
        assert errs[min(errs)] > 3 * errs[1e-3]
    assert r["summary"]["soft oil"]["first_T_breached"] is not None
    # the cost's noise floor: the same gains through two compiled programs agree to round-off on the
    # paper's loop, not on soft oil, where the unstable phases amplify round-off
    assert r["summary"]["paper"]["max_repro_rel_ise"] < 1e-10 < 1e-8 < r["summary"]["soft oil"]["max_repro_rel_ise"]
