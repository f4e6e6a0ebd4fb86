"""Bad input found by fuzzing (issue 14): each is exit 2 with one line naming the key, nothing written,
and refused before any work; faults (truncated chunks, two runs into one folder) are handled."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from phajax.case import CaseError, case_file, parse
from phajax.cli import main

PAPER = case_file("paper_sim")
UNCERTAIN = """
[sim]
T = 0.2
[uncertainty]
seed = 3
m = { dist = "uniform", low = 6.4, high = 9.6 }
"""


def _exit2(capsys, argv, needle, out=None):
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err
    assert "Traceback" not in err
    if out is not None:
        assert not Path(out).exists()
    return err


@pytest.fixture
def uncertain(tmp_path):
    p = tmp_path / "u.toml"
    p.write_text(UNCERTAIN)
    return p


# --- values ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("raw, key", [
    ({"plant": {"m": 10**400}}, "plant.m"),
    ({"sim": {"T": 10**400}}, "sim.T"),
    ({"controller": {"k1": -(10**400)}}, "controller.k1"),
    ({"sim": {"dt": 5e-324}}, "sim.dt"),
    ({"sim": {"T": 1e7}}, "sim.T"),
    ({"sim": {"dt": 1e-12}}, "sim.dt"),
    ({"sim": {"T": 0.2, "window": [0.1, 0.1004]}}, "sim.window"),  # no 1 ms sample inside
    ({"constraint": {"kb": 1e308}}, "constraint.kb"),  # not plant.V01
    ({"tuning": 3}, "[tuning]"),
    ({"uncertainty": {"initial.y": {"dist": "uniform", "low": -2e-3, "high": 2e-3}}}, "uncertainty.initial.y"),
    ({"uncertainty": {"seed": 2**70, "m": {"dist": "fixed", "value": 8.0}}}, "uncertainty.seed"),
    ({"rig": {"dt": 5e-324}}, "rig.dt"),
])
def test_values_beyond_range_name_the_key(raw, key):
    with pytest.raises(CaseError) as e:
        parse(raw)
    msg = str(e.value)
    assert key in msg and "\n" not in msg and len(msg) < 400, msg


def test_a_400_digit_integer_is_one_short_line(tmp_path, capsys):
    case = tmp_path / "big.toml"
    case.write_text(f"[plant]\nm = {'9' * 400}\n")
    err = _exit2(capsys, ["simulate", str(case), "--out", str(tmp_path / "o")], "plant.m", tmp_path / "o")
    assert len(err) < 300


def test_files_that_are_not_utf8_or_not_files(tmp_path, capsys):
    out = tmp_path / "o"
    latin = tmp_path / "latin.toml"
    latin.write_bytes("[plant]\nm = 8.0 # Masse \xe9\n".encode("latin-1"))
    _exit2(capsys, ["simulate", str(latin), "--out", str(out)], "UTF-8", out)
    _exit2(capsys, ["simulate", str(tmp_path), "--out", str(out)], "directory", out)
    inc = tmp_path / "inc.toml"
    inc.write_text('include = "."\n')
    _exit2(capsys, ["simulate", str(inc), "--out", str(out)], "directory", out)
    inc.write_text('include = "latin.toml"\n')
    _exit2(capsys, ["simulate", str(inc), "--out", str(out)], "UTF-8", out)
    _exit2(capsys, ["simulate", str(PAPER), "--gains", str(tmp_path), "--out", str(out)], "gains file", out)
    _exit2(capsys, ["simulate", str(PAPER), "--gains", str(latin), "--out", str(out)], "gains file", out)


@pytest.mark.parametrize("what", ["paper-sim", "rig"])
@pytest.mark.parametrize("T", ["nan", "inf", "-inf", "0.0005", "1e7"])
def test_reproduce_refuses_horizons_it_cannot_run(tmp_path, capsys, what, T):
    out = tmp_path / "o"
    _exit2(capsys, ["reproduce", what, "--out", str(out), f"--T={T}"], "--T", out)


def test_montecarlo_sizes_and_seeds_refused_at_once(tmp_path, capsys, uncertain, monkeypatch):
    from phajax import runner

    def boom(*a, **kw):
        raise AssertionError("work started")

    monkeypatch.setattr(runner, "Runner", boom)
    out = tmp_path / "o"
    mc = ["montecarlo", str(uncertain), "--out", str(out)]
    _exit2(capsys, [*mc, "--samples", str(10**30)], "--samples", out)
    _exit2(capsys, [*mc, "--samples", str(2**32 + 1)], "--samples", out)
    _exit2(capsys, [*mc, "--samples", str(2**40), "--method", "lhs"], "--samples", out)
    _exit2(capsys, [*mc, "--samples", "-7"], "--samples", out)
    _exit2(capsys, [*mc, "--samples", "8", "--seed", str(2**70)], "--seed", out)
    _exit2(capsys, [*mc, "--samples", "8", "--seed", "-1"], "--seed", out)
    _exit2(capsys, [*mc, "--samples", "8", "--envelope", "-5"], "--envelope", out)
    _exit2(capsys, [*mc, "--samples", "8", "--beta", "nan"], "--beta", out)


def test_simulate_sample_arguments(tmp_path, capsys, uncertain):
    out = tmp_path / "o"
    sim = ["simulate", str(uncertain), "--out", str(out)]
    _exit2(capsys, [*sim, "--sample", "0", "--samples", "4", "--seed", "-1"], "--seed", out)
    _exit2(capsys, [*sim, "--sample", "0", "--samples", "4", "--seed", str(2**70)], "--seed", out)
    _exit2(capsys, [*sim, "--samples", "-7"], "--sample", out)  # --samples without --sample
    _exit2(capsys, [*sim, "--sample", str(2**32), "--samples", str(2**32 + 1)], "--samples", out)  # keys would wrap
    _exit2(capsys, [*sim, "--sample", "4", "--samples", "4"], "--sample", out)


# --- outputs: never NaN in JSON, never half of them, diverged runs said so -------------------------------


def test_json_writes_null_for_nan_and_inf(tmp_path):
    from phajax.io import write_json

    write_json(tmp_path / "a.json", {"x": float("nan"), "y": [1.0, float("inf")], "z": {"w": -math.inf}})
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": None, "y": [1.0, None], "z": {"w": None}}


def test_a_diverged_run_says_so_exits_3_and_writes_valid_json(tmp_path, capsys):
    out = tmp_path / "o"
    rc = main(["simulate", str(PAPER), "--set", "sim.T=0.2", "--set", "sim.window=[0.1, 0.2]",
               "--set", "controller.k1=1e300", "--set", "controller.k2=1e300", "--out", str(out)])
    assert rc == 3
    said = capsys.readouterr().out
    assert "diverged at t = " in said and "VIOLATED" not in said
    m = json.loads((out / "metrics.json").read_text())  # strict JSON: no NaN tokens
    assert m["finite"] is False and m["diverged_at_s"] is not None and 0 <= m["diverged_at_s"] <= 0.2
    assert all(m[k] is None for k in m["nonfinite"])
    assert (out / "trajectory.npz").exists()


def test_montecarlo_statistics_leave_out_nonfinite_samples():
    from phajax import runner, uncertainty

    res = {"index": np.arange(4), "param:m": np.array([7.0, 8.0, 9.0, 10.0]),
           "max_mm": np.array([0.1, 0.2, 786.0, 0.3]), "ise_mm2s": np.ones(4), "itae": np.ones(4),
           "peak_mm": np.array([0.1, 0.2, 786.0, 0.3]), "max_abs_u": np.ones(4), "violated": np.zeros(4, bool),
           "first_violation_s": np.full(4, np.inf), "finite": np.array([True, True, False, True])}
    spec = uncertainty.Spec((("m", uncertainty.Dist("uniform", 6.0, 10.0)),), 0, "random")
    s = runner.summarize(res, spec, 1.2)
    assert s["nonfinite"] == 1 and s["violations"] == 1  # a diverged sample fails
    assert s["max_mm"]["max"] == pytest.approx(0.3) and s["peak_mm"]["max"] == pytest.approx(0.3)


# --- faults: truncated chunks, two runs into one folder ---------------------------------------------------


def test_a_truncated_or_foreign_chunk_file_is_recomputed(tmp_path):
    from phajax.io import write_npz
    from phajax.runner import _load_chunk

    idx = np.arange(8, 16)
    good = tmp_path / "c.npz"
    write_npz(good, {"index": idx, "max_mm": np.ones(8)})
    assert _load_chunk(good, idx)["max_mm"].shape == (8,)
    assert _load_chunk(good, np.arange(0, 8)) is None  # another chunk's
    cut = tmp_path / "cut.npz"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    assert _load_chunk(cut, idx) is None
    (tmp_path / "empty.npz").write_bytes(b"")
    assert _load_chunk(tmp_path / "empty.npz", idx) is None


@pytest.mark.slow  # 44 s on the 2-core AVX2 machine: out of CI for the suite's time (passed in the full suite at a94f616)
def test_resume_over_a_truncated_chunk_gives_the_uninterrupted_result(tmp_path, monkeypatch, uncertain):
    from phajax import runner as mc

    opts = ["--samples", "24", "--chunk", "8", "--envelope", "0", "-q"]
    assert main(["montecarlo", str(uncertain), *opts, "--out", str(tmp_path / "full")]) == 0
    real = mc.Runner.run_chunk
    calls = {"n": 0}

    def dying(self, c):
        if calls["n"] == 2:
            raise KeyboardInterrupt
        calls["n"] += 1
        return real(self, c)

    monkeypatch.setattr(mc.Runner, "run_chunk", dying)
    part = tmp_path / "part"
    with pytest.raises(KeyboardInterrupt):
        main(["montecarlo", str(uncertain), *opts, "--out", str(part)])
    monkeypatch.setattr(mc.Runner, "run_chunk", real)
    chunks = sorted((part / "chunks").glob("chunk_*.npz"))
    assert len(chunks) == 2
    chunks[1].write_bytes(chunks[1].read_bytes()[:100])  # cut short, as by a full disk
    assert main(["montecarlo", str(uncertain), *opts, "--out", str(part), "--resume"]) == 0
    za, zb = np.load(tmp_path / "full" / "samples.npz"), np.load(part / "samples.npz")
    assert set(za.files) == set(zb.files)
    for k in za.files:
        assert np.array_equal(za[k], zb[k]), k


def test_a_second_montecarlo_into_the_same_folder_is_refused(tmp_path, capsys, uncertain):
    import jax

    from phajax.io import OutputLock

    out = tmp_path / "o"
    name = f"montecarlo_p{jax.process_index()}of{jax.process_count()}"
    with OutputLock(out, name):
        _exit2(capsys, ["montecarlo", str(uncertain), "--samples", "8", "--chunk", "8", "--envelope", "0",
                        "--out", str(out)], "another phajax run")
        assert not (out / "samples.npz").exists() and not (out / "summary.json").exists()
    with OutputLock(out, name):  # released: it can be taken again
        pass


def test_a_fresh_run_deletes_its_own_stale_chunks_not_a_peers(tmp_path, monkeypatch, uncertain):
    """Multi-host: a process starting without --resume must not delete another process's chunks in the
    shared folder (they are named ..._pIofN); its own stale ones go."""
    from phajax import runner as mc

    out = tmp_path / "o"
    chunks = out / "chunks"
    chunks.mkdir(parents=True)
    peer = chunks / "chunk_000001_0123456789abcdef_p1of2.npz"
    own = chunks / "chunk_000000_0123456789abcdef_p0of1.npz"
    peer.write_bytes(b"peer")
    own.write_bytes(b"stale")
    seen = {}
    real = mc.run

    def spy(*a, **kw):
        seen["peer"], seen["own"] = peer.exists(), own.exists()
        return real(*a, **kw)

    monkeypatch.setattr(mc, "run", spy)
    assert main(["montecarlo", str(uncertain), "--samples", "8", "--chunk", "8", "--envelope", "0", "-q",
                 "--out", str(out)]) == 0
    assert seen == {"peer": True, "own": False}
