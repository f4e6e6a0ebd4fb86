"""The declared floors are true and the install is clean (issue 14): requires-python and the jax floor
are at least what the code needs (tomllib: 3.11; jax.sharding.AxisType) and what runs here; no generic
top-level ``experiments`` package goes into site-packages."""

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def _floor(spec: str) -> tuple:
    return tuple(int(x) for x in re.search(r">=\s*([0-9.]+)", spec).group(1).split("."))


def test_python_floor_covers_tomllib_and_is_what_runs():
    import sys

    floor = _floor(PROJECT["project"]["requires-python"])
    assert floor >= (3, 11)  # phajax/case.py imports tomllib
    assert sys.version_info[:2] >= floor


def test_jax_floor_has_the_apis_used_and_is_what_runs():
    import jax
    from jax.sharding import AxisType  # noqa: F401  (phajax/runner.py)

    dep = next(d for d in PROJECT["project"]["dependencies"] if d.startswith("jax"))
    floor = _floor(dep)
    assert floor >= (0, 10, 2)
    assert tuple(int(x) for x in jax.__version__.split(".")[:3]) >= floor


def test_no_generic_experiments_package_is_installed():
    from setuptools import find_packages

    find = PROJECT["tool"]["setuptools"]["packages"]["find"]
    pkgs = find_packages(str(ROOT), include=find["include"], exclude=find.get("exclude", ()))
    assert "phajax" in pkgs and "phajax.reproduce" in pkgs
    assert not any(p == "experiments" or p.startswith("experiments.") for p in pkgs), pkgs
    assert not any(p.startswith(("tests", "benchmarks")) for p in pkgs), pkgs
