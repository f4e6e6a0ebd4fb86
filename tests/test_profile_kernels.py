"""benchmarks/profile_kernels.py: the trace is read back, every kernel is found in the optimised HLO, and
the counts are the loop's (a small batch, 10 ms simulated: 40 RK4 steps)."""

import math

from benchmarks import profile_kernels as pk


def test_profile_of_a_small_batch_joins_the_trace_with_the_hlo(tmp_path):
    out = pk.main(["--what", "batch", "--n", "8", "--T", "0.01", "--repeats", "1", "--top", "200",
                   "--out", str(tmp_path / "p.json")])
    assert (tmp_path / "p.json").exists()
    assert out["rk4_steps"] == 40 and out["plants"] == 8
    rows = out["top"]
    assert rows and math.isclose(sum(r["share"] for r in rows) + out["rest_share"], 1.0, rel_tol=1e-9)
    # the kernels the trace names are the optimised module's own: each has its HLO op and output shape
    fusions = [r for r in rows if r["op"] == "fusion"]
    assert len(fusions) >= len(rows) // 2, [r["kernel"] for r in rows if not r["op"]]
    # the RK4 stages: fusions producing the (plants, state) array, launched at least once per RK4 step
    stages = [r for r in fusions if r["shape"].startswith("f64[8,5]") and r["launches"] >= 10]
    assert stages, [(r["kernel"], r["shape"], r["launches"]) for r in fusions]
    assert out["kernels_per_step"] > 4  # at least one kernel per RK4 stage
    assert 0 < out["wall_s"] < out["traced_wall_s"] * 10


def test_unknown_program_is_refused():
    import pytest

    with pytest.raises(SystemExit):
        pk.main(["--what", "nothing"])


def test_bench_leaves_times_each_way_of_batching_the_same_plants():
    """benchmarks/bench_leaves.py at tiny N: four rows, the same ISE to rounding (the added leaves hold
    one value each), and the slowdowns are ratios to the first row."""
    from benchmarks import bench_leaves

    out = bench_leaves.main(["--n", "8", "--T", "0.01", "--repeats", "1"])
    rows = out["rows"]
    assert set(rows) == {"varied_leaves", "plus_frequency", "plus_13_plant_leaves", "plus_both"}
    assert rows["varied_leaves"]["slowdown_vs_varied_leaves"] == 1.0
    assert all(r["ise_max_rel_diff"] < 1e-9 and r["plant_steps_per_s"] > 0 for r in rows.values())


def test_bench_ab_runs_each_variant_from_its_own_tree(tmp_path):
    """benchmarks/bench_ab.py with two source trees: each worker imports the phajax of its variant's tree
    (before the fix the repository's own phajax shadowed any other tree)."""
    import json
    import shutil
    from pathlib import Path

    from benchmarks import bench_ab

    root = Path(bench_ab.HERE)
    other = tmp_path / "other"
    shutil.copytree(root / "phajax", other / "phajax", ignore=shutil.ignore_patterns("__pycache__"))
    out = tmp_path / "ab.json"
    bench_ab.main(["--variant", f"base={root}:", "--variant", f"other={other}:", "--task", "batch", "--n", "8",
                   "--T", "0.01", "--rounds", "1", "--repeats", "1", "--devices", "1", "--out", str(out)])
    rounds = json.loads(out.read_text())["rounds"]
    files = {r["variant"]: Path(r["phajax"]).resolve() for r in rounds}
    assert files["base"].is_relative_to(root) and files["other"].is_relative_to(other.resolve())
