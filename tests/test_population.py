"""``strategy = "population"`` (tuning/population.py): one CMA-ES run with cutting planes."""

import json

import numpy as np
import pytest
from test_scenario import CFG, PARAM  # the same 0.2 s problem: its compiled functions are shared

import phajax
from phajax import uncertainty as unc
from tuning import population as pop
from tuning import scenario as sc

# 2 training plants, a pool of 8 whose worst plants breach a 0.3 margin at the paper's gains, so cuts add plants
BASE = dict(strategy="population", samples=2, pool=8, add=2, margin=0.3, budget=500.0, every=2, patience=3,
            popsize=8, archive=4, chunk=8, heldout=0, check_plants=0, refine=0, nudges=0)


@pytest.fixture(scope="module")
def setup():
    lc = phajax.load_case("phajax/cases/paper_sim_uncertain.toml")
    ev = sc.evaluator(lc.case, PARAM, CFG, sc.Settings())
    return lc, unc.parse(lc.uncertainty, lc.case), ev, np.asarray(PARAM.from_gains(lc.case.gains, ev.kb, ev.e1_0))


@pytest.fixture(scope="module")
def full(setup):
    lc, spec, ev, theta0 = setup
    return pop.tune(lc.case, PARAM, CFG, spec, theta0, settings=sc.Settings(**BASE), log=None)


def test_the_result_is_feasible_on_its_scenario_set_and_the_pool_is_clean_where_it_says(setup, full):
    lc, spec, ev, theta0 = setup
    s = sc.Settings(**BASE)
    st = full.state
    assert st.gen > 0 and st.rounds, "the search ran no generation or no pool check"
    assert any(r["added"] for r in st.rounds), "no cut added a plant: the test's margin no longer makes one"
    # judged again by a fresh evaluator, the returned θ keeps every constraint on the final S, with the slack
    plants = sc._cat(sc.plant_values(spec, sc.SET_OFFSET, np.arange(2)),
                     sc._take(sc.plant_values(spec, sc.POOL_OFFSET, np.arange(8)), st.added))
    h = sc.evaluator(lc.case, PARAM, CFG, s).values(full.theta, plants)["h"]
    assert h.max() <= -s.slack + 1e-9, h.max()
    pm = ev.pool(full.theta, sc.plant_values(spec, sc.POOL_OFFSET, np.arange(8)), 8)
    s_margin = np.exp(pm["h"][:, :2]) * (1 - sc.Settings().margin) / (1 - s.margin)  # the same runs, this margin
    assert st.done == bool(np.all(s_margin <= 1.0 + 1e-12)) and st.done
    # the archive is sorted and the result is its best
    fs = [e[1] for e in st.archive]
    assert fs == sorted(fs) and full.theta.tolist() == st.archive[0][0]
    assert st.log[-1]["strategy"] == "population" and st.log[-1]["stop"] in ("converged", "budget")


def test_resume_after_a_kill_mid_search_ends_in_the_same_gains_and_history(setup, full, tmp_path):
    lc, spec, ev, theta0 = setup
    s = sc.Settings(**BASE)
    ck = tmp_path / "checkpoint.json"

    class Kill(Exception):
        pass

    def kill(k, n, txt):
        if k >= 40:
            raise Kill

    with pytest.raises(Kill):
        pop.tune(lc.case, PARAM, CFG, spec, theta0, settings=s, checkpoint=ck, meta={"m": 1}, progress=kill, log=None)
    gen = json.loads(ck.read_text())["state"]["gen"]
    assert 0 < gen < full.state.gen and pop.cma_file(ck).exists()
    resumed = pop.tune(lc.case, PARAM, CFG, spec, theta0, settings=s, checkpoint=ck, resume=True, meta={"m": 1},
                      log=None)
    np.testing.assert_array_equal(full.theta, resumed.theta)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "wall_s"} for r in rows]  # noqa: E731
    assert strip(full.state.gens) == strip(resumed.state.gens)
    assert strip(full.state.rounds) == strip(resumed.state.rounds)
    assert full.state.archive == resumed.state.archive


def test_a_dropped_incumbent_leaves_a_returnable_point(setup):
    # every cut adds plants and screens the archive on them; with a one-member archive the incumbent is all
    # there is, and a run that loses it must still return the least violating point, marked not done
    lc, spec, ev, theta0 = setup
    s = sc.Settings(**{**BASE, "archive": 1, "margin": 0.6, "budget": 200.0})
    res = pop.tune(lc.case, PARAM, CFG, spec, theta0, settings=s, log=None)
    assert np.all(np.isfinite(res.theta))
    if res.state.archive:
        assert res.theta.tolist() == res.state.archive[0][0]
    else:
        assert not res.state.done and res.state.least is not None
        assert res.theta.tolist() == res.state.least[0]


def test_a_failed_step_check_sends_the_search_on_at_a_quarter_step_with_a_fresh_budget(setup):
    # dt_tol = 1e-12 without nudges: the plain rule, which any change of the step fails, so the step check
    # at the incumbent must fail at the run's step; the search goes on at dt/4 (at most refine = 1 times) and
    # the checks after it start there
    lc, spec, ev, theta0 = setup
    s = sc.Settings(**{**BASE, "refine": 1, "dt_tol": 1e-12, "check_plants": 4, "budget": 300.0})
    res = pop.tune(lc.case, PARAM, CFG, spec, theta0, settings=s, log=None)
    st = res.state
    (ref,) = st.refinements
    assert ref["kind"] == "step_check" and not ref["passed"] and ref["dt"] == CFG.dt
    assert st.dt == CFG.dt / 4 and res.train_dt == CFG.dt / 4
    assert [c["dt"] for c in res.step_checks] == [CFG.dt / 4]  # refine spent: one check, at the finer step
    dts = [g["dt"] for g in st.gens]
    k = dts.index(CFG.dt / 4)
    assert set(dts[:k]) == {CFG.dt} and set(dts[k:]) == {CFG.dt / 4}  # every generation after it at dt/4
    # a fresh budget: the first search ran to its own (or converged), the refined one beyond it, up to 2 budgets
    assert st.gens[k - 2]["sim_equivalents"] < s.budget and st.gens[-1]["sim_equivalents"] > s.budget
    assert st.gens[-2]["sim_equivalents"] < 2 * s.budget


def test_ranks_put_feasible_members_first_and_break_ties_at_the_resolution_by_margin():
    v = np.array([0.0, 0.3, 0.0, 0.0, 0.1])
    f = np.array([-9.0, -20.0, -15.0, -14.0, -30.0])
    hmax = np.array([-0.1, 0.5, -0.05, -0.4, 0.2])
    # without a floor: F decides among the feasible (2, 3, 0), the infeasible follow by their violation
    r = pop.ranks(v, f, hmax, None)
    assert list(np.argsort(r, kind="stable")) == [2, 3, 0, 4, 1]
    assert r[1] == 1e3 + 0.3 and r[4] == 1e3 + 0.1
    # with a cutoff at -12: members 2 and 3 are both below it, tied on F, and the one with more margin wins
    r = pop.ranks(v, f, hmax, -12.0)
    assert list(np.argsort(r, kind="stable")) == [3, 2, 0, 4, 1]
    assert pop.rank_key(-15.0, -0.05, -12.0) == (-12.0, -0.05) and pop.rank_key(-15.0, -0.05, None) == (-15.0, 0.0)
