"""Monte-Carlo: sampling, statistics, chunking and sharding, replay, resume, bad input."""

import json
import os
import socket
import subprocess
import sys
import types
from pathlib import Path

import jax
import numpy as np
import pytest
import scipy.stats

from phajax import runner as mc
from phajax import uncertainty as unc
from phajax.case import CaseError, case_file, parse
from phajax.cli import main
from phajax.simulate import simulate
from phajax.stats import clopper_pearson, scenario_bound

ROOT = Path(__file__).resolve().parents[1]
CASE = """
[controller]
kind = "{kind}"
[sim]
T = {T}
[uncertainty]
seed = 7
m = {{ dist = "uniform", low = 6.4, high = 9.6 }}
beta_e = {{ dist = "normal", rel = 0.1 }}
Ct = {{ dist = "lognormal", rel = 0.5 }}
"friction.6" = {{ dist = "uniform", low = 210.0, high = 390.0 }}
"disturbance.amplitude" = {{ dist = "uniform", low = 25.0, high = 75.0 }}
"""


def _case_file(tmp_path, kind="spc", T=0.3):
    p = tmp_path / f"mc_{kind}.toml"
    p.write_text(CASE.format(kind=kind, T=T))
    return p


def _loaded(kind="spc", T=0.3):
    import tomllib

    return parse(tomllib.loads(CASE.format(kind=kind, T=T)))


# --- sampling ------------------------------------------------------------------------------------

def test_sampling_statistics():
    lc = _loaded()
    spec = unc.parse(lc.uncertainty, lc.case)
    n = 20000
    v = unc.draw(spec, np.arange(n), n)
    assert abs(v["m"].mean() - 8.0) < 0.02 and abs(v["m"].std() - 3.2 / np.sqrt(12)) < 0.02
    assert v["m"].min() >= 6.4 and v["m"].max() <= 9.6
    assert abs(v["beta_e"].mean() / 1e9 - 1.0) < 0.003 and abs(v["beta_e"].std() / 1e8 - 1.0) < 0.02
    assert v["beta_e"].min() >= 1e9 - 4.0001e8  # truncated at 4 sd
    assert abs(np.median(v["Ct"]) / 5e-13 - 1.0) < 0.02 and abs(np.log(v["Ct"]).std() - 0.5) < 0.01


def test_random_design_sample_depends_only_on_seed_and_index():
    lc = _loaded()
    spec = unc.parse(lc.uncertainty, lc.case)
    a = unc.draw(spec, np.arange(10), 10)
    b = unc.draw(spec, np.array([3, 7]), 1000)
    for k in a:
        assert a[k][3] == b[k][0] and a[k][7] == b[k][1]
    other = unc.draw(unc.Spec(spec.dists, 8, "random"), np.arange(10), 10)
    assert not np.array_equal(other["m"], a["m"])


def test_latin_hypercube_puts_one_sample_in_each_stratum():
    lc = _loaded()
    spec = unc.parse({**lc.uncertainty, "method": "lhs"}, lc.case)
    n = 50
    v = unc.draw(spec, np.arange(n), n)
    strata = np.floor((v["m"] - 6.4) / 3.2 * n).astype(int)
    assert sorted(strata) == list(range(n))


@pytest.mark.parametrize("table, key", [
    ({"m": {"dist": "normal", "rel": -0.1}}, "uncertainty.m.rel"),
    ({"m": {"dist": "uniform", "low": 9.6, "high": 6.4}}, "uncertainty.m"),
    ({"mass": {"dist": "uniform", "low": 1, "high": 2}}, "uncertainty.mass"),
    ({"m": {"dist": "gamma"}}, "uncertainty.m.dist"),
    ({"m": {"dist": "normal", "rel": 0.3}}, "uncertainty.m"),  # draws reach m <= 0 within 4 sd
    ({"m": {"dist": "uniform", "low": 1.0}}, "uncertainty.m"),
    ({"friction.7": {"dist": "fixed", "value": 1.0}}, "uncertainty.friction.7"),
    ({"seed": -1}, "uncertainty.seed"),
    ({"method": "sobol"}, "uncertainty.method"),
])
def test_bad_uncertainty_names_the_key(table, key):
    with pytest.raises(CaseError) as err:
        parse({"uncertainty": table})
    assert key in str(err.value) and "\n" not in str(err.value)


# --- statistics ------------------------------------------------------------------------------------

def test_clopper_pearson_and_scenario_bound_against_hand_values():
    # k = 0: upper = 1 − (α/2)^(1/n); k = n: lower = (α/2)^(1/n)
    lo, hi = clopper_pearson(0, 100, 0.95)
    assert lo == 0.0 and abs(hi - (1 - 0.025 ** (1 / 100))) < 1e-10
    lo, hi = clopper_pearson(20, 20, 0.95)
    assert hi == 1.0 and abs(lo - 0.025 ** (1 / 20)) < 1e-10
    for k, n in ((3, 50), (17, 1000), (1, 10000)):
        lo, hi = clopper_pearson(k, n, 0.95)
        assert abs(lo - scipy.stats.beta.ppf(0.025, k, n - k + 1)) < 1e-10
        assert abs(hi - scipy.stats.beta.ppf(0.975, k + 1, n - k)) < 1e-10
    # 10,000 clean samples, beta = 1e-3: 1 − 1e-3^(1e-4) = 6.905e-4
    assert abs(scenario_bound(10000, 1e-3) - 6.905e-4) < 1e-7
    assert abs(scenario_bound(1, 0.5) - 0.5) < 1e-15


# --- the runner ------------------------------------------------------------------------------------

def test_chunked_vmapped_run_equals_a_plain_loop_over_samples():
    lc = _loaded("bdc", T=0.3)
    spec = unc.parse(lc.uncertainty, lc.case)
    n = 13  # not a multiple of the chunk: the last chunk is padded
    runner = mc.Runner(lc, spec, n, 8, tuple(jax.local_devices()))
    res = mc.run(runner)
    assert list(res["index"]) == list(range(n))
    batch = unc.apply(lc.case, unc.draw(spec, np.arange(n), n))
    for i in range(n):
        m = simulate(unc.index_case(batch, i), lc.config, save=False).metrics
        np.testing.assert_allclose(res["ise_mm2s"][i], float(m.ise) * 1e6, rtol=1e-9)
        np.testing.assert_allclose(res["peak_mm"][i], float(m.peak_abs_e1) * 1e3, rtol=1e-9)
        assert res["param:m"][i] == batch.params["m"][i]


def test_replay_by_index_is_bit_identical(tmp_path):
    case = _case_file(tmp_path)
    out = tmp_path / "mc"
    assert main(["montecarlo", str(case), "--samples", "20", "--out", str(out), "--chunk", "8", "--envelope", "4"]) == 0
    z = np.load(out / "samples.npz")
    rep = tmp_path / "rep"
    assert main(["simulate", str(case), "--out", str(rep), "--sample", "13", "--samples", "20", "--chunk", "8"]) == 0
    r = json.loads((rep / "sample.json").read_text())
    i = int(np.where(z["index"] == 13)[0][0])
    for k in ("ise_mm2s", "peak_mm", "max_mm", "max_abs_u"):
        assert r["metrics"][k] == z[k][i], k
    assert r["params"]["m"] == z["param:m"][i]
    summary = json.loads((out / "summary.json").read_text())
    for k in ("samples", "violations", "violation_probability", "ci_low", "ci_high", "scenario_bound", "beta"):
        assert k in summary
    assert set(summary["ise_mm2s"]) == {"mean", "median", "p95", "p99", "max"}
    for f in ("hist_max.png", "hist_ise.png", "envelope.png", "violation_map.png"):
        assert (out / f).stat().st_size > 0
    assert not (out / "chunks").exists()


def test_resume_after_an_interruption_gives_the_same_summary(tmp_path, monkeypatch):
    case = _case_file(tmp_path)
    full = tmp_path / "full"
    assert main(["montecarlo", str(case), "--samples", "24", "--out", str(full), "--chunk", "8", "--envelope", "0"]) == 0
    # an interrupted run: the first two of three chunks finished, then the process died
    part = tmp_path / "part"
    calls = {"n": 0}
    real = mc.Runner.run_chunk

    def dying(self, c):
        if calls["n"] == 2:
            raise KeyboardInterrupt
        calls["n"] += 1
        return real(self, c)

    monkeypatch.setattr(mc.Runner, "run_chunk", dying)
    with pytest.raises(KeyboardInterrupt):
        main(["montecarlo", str(case), "--samples", "24", "--out", str(part), "--chunk", "8", "--envelope", "0"])
    assert len(list((part / "chunks").glob("chunk_*.npz"))) == 2
    assert not (part / "summary.json").exists() and not (part / "samples.npz").exists()
    # resume computes only the missing chunk
    calls["n"] = 0
    monkeypatch.setattr(mc.Runner, "run_chunk", lambda self, c: (calls.__setitem__("n", calls["n"] + 1), real(self, c))[1])
    assert main(["montecarlo", str(case), "--samples", "24", "--out", str(part), "--chunk", "8", "--envelope", "0",
                 "--resume"]) == 0
    assert calls["n"] == 1
    a = json.loads((full / "summary.json").read_text())
    b = json.loads((part / "summary.json").read_text())
    assert a == b
    za, zb = np.load(full / "samples.npz"), np.load(part / "samples.npz")
    assert set(za.files) == set(zb.files)
    for k in za.files:
        assert np.array_equal(za[k], zb[k]), k


@pytest.mark.slow  # 84 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_resume_after_the_seed_or_case_changed_uses_no_stale_chunk(tmp_path, monkeypatch):
    """An interrupted run leaves chunks; resuming with another seed or another case must give
    what a fresh run with those settings gives, not reuse the stale chunks. (With the random
    design a changed N keeps the first samples' plants, so reuse would be harmless there.)"""
    import shutil

    case = _case_file(tmp_path)
    other = tmp_path / "other.toml"  # another case: a shorter horizon, so other metrics
    other.write_text(CASE.format(kind="spc", T=0.2))
    stale = tmp_path / "stale"
    real = mc.Runner.run_chunk
    calls = {"n": 0}

    def dying(self, c):
        if calls["n"] == 2:
            raise KeyboardInterrupt
        calls["n"] += 1
        return real(self, c)

    monkeypatch.setattr(mc.Runner, "run_chunk", dying)
    opts = ["--samples", "24", "--chunk", "8", "--envelope", "0"]
    with pytest.raises(KeyboardInterrupt):
        main(["montecarlo", str(case), *opts, "--out", str(stale)])
    monkeypatch.setattr(mc.Runner, "run_chunk", real)
    assert len(list((stale / "chunks").glob("chunk_*.npz"))) == 2
    for label, path, extra in (("seed", case, ["--seed", "8"]), ("case", other, [])):
        fresh, resumed = tmp_path / f"fresh_{label}", tmp_path / f"resumed_{label}"
        assert main(["montecarlo", str(path), *opts, *extra, "--out", str(fresh)]) == 0
        shutil.copytree(stale, resumed)
        assert main(["montecarlo", str(path), *opts, *extra, "--out", str(resumed), "--resume"]) == 0
        za, zb = np.load(fresh / "samples.npz"), np.load(resumed / "samples.npz")
        for k in za.files:
            assert np.array_equal(za[k], zb[k]), (label, k)
        sa = json.loads((fresh / "summary.json").read_text())
        assert sa == json.loads((resumed / "summary.json").read_text())
    # and reusing the stale chunks would have shown: their numbers are not the fresh runs'
    old = np.concatenate([np.load(f)["ise_mm2s"] for f in sorted((stale / "chunks").glob("chunk_*.npz"))])
    for label in ("seed", "case"):
        new = np.load(tmp_path / f"fresh_{label}" / "samples.npz")["ise_mm2s"][: old.size]
        assert not np.any(new == old), label
    assert json.loads((tmp_path / "fresh_seed" / "summary.json").read_text())["seed"] == 8


def test_bad_cli_input_exits_2_and_writes_nothing(tmp_path):
    case = _case_file(tmp_path)
    out = tmp_path / "o"
    assert main(["montecarlo", str(case), "--samples", "0", "--out", str(out)]) == 2
    assert main(["montecarlo", str(case), "--samples", "10", "--out", str(out), "--chunk", "0"]) == 2
    assert main(["montecarlo", str(case), "--samples", "10", "--out", str(out), "--chunk", "100000000"]) == 2
    assert main(["montecarlo", str(case), "--samples", "10", "--out", str(out), "--beta", "1.5"]) == 2
    plain = tmp_path / "plain.toml"
    plain.write_text("[sim]\nT = 0.3\n")
    assert main(["montecarlo", str(plain), "--samples", "10", "--out", str(out)]) == 2
    assert not out.exists()


# --- devices and processes -------------------------------------------------------------------------

def _run_cli(args, env_extra=None, timeout=600):
    env = {**os.environ, "JAX_PLATFORMS": "cpu", **(env_extra or {})}  # host devices, also on a GPU machine
    return subprocess.run([sys.executable, "-m", "phajax.cli", *args], capture_output=True, text=True,
                          env=env, timeout=timeout, cwd=ROOT)


@pytest.mark.slow  # 102 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_two_devices_give_identical_results(tmp_path):
    case = _case_file(tmp_path)
    outs = {}
    for ndev in (1, 2):
        out = tmp_path / f"d{ndev}"
        r = _run_cli(["montecarlo", str(case), "--samples", "40", "--out", str(out), "--chunk", "8", "--envelope", "0"],
                     {"XLA_FLAGS": f"--xla_force_host_platform_device_count={ndev}"})
        assert r.returncode == 0, r.stderr
        outs[ndev] = out
    # one of the two devices only (one process per GPU runs so: --local-device-ids I)
    out = outs["2:1"] = tmp_path / "d2-1"
    r = _run_cli(["montecarlo", str(case), "--samples", "40", "--out", str(out), "--chunk", "8", "--envelope", "0",
                  "--local-device-ids", "1"], {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})
    assert r.returncode == 0, r.stderr
    assert json.loads((outs[2] / "summary.json").read_text())["devices_per_process"] == 2
    assert json.loads((outs["2:1"] / "summary.json").read_text())["devices_per_process"] == 1
    a = np.load(outs[1] / "samples.npz")
    for other in (2, "2:1"):
        b = np.load(outs[other] / "samples.npz")
        for k in a.files:
            assert np.array_equal(a[k], b[k]), (other, k)


def test_device_options_bad_input(tmp_path, capsys):
    """--local-device-ids names devices this process has; --distributed-auto excludes explicit peers;
    each refusal is one line, exit 2, nothing written."""
    case = _case_file(tmp_path)
    for argv, words in ((["--local-device-ids", "7"], "no local device 7"),
                        (["--local-device-ids", "0,0"], "distinct"),
                        (["--local-device-ids", "a"], "device numbers"),
                        (["--distributed-auto", "--num-processes", "2"], "--distributed-auto")):
        out = tmp_path / "o"
        assert main(["montecarlo", str(case), "--samples", "8", "--out", str(out), *argv]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and words in err, (argv, err)
        assert not out.exists()
    # without --chunk: the CPU's chunk on CPU devices, a GPU-sized one on an accelerator
    assert mc.default_chunk(jax.local_devices()[0]) == mc.CPU_CHUNK == 256
    assert mc.default_chunk(types.SimpleNamespace(platform="gpu")) == mc.GPU_CHUNK


@pytest.mark.slow  # kept out of CI for the suite's time (docs: run with --runslow)
def test_two_processes_on_localhost_give_the_same_summary(tmp_path):
    case = _case_file(tmp_path)
    single = tmp_path / "single"
    r = _run_cli(["montecarlo", str(case), "--samples", "40", "--out", str(single), "--chunk", "8", "--envelope", "0"])
    assert r.returncode == 0, r.stderr
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    multi = tmp_path / "multi"
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=1", "JAX_PLATFORMS": "cpu"}  # not one GPU twice
    procs = [subprocess.Popen([sys.executable, "-m", "phajax.cli", "montecarlo", str(case), "--samples", "40",
                               "--out", str(multi), "--chunk", "8", "--envelope", "0",
                               "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)],
                              cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err
    a = json.loads((single / "summary.json").read_text())
    b = json.loads((multi / "summary.json").read_text())
    assert b["processes"] == 2
    for k in ("processes", "devices_per_process"):
        a.pop(k), b.pop(k)
    assert a == b
    za, zb = np.load(single / "samples.npz"), np.load(multi / "samples.npz")
    for k in za.files:
        assert np.array_equal(za[k], zb[k]), k


def test_the_robustness_study_runs_the_shipped_uncertain_case():
    from experiments import robustness
    from phajax.case import load

    lc = load(case_file("paper_sim_uncertain"))
    study = robustness.loaded_case("rnc", 1.0)
    assert study.controller == "rnc" and study.uncertainty == lc.uncertainty
    assert study.config.window == (0.8, 1.0)  # the default window of a shortened run
    # the shipped file's friction spread is the study's: ±30 % on each of the paper's coefficients
    spec = dict(unc.parse(lc.uncertainty, lc.case).dists)
    for i, g in enumerate(lc.case.plant.friction):
        d = spec[f"friction.{i + 1}"]
        assert (d.kind, d.a, d.b) == ("uniform", 0.7 * float(g), 1.3 * float(g))


@pytest.mark.slow  # 25 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_montecarlo_runs_a_rig_case_and_replays_one_sample_bit_identically(tmp_path):
    """A [rig] case through `phajax montecarlo` (per-sample noise keys) and `simulate --sample`."""
    import json

    from phajax.case import case_file
    from phajax.cli import main

    case = tmp_path / "rig_mc.toml"
    case.write_text(f'include = "{case_file("rig_case1")}"\n[sim]\nT = 0.2\nwindow = [0.1, 0.2]\n'
                    '[uncertainty]\nm = { dist = "uniform", low = 7.0, high = 9.0 }\n')
    assert main(["montecarlo", str(case), "--samples", "16", "--chunk", "8", "--envelope", "0",
                 "--out", str(tmp_path / "mc")]) == 0
    z = np.load(tmp_path / "mc" / "samples.npz")
    assert z["index"].size == 16 and np.all(z["finite"])
    # different plants and different noise: no two samples give the same ISE
    assert np.unique(z["ise_mm2s"]).size == 16
    assert main(["simulate", str(case), "--sample", "5", "--samples", "16", "--chunk", "8",
                 "--out", str(tmp_path / "s5")]) == 0
    rep = json.loads((tmp_path / "s5" / "sample.json").read_text())
    i = int(np.where(z["index"] == 5)[0][0])
    assert rep["metrics"]["ise_mm2s"] == float(z["ise_mm2s"][i])
    assert rep["metrics"]["max_mm"] == float(z["max_mm"][i])
