"""Scenario tuning (tuning/scenario.py): Jacobian, stiffness, SQP feasibility, phase I, cutting planes, resume.

Every test uses the same 0.2 s problem, so the compiled functions are shared (tuning.scenario.evaluator).
"""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import phajax
from phajax import uncertainty as unc
from phajax.case import CaseError
from tuning import scenario as sc
from tuning.parameterisation import Parameterisation

CFG = phajax.SimConfig(T=0.2, window=(0.1, 0.2))
PARAM = Parameterisation("spc")


@pytest.fixture(scope="module")
def setup():
    lc = phajax.load_case("phajax/cases/paper_sim_uncertain.toml")
    spec = unc.parse(lc.uncertainty, lc.case)
    ev = sc.evaluator(lc.case, PARAM, CFG, sc.Settings())
    theta0 = np.asarray(PARAM.from_gains(lc.case.gains, ev.kb, ev.e1_0))
    plants = sc.plant_values(spec, 0, np.arange(2))
    return lc, spec, ev, theta0, plants


def resimulate(lc, ev, theta, plants):
    """The constraint ratios at θ from a fresh, independent run (phajax.run_batch)."""
    case = dataclasses.replace(lc.case, gains=PARAM.to_gains(jnp.asarray(theta), ev.kb, ev.e1_0))
    # vmapped by hand: phajax.run_batch -> batches.batch_size zips tree leaves of the case with those of
    # in_axes, whose None leaves jax drops, and fails here with an IndexError (reported, not edited here)
    b = phajax.batch(case, values=plants)
    m = jax.jit(jax.vmap(phajax.metrics_fn(CFG), in_axes=(b.in_axes, None)))(b.case, None)
    return np.maximum(np.asarray(m.soft_e1_ratio), np.asarray(m.soft_s_ratio)), m


def test_jacobian_matches_central_differences(setup):
    lc, spec, ev, theta0, plants = setup
    v, j = ev.jacobian(theta0, plants)
    h = 1e-5
    for k in (0, 1, 3, 5):  # k1, k2, h2, r (h1's and ρ's sensitivities are tiny at this start)
        e = np.zeros_like(theta0)
        e[k] = h
        vp, vm = ev.values(theta0 + e, plants), ev.values(theta0 - e, plants)
        for name in ("logise", "h"):
            fd = (vp[name] - vm[name]) / (2 * h)
            an = j[name][..., k]
            np.testing.assert_allclose(an, fd, rtol=2e-3, atol=1e-6 * max(1.0, np.abs(fd).max()))


@pytest.mark.slow  # 25 s on the 2-core AVX2 machine (the floor is off by default): out of CI for the suite's time (passed in the full suite at a94f616)
def test_the_measure_adds_the_resolution_floor_and_its_jacobian_shrinks_below_it(setup):
    # F's per-plant term is log(ISE + resolution²·window) in mm²·s: with resolution 0 it is log ISE;
    # the Jacobian of the floored term is ISE/(ISE + floor) times that of log ISE
    lc, spec, ev, theta0, plants = setup
    bare = sc.evaluator(lc.case, PARAM, CFG, sc.Settings(resolution=0.0))
    res = 2e-6
    floored = sc.evaluator(lc.case, PARAM, CFG, sc.Settings(resolution=res))
    v0, j0 = bare.jacobian(theta0, plants)
    v1, j1 = floored.jacobian(theta0, plants)
    ise_mm = np.asarray(v0["ise"]) * 1e6
    floor = (res * 1e3) ** 2 * (CFG.window[1] - CFG.window[0])
    np.testing.assert_allclose(v0["logise"], np.log(ise_mm), rtol=1e-12)
    np.testing.assert_allclose(v1["logise"], np.log(ise_mm + floor), rtol=1e-12)
    w = ise_mm / (ise_mm + floor)
    np.testing.assert_allclose(j1["logise"], w[:, None] * j0["logise"], rtol=1e-9, atol=1e-14)
    np.testing.assert_array_equal(v0["h"], v1["h"])  # the constraints do not see it
    assert 0.0 < w.min() < 1.0


def test_forward_difference_jacobian_is_one_batch_and_matches_the_exact_one(setup):
    """``jacobian = "fd"``: θ and its d neighbours in one vmapped call; at a small step it agrees with
    forward mode, at the default step (1e-3) to its first-order error."""
    lc, spec, ev, theta0, plants = setup
    v, j = ev.jacobian(theta0, plants)
    for step, rtol in ((1e-6, 1e-3), (1e-3, 5e-2)):
        vf, jf = ev.jacobian_fd(theta0, plants, step)
        for name in ("logise", "h"):
            # the value at θ: the same runs in another batch shape (the last bits may differ)
            np.testing.assert_allclose(vf[name], ev.values(theta0, plants)[name], rtol=1e-12, atol=1e-12)
            for k in (0, 1, 3, 5):  # as above: the sensitivities that are not tiny here
                np.testing.assert_allclose(jf[name][..., k], j[name][..., k], rtol=rtol,
                                           atol=1e-6 * max(1.0, np.abs(j[name][..., k]).max()))
    prob = sc.SetProblem(ev, plants, sc.Settings(jacobian="fd"), sc.Counter(), n_obj=2)
    prob.df(theta0)
    assert prob.count.jac_plants == 0 and prob.count.value_plants == 2 * (theta0.size + 1)
    with pytest.raises(CaseError, match="tuning.jacobian"):
        sc.Settings(jacobian="adjoint")


def _numeric_radius(case):
    """max |λ| of a central-difference Jacobian of the loop's RHS (numpy): independent of jacfwd and the LSE."""
    from jax.flatten_util import ravel_pytree

    from phajax.simulate import init, prepare, rhs

    prep = prepare(case)
    x0, unravel = ravel_pytree(init(case))
    f = lambda xx: np.asarray(ravel_pytree(rhs(case, 0.0, unravel(jnp.asarray(xx)), prep=prep)[0])[0])  # noqa: E731
    x0 = np.asarray(x0)
    J = np.zeros((x0.size, x0.size))
    for i in range(x0.size):
        d = 1e-6 * max(1.0, abs(x0[i]))
        e = np.zeros_like(x0)
        e[i] = d
        J[:, i] = (f(x0 + e) - f(x0 - e)) / (2 * d)
    return float(np.max(np.abs(np.linalg.eigvals(J))))


@pytest.mark.parametrize("h2_factor", [1.0, 1e-2])
def test_stiffest_mode_matches_a_finite_difference_jacobian(setup, h2_factor):
    lc, *_ = setup
    case = dataclasses.replace(lc.case, gains=lc.case.gains._replace(h2=lc.case.gains.h2 * h2_factor))
    lam = float(sc.stiffest_mode(case))
    assert lam == pytest.approx(_numeric_radius(case), rel=0.02)  # the smooth max is ≥ the max, within 2 %


def test_the_stiffness_bound_separates_converged_from_unstable_runs(setup):
    """Past RK4's real bound (|λ·dt| > 2.785) the run is not an approximation of the loop any more; well
    inside it the run agrees with a quarter step: the reason the tuner constrains |λ|·dt ≤ κ."""
    lc, *_ = setup
    cfg = phajax.SimConfig(T=0.2, window=(0.0, 0.2))
    out = {}
    for f in (1.0, 1e-2):  # h2 / 100: the second DOB 100× faster
        case = dataclasses.replace(lc.case, gains=lc.case.gains._replace(h2=lc.case.gains.h2 * f))
        lam_dt = float(sc.stiffest_mode(case)) * cfg.dt
        a = phajax.simulate(case, cfg, save=False).metrics
        b = phajax.simulate(case, dataclasses.replace(cfg, dt=cfg.dt / 4), save=False).metrics
        rel = abs(float(a.ise) - float(b.ise)) / float(b.ise) if bool(a.finite) else float("inf")
        out[f] = (lam_dt, rel)
    (lam_ok, rel_ok), (lam_bad, rel_bad) = out[1.0], out[1e-2]
    assert lam_ok < sc.Settings().stiffness and rel_ok < 1e-2
    assert lam_bad > 2.785 and rel_bad > 0.5, out


@pytest.mark.parametrize("solver", ["slsqp", "cma"])
def test_the_solver_returns_a_point_feasible_when_resimulated(setup, solver):
    lc, spec, ev, theta0, plants = setup
    s = sc.Settings(maxiter=6, solver=solver)
    prob = sc.SetProblem(ev, plants, s, sc.Counter(), n_obj=2)
    assert prob.hmax(theta0) <= 0, "this test starts feasible"
    log = []
    th = sc.solve_round(prob, theta0, theta0 - 1.0, theta0 + 1.0, s, log)
    assert log[-1]["phase"] == 2 and log[-1]["accepted"]
    assert prob.f(th) < prob.f(theta0)
    ratio, m = resimulate(lc, ev, th, plants)
    assert np.all(ratio <= 1 - s.margin + 1e-9), ratio
    assert not np.any(np.asarray(m.barrier_breached)) and np.all(np.asarray(m.finite))


@pytest.mark.slow  # 67 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_phase_one_turns_an_infeasible_start_feasible(setup):
    lc, spec, ev, theta0, plants = setup
    ratio0, _ = resimulate(lc, ev, theta0, plants)
    margin = 1.0 - 0.6 * ratio0.max()  # the start violates on the worst plant by 40 %
    s = sc.Settings(margin=float(margin), maxiter=10)
    ev_m = sc.evaluator(lc.case, PARAM, CFG, s)
    prob = sc.SetProblem(ev_m, plants, s, sc.Counter(), n_obj=2)
    assert prob.hmax(theta0) > 0
    log = []
    th = sc.solve_round(prob, theta0, theta0 - 2.0, theta0 + 2.0, s, log)
    assert log[0]["phase"] == 1 and log[0]["h_end"] <= 0
    ratio, _ = resimulate(lc, ev, th, plants)
    assert np.all(ratio <= 1 - margin + 1e-9), (ratio, 1 - margin)


def test_the_cutting_plane_loop_adds_the_most_violating_pool_plants(setup):
    lc, spec, ev, theta0, plants = setup
    pool = sc.plant_values(spec, sc.POOL_OFFSET, np.arange(8))
    h_set = ev.values(theta0, sc.plant_values(spec, sc.SET_OFFSET, [0, 1]))["h"][:, :2].max()
    h_pool = ev.values(theta0, pool)["h"][:, :2].max(axis=1)  # the e1 and s constraints (not the stiffness)
    assert h_pool.max() > h_set, "this test needs a pool plant closer to kb than the set's plants"
    # a margin between the set's worst and the pool's worst plant: some pool plants violate, no set plant
    ratio = np.exp(np.r_[h_set, np.sort(h_pool)]) * (1 - sc.Settings().margin)
    target = 0.5 * (max(ratio[0], ratio[-3]) + ratio[-1])
    s = sc.Settings(margin=float(1 - target), stiffness=0.0, samples=2, pool=8, rounds=1, add=2, maxiter=1,
                    step_box=1e-9, chunk=8, heldout=0, check_plants=0, refine=0)
    res = sc.tune(lc.case, PARAM, CFG, spec, theta0, settings=s, log=None)
    r0 = res.state.rounds[0]
    e1_ratio = np.exp(h_pool) * (1 - sc.Settings().margin)  # max(‖e1/kb‖, ‖s/ρ‖) per pool plant
    violators = np.flatnonzero(e1_ratio > target)
    assert r0["pool_violating"] == len(violators) >= 1
    expect = [int(i) for i in violators[np.argsort(-e1_ratio[violators], kind="stable")][:2]]
    assert r0["added"] == expect


def test_resume_after_a_round_ends_in_the_same_gains(setup, tmp_path):
    lc, spec, ev, theta0, plants = setup
    s = sc.Settings(samples=2, pool=8, rounds=2, maxiter=2, chunk=8, heldout=0, check_plants=0, refine=0)
    full = sc.tune(lc.case, PARAM, CFG, spec, theta0, settings=s, log=None)
    ck = tmp_path / "checkpoint.json"

    class Kill(Exception):
        pass

    def kill(k, n, txt):
        if k == 1:
            raise Kill

    with pytest.raises(Kill):
        sc.tune(lc.case, PARAM, CFG, spec, theta0, settings=s, checkpoint=ck, meta={"m": 1}, progress=kill, log=None)
    assert json.loads(ck.read_text())["state"]["round"] == 1
    resumed = sc.tune(lc.case, PARAM, CFG, spec, theta0, settings=s, checkpoint=ck, resume=True, meta={"m": 1},
                      log=None)
    np.testing.assert_array_equal(full.theta, resumed.theta)
    strip = lambda rows: [{k: v for k, v in r.items() if k not in ("wall_s", "sim_equivalents")} for r in rows]  # noqa: E731
    assert strip(full.state.rounds) == strip(resumed.state.rounds)
    with pytest.raises(CaseError, match="resume"):
        sc.tune(lc.case, PARAM, CFG, spec, theta0, settings=s, checkpoint=ck, resume=True, meta={"m": 2}, log=None)


@pytest.mark.slow  # 156 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_a_round_whose_result_leaves_a_constraint_at_a_quarter_step_is_solved_again_at_that_step(setup):
    """The step follows the candidate (issue 12): u_max is put between the paper gains' peak drive at dt
    and at dt/4, so the start is feasible at the run's step and past u_max / (1 - margin) at a quarter
    of it; the round check must refine the training step once, redo round 0 there, and the final check
    must start from the refined step. With ``refine = 0`` nothing is checked or refined."""
    lc, spec, ev, theta0, plants = setup
    base = dict(stiffness=0.0, samples=2, pool=8, rounds=1, maxiter=1, step_box=1e-9, chunk=8, heldout=0,
                check_plants=0, nudges=0)
    probe = sc.Settings(**base, u_max=1e6)
    set_plants = sc.plant_values(spec, sc.SET_OFFSET, [0, 1])
    u_dt = sc.evaluator(lc.case, PARAM, CFG, probe).values(theta0, set_plants)["max_abs_u"].max()
    u_fine = sc.evaluator(lc.case, PARAM, sc.at_step(CFG, CFG.dt / 4), probe).values(theta0, set_plants)["max_abs_u"].max()
    assert u_fine > u_dt * (1 + 1e-9), (u_dt, u_fine)  # RK4's error at 0.25 ms moves the peak drive
    margin = 0.25 * (u_fine / u_dt - 1)  # u_fine / (1 - margin) lies beyond...
    u_max = float(u_dt * (1 + 2 * margin))  # ...this bound, which u_dt keeps
    s = sc.Settings(**base, u_max=u_max, margin=float(margin), refine=1)
    assert sc.round_check(lc.case, PARAM, CFG, s, theta0, set_plants)["passed"] is False
    res = sc.tune(lc.case, PARAM, CFG, spec, theta0, settings=s, log=None)
    (ref,) = res.state.refinements
    assert ref["round"] == 0 and ref["dt_fine"] == CFG.dt / 4 and ref["hmax_by"]["effort"] > ref["limit"]
    assert res.train_dt == CFG.dt / 4 and res.state.rounds[0]["dt"] == CFG.dt / 4
    assert len(res.state.rounds) == 1 and res.step_checks[0]["dt"] == CFG.dt / 4
    assert res.state.counter.weight == 4
    # the refined run's stiffness still holds the gains to the case's step, where they will be used
    ev_run = sc.evaluator(lc.case, PARAM, sc.at_step(CFG, CFG.dt / 4), dataclasses.replace(s, stiffness=2.0),
                          stiffness_dt=CFG.dt)
    ev_case = sc.evaluator(lc.case, PARAM, CFG, dataclasses.replace(s, stiffness=2.0))
    lam = [e.values(theta0, set_plants)["lam_dt"] for e in (ev_run, ev_case)]
    np.testing.assert_allclose(lam[0], lam[1], rtol=1e-12)
    plain = sc.tune(lc.case, PARAM, CFG, spec, theta0, settings=dataclasses.replace(s, refine=0), log=None)
    assert plain.state.refinements == [] and plain.train_dt == CFG.dt and plain.state.rounds[0]["round_check"] is None
    # the paper's gains on their own case: the round check passes at the default margin
    assert sc.round_check(lc.case, PARAM, CFG, sc.Settings(), theta0, set_plants)["passed"]


def test_a_short_training_horizon_runs_the_rounds_short_and_the_checks_at_the_cases_horizon(setup):
    """``tuning.horizon``: the rounds (their F and constraints, the pool) run the shortened case, its window
    the last fifth; the step check and the held-out check run the case's own horizon. Checked against
    independent evaluations at each horizon, which differ."""
    lc, spec, ev, theta0, plants = setup
    case_cfg = phajax.SimConfig(T=0.4, window=(0.32, 0.4))
    s = sc.Settings(samples=2, pool=8, rounds=1, maxiter=1, chunk=8, heldout=8, check_plants=0, nudges=0,
                    refine=0, horizon=0.2)
    short = sc.training_config(case_cfg, s)
    assert short.T == 0.2 and short.window == pytest.approx((0.16, 0.2), rel=1e-12)
    for h in (0.0, 0.4, 1.0):  # off, or not shorter: the case's own
        assert sc.training_config(case_cfg, dataclasses.replace(s, horizon=h)) is case_cfg
    with pytest.raises(CaseError, match=r"tuning\.horizon = 0\.2005"):  # not a whole number of 1 ms samples
        sc.training_config(case_cfg, dataclasses.replace(s, horizon=0.2005))
    res = sc.tune(lc.case, PARAM, case_cfg, spec, theta0, settings=s, log=None)
    assert res.train_T == 0.2 and (res.scenario_bound is None or res.scenario_bound["horizon_s"] == 0.2)
    set_plants = sc.plant_values(spec, sc.SET_OFFSET, [0, 1])
    f_at = {T: sc.measure_value(sc.evaluator(lc.case, PARAM, cfg, s).values(res.theta, set_plants)["logise"], s)
            for T, cfg in ((0.2, short), (0.4, case_cfg))}
    assert abs(f_at[0.2] - f_at[0.4]) > 1e-3  # the two horizons are told apart
    # (the round's F may come from the Jacobian pass's primal, equal to a cost pass's to ~1e-8)
    assert res.state.rounds[0]["set_f"] == pytest.approx(f_at[0.2], abs=1e-5)
    hp = sc.plant_values(spec, sc.HELDOUT_OFFSET, np.arange(8))
    held = {T: sc.heldout(lc.case, PARAM, cfg, s, {"tuned": res.theta}, hp)["tuned"]["median_ise_mm2s"]
            for T, cfg in ((0.2, short), (0.4, case_cfg))}
    assert res.heldout["tuned"]["median_ise_mm2s"] == pytest.approx(held[0.4], rel=1e-12)
    assert held[0.2] != pytest.approx(held[0.4], rel=1e-3)
    assert res.step_checks[0]["dt"] == case_cfg.dt and res.step_checks[0]["T"] == 0.4


def test_the_late_check_lengthens_the_horizon_when_a_pool_plant_leaves_the_barrier_only_later(setup):
    """At the paper's gains, pool plants 3 and 5 of this case reach |s|/ρ = 0.25 and 0.47 within 0.4 s but
    stay below 0.05 within 0.2 s (measured here). With 1 − margin = 0.2 between, rounds at 0.2 s find the
    pool clean; the late check at the case's 0.4 s must find exactly those two (by their exact peaks, from
    an independent evaluation at 0.4 s), add them to S and run the next round at twice the horizon."""
    lc, spec, ev, theta0, plants = setup
    case_cfg = phajax.SimConfig(T=0.4, window=(0.32, 0.4))
    s = sc.Settings(samples=2, pool=8, rounds=2, maxiter=1, step_box=1e-9, chunk=8, heldout=0, check_plants=0,
                    nudges=0, refine=0, horizon=0.2, margin=0.8, generations=2)
    res = sc.tune(lc.case, PARAM, case_cfg, spec, theta0, settings=s, log=None)
    r0 = res.state.rounds[0]
    assert r0["T"] == 0.2 and r0["pool_violating"] == 0
    pool = sc.plant_values(spec, sc.POOL_OFFSET, np.arange(8))
    start = dict(zip(PARAM.names, (float(g) for g in PARAM.to_gains(jnp.asarray(theta0), ev.kb, ev.e1_0))))
    assert r0["gains"] == pytest.approx(start, rel=1e-8)  # the trust box of 1e-9 keeps round 0 at the start
    v = sc.evaluator(lc.case, PARAM, case_cfg, s).values(theta0, pool)
    late = np.flatnonzero(~v["finite"] | (np.maximum(v["peak_e1"] / ev.kb, v["s_ratio"]) > 0.2))
    assert sorted(late.tolist()) == [3, 5]
    (lt,) = res.state.late
    assert (lt["round"], lt["T"], lt["T_new"], lt["plants"]) == (0, 0.2, 0.4, 2) and sorted(lt["added"]) == [3, 5]
    assert r0["late_plants"] == 2 and set(lt["added"]) <= set(res.state.added)
    assert res.state.rounds[1]["T"] == 0.4 and res.train_T == 0.4 and res.state.counter.weight == 1.0
    # without a shorter horizon nothing is checked late
    plain = sc.tune(lc.case, PARAM, case_cfg, spec, theta0, settings=dataclasses.replace(s, horizon=0.0, rounds=1),
                    log=None)
    assert plain.state.late == [] and "late_plants" not in plain.state.rounds[0] and plain.train_T == 0.4


def test_the_late_check_counts_the_effort_bound(setup):
    """A pool plant whose peak drive passes u_max at the case's horizon is late, as one past kb or the
    barrier is: with u_max at the median of the pool's peak drives (measured by an independent evaluation
    without an effort constraint), the late plants are exactly those past 1 − margin of kb or ρ, past
    u_max, or diverged; and without the bound the effort plants are not among them."""
    lc, spec, ev, theta0, plants = setup
    case_cfg = phajax.SimConfig(T=0.4, window=(0.32, 0.4))
    pool = sc.plant_values(spec, sc.POOL_OFFSET, np.arange(8))
    free = sc.Settings(u_max=0.0, chunk=8, margin=0.0)
    v = sc.evaluator(lc.case, PARAM, case_cfg, free).values(theta0, pool)
    u_max = float(np.median(v["max_abs_u"]))
    past_peak = ~v["finite"] | (np.maximum(v["peak_e1"] / ev.kb, v["s_ratio"]) > 1.0)
    past_u = v["max_abs_u"] > u_max
    assert past_u.any() and (past_u & ~past_peak).any(), (v["max_abs_u"], past_peak)  # the case tests something
    none = np.zeros(8, bool)
    for cfg_s, expect in ((dataclasses.replace(free, u_max=u_max), past_peak | past_u), (free, past_peak)):
        ev_case = sc.evaluator(lc.case, PARAM, case_cfg, cfg_s)
        n_late, pick, hmax = sc.late_check(ev_case, theta0, pool, none, cfg_s, sc.Counter())
        assert n_late == int(expect.sum()) and len(pick) == min(n_late, cfg_s.add)
        assert set(pick) <= set(np.flatnonzero(expect).tolist())
        if cfg_s.u_max > 0:
            assert hmax == pytest.approx(max(np.log(v["max_abs_u"].max() / u_max),
                                             np.log(np.maximum(v["peak_e1"] / ev.kb, v["s_ratio"]).max())), rel=1e-9)


def test_step_check_passes_at_the_paper_gains_on_a_short_run(setup):
    lc, spec, ev, theta0, plants = setup
    chk = sc.step_check(lc.case, PARAM, CFG, sc.Settings(), theta0, plants)
    assert chk["passed"] and chk["worst"] < 1e-2 and chk["dt_fine"] == CFG.dt / 4
    # a 0.2 s run is not chaotic: the 1e-9 nudge moves the metrics by about 1e-9, so the floor cannot
    # hide a step error there, and the limit is dt_tol itself
    assert max(chk["chaos_floor"].values()) < 1e-6, chk["chaos_floor"]
    assert all(v == sc.Settings().dt_tol for v in chk["allowed"].values())


def test_the_step_check_fails_where_the_step_moves_a_metric_beyond_the_floor(setup):
    lc, spec, ev, theta0, plants = setup
    tight = sc.Settings(dt_tol=1e-12)  # far below RK4's error at 0.25 ms against 62.5 µs, far above the floor
    chk = sc.step_check(lc.case, PARAM, CFG, tight, theta0, plants)
    assert not chk["passed"] and chk["worst_over_allowed"] > 1.0


def _per_metric_rule(step, nudges, dt_tol):  # the step check's earlier rule: each metric on its own
    return all(step[k] <= max(dt_tol, max(m[k] for m in nudges)) for k in step)


def test_the_joint_rank_test_holds_its_level_over_all_metrics_where_the_per_metric_rule_did_not():
    """If the step were one more invisible perturbation (its changes drawn like the nudges'), the joint
    test fails about 1/20 of sound results with 19 nudges, for 4 metrics together; the per-metric rule
    it replaces failed about 1 − 0.95⁴ = 19 % of them."""
    rng = np.random.default_rng(0)
    keys = sc.STEP_METRICS
    trials, joint_fails, old_fails = 4000, 0, 0
    for _ in range(trials):
        draws = np.exp(rng.normal(np.log(0.02), 1.0, size=(20, len(keys))))  # changes around 2 %, all alike
        rows = [dict(zip(keys, r)) for r in draws]
        joint_fails += not sc.joint_rank_test(rows[0], rows[1:], 0.01)[0]
        old_fails += not _per_metric_rule(rows[0], rows[1:], 0.01)
    assert joint_fails / trials <= 0.05 + 3 * (0.05 * 0.95 / trials) ** 0.5, joint_fails / trials
    assert old_fails / trials > 0.12, old_fails / trials


@settings(max_examples=200, deadline=None)
@given(st.lists(st.lists(st.floats(0.0, 0.2), min_size=4, max_size=4), min_size=2, max_size=20))
def test_every_result_the_per_metric_rule_passed_the_joint_test_passes(rows):
    keys = sc.STEP_METRICS
    step, nudges = dict(zip(keys, rows[0])), [dict(zip(keys, r)) for r in rows[1:]]
    if _per_metric_rule(step, nudges, 0.01):
        assert sc.joint_rank_test(step, nudges, 0.01)[0]


def test_the_joint_rank_test_fails_a_step_far_above_every_nudge_and_is_the_plain_rule_without_nudges():
    keys = sc.STEP_METRICS
    nudges = [dict.fromkeys(keys, 0.02 + 0.001 * j) for j in range(19)]
    assert sc.joint_rank_test(dict.fromkeys(keys, 0.02), nudges, 0.01)[0]
    assert not sc.joint_rank_test({**dict.fromkeys(keys, 0.02), keys[1]: 0.2}, nudges, 0.01)[0]
    assert sc.joint_rank_test(dict.fromkeys(keys, 0.009), [], 0.01)[0]
    assert not sc.joint_rank_test({**dict.fromkeys(keys, 0.009), keys[0]: 0.011}, [], 0.01)[0]


@pytest.mark.parametrize("kw, key", [
    ({"margin": 1.0}, "tuning.margin"), ({"margin": -0.1}, "tuning.margin"), ({"measure": "median"}, "tuning.measure"),
    ({"constraint": "hard"}, "tuning.constraint"), ({"samples": 0}, "tuning.samples"), ({"pool": 0}, "tuning.pool"),
    ({"stiffness": 3.0}, "tuning.stiffness"), ({"alpha": float("nan")}, "tuning.alpha"), ({"rounds": 1.5}, "tuning.rounds"),
    ({"popsize": 0}, "tuning.popsize"), ({"solver": "bfgs"}, "tuning.solver"), ({"sigma": 0.0}, "tuning.sigma"), ({"generations": -1}, "tuning.generations"),
    ({"resolution": -1e-6}, "tuning.resolution"), ({"resolution": float("inf")}, "tuning.resolution"),
    ({"horizon": -1.0}, "tuning.horizon"), ({"horizon": float("nan")}, "tuning.horizon"),
    ({"strategy": "swarm"}, "tuning.strategy"), ({"budget": 0.0}, "tuning.budget"), ({"every": 0}, "tuning.every"),
    ({"search_seed": 0}, "tuning.search_seed"), ({"archive": 2.5}, "tuning.archive"),
])
def test_a_bad_setting_is_refused_naming_the_key(kw, key):
    with pytest.raises(CaseError, match=key.replace(".", r"\.")):
        sc.Settings(**kw)


@pytest.mark.slow  # 43 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_the_worst_plant_search_climbs_inside_the_box_and_matches_a_resimulation(setup):
    """Gradient ascent on the plant parameters raises the plants' largest constraint, stays inside the
    uncertainty box, and the value it reports is the evaluator's own at the point it returns."""
    lc, spec, ev, theta0, plants = setup
    counter = sc.Counter()
    h0 = ev.values(theta0, plants)["h"].max(axis=1)
    vals, hv = sc.worst_plants(ev, theta0, plants, spec, steps=3, counter=counter)
    bx = sc.box(spec)
    for k, (lo, hi) in bx.items():
        assert np.all(vals[k] >= lo - 1e-12) and np.all(vals[k] <= hi + 1e-12), k
    h1 = ev.values(theta0, vals)["h"].max(axis=1)
    assert np.all(h1 >= h0 - 1e-12) and np.any(h1 > h0 + 1e-3), (h0, h1)
    # the smooth maximum it climbs is within LSE's bound of the true maximum
    n_c = ev.values(theta0, vals)["h"].shape[1]
    assert np.all(hv >= h1 - 1e-9) and np.all(hv <= h1 + np.log(n_c) / sc.LSE_BETA + 1e-9)
    assert counter.jac_calls == 4


@pytest.mark.slow
def test_the_short_experiment_writes_results(tmp_path):
    from experiments import scenario_tuning

    res = scenario_tuning.main(["--out", str(tmp_path), "--short"])
    on_disk = json.loads((tmp_path / "results.json").read_text())
    run = on_disk["runs"]["paper"]
    assert {"paper", "paper_start", "tuned"} <= set(run["heldout"])
    assert run["work"]["sim_equivalents"] > 0 and run["eval_dt"] > 0
    assert run["heldout"]["paper"] == res["runs"]["paper"]["heldout"]["paper_start"]


@pytest.mark.slow  # a study's or benchmark's smoke run (10-28 s): out of CI for the suite's time
def test_the_jacobian_benchmark_runs_short_and_reports_its_ratios():
    from benchmarks import bench_scenario

    out = bench_scenario.main(["--T", "0.1", "--sizes", "2", "--repeats", "1", "--layouts"])
    assert [r["plants"] for r in out["rows"]] == [2]
    lay = out["rows"][0]["layouts"]
    assert lay["today"]["identical_to_today"] and lay["tangent_axis_first"]["identical_to_today"]  # a transpose only
    assert set(lay) == {"today", "tangent_axis_first", "primal_broadcast", "linearize"}
    for r in out["rows"]:
        assert r["ratio"] == pytest.approx(r["value_and_jacobian_s"] / r["value_s"])
        assert r["jacobian_over_value_7n"] == pytest.approx(r["value_and_jacobian_s"] / r["value_7n_s"])


def test_the_summary_counts_plants_outside_the_tuners_own_constraints():
    """A plant inside kb and the barrier but over the effort bound (its h > 0) or non-finite counts as
    outside the constraints; one with every h ≤ 0 does not."""
    v = {"ise": [1e-10, 2e-10, 3e-10, np.inf], "finite": [True, True, True, False],
         "peak_e1": [1e-4] * 4, "s_ratio": [0.1] * 4, "lam_dt": [1.0] * 4, "max_abs_u": [2.0, 12.0, 2.0, 2.0],
         "violated": [False, False, False, True], "breached": [False, False, False, True],
         "h": [[-1.0, -0.5, -0.2], [-1.0, -0.5, 0.18], [-1.0, -0.5, 0.0], [5.0, 5.0, 5.0]]}
    out = sc.summary(v, ("e1", "s", "effort"))
    assert out["outside_constraints"] == 2 and out["violated"] == 1 and out["breached"] == 1
    assert out["outside_by"] == {"e1": 0, "s": 0, "effort": 1}  # finite plants only: the non-finite one is apart
    lo, hi = out["outside_constraints_ci95"]
    assert 0 < lo < 0.5 < hi <= 1
    v.pop("h")
    assert "outside_constraints" not in sc.summary(v)  # values without h (older files) as before


def test_heldout_counts_each_constraint_as_an_independent_run_does(setup):
    """sc.heldout's outside_by against the soft ratios of an independent run of the same plants, with a
    margin wide enough (0.96: ratios above 0.04, where this 0.2 s case's lie) that some plants are
    outside and others inside."""
    lc, spec, ev, theta0, _ = setup
    plants = sc.plant_values(spec, sc.HELDOUT_OFFSET, np.arange(16))
    s = sc.Settings(margin=0.96, stiffness=0.0)
    lim = 1.0 - s.margin
    out = sc.heldout(lc.case, PARAM, CFG, s, {"paper": theta0}, plants)["paper"]
    _, m = resimulate(lc, ev, theta0, plants)
    e1, sr = np.asarray(m.soft_e1_ratio), np.asarray(m.soft_s_ratio)
    assert out["outside_by"]["e1"] == int(np.sum(e1 > lim)) and out["outside_by"]["s"] == int(np.sum(sr > lim))
    assert out["outside_constraints"] == int(np.sum((e1 > lim) | (sr > lim)))
    assert 0 < out["outside_constraints"] < 16, (e1, sr)  # the count discriminates here


def test_gauss_newton_terms_are_the_isesums_own_and_leave_the_exact_jacobian_alone(setup):
    """``solver = "gn"``'s Jacobian pass: Ts·Σe1² over the window samples is the run's own ISE, 2·Ts·Jᵀe/ISE
    is forward mode's ∂ln ISE/∂θ, Ts·JᵀJ is symmetric positive semidefinite and matches central
    differences of e1(t_k) (an independent route to J), and the plain Jacobian pass is unchanged."""
    lc, spec, ev, theta0, plants = setup
    v0, j0 = ev.jacobian(theta0, plants)
    v, j = ev.jacobian_gn(theta0, plants)
    np.testing.assert_allclose(v["ise_w"], v["ise"], rtol=1e-12)
    ise = np.exp(v["logise"]) * 1e-6
    np.testing.assert_allclose(2 * j["ejt"] / ise[:, None], j["logise"], rtol=1e-9, atol=1e-12)
    for name in ("logise", "h"):  # the same values and tangents as the plain pass, to rounding
        np.testing.assert_allclose(j[name], j0[name], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(v[name], v0[name], rtol=1e-12, atol=1e-12)
    g = j["gram"]
    np.testing.assert_allclose(g, np.swapaxes(g, 1, 2), rtol=1e-12, atol=0)
    assert np.linalg.eigvalsh(g).min() > -1e-9 * np.abs(g).max()
    # J by central differences of the sampled error itself (phajax.simulate with save=True)
    w0, w1 = CFG.window_samples

    def e1(theta, i):
        c = dataclasses.replace(lc.case, gains=PARAM.to_gains(jnp.asarray(theta), ev.kb, ev.e1_0))
        c = unc.apply(c, sc._take(plants, [i])).case
        c = jax.tree.map(lambda x: x[0] if np.ndim(x) else x, c)
        return np.asarray(phajax.simulate(c, CFG).trajectory.signals.e1[w0 + 1: w1 + 1])

    step = 1e-6
    jd = np.stack([(e1(theta0 + step * np.eye(6)[k], 0) - e1(theta0 - step * np.eye(6)[k], 0)) / (2 * step)
                   for k in range(6)], axis=-1)
    gd = CFG.sample_dt * jd.T @ jd
    np.testing.assert_allclose(g[0], gd, rtol=1e-4, atol=1e-6 * np.abs(gd).max())


def test_gauss_newton_solver_keeps_every_constraint_and_lowers_f(setup):
    lc, spec, ev, theta0, plants = setup
    s = sc.Settings(solver="gn", maxiter=4)
    prob = sc.SetProblem(ev, plants, s, sc.Counter(), n_obj=2)
    assert prob.hmax(theta0) <= 0  # the paper's gains hold these two plants at 0.2 s
    log = []
    th = sc.phase2_gn(prob, theta0, theta0 - 1.0, theta0 + 1.0, s, log)
    assert prob.hmax(th) <= 0 and prob.f(th) < prob.f(theta0)
    entry = log[-1]
    assert entry["solver"] == "gn" and 1 <= entry["nit"] <= 4 and entry["accepted_steps"] >= 1
    assert prob.count.jac_calls == entry["nit"] and all(np.isfinite(x["predicted"]) for x in entry["steps"])
    with pytest.raises(CaseError, match="tuning.measure"):
        sc.Settings(solver="gn", measure="cvar")


def test_explore_returns_the_best_feasible_member_that_passes_the_check(setup):
    """``explore``: a global population search before phase II; the member returned is feasible, no
    worse than the start, and the best one the check accepted; a member the check refuses is never
    returned (a check that refuses all leaves the feasible start)."""
    lc, spec, ev, theta0, plants = setup
    s = sc.Settings(explore=4, popsize=6, sigma=0.5)
    prob = sc.SetProblem(ev, plants, s, sc.Counter(), n_obj=2)
    f0 = prob.f(theta0)
    lo, hi = theta0 - 2.0, theta0 + 2.0
    log = []
    th = sc.explore(prob, theta0, lo, hi, s, log)
    e = log[-1]
    assert e["phase"] == "explore" and e["generations"] == 4 and e["refused"] == 0 and e["vetted"] >= 1
    assert e["f_end"] <= f0 and e["best_f_by_generation"][-1] == e["f_end"]
    assert all(a >= b for a, b in zip(e["best_f_by_generation"], e["best_f_by_generation"][1:]))
    v, f, _ = prob.many(th[None], slack=0.0)
    assert v[0] == 0 and f[0] == pytest.approx(e["f_end"], rel=1e-9)
    assert np.all(th >= lo) and np.all(th <= hi)
    seen = []
    th_none = sc.explore(prob, theta0, lo, hi, s, log, check=lambda t: seen.append(t) or False)
    np.testing.assert_array_equal(th_none, theta0)
    assert log[-1]["refused"] == log[-1]["vetted"] == len(seen) >= 1 and log[-1]["f_end"] == pytest.approx(f0, rel=1e-9)
    calls = []
    th2 = sc.explore(prob, theta0, lo, hi, s, log, check=lambda t: calls.append(t.copy()) or len(calls) >= 2)
    assert log[-1]["refused"] == 1 and any(np.array_equal(th2, c) for c in calls[1:])
    assert not np.array_equal(th2, calls[0])  # the refused member is not returned
    with pytest.raises(CaseError, match="tuning.explore"):
        sc.Settings(explore=-1)


def test_the_box_stops_where_an_offset_gain_would_reach_zero(setup):
    """With k2 searched as ln(k2 + b3) (tuning.k2_offset), the run's box is ±box around the start but not below
    k2 = 1e-6·b3: from the naive start's k2 = 5e-12 (b3/290) θ0 − box would give a negative k2. Every other
    coordinate keeps ±box; the box's lowest k2 and the start's are what the parameterisation says."""
    from tuning import config as tcfg
    from tuning.parameterisation import Parameterisation

    lc, spec, ev, theta0, plants = setup
    b3 = tcfg.k2_offset("spc", lc.case)
    param = Parameterisation("spc", offsets={"k2": b3})
    naive = lc.case.gains._replace(k1=1e3, k2=5e-12, h1=5e7, h2=1e8, rho=6e-4, r=0.5)
    th0 = np.asarray(param.from_gains(naive, ev.kb, ev.e1_0))
    s = sc.Settings(samples=2, pool=4)
    r = sc.open_run(lc.case, param, CFG, spec, th0, s, None, False, {}, lambda *a: None)
    k = param.names.index("k2")
    others = [i for i in range(6) if i != k]
    np.testing.assert_array_equal(r.lower[others], th0[others] - s.box)
    np.testing.assert_array_equal(r.upper, th0 + s.box)
    low = param.to_gains(jnp.asarray(r.lower), ev.kb, ev.e1_0)
    high = param.to_gains(jnp.asarray(r.upper), ev.kb, ev.e1_0)
    assert float(low.k2) == pytest.approx(1e-6 * b3, rel=1e-6)
    assert float(high.k2) == pytest.approx(1000 * (5e-12 + b3) - b3, rel=1e-9)  # the box's 1000x on k2 + b3
    plain = sc.open_run(lc.case, PARAM, CFG, spec, np.asarray(PARAM.from_gains(naive, ev.kb, ev.e1_0)), s, None, False,
                        {}, lambda *a: None)
    assert float(PARAM.to_gains(jnp.asarray(plain.upper), ev.kb, ev.e1_0).k2) == pytest.approx(5e-9, rel=1e-9)
