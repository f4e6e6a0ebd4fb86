"""Tuning: parameterisation, objective, gradients against finite differences, the loop, resume, CLI."""

import dataclasses
import functools
import json

import jax.numpy as jnp
import numpy as np
import pytest

import phajax
from phajax.case import CaseError, case_file, load, parse, read_case
from phajax.cli import main
from phajax.conditions import condition_38
from tuning import config as tcfg
from tuning.objective import Objective
from tuning.optimize import Problem, Problems, Settings, tune
from tuning.parameterisation import Parameterisation

SHORT = {"sim": {"T": 0.2, "window": [0.0, 0.2]},
         "uncertainty": {"seed": 5, "m": {"dist": "uniform", "low": 6.4, "high": 9.6},
                         "beta_e": {"dist": "uniform", "low": 0.7e9, "high": 1.3e9}}}

# the suite's store of compiled Problems: tests on the same batch compile it once
PROBLEMS = Problems(maxsize=32)


@pytest.mark.parametrize("controller", ["spc", "rnc", "bdc"])
def test_parameterisation_round_trips_and_keeps_38(controller):
    lc = parse({"controller": {"kind": controller}})
    p = Parameterisation(controller)
    th = p.from_gains(lc.case.gains, lc.case.kb, 0.0)
    g = p.to_gains(th, lc.case.kb, 0.0)
    for a, b in zip(g, lc.case.gains):
        np.testing.assert_allclose(float(a), float(b), rtol=1e-5)  # rho: sigma clipped at 1 - 1e-6
    rng = np.random.default_rng(0)
    for _ in range(20):
        gg = p.to_gains(th + jnp.asarray(rng.normal(scale=5.0, size=th.shape)), lc.case.kb, 0.0)
        assert all(float(v) > 0 for v in gg)
        if controller == "spc":
            assert bool(condition_38(gg, lc.case.kb, 0.0))


def test_box_bounds_hold_for_any_theta():
    p = Parameterisation("spc", {"k1": (1e3, 1e7)})
    for x in (-1e3, -3.0, 0.0, 4.0, 1e3):
        k1 = float(p.to_gains(jnp.full(6, x), 1.2e-3, 0.0).k1)
        assert 1e3 <= k1 <= 1e7


def test_k2_offset_searches_the_fast_loops_rate_and_reads_b3_from_the_model():
    """tuning.k2_offset: θ_k2 = ln(k2 + b3) with b3 = Ct·mismatch.b3·(1/V1 + 1/V2) of the controller's model at
    the start (computed here by hand from the case's numbers); the gains round-trip, the box floor keeps
    k2 ≥ 1e-6·b3, other gains are untouched, and the option refuses a law without k2 and a missing case."""
    lc = parse({"controller": {"kind": "spc"}})
    m = lc.case.model
    v1 = float(m.nominal.V01 + m.nominal.A * lc.case.x0.x1)
    v2 = float(m.nominal.V02 - m.nominal.A * lc.case.x0.x1)
    b3 = float(m.nominal.Ct * m.mismatch.b3) * (1 / v1 + 1 / v2)
    p = tcfg.plan({"k2_offset": True}, "spc", case=lc.case).param
    assert p.offsets["k2"] == pytest.approx(b3, rel=1e-12) and 1e-9 < b3 < 1e-8
    plain = Parameterisation("spc")
    th, th_plain = p.from_gains(lc.case.gains, lc.case.kb, 0.0), plain.from_gains(lc.case.gains, lc.case.kb, 0.0)
    k = p.names.index("k2")
    assert float(th[k]) == pytest.approx(np.log(float(lc.case.gains.k2) + b3), rel=1e-14)
    np.testing.assert_array_equal(np.delete(np.asarray(th), k), np.delete(np.asarray(th_plain), k))
    g = p.to_gains(th, lc.case.kb, 0.0)
    assert float(g.k2) == pytest.approx(float(lc.case.gains.k2), rel=1e-9)
    floor = p.theta_floor()
    assert np.isinf(floor).sum() == 5 and float(p.to_gains(jnp.asarray(np.where(np.isinf(floor), 0.0, floor)),
                                                           lc.case.kb, 0.0).k2) == pytest.approx(1e-6 * b3, rel=1e-6)
    with pytest.raises(CaseError, match="k2_offset.*spc"):
        tcfg.plan({"k2_offset": True}, "rnc", case=lc.case)
    with pytest.raises(CaseError, match="k2_offset.*model"):
        tcfg.plan({"k2_offset": True}, "spc")
    with pytest.raises(CaseError, match="k2_offset.*bounds.k2"):
        tcfg.plan({"k2_offset": True, "bounds": {"k2": [1e-12, 1e-6]}}, "spc", case=lc.case)
    with pytest.raises(CaseError, match="tuning.k2_offset = 1: must be true or false"):
        tcfg.plan({"k2_offset": 1}, "spc", case=lc.case)
    with pytest.raises(CaseError, match="offset on k2"):
        Parameterisation("spc", offsets={"k2": 0.0})


@functools.lru_cache(maxsize=None)  # compiled once per mode, shared by the gradient tests
def _problem(grad):
    lc = parse({**SHORT, "controller": {"kind": "spc"}})
    pr = Problem(lc, Parameterisation("spc"), Objective(), 2, 0, grad)
    th = Parameterisation("spc").from_gains(lc.case.gains, lc.case.kb, 0.0)
    pr.set_scale(th)
    return pr, th


# rev: 55 s on the 2-core AVX2 machine, out of CI for the suite's time (passed in the full suite at a94f616);
# the fused adjoint's own agreement test (tests/test_gradients.py) stays in CI
@pytest.mark.parametrize("grad", [pytest.param("rev", marks=pytest.mark.slow), "fwd"])
def test_gradient_agrees_with_central_finite_differences(grad):
    pr, th = _problem(grad)
    (val, _), g = pr.value_and_grad(th)
    g = np.asarray(g)
    f = lambda x: float(pr.cost(x)[0])  # noqa: E731
    for i in range(th.size):
        h = 1e-4
        e = jnp.zeros_like(th).at[i].set(h)
        fd = (f(th + e) - f(th - e)) / (2 * h)
        assert abs(g[i] - fd) <= 1e-4 * max(1e-3, abs(fd)), (i, g[i], fd)
    assert np.all(np.isfinite(g)) and np.linalg.norm(g) > 0


def test_rev_and_fwd_gradients_agree():
    (pr1, th1), (pr2, th2) = _problem("rev"), _problem("fwd")
    (_, _), g1 = pr1.value_and_grad(th1)
    (_, _), g2 = pr2.value_and_grad(th2)
    np.testing.assert_allclose(np.asarray(g1), np.asarray(g2), rtol=1e-8, atol=1e-12)


def test_auto_gradient_picks_by_the_measured_cost_table():
    from tuning.optimize import GRAD_COST_6, pick_grad

    # at each measured batch size, the cheaper of the two measured ratios
    for n, (fwd, rev) in GRAD_COST_6.items():
        assert pick_grad(n, 6) == ("rev" if rev < fwd else "fwd"), n
    assert pick_grad(4, 6) == "fwd"  # the Adam tuner's default 4 training plants: forward mode, as before
    assert pick_grad(1, 200) == "rev"  # many parameters: the adjoint's cost does not grow with them
    assert pick_grad(10 ** 6, 6) == pick_grad(max(GRAD_COST_6), 6)  # beyond the table: its last row
    lc = parse({**SHORT, "controller": {"kind": "spc"}})
    assert Problem(lc, Parameterisation("spc"), Objective(), 2, 0, "auto").grad == "fwd"
    assert Settings().grad == "auto"


@pytest.mark.slow  # 49 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_a_breached_candidate_gets_a_finite_cost_and_gradient():
    lc = parse({**SHORT, "controller": {"kind": "spc"}, "initial": {"v": 0.01}})
    p = Parameterisation("spc")
    pr = Problem(lc, p, Objective(), 2, 0, "rev")
    th = p.from_gains(lc.case.gains._replace(rho=jnp.asarray(0.005)), lc.case.kb, 0.0)  # s(0) = 2 rho
    pr.set_scale(th)
    (val, (t, m)), g = pr.value_and_grad(th)
    assert bool(jnp.all(m.barrier_breached))
    assert np.isfinite(float(val)) and float(jnp.mean(t["constraint"])) > 0
    assert np.all(np.isfinite(np.asarray(g))) and np.linalg.norm(np.asarray(g)) > 0


class _Count:
    """Counts evaluations by (role, kind): an ``on_eval`` callback for tune()."""

    def __init__(self):
        self.n = {}

    def __call__(self, pr, kind, theta, out):
        self.n[(pr.role, kind)] = self.n.get((pr.role, kind), 0) + 1


@pytest.mark.slow  # 48 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_tuner_lowers_the_cost_and_never_accepts_a_breach(tmp_path):
    lc = parse({**SHORT, "controller": {"kind": "spc"}})
    s = Settings(steps=4, samples=2, val_samples=2, val_every=2, lr=0.1)
    count = _Count()
    r = tune(lc, Parameterisation("spc"), Objective(), s, tmp_path, on_eval=count, problems=PROBLEMS)
    h = [e for e in r["history"] if "cost" in e]
    assert h[-1]["cost"] < h[0]["cost"]
    # a candidate is judged by its cost; only the start and each accepted step pay for a gradient
    n_acc = sum(e["accepted"] for e in h)
    assert count.n[(0, "vg")] == 1 + n_acc
    assert count.n[(0, "cost")] == n_acc + sum(e["breached_candidates"] for e in h)
    assert r["best_val"] < r["history"][0]["val_cost"]
    pr = r["train"]
    _, (_, m) = pr.cost(r["best_theta"])
    assert not bool(jnp.any(m.barrier_breached)) and not bool(jnp.any(m.violated))


def test_a_step_whose_every_candidate_breaches_ends_the_run(tmp_path):
    lc = parse({**SHORT, "controller": {"kind": "spc"}})
    s = Settings(steps=5, samples=2, val_samples=2, val_every=5, lr=30.0, max_halvings=1)  # steps of e^30, e^15
    fixed = {"ise": 2.0, "itae": 1.0, "smooth_max": 0.5, "effort": 3.0}  # a normalisation given, not measured
    count = _Count()
    r = tune(lc, Parameterisation("spc"), Objective(), s, tmp_path, scale=fixed, on_eval=count, problems=PROBLEMS)
    assert r["scale"] == fixed == r["train"].scale == r["val"].scale
    assert r["history"][0]["val_cost"] == float(r["val"].cost(r["theta0"])[0])
    last = r["history"][-1]
    assert r["stopped"] == last["stopped"] == "stuck" and last["step"] == 1
    assert last["breached_candidates"] == 2 and not last["accepted"]
    assert count.n[(0, "vg")] == 1 and count.n[(0, "cost")] == 2  # the rejected candidates cost no gradient
    assert (0, "scale") not in count.n
    assert "val_cost" in last and r["best_step"] == 0  # the last iterate (the start) is validated


@pytest.mark.slow  # 47 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_resume_after_a_kill_ends_in_the_same_gains(tmp_path, monkeypatch):
    lc = parse({**SHORT, "sim": {"T": 0.1, "window": [0.0, 0.1]}, "controller": {"kind": "spc"}})
    s = Settings(steps=3, samples=2, val_samples=2, val_every=1, lr=0.1)
    full = tune(lc, Parameterisation("spc"), Objective(), s, tmp_path / "a", problems=PROBLEMS)
    calls = {"n": 0}

    def killer(step, *a):
        calls["n"] += 1
        if step == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        tune(lc, Parameterisation("spc"), Objective(), s, tmp_path / "b", progress=killer, problems=PROBLEMS)
    assert (tmp_path / "b" / "checkpoint.npz").exists()
    resumed = tune(lc, Parameterisation("spc"), Objective(), s, tmp_path / "b", resume=True, problems=PROBLEMS)
    np.testing.assert_array_equal(np.asarray(full["best_theta"]), np.asarray(resumed["best_theta"]))
    assert [e.get("cost") for e in full["history"]] == [e.get("cost") for e in resumed["history"]]


@pytest.mark.parametrize("table, key", [
    ({"ise": -1.0}, "tuning.ise"),
    ({"wobble": 1.0}, "tuning.wobble"),
    ({"steps": 0}, "tuning.steps"),
    ({"max_halvings": -1}, "tuning.max_halvings"),
    ({"aggregate": "median"}, "tuning.aggregate"),
    ({"ise": 0.0, "smooth_max": 0.0}, "tuning"),
    ({"bounds": {"k9": [1, 2]}}, "tuning.bounds.k9"),
    ({"bounds": {"k1": [5, 2]}}, "tuning.bounds.k1"),
])
def test_bad_tuning_input_names_the_key(table, key):
    with pytest.raises(CaseError) as err:
        tcfg.parse(table, "spc")
    assert key in str(err.value)


@pytest.mark.slow  # a smoke run of a study or a second path (CI time; run with --runslow)
def test_cli_tune_short_writes_gains_that_simulate_loads(tmp_path):
    case = tmp_path / "c.toml"
    case.write_text("""
[sim]
T = 0.2
window = [0.0, 0.2]
[uncertainty]
seed = 5
m = { dist = "uniform", low = 6.4, high = 9.6 }
[tuning]
method = "adam"
steps = 2
samples = 2
val_samples = 2
val_every = 1
""")
    out = tmp_path / "t"
    assert main(["tune", str(case), "--out", str(out)]) == 0
    for f in ("gains.toml", "history.json", "cost.png", "errors_before_after.png", "before_after.json"):
        assert (out / f).stat().st_size > 0
    assert not (out / "checkpoint.npz").exists()
    hist = json.loads((out / "history.json").read_text())["history"]
    assert {"cost", "terms", "gains", "grad_norm", "breached_candidates"} <= set(hist[1])
    assert main(["simulate", str(case), "--gains", str(out / "gains.toml"), "--out", str(tmp_path / "s")]) == 0
    lc = load(case, gains=out / "gains.toml")
    assert lc.controller == "spc" and float(lc.case.gains.k1) != 1e5
    # the tune command's claim: the gains it writes lower the validation cost from the start's
    ba = json.loads((out / "before_after.json").read_text())
    assert ba["tuned"]["val_cost"] < ba["start"]["val_cost"], ba
    assert ba["tuned"]["gains"] == pytest.approx({k: float(v) for k, v in zip(lc.case.gains._fields, lc.case.gains)})
    # and the nominal numbers it prints are those of a plain simulate with the written gains
    m = json.loads((tmp_path / "s" / "metrics.json").read_text())
    assert ba["tuned"]["nominal_max_mm"] == pytest.approx(m["max_mm"], rel=1e-12)


def test_cli_tune_bad_input_exits_2_and_writes_nothing(tmp_path):
    case = tmp_path / "c.toml"
    case.write_text("[controller]\nrho = 0.07\n")
    out = tmp_path / "t"
    assert main(["tune", str(case), "--out", str(out)]) == 2
    assert main(["tune", "--steps", "0", "--out", str(out)]) == 2
    bad = tmp_path / "b.toml"
    bad.write_text("[tuning]\nmethod = \"adam\"\nise = -1.0\n")
    assert main(["tune", str(bad), "--out", str(out)]) == 2
    assert not out.exists()


RIG_CASE = case_file("rig_case1")


def _rig_case(tmp_path, extra=""):
    case = tmp_path / "rig.toml"
    case.write_text(f'include = "{RIG_CASE}"\n[sim]\nT = 0.3\nwindow = [0.1, 0.3]\n'
                    '[uncertainty]\nseed = 4\nm = { dist = "uniform", low = 6.4, high = 9.6 }\n' + extra)
    return case


def test_rig_gradient_agrees_with_central_finite_differences(tmp_path):
    # on the rig (sampled loop, filters, two-chamber plant with charge valves, motor lag,
    # saturation) without the encoder's quantiser and the pressure noise: with the quantiser the
    # cost is a staircase in θ, and with the noise it has structure finer than h = 1e-4
    # (docs/rig.md, "Gradients on the rig")
    from phajax.case import read_case

    loaded = parse(read_case(_rig_case(tmp_path, "[rig]\nencoder_step = 0.0\npressure_noise = 0.0\n")))
    param = Parameterisation("spc")
    pr = Problem(loaded, param, Objective(), 2, 0, "fwd")
    th = param.from_gains(loaded.case.gains, pr.kb, pr.e1_0)
    pr.set_scale(th)
    (val, (_, m)), g = pr.value_and_grad(th)
    assert np.all(np.isfinite(np.asarray(g))) and bool(np.all(np.asarray(m.finite)))
    f = lambda x: float(pr.cost(x)[0])  # noqa: E731
    for i in range(th.size):
        # h = 1e-6: the valves' max(·, 0) kinks leave a ~1e-4 truncation error in a difference of
        # h = 1e-4 on the converged rig (issue 17; experiments.rig_gradient_check: 9.6e-5 at 1e-4, 1e-10 at 1e-6)
        h = 1e-6
        e = jnp.zeros_like(th).at[i].set(h)
        fd = (f(th + e) - f(th - e)) / (2 * h)
        assert abs(float(g[i]) - fd) <= 1e-4 * max(1e-3, abs(fd)), (i, float(g[i]), fd)


@pytest.mark.slow  # 42 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_cli_tunes_on_the_rig_and_refuses_reverse_mode(tmp_path):
    case = _rig_case(tmp_path, "[tuning]\nsteps = 2\nsamples = 2\nval_samples = 2\nval_every = 1\n")
    out = tmp_path / "t"
    assert main(["tune", str(case), "--out", str(out)]) == 0
    assert (out / "gains.toml").exists() and (out / "errors_before_after.png").exists()
    ba = json.loads((out / "before_after.json").read_text())
    hist = json.loads((out / "history.json").read_text())
    if hist["best_step"] > 0:  # it moved: to gains with a lower validation cost on the rig
        assert ba["tuned"]["val_cost"] < ba["start"]["val_cost"], ba
    else:
        assert ba["tuned"]["val_cost"] == ba["start"]["val_cost"]
    bad = _rig_case(tmp_path / "b" if (tmp_path / "b").mkdir() is None else tmp_path, '[tuning]\ngrad = "rev"\n')
    assert main(["tune", str(bad), "--out", str(tmp_path / "r")]) == 2
    assert not (tmp_path / "r").exists()


@pytest.mark.slow  # 43 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_secant_gradient_is_central_differences_of_the_cost():
    pr, th = _problem("fwd")
    loaded = pr.loaded
    sec = Problem(loaded, pr.param, pr.obj, 2, 0, "secant", secant_h=1e-3)
    sec.scale = pr.scale
    (_, _), g = sec.value_and_grad(th)
    (_, _), g_exact = pr.value_and_grad(th)
    f = lambda x: float(pr.cost(x)[0])  # noqa: E731
    e = jnp.zeros_like(th).at[1].set(1e-3)
    assert float(g[1]) == pytest.approx((f(th + e) - f(th - e)) / 2e-3, rel=1e-9)
    # on this smooth problem a 1e-3 secant is close to the exact gradient
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_exact), rtol=2e-2, atol=1e-3 * float(jnp.max(jnp.abs(g_exact))))
    with pytest.raises(CaseError, match="tuning.secant_h"):
        Settings(grad="secant", secant_h=0.0)


SCENARIO_CASE = """
[sim]
T = 0.2
window = [0.1, 0.2]
[uncertainty]
seed = 5
m = { dist = "uniform", low = 6.4, high = 9.6 }
beta_e = { dist = "uniform", low = 0.5e9, high = 1.5e9 }
[tuning]
samples = 2
pool = 8
heldout = 8
rounds = 1
maxiter = 3
chunk = 8
check_plants = 2
refine = 0
"""


def test_cli_tune_scenario_default_writes_a_heldout_table_that_an_independent_run_confirms(tmp_path, capsys):
    """The default method: gains.toml, history.json, heldout.json, plots, and a printed table and verdict
    whose held-out numbers equal a plain phajax.run_batch of the written gains on the same unseen plants."""
    from phajax import uncertainty as unc
    from tuning.scenario import HELDOUT_OFFSET

    case = tmp_path / "c.toml"
    case.write_text(SCENARIO_CASE)
    out = tmp_path / "t"
    assert main(["tune", str(case), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "held-out check on 8 unseen plants" in printed and "verdict:" in printed
    for f in ("gains.toml", "history.json", "heldout.json", "rounds.png", "errors_before_after.png"):
        assert (out / f).stat().st_size > 0
    assert not (out / "checkpoint.json").exists()
    hist = json.loads((out / "history.json").read_text())
    assert hist["method"] == "scenario" and len(hist["rounds"]) == 1 and hist["step_checks"]
    last = hist["rounds"][-1]
    assert max(last["pool_hmax_by"].values()) == last["pool_hmax"]
    # one round, its limit: the printout says so exactly when pool plants are left outside the constraints
    assert ("note: the run stopped at its round limit (1) with" in printed) == (last["pool_violating"] > 0)
    held = json.loads((out / "heldout.json").read_text())
    lc = load(case, gains=out / "gains.toml")
    spec = unc.parse(lc.uncertainty, lc.case)
    plants = unc.draw(unc.Spec(spec.dists, spec.seed + HELDOUT_OFFSET, "random"), np.arange(8), 8)
    cfg = dataclasses.replace(lc.config, dt=held["dt"])
    m = phajax.run_batch(phajax.batch(lc.case, values=plants), cfg)
    ise = np.asarray(m.ise) * 1e6
    assert held["tuned"]["median_ise_mm2s"] == pytest.approx(float(np.median(ise)), rel=1e-9)
    assert held["tuned"]["breached"] == int(np.sum(np.asarray(m.barrier_breached)))
    assert held["tuned"]["median_ise_mm2s"] < held["start"]["median_ise_mm2s"]
    # the plants outside the tuner's own constraints: printed, and recounted from the same run for kb and
    # the barrier (the soft ratios against 1 - margin, as the tuner's constraints h are)
    t = held["tuned"]
    assert "outside constraints (95% CI)" in printed
    assert ("leave the tuner's own constraints" in printed) == (t["outside_constraints"] > 0)
    lim = 1.0 - 0.05
    assert t["outside_by"]["e1"] == int(np.sum(np.asarray(m.soft_e1_ratio) > lim))
    assert t["outside_by"]["s"] == int(np.sum(np.asarray(m.soft_s_ratio) > lim))
    assert max(t["outside_by"].values()) <= t["outside_constraints"] <= sum(t["outside_by"].values()) + t["nonfinite"]


@pytest.mark.parametrize("table, key", [
    ({"method": "newton"}, "tuning.method"),
    ({"measure": "median"}, "tuning.measure"),
    ({"margin": 1.0}, "tuning.margin"),
    ({"samples": 0}, "tuning.samples"),
    ({"steps": 3}, "tuning.steps"),  # an Adam key under the default method
    ({"bounds": {"k1": [1e3, float("inf")]}}, "tuning.bounds.k1"),
])
def test_bad_scenario_tuning_input_names_the_key(table, key):
    with pytest.raises(CaseError) as err:
        tcfg.plan(table, "spc")
    assert key in str(err.value)


@pytest.mark.slow  # 34 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_the_scenario_method_runs_on_a_rig_case_cost_only(tmp_path):
    """``method = "scenario"`` on a [rig] case: CMA-ES in both phases (the rig's tangents explode), no
    stiffness constraint (its controller is sampled; a non-zero one is refused), each plant its own
    noise key; the held-out table and the quarter-step check on the rig's plant sub-step."""
    assert tcfg.plan(None, "spc", rig=True).method == "adam"  # the rig's default is unchanged
    assert tcfg.plan(None, "spc").method == "scenario"
    plan = tcfg.plan({"method": "scenario"}, "spc", rig=True)
    assert plan.settings.solver == "cma" and plan.settings.stiffness == 0.0 and plan.settings.horizon == 0.0
    with pytest.raises(CaseError, match="tuning.stiffness"):
        tcfg.plan({"method": "scenario", "stiffness": 2.0}, "spc", rig=True)
    case = _rig_case(tmp_path, '[tuning]\nmethod = "scenario"\nsamples = 2\npool = 4\nheldout = 4\nrounds = 1\n'
                               'maxiter = 2\ngenerations = 2\npopsize = 4\nchunk = 8\ncheck_plants = 2\nrefine = 0\n'
                               'nudges = 0\n')
    out = tmp_path / "t"
    assert main(["tune", str(case), "--out", str(out), "--quiet"]) == 0
    hist = json.loads((out / "history.json").read_text())
    held = json.loads((out / "heldout.json").read_text())
    assert hist["rig"] and hist["dt"] == 5e-5 and hist["step_checks"][0]["dt_fine"] == 1.25e-5
    assert hist["work"]["jac_plants"] == 0 and all(s["phase"] != 2 or s.get("solver") == "cma" for s in hist["solves"])
    assert held["tuned"]["n"] == 4 and held["start"]["n"] == 4
    # the plants' noise keys differ, so the held-out plants are not one noise realisation four times
    from tuning import scenario as sc

    keys = sc.plant_values(None, sc.HELDOUT_OFFSET, np.arange(4), parse(read_case(case)).rig)["_key"]
    assert len({tuple(k) for k in keys}) == 4


@pytest.mark.parametrize("key, value", [("screen", 1000), ("promote", 2), ("promote_max", 16), ("promote_above", 0.8),
                                        ("breached", "carry")])
def test_the_adam_tuners_removed_acceptance_rules_are_unknown_keys(key, value):
    """Screening with promotion, its safeguard and ``carry`` were removed in issue 12 (docs/tuning_study.md):
    a case that still sets one is told so by name, not silently run without it."""
    with pytest.raises(CaseError, match=f"tuning.{key}: unknown key"):
        tcfg.plan({"method": "adam", key: value}, "spc")


def test_the_printout_says_when_the_run_stopped_with_pool_plants_outside_its_constraints():
    """A run that ends at its round limit with pool plants past (1 - margin) x a bound says how many and on
    which constraint, before the verdict (the held-out check can pass while the pool is not clean)."""
    from types import SimpleNamespace

    from phajax.cli import _print_heldout

    chk = {"rel_change": {"median_ise": 0.001}, "allowed": {"median_ise": 0.01}, "nudges": 0, "dt": 2.5e-4,
           "dt_fine": 6.25e-5, "n": 4, "passed": True}
    rounds = [{"pool_violating": 37, "pool_hmax": 0.073, "pool_hmax_by": {"e1": -2.6, "stiffness": 0.073}}]
    settings = SimpleNamespace(rounds=4, pool=1000, dt_tol=0.01, strategy="rounds")
    loaded = SimpleNamespace(rig=None, config=SimpleNamespace(dt=2.5e-4, T=20.0), controller="spc")

    def printed(done: bool, start="note: the run stopped", train_T=20.0, late=()) -> list:
        res = SimpleNamespace(step_checks=[chk], heldout={}, eval_dt=2.5e-4, train_dt=2.5e-4, train_T=train_T,
                              state=SimpleNamespace(refinements=[], rounds=rounds, done=done, late=list(late)))
        lines = []
        _print_heldout(res, settings, loaded, lambda *t: lines.append(" ".join(t)))
        return [ln for ln in lines if ln.startswith(start)]

    note = printed(done=False)
    assert len(note) == 1 and "37 of the pool's 1000 plants" in note[0] and "on stiffness" in note[0]
    assert printed(done=True) == []
    # the rounds' horizon and the late check are said too, and nothing about them when the rounds ran 20 s
    late = [{"round": 2, "T": 5.0, "T_new": 10.0, "plants": 1}]
    notes = printed(done=True, start="note:", train_T=10.0, late=late)
    assert any("after round 2, 1 pool plants" in n and "ran 10 s from then on" in n for n in notes), notes
    assert any("the rounds ran 10 s" in n and "the case's 20 s" in n for n in notes), notes
    assert printed(done=True, start="note:") == []


def test_the_gauss_newton_solver_and_explore_are_checked_before_anything_runs():
    """``solver = "gn"`` needs the simulation's per-sample error: refused on a [rig] case; ``explore``
    and ``radius`` are validated like every other key."""
    assert tcfg.plan({"solver": "gn", "explore": 5, "radius": 0.2}, "spc").settings.solver == "gn"
    with pytest.raises(CaseError, match='tuning.solver = "gn"'):
        tcfg.plan({"method": "scenario", "solver": "gn"}, "spc", rig=True)
    for bad, key in (({"explore": -3}, "tuning.explore"), ({"radius": 0.0}, "tuning.radius"),
                     ({"solver": "gn", "measure": "cvar"}, "tuning.measure")):
        with pytest.raises(CaseError, match=key):
            tcfg.plan(bad, "spc")


@pytest.mark.slow  # 35 s on the 2-core AMD (AVX2): out of CI for the suite's time (passed at this commit)
def test_cli_population_run_with_k2_offset_writes_gains_from_theta_in_its_coordinates(tmp_path):
    """`phajax tune` with k2_offset (and the population strategy, the pairing measured from the naive start):
    history.json's θ are in ln(k2 + b3), gains.toml holds the gains themselves, and each is the other's
    image through the offset; the start's θ_k2 is ln(k2 + b3) of the case's k2."""
    case = tmp_path / "c.toml"
    case.write_text('[controller]\nkind = "spc"\n[sim]\nT = 0.2\nwindow = [0.1, 0.2]\n[uncertainty]\nseed = 4\n'
                    'm = { dist = "uniform", low = 6.4, high = 9.6 }\n[tuning]\nk2_offset = true\n'
                    'strategy = "population"\nsamples = 2\npool = 8\nbudget = 150.0\nevery = 2\npatience = 3\n'
                    'popsize = 4\narchive = 2\nchunk = 8\nheldout = 4\ncheck_plants = 2\nrefine = 0\nnudges = 0\n')
    out = tmp_path / "t"
    assert main(["tune", str(case), "--out", str(out), "--quiet"]) == 0
    hist = json.loads((out / "history.json").read_text())
    assert hist["settings"]["k2_offset"] is True
    lc = load(str(case))
    b3 = tcfg.k2_offset("spc", lc.case)
    k = Parameterisation("spc").names.index("k2")
    assert hist["theta0"][k] == pytest.approx(np.log(float(lc.case.gains.k2) + b3), rel=1e-14)
    tuned = load(str(case), gains=str(out / "gains.toml")).case.gains
    assert float(tuned.k2) == pytest.approx(np.exp(hist["theta"][k]) - b3, rel=1e-9) and float(tuned.k2) > 0
    # a bad value is one line, exit status 2, nothing written
    bad = tmp_path / "b.toml"
    bad.write_text(case.read_text().replace("k2_offset = true", "k2_offset = 1"))
    assert main(["tune", str(bad), "--out", str(tmp_path / "b")]) == 2 and not (tmp_path / "b").exists()
