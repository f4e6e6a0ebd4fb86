"""Baselines (CMA-ES, random search), their accounting, gradient health, and the tuning study's smoke run."""

import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from tuning import baselines as bl
from tuning.health import fd_check
from tuning.optimize import Problems, Settings
from tuning.parameterisation import Parameterisation

PROBLEMS = Problems(maxsize=32)  # this module's compiled Problems, shared by the fixture, the study and bl.gradient


@pytest.fixture(scope="module")
def tiny():
    """The smoke study's own training problem (naive SPC start, 2 plants, T = 0.3 s), so that the
    smoke run below reuses its compiled functions (through the store PROBLEMS, passed to both)."""
    from experiments import tuning_study as ts

    cfg = ts.SMOKE
    lc = ts._loaded("spc", cfg, ts.naive_gains())
    p = Parameterisation("spc")
    pr = PROBLEMS.get(lc, p, cfg.objective(), cfg.samples, 0, "fwd")
    th = p.from_gains(lc.case.gains, pr.kb, pr.e1_0)
    pr.set_scale(th)
    return lc, p, pr, th, cfg


def _check_history(r, per_eval):
    h = r["history"]
    best = [row["best_cost"] for row in h]
    assert all(b2 <= b1 for b1, b2 in zip(best, best[1:])), "best cost must never increase"
    sims = [row["sims"] for row in h]
    assert all(s2 > s1 for s1, s2 in zip(sims, sims[1:]))
    walls = [row["wall_s"] for row in h]
    assert all(w2 >= w1 for w1, w2 in zip(walls, walls[1:]))
    if per_eval is not None:  # cost-only methods: S simulations per evaluation, exactly
        np.testing.assert_allclose(np.diff([0.0] + sims), per_eval)
    costs = [row["cost"] for row in h if row["feasible"]]
    assert math.isclose(r["best_cost"], min(costs))
    assert r["sims"] == sims[-1]


def test_random_search_counts_simulations_and_is_deterministic(tiny):
    _, _, pr, th, _ = tiny
    a = bl.random_search(pr, th, 21, seed=3)
    assert len(a["history"]) == 10 and a["sims"] == 20  # 2 plants an evaluation; the 11th would pass 21
    _check_history(a, pr.n)
    assert a["history"][0]["cost"] == pytest.approx(float(pr.cost(th)[0]))  # the start comes first
    b = bl.random_search(pr, th, 21, seed=3)
    c = bl.random_search(pr, th, 21, seed=4)
    assert [r["cost"] for r in a["history"]] == [r["cost"] for r in b["history"]]
    assert a["best_theta"] == b["best_theta"]
    assert [r["cost"] for r in a["history"]][1:] != [r["cost"] for r in c["history"]][1:]
    lo, hi = a["box"]
    assert np.all(np.asarray(lo) <= np.asarray(th)) and np.all(np.asarray(th) <= np.asarray(hi))


def test_cmaes_runs_whole_generations_within_the_budget(tiny):
    _, _, pr, th, _ = tiny
    r = bl.cmaes(pr, th, 2 + 3 * 4 * pr.n + 1, popsize=4, seed=1)
    assert r["generations"] == 3 and r["sims"] == 2 + 3 * 4 * pr.n  # a 4th would pass the budget by 7
    _check_history(r, pr.n)
    # room for exactly one more generation: it is run, and no partial one after it
    r4 = bl.cmaes(pr, th, 2 + 4 * 4 * pr.n, popsize=4, seed=1)
    assert r4["generations"] == 4 and r4["sims"] == 2 + 4 * 4 * pr.n
    # the same seed repeats the first three generations exactly; CMA-ES improves on the naive start
    assert [h["cost"] for h in r4["history"][: len(r["history"])]] == [h["cost"] for h in r["history"]]
    assert r4["best_cost"] < r4["history"][0]["cost"]


@pytest.mark.slow  # a study's or benchmark's smoke run (10-28 s): out of CI for the suite's time
def test_gradient_tuner_history_counts_gradients_candidates_and_validation(tiny, tmp_path):
    lc, p, pr, th, cfg = tiny
    s = Settings(steps=3, samples=2, val_samples=2, val_every=1, lr=0.1)
    ratio = 7.0
    r = bl.gradient(lc, p, cfg.objective(), s, tmp_path, ratio=ratio, scale=pr.scale, problems=PROBLEMS)
    _check_history(r, None)
    hist = r["tuner_history"]
    steps = [e for e in hist if e["step"] > 0]
    # per step: every candidate's cost, the accepted one's gradient, and one validation run of 2 plants
    n_acc = sum(e["accepted"] for e in steps)
    n_cost = n_acc + sum(e["breached_candidates"] for e in steps)
    n_val = 1 + sum("val_cost" in e for e in steps)
    assert r["sims"] == pytest.approx((1 + n_acc) * ratio * 2 + n_cost * 2 + n_val * 2)
    start = next(row["cost"] for row in r["history"] if row["cost"] is not None)  # after the validation of θ0
    assert r["best_cost"] < start and r["stopped"] is None
    assert "set_scale" not in pr.__dict__  # the recording patches nothing on the Problem


@pytest.mark.slow  # a smoke run of a study or a second path (CI time; run with --runslow)
def test_gradient_tuner_stops_at_the_budget(tiny, tmp_path):
    lc, p, pr, _, cfg = tiny
    s = Settings(steps=50, samples=2, val_samples=2, val_every=1, lr=0.1)
    ratio, budget, n = 5.0, 60, 2
    r = bl.gradient(lc, p, cfg.objective(), s, tmp_path, ratio=ratio, scale=pr.scale, budget_sims=budget,
                    problems=PROBLEMS)
    assert r["stopped_by_budget"] and len(r["tuner_best_theta"]) == 6
    # the stopping rule: the last step started within the budget, and the next one's gradient
    # would have passed it. A step costs its candidates' costs, the accepted one's gradient and
    # one validation (val_every = 1), each on n = 2 plants.
    steps = [e for e in r["tuner_history"] if e["step"] > 0]
    last = steps[-1]
    last_cost = (last["accepted"] + last["breached_candidates"]) * n + last["accepted"] * ratio * n + n
    assert r["sims"] - last_cost + ratio * n <= budget
    assert r["sims"] + ratio * n > budget


def test_grad_ratio_times_the_cost_and_the_gradient_each():
    """On a problem whose cost takes 20 ms and whose value-and-gradient takes 60 ms, the measured
    ratio is 3 (the real problem's ratio cannot be known in advance; this one can)."""
    import time

    class Slow:
        n = 2

        def cost(self, th):
            time.sleep(0.02)
            return jnp.sum(th)

        def value_and_grad(self, th):
            time.sleep(0.06)
            return jnp.sum(th), th

    t = bl.grad_ratio(Slow(), jnp.ones(3), repeats=3)
    assert t["cost_s"] == pytest.approx(0.02, abs=0.015) and t["grad_s"] == pytest.approx(0.06, abs=0.015)
    assert 2.0 < t["ratio"] < 4.0 and t["plants"] == 2


@pytest.mark.slow  # 38 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_fd_check_agrees_on_a_short_horizon(tiny):
    _, _, pr, th, _ = tiny
    h = fd_check(pr, th + 0.3)
    assert h["max_rel_err"] < 1e-4 and h["cosine_grad_fd"] > 1 - 1e-8
    assert len(h["per_plant_grad_norm"]) == pr.n and h["per_plant_finite"]
    # with the mean aggregate the batch gradient is the mean of the plants' gradients
    assert float(np.linalg.norm(h["grad"])) <= float(np.mean(h["per_plant_grad_norm"])) + 1e-12


@pytest.mark.slow  # 80 s on 2 cores: the whole study script at a tiny setting (its parts are tested above)
def test_tuning_study_smoke(tmp_path):
    from experiments import tuning_study

    res = tuning_study.run(tmp_path, tuning_study.SMOKE, log=lambda *a: None, problems=PROBLEMS)
    for f in ("study.json", "study.md", "tuning_baselines.png", "tuning_pareto.png", "tuning_equal_budget.png"):
        assert (tmp_path / f).stat().st_size > 0, f
    saved = json.loads((tmp_path / "study.json").read_text())
    assert set(saved["heldout"]) >= {"SPC naive", "SPC paper", "RNC paper", "BDC paper"}
    assert all(r["plants"] == tuning_study.SMOKE.heldout for r in saved["heldout"].values())
    chosen = [r for r in res["screen"] if r.get("chosen")]
    assert len(chosen) == 1 and chosen[0]["finite"] and not chosen[0]["violated"]
    for k in ("spc_naive", "cmaes", "random", "rnc_paper", "bdc_paper"):
        assert res["runs"][k]["sims"] <= tuning_study.SMOKE.budget + 7 * 10 * tuning_study.SMOKE.samples
    assert "Held-out plants" in (tmp_path / "study.md").read_text()
    assert jnp.isfinite(res["health"]["start"]["grad_norm"])
