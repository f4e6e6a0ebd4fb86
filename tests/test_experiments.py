"""Every experiment script runs on a short horizon, plotting into a temporary folder."""

import json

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
