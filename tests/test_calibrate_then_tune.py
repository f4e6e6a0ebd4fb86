"""experiments/calibrate_then_tune.py: record a hidden rig, calibrate, tune on both models, judge on the true rig."""

import json

import pytest

from experiments import calibrate_then_tune as ctt
from phajax import uncertainty as unc
from phajax.case import load


def test_spread_is_k_standard_errors_floored_at_a_fraction_of_the_value():
    assert ctt.spread(1000.0, 30.0) == pytest.approx((1000.0 - ctt.K_SE * 30.0, 1000.0 + ctt.K_SE * 30.0))
    assert ctt.spread(1000.0, 1.0) == pytest.approx((1000.0 * (1 - ctt.FLOOR), 1000.0 * (1 + ctt.FLOOR)))
    assert ctt.spread(1000.0, None) is None  # undetermined: the shipped spread stays
    assert ctt.spread(10.0, 100.0)[0] == 0.0  # never below zero (friction is nonnegative)


def test_the_true_rig_differs_from_the_model_in_the_hidden_keys_only(tmp_path):
    true = load(ctt.write_true_rig(tmp_path))
    nominal = load(ctt.write_start(tmp_path, 20.0))
    for k in ("friction.1", "friction.4", "friction.6"):
        assert unc.nominal_value(true.case, k) == pytest.approx(ctt.TRUE[k], rel=1e-15)
        assert unc.nominal_value(nominal.case, k) == pytest.approx(ctt.NOMINAL[k], rel=1e-15)
    assert float(true.rig.params.actuator.motor_tau) == ctt.TRUE_MOTOR_TAU and float(nominal.rig.params.actuator.motor_tau) == ctt.NOMINAL["rig.motor_tau"]
    for k in ("m", "beta_e", "Ct", "friction.2", "friction.3", "friction.5"):
        assert unc.nominal_value(true.case, k) == unc.nominal_value(nominal.case, k), k
    assert true.rig.config.dt == nominal.rig.config.dt == ctt.RIG_DT


def test_truncate_run_keeps_the_first_seconds_bit_for_bit(tmp_path):
    import numpy as np

    from phajax.runs import read_run, write_run

    t = np.arange(11) * 1e-3
    src = write_run(tmp_path / "r.csv", t, 1e-3 * np.sin(t), 0.1 * t, p1=1e6 + t, p2=1e6 - t)
    r = read_run(ctt.truncate_run(src, tmp_path / "cut.csv", 0.004))
    assert r.t.tolist() == t[:5].tolist() and r.p2.tolist() == (1e6 - t[:5]).tolist() and r.yd is None


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(SystemExit) as e:
        ctt.main(["--out", str(tmp_path), "--plants", "0"])
    assert e.value.code == 2
    assert not (tmp_path / "true_rig.toml").exists()


@pytest.mark.slow  # two recorded runs, a calibration, two tiny tunes and the judgement (about a minute)
def test_calibrate_then_tune_short_recovers_the_hidden_rig_and_judges_three_gain_sets(tmp_path):
    res = ctt.main(["--out", str(tmp_path), "--short"])
    for f in ("true_rig.toml", "true_rig_uncertain.toml", "start.toml", "record/run_seed1.csv", "record/run_seed2.csv",
              "calibrate/fit.json", "calibrate/calibrated.toml",
              "calibrate_prefix/fit.json", "record/run_seed1_first0.2s.csv", "calibrated_uncertain.toml",
              "tune_uncalibrated/gains.toml", "tune_calibrated/gains.toml", "results.json", "results.md"):
        assert (tmp_path / f).is_file(), f
    # the tuner never reads the true rig: no tuning or calibration case includes it
    for f in ("start.toml", "calibrate/calibrated.toml", "calibrated_uncertain.toml"):
        assert "true_rig" not in (tmp_path / f).read_text(), f
    # the fit moved every key from the model's value to the hidden one, within a few standard errors
    fit = res["fit"]
    assert res["stages"] == 2 and set(res["first_stage"]["values"]) == set(ctt.FIT)
    for k in ctt.FIT:
        v, se = fit["values"][k], fit["stderr"][k]
        assert se is not None and se > 0, k
        assert abs(v - ctt.TRUE[k]) < 0.02 * abs(ctt.TRUE[k] - ctt.NOMINAL[k]), (k, v)
        assert abs(v - ctt.TRUE[k]) < 5 * se, (k, v, se)
    # the calibrated tuning case: centred on the fit, the fitted friction at ± max(K_SE s.e., FLOOR),
    # the rest as rig_case1_uncertain ships it, τ_m fixed at its fitted value
    cal = load(tmp_path / "calibrated_uncertain.toml")
    assert float(cal.rig.params.actuator.motor_tau) == pytest.approx(fit["values"]["rig.motor_tau"], rel=1e-12)
    assert cal.case.plant.friction[3] == pytest.approx(fit["values"]["friction.4"], rel=1e-12)
    u = cal.uncertainty
    for k in ("friction.1", "friction.4", "friction.6"):
        lo, hi = ctt.spread(fit["values"][k], fit["stderr"][k])
        assert (u[k]["low"], u[k]["high"]) == pytest.approx((lo, hi), rel=1e-12), k
        assert res["tuning_spread"][k] == pytest.approx((hi - lo) / 2, rel=1e-12)
    assert u["friction.2"] == {"dist": "uniform", "low": 105.0, "high": 195.0} and u["seed"] == 2027
    # two different models tuned to two different gain sets, each with the tuner's own step check
    assert res["tunes"]["uncalibrated"]["gains"] != res["tunes"]["calibrated"]["gains"]
    for t in res["tunes"].values():
        assert t["step_checks"] and all("passed" in c for c in t["step_checks"])
    # every gain set judged on the true rig, nominal and on plants around it, at two steps
    j = res["judge"]
    assert j["dt_quarter"] == pytest.approx(j["dt"] / 4)
    for n in ctt.GAINS:
        assert j["nominal"][n]["finite_runs"] == 1 and j["nominal"][n]["ise_mm2s"] > 0
        assert j["plants"][n]["n"] == j["plants_quarter_step"][n]["n"] == 8 and j["plants"][n]["nonfinite"] == 0
        assert set(j["step_change"]["plants"][n]) == set(ctt.sc.STEP_METRICS)
    assert j["nominal"]["uncalibrated"]["ise_mm2s"] != j["nominal"]["calibrated"]["ise_mm2s"]
    b = res["buys"]
    assert b["median_ise_ratio"] == pytest.approx(j["plants"]["uncalibrated"]["median_ise_mm2s"]
                                                  / j["plants"]["calibrated"]["median_ise_mm2s"], rel=1e-12)
    written = json.loads((tmp_path / "results.json").read_text())
    assert written["buys"]["median_ise_ratio"] == b["median_ise_ratio"] and written["fit"]["values"] == fit["values"]
    md = (tmp_path / "results.md").read_text()
    assert "What calibration buys" in md and md.count("| calibrated |") == 3
