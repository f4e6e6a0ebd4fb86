"""Every experiment script runs on a short horizon, plotting into a temporary folder."""

import dataclasses
import json
import math

import numpy as np

from phajax.cli import main as cli_main


def test_paper_simulation_short(tmp_path):
    from experiments import paper_simulation

    summary = paper_simulation.main(tmp_path, T=1.0)
    for f in ("fig3_tracking.png", "fig4_errors.png", "fig5_spc_states.png", "fig6_dob.png", "fig7_input.png",
              "table.md", "table.json"):
        assert (tmp_path / f).stat().st_size > 0, f
    rows = summary["controllers"]
    assert set(rows) == {"spc", "rnc", "bdc"}
    assert all(r["finite"] for r in rows.values())
    assert json.loads((tmp_path / "table.json").read_text())["controllers"]["spc"]["max_mm"] == rows["spc"]["max_mm"]


def test_reproduce_paper_sim_cli_short(tmp_path):
    assert cli_main(["reproduce", "paper-sim", "--out", str(tmp_path), "--T", "0.5"]) == 0
    assert (tmp_path / "table.md").exists()


def test_convergence_study_short(tmp_path):
    from experiments import convergence_study

    res = convergence_study.main(tmp_path, T=0.2, substeps=(2, 4, 8))
    assert (tmp_path / "convergence.png").exists()
    for name, r in res.items():
        errs = [x["vs_radau_max_abs_diff_mm"] for x in r["runs"]]
        assert errs[-1] < 1e-3 * r["radau"]["max_abs_e1_mm"]


def test_robustness_study_short(tmp_path):
    from experiments import robustness

    rows = robustness.run(tmp_path, samples=16, T=0.3, chunk=8)
    assert set(rows) == {"spc", "rnc", "bdc"}
    for name, s in rows.items():
        assert s["samples"] == 16 and (tmp_path / name / "samples.npz").exists()
        assert (tmp_path / name / "violation_map.png").exists()
    assert "| SPC |" in (tmp_path / "robustness.md").read_text()


def test_tuning_tail_probes_breach_runs_and_tail_step(tmp_path):
    import jax.numpy as jnp

    from experiments import tuning_study as ts
    from experiments import tuning_tail_probes as tp
    import phajax.controllers.spc as spc

    gains = {"k1": 1e5, "k2": 5e-10, "h1": 5e5, "h2": 1e6, "rho": 0.01, "r": 50.0}
    # two plants that start outside the barrier (s(0) = v(0) > rho) and one inside
    values = {"initial.v": np.array([0.015, 0.0, 0.02])}
    rows = tp.breach_runs(gains, values, settings=((2.5e-4, None), (1.25e-4, 1e-6)), T=0.05)
    assert [r["breached"] for r in rows] == [2, 2]  # a breach at t = 0 is no matter of dt or clip
    assert rows[1]["barrier_clip"] == 1e-6 and spc.BARRIER_CLIP == rows[0]["barrier_clip"]  # restored
    assert all(r["first_breach_s"][0] == 0.0 and math.isinf(r["first_breach_s"][1]) for r in rows)
    # the secant step on a claim run's pick, at the smoke setting with a 4-plant screen
    cfg = dataclasses.replace(ts.SMOKE, screen=4, T=0.1)
    g = {k: float(v) for k, v in zip(ts._loaded("spc", cfg).case.gains._fields, ts._loaded("spc", cfg).case.gains)}
    claim = tmp_path / "claim"
    claim.mkdir()
    (claim / "claim.json").write_text(json.dumps({"config": dataclasses.asdict(cfg), "heldout": {tp.PICK: {"gains": g}},
                                                  "run": {"tuner_history": []}}))
    out = tp.tail_step(claim, steps=1)
    assert isinstance(out["start"]["screen_breached"], int) and np.isfinite(out["secant_grad_norm"])
    assert len(out["steps"]) == 1 and ("cost" in out["steps"][0]) == out["steps"][0]["accepted"]
    assert jnp.isfinite(out["fwd_grad_norm"])
