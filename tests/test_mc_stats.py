"""Monte-Carlo statistics and sampling against scipy and hand values (no simulation needed):
describe's percentiles, what counts as a failure, the scenario bound, influence() against
scipy.stats.spearmanr, a KS test per distribution, Latin-hypercube strata in every dimension, replay."""

import math
import tomllib

import numpy as np
import pytest
import scipy.stats

from phajax import runner as mc
from phajax import uncertainty as unc
from phajax.case import parse
from phajax.stats import describe

CASE = """
[uncertainty]
seed = 11
m = { dist = "uniform", low = 6.4, high = 9.6 }
beta_e = { dist = "normal", rel = 0.1 }
Ct = { dist = "lognormal", rel = 0.5 }
"friction.6" = { dist = "normal", sd = 20.0 }
"model_mismatch.b1" = { dist = "fixed", value = 0.9 }
"""


def _spec(method="random"):
    lc = parse(tomllib.loads(CASE))
    return unc.parse({**lc.uncertainty, "method": method}, lc.case), lc


def _cdf(d: unc.Dist):
    """The distribution a key should follow, as a scipy frozen distribution (truncated at ±4 sd)."""
    t = unc.TRUNCATE_SD
    if d.kind == "uniform":
        return scipy.stats.uniform(d.a, d.b - d.a), lambda v: v
    if d.kind == "normal":
        return scipy.stats.truncnorm(-t, t, loc=d.a, scale=d.b), lambda v: v
    return scipy.stats.truncnorm(-t, t, loc=d.a, scale=d.b), np.log  # lognormal: ln(v) is a truncated normal


# --- describe and summarize ----------------------------------------------------------------------------


def test_describe_percentiles_and_non_finite_values_by_hand():
    x = np.arange(1.0, 102.0)  # 1 … 101: the q-th percentile (linear) is 1 + q
    x = np.concatenate([x, [np.nan, np.inf, -np.inf]])
    d = describe(x)
    assert d == {"mean": 51.0, "median": 51.0, "p95": 96.0, "p99": 100.0, "max": 101.0}
    assert describe(np.array([np.inf, np.nan])) == {"mean": None, "median": None, "p95": None, "p99": None,
                                                    "max": None}
    assert describe(np.array([1.0, 2.0]))["p95"] == pytest.approx(1.95)


def _res(violated, finite, peak=None):
    n = len(violated)
    peak = np.linspace(0.1, 1.0, n) if peak is None else np.asarray(peak, float)
    return {"index": np.arange(n), "violated": np.asarray(violated), "finite": np.asarray(finite),
            "peak_mm": peak, "max_mm": peak, "param:m": np.linspace(6.4, 9.6, n)}


def test_summary_counts_a_nonfinite_sample_as_a_failure_and_gives_the_scenario_bound_only_when_clean():
    spec, _ = _spec()
    n = 200
    viol = np.zeros(n, bool)
    fin = np.ones(n, bool)
    clean = mc.summarize(_res(viol, fin), spec, 1.2, beta=1e-3)
    assert clean["violations"] == 0 and clean["ci_low"] == 0.0
    assert clean["scenario_bound"] == pytest.approx(1 - 1e-3 ** (1 / n), rel=1e-12)
    assert clean["ci_high"] == pytest.approx(1 - 0.025 ** (1 / n), rel=1e-9)
    # two runs went non-finite (not flagged as violations), three violated, one did both
    fin[[3, 50, 7]] = False
    viol[[7, 8, 9]] = True
    s = mc.summarize(_res(viol, fin), spec, 1.2, beta=1e-3)
    assert s["violations"] == 5 and s["nonfinite"] == 3 and s["violation_probability"] == 5 / n
    assert s["scenario_bound"] is None  # k > 0: the bound for violation-free runs does not apply
    assert s["ci_low"] == pytest.approx(scipy.stats.beta.ppf(0.025, 5, n - 5 + 1), abs=1e-10)
    assert s["ci_high"] == pytest.approx(scipy.stats.beta.ppf(0.975, 5 + 1, n - 5), abs=1e-10)
    worst = {w["index"]: w["violated"] for w in s["worst"]}
    assert list(worst) == [199, 198, 197, 196, 195]  # by peak, descending
    s2 = mc.summarize(_res(viol, fin, peak=np.where(fin, 0.1, 5.0)), spec, 1.2)
    assert {w["index"] for w in s2["worst"][:3]} == {3, 7, 50} and all(w["violated"] for w in s2["worst"][:3])


def test_influence_is_spearmans_rho_with_tied_ranks_averaged():
    rng = np.random.default_rng(2)
    n = 300
    a = rng.uniform(size=n)
    b = np.round(rng.uniform(size=n), 1)  # many ties
    c = np.full(n, 3.0)  # no spread
    peak = np.round(2 * a + b + 0.3 * rng.normal(size=n), 1)  # ties in the metric too
    res = {"peak_mm": peak, "param:a": a, "param:b": b, "param:c": c}
    got = dict(mc.influence(res))
    for k, x in (("a", a), ("b", b)):
        assert got[k] == pytest.approx(scipy.stats.spearmanr(x, peak).statistic, abs=1e-12), k
    assert got["c"] == 0.0
    assert [k for k, _ in mc.influence(res)] == ["a", "b", "c"]  # ranked by |rho|


# --- sampling ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("method", ["random", "lhs"])
def test_each_distribution_passes_a_ks_test_against_scipy(method):
    spec, _ = _spec(method)
    n = 4000
    v = unc.draw(spec, np.arange(n), n)
    for key, d in spec.dists:
        if d.kind == "fixed":
            assert np.all(v[key] == d.a)
            continue
        dist, tr = _cdf(d)
        p = scipy.stats.kstest(tr(v[key]), dist.cdf).pvalue
        assert p > 0.01, (key, d, p)
        if method == "lhs":  # stratified: far closer to the CDF than random draws would be
            assert scipy.stats.kstest(tr(v[key]), dist.cdf).statistic < 2.0 / n
    # the test has power: a sd 20 % off is rejected
    d = dict(spec.dists)["beta_e"]
    wrong = scipy.stats.truncnorm(-4, 4, loc=d.a, scale=1.2 * d.b)
    assert scipy.stats.kstest(v["beta_e"], wrong.cdf).pvalue < 1e-6


def test_latin_hypercube_has_one_sample_per_stratum_in_every_dimension_and_replays():
    spec, _ = _spec("lhs")
    n = 64
    v = unc.draw(spec, np.arange(n), n)
    for key, d in spec.dists:
        if d.kind == "fixed":
            continue
        dist, tr = _cdf(d)
        strata = np.floor(dist.cdf(tr(v[key])) * n).astype(int)
        assert sorted(strata) == list(range(n)), key
    # replay: any subset of indices gives those samples' values, bit for bit, for the same (seed, N)
    idx = np.array([63, 0, 17, 17, 40])
    sub = unc.draw(spec, idx, n)
    for key in v:
        assert np.array_equal(sub[key], v[key][idx]), key
    # another N is another design (LHS depends on (seed, N)), another seed too
    assert not np.array_equal(unc.draw(spec, np.arange(n), n + 1)["m"], v["m"])
    other = unc.Spec(spec.dists, spec.seed + 1, "lhs")
    assert not np.array_equal(unc.draw(other, np.arange(n), n)["m"], v["m"])


def test_fixed_and_truncation_bounds_hold():
    spec, _ = _spec()
    n = 20000
    v = unc.draw(spec, np.arange(n), n)
    d = dict(spec.dists)
    t = unc.TRUNCATE_SD
    assert np.all(np.abs(v["beta_e"] - d["beta_e"].a) <= t * d["beta_e"].b * (1 + 1e-12))
    assert np.all(np.abs(np.log(v["Ct"]) - d["Ct"].a) <= t * d["Ct"].b * (1 + 1e-12))
    assert math.isclose(np.median(v["Ct"]), math.exp(d["Ct"].a), rel_tol=0.03)


def test_the_compression_bound_solves_its_defining_equation_exactly():
    """ε(k) = 1 − (β / (n·C(n, k)))^(1/(n − k)) is where n·C(n, k)·(1 − ε)^(n − k) = β, checked with exact
    integer binomials (math.comb) rather than the log-gamma the function uses; it grows with k."""
    import math

    from phajax.stats import compression_bound

    for n, k in ((100, 0), (1008, 16), (1008, 40), (50, 7)):
        eps = compression_bound(n, k, 0.05)
        assert n * math.comb(n, k) * (1 - eps) ** (n - k) == pytest.approx(0.05, rel=1e-9)
    assert compression_bound(1008, 8) < compression_bound(1008, 16) < compression_bound(1008, 32) < 1
    with pytest.raises(ValueError, match="k=5, n=5"):
        compression_bound(5, 5)
