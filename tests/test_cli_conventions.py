"""The command's conventions (issue 14): a description and help text everywhere, defaults shown,
--version, bare `phajax` prints usage, no internal names in messages, one --out convention checked
before any work, --set KEY=VALUE validated like the file, --quiet, a progress bar on long runs."""

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

from phajax import __version__
from phajax.case import CaseError, case_file, override, parse_value
import phajax.reproduce.paper_sim  # noqa: F401  imported before a test stubs phajax.simulate.simulate,
import phajax.reproduce.rig  # noqa: F401  which they bind at import (the stub must not leak into them)
from phajax.cli import build_parser, main

PAPER = case_file("paper_sim")
SHORT = ["--set", "sim.T=0.2", "--set", "sim.window=[0.1, 0.2]"]


def _subparsers(p):
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return a.choices
    return {}


def test_every_command_has_a_description_and_every_option_help():
    p = build_parser()
    subs = _subparsers(p)
    assert set(subs) >= {"simulate", "montecarlo", "reproduce", "tune", "conditions"}
    for name, sp in subs.items():
        assert sp.description and len(sp.description) > 40, name
        for a in sp._actions:
            assert a.help and a.help != argparse.SUPPRESS, (name, a.dest)
    for a in p._actions:
        assert a.help, a.dest


def test_help_shows_defaults_but_not_none():
    h = _subparsers(build_parser())["montecarlo"].format_help()
    assert "(default: 256 on CPU devices" in h and "(default: 0.001)" in h and "(default: 64)" in h
    assert "(default: out/montecarlo)" in h
    assert "default: None" not in h and "default: False" not in h


def test_every_case_command_has_set_quiet_and_out_convention():
    subs = _subparsers(build_parser())
    for name in ("simulate", "montecarlo", "tune", "conditions", "calibrate"):
        opts = {o for a in subs[name]._actions for o in a.option_strings}
        assert {"--set", "--quiet", "--gains"} <= opts, name
    for name in ("simulate", "montecarlo", "tune", "reproduce"):
        out = next(a for a in subs[name]._actions if "--out" in a.option_strings)
        assert not out.required, name  # one convention: optional, default out/<command>
    for name in ("simulate", "montecarlo", "tune"):
        out = next(a for a in subs[name]._actions if "--out" in a.option_strings)
        assert out.default == f"out/{name}"


def test_version_and_bare_command(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip().startswith(f"phajax {__version__}")
    assert main([]) == 2
    err = capsys.readouterr().err
    assert err.startswith("usage: phajax") and "simulate" in err and "montecarlo" in err


@pytest.mark.parametrize("argv, needle", [(["bogus"], "COMMAND"), (["reproduce"], "{paper-sim,rig}"),
                                          (["reproduce", "paper"], "invalid choice")])
def test_usage_errors_name_no_internal_dest(capsys, argv, needle):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert needle in err and len(err.splitlines()) == 1, err
    for internal in ("cmd", "command:", "what", "experiment"):
        assert internal not in err.replace("COMMAND", ""), err


def test_python_dash_m_phajax_help():
    r = subprocess.run([sys.executable, "-m", "phajax", "--help"], capture_output=True, text=True,
                       cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 0 and "usage: phajax" in r.stdout


# --- --set ------------------------------------------------------------------------------------------------


def test_override_sets_nested_keys_and_creates_tables():
    raw = {"sim": {"T": 20.0}, "plant": {"m": 8.0}}
    new = override(raw, ["sim.T=2", "plant.m=9.5", "uncertainty.m={ dist = \"uniform\", low = 6, high = 9 }",
                         "controller.kind=rnc", "sim.window=[0.1, 2]"])
    assert new == {"sim": {"T": 2, "window": [0.1, 2]}, "plant": {"m": 9.5}, "controller": {"kind": "rnc"},
                   "uncertainty": {"m": {"dist": "uniform", "low": 6, "high": 9}}}
    assert raw == {"sim": {"T": 20.0}, "plant": {"m": 8.0}}  # the input is not mutated
    assert parse_value("k", '"a b"') == "a b" and parse_value("k", "true") is True
    assert parse_value("k", "inf") == float("inf")


@pytest.mark.parametrize("assign, needle", [("sim.T", "KEY=VALUE"), ("=3", "KEY=VALUE"), ("sim..T=1", "KEY=VALUE"),
                                            ("sim.T=[1,", "sim.T"), ("sim.T=1 2", "sim.T"),
                                            ("sim.T.x=1", "sim.T")])
def test_override_refuses_bad_assignments_by_key(assign, needle):
    with pytest.raises(CaseError) as e:
        override({"sim": {"T": 2.0}}, [assign])
    assert needle in str(e.value) and "\n" not in str(e.value)


def test_set_is_validated_like_the_file(tmp_path, capsys):
    assert main(["conditions", str(PAPER), "--set", "controller.rho=0.05"]) == 0
    assert json.loads(capsys.readouterr().out)["condition_38"]["rho"] == 0.05
    for assign, needle in (("plant.mass=3", "plant.mass"), ("plant.m=-1", "plant.m"), ("plant.m=\"8\"", "plant.m"),
                           ("sim.T=[1,", "sim.T"), ("controller.rho=0.07", "controller.rho"),
                           ("nosuch.x=1", "[nosuch]")):
        assert main(["conditions", str(PAPER), "--set", assign]) == 2, assign
        err = capsys.readouterr().err.strip()
        assert needle in err and len(err.splitlines()) == 1, err


def test_set_changes_what_simulate_runs_and_is_recorded(tmp_path, capsys):
    out = tmp_path / "o"
    assert main(["simulate", str(PAPER), *SHORT, "--set", "controller={kind=\"rnc\"}", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["provenance"]["controller"] == "rnc" and m["window_s"] == [0.1, 0.2]
    import tomllib

    assert tomllib.loads(m["provenance"]["case_toml"])["sim"]["T"] == 0.2
    assert "rnc on the simulation" in capsys.readouterr().out


def test_set_sim_T_against_a_files_window_says_what_to_do(capsys):
    assert main(["simulate", str(PAPER), "--set", "sim.T=0.2"]) == 2
    err = capsys.readouterr().err
    assert "sim.window" in err and "sim.T" in err and len(err.strip().splitlines()) == 1


# --- --out checked first; --quiet; progress ------------------------------------------------------------------


@pytest.mark.parametrize("cmd", [["simulate", str(PAPER), *SHORT], ["reproduce", "paper-sim", "--T", "0.5"],
                                 ["reproduce", "rig", "--T", "0.3"], ["tune", "--steps", "1"],
                                 ["montecarlo", str(case_file("paper_sim_uncertain")), "--samples", "8", *SHORT]])
def test_out_that_is_a_file_is_refused_before_any_work(tmp_path, capsys, monkeypatch, cmd):
    def boom(*a, **kw):
        raise AssertionError("computed before --out was checked")

    monkeypatch.setattr(sys.modules["phajax.simulate"], "simulate", boom)  # the module (phajax.simulate is the function)
    monkeypatch.setattr("phajax.reproduce.paper_sim.run", boom)
    monkeypatch.setattr("phajax.reproduce.rig.run_case", boom)
    f = tmp_path / "afile"
    f.write_text("x")
    assert main([*cmd, "--out", str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--out" in err and "is a file" in err and len(err.splitlines()) == 1
    assert main([*cmd, "--out", str(f / "sub")]) == 2
    assert "--out" in capsys.readouterr().err and f.read_text() == "x"


def test_out_that_cannot_be_written_is_refused(tmp_path, capsys):
    import os

    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if os.access(ro, os.W_OK):
            pytest.skip("running as root: permissions do not bind")
        assert main(["simulate", str(PAPER), *SHORT, "--out", str(ro / "new")]) == 2
        assert "cannot be written" in capsys.readouterr().err
        assert not (ro / "new").exists()
    finally:
        ro.chmod(0o700)


def test_quiet_prints_nothing(tmp_path, capsys):
    assert main(["simulate", str(PAPER), *SHORT, "--out", str(tmp_path / "o"), "-q"]) == 0
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""
    assert (tmp_path / "o" / "metrics.json").exists()


def test_reproduce_rig_shows_progress_and_quiet_hides_it(tmp_path, capsys, monkeypatch):
    from phajax.reproduce import rig

    calls = []

    def fake_main(out, repeats=1, T=None, *, on_progress=None, quiet=False):
        for k in range(1, len(rig.CASES) * len(rig.CONTROLLERS) + 1):
            on_progress(k)
        calls.append(quiet)

    monkeypatch.setattr(rig, "main", fake_main)
    assert main(["reproduce", "rig", "--out", str(tmp_path / "r")]) == 0
    err = capsys.readouterr().err
    assert "reproduce rig [" in err and "9/9 runs" in err
    assert main(["reproduce", "rig", "--out", str(tmp_path / "r"), "--quiet"]) == 0
    assert capsys.readouterr().err == "" and calls == [False, True]
