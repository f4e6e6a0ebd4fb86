"""Every output file against its schema in docs/outputs.md: each field or array of a file is documented,
each row not marked "(if …)" is present, the units a file records are the documented ones, the JSON
types match, and the provenance (versions, gains, seed, the case as TOML) is there and parses."""

import csv
import json
import platform
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from phajax.cli import main

ROOT = Path(__file__).resolve().parents[1]
DOC = (ROOT / "docs" / "outputs.md").read_text()
META = ("units_json", "case_toml", "provenance_json")
CASE = """
[controller]
kind = "spc"
[sim]
T = 0.2
window = [0.1, 0.2]
[uncertainty]
seed = 4
m = { dist = "uniform", low = 6.4, high = 9.6 }
"friction.6" = { dist = "uniform", low = 210.0, high = 390.0 }
"""


def schema(section: str) -> dict:
    """{name: row} of the first table under the heading that contains ``section``; a row is a dict of
    the table's columns plus ``optional`` (the meaning starts "(if …)")."""
    parts = re.split(r"^## ", DOC, flags=re.M)
    body = next(p for p in parts if p.splitlines()[0].find(section) >= 0)
    lines = [ln for ln in body.splitlines() if ln.startswith("|")]
    head = [c.strip() for c in lines[0].strip("|").split("|")]
    rows = {}
    for ln in lines[2:]:
        cells = [c.strip() for c in re.split(r"(?<!\\)\|", ln.strip().strip("|"))]
        row = dict(zip(head, cells))
        name = re.fullmatch(r"`([^`]+)`", row["name"]).group(1)
        row["optional"] = row.get("meaning", "").startswith("*(if")
        rows[name] = row
    return rows


def _type_ok(v, t: str) -> bool:
    kinds = {"number": (int, float), "bool": (bool,), "string": (str,), "array": (list,), "object": (dict,)}
    allowed = [x.strip() for x in t.split(" or ")]
    if v is None:
        return "null" in allowed
    return any(isinstance(v, kinds[a]) and not (a == "number" and isinstance(v, bool)) for a in allowed if a in kinds)


def check_json(obj: dict, section: str):
    rows = schema(section)
    assert set(obj) <= set(rows), f"{section}: undocumented {sorted(set(obj) - set(rows))}"
    missing = {k for k, r in rows.items() if not r["optional"]} - set(obj)
    assert not missing, f"{section}: missing {sorted(missing)}"
    for k, v in obj.items():
        assert _type_ok(v, rows[k]["type"]), (section, k, v, rows[k]["type"])
    for k, u in obj.get("units", {}).items():
        if k in rows and isinstance(u, str):
            assert u == rows[k]["unit"], (section, k, u, rows[k]["unit"])


def check_arrays(names, units: dict, section: str):
    rows = schema(section)
    documented = lambda k: k in rows or (k.startswith("param:") and "param:KEY" in rows)  # noqa: E731
    assert all(documented(k) for k in names), f"{section}: undocumented {[k for k in names if not documented(k)]}"
    missing = {k for k, r in rows.items() if not r["optional"] and k != "param:KEY"} - set(names)
    assert not missing, f"{section}: missing {sorted(missing)}"
    for k in names:
        if k in META:
            continue
        assert k in units, (section, k)
        if k in rows:
            assert units[k] == rows[k]["unit"], (section, k, units[k], rows[k]["unit"])
        else:
            assert units[k] not in ("?", ""), (section, k)


def check_provenance(prov: dict, controller: str, seed):
    check_json(prov, "Provenance")
    assert prov["controller"] == controller and prov["seed"] == seed
    import jax

    import phajax

    assert prov["phajax_version"] == phajax.__version__ and prov["jax_version"] == jax.__version__
    assert set(prov["gains"]) == {"k1", "k2", "h1", "h2", "rho", "r"}
    assert tomllib.loads(prov["case_toml"])["sim"]["T"] == 0.2


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("outputs")
    case = d / "c.toml"
    case.write_text(CASE)
    assert main(["simulate", str(case), "--out", str(d / "sim"), "-q"]) == 0
    assert main(["simulate", str(case), "--out", str(d / "csv"), "--format", "csv", "-q"]) == 0
    assert main(["montecarlo", str(case), "--samples", "16", "--chunk", "8", "--envelope", "0", "--out", str(d / "mc"),
                 "-q"]) == 0
    assert main(["simulate", str(case), "--sample", "3", "--samples", "16", "--chunk", "8", "--out", str(d / "rep"),
                 "-q"]) == 0
    return d


def test_metrics_json_and_trajectory_npz_match_the_schema(runs):
    m = json.loads((runs / "sim" / "metrics.json").read_text())
    check_json(m, "`metrics.json`")
    assert m["nonfinite"] == [] and m["finite"] is True
    check_provenance(m["provenance"], "spc", None)
    with np.load(runs / "sim" / "trajectory.npz") as z:
        units = json.loads(str(z["units_json"]))
        check_arrays(z.files, units, "`trajectory.npz`")
        prov = json.loads(str(z["provenance_json"]))
        assert prov == {k: v for k, v in m["provenance"].items() if k != "case_toml"}
        assert str(z["case_toml"]) == m["provenance"]["case_toml"]
        assert "s" in z.files and "z2" not in z.files  # SPC's own signals only


def test_trajectory_csv_holds_the_npz_arrays_with_units_in_the_header(runs):
    with np.load(runs / "sim" / "trajectory.npz") as z:
        arrays = {k: z[k] for k in z.files if k not in META}
        units = json.loads(str(z["units_json"]))
    with open(runs / "csv" / "trajectory.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == [f"{k} [{units[k]}]" for k in arrays]
    assert len(rows) - 1 == arrays["t"].size
    for j, k in enumerate(arrays):
        np.testing.assert_array_equal(np.array([float(r[j]) for r in rows[1:]]), arrays[k])
    assert not (runs / "csv" / "trajectory.npz").exists()
    check_provenance(json.loads((runs / "csv" / "metrics.json").read_text())["provenance"], "spc", None)


def test_summary_json_and_samples_npz_match_the_schema(runs):
    s = json.loads((runs / "mc" / "summary.json").read_text())
    check_json(s, "`summary.json`")
    check_provenance(s["provenance"], "spc", 4)
    assert s["units"]["parameters"] == {"friction.6": "N*s/m", "m": "kg"}
    with np.load(runs / "mc" / "samples.npz") as z:
        units = json.loads(str(z["units_json"]))
        check_arrays(z.files, units, "`samples.npz`")
        assert units["param:m"] == "kg" and units["param:friction.6"] == "N*s/m"
        assert z["index"].tolist() == list(range(16))


def test_samples_csv_writer(runs, tmp_path):
    from phajax.cli import _write_table

    with np.load(runs / "mc" / "samples.npz") as z:
        res = {k: z[k] for k in z.files if k not in META}
        units = json.loads(str(z["units_json"]))
    _write_table(tmp_path / "samples", res, units, {"case_toml": ""}, "csv")
    with open(tmp_path / "samples.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0][:2] == ["index [1]", "param:friction.6 [N*s/m]"] and len(rows) == 17
    j = rows[0].index("violated [bool]")
    assert {r[j] for r in rows[1:]} <= {"0", "1"}


def test_sample_json_matches_the_schema(runs):
    s = json.loads((runs / "rep" / "sample.json").read_text())
    check_json(s, "`sample.json`")
    assert s["index"] == 3 and set(s["params"]) == {"m", "friction.6"}
    check_provenance(s["provenance"], "spc", 4)
    with np.load(runs / "mc" / "samples.npz") as z:
        assert s["metrics"]["max_mm"] == float(z["max_mm"][3])  # the replay is bit-identical


def test_tune_history_and_heldout_json_match_the_schema(tmp_path):
    case = tmp_path / "c.toml"
    case.write_text(CASE + "[tuning]\nsamples = 2\npool = 8\nrounds = 1\nmaxiter = 2\nchunk = 8\nheldout = 8\n"
                           "check_plants = 2\nrefine = 0\nnudges = 2\n")
    assert main(["tune", str(case), "--out", str(tmp_path / "t"), "-q"]) == 0
    hist = json.loads((tmp_path / "t" / "history.json").read_text())
    check_json(hist, "tune (scenario): `history.json`")
    prov = hist["provenance"]  # what the result's last bits depend on, the machine's own values
    import jax
    import scipy

    assert prov["jax_version"] == jax.__version__ and prov["scipy_version"] == scipy.__version__
    assert prov["cpu_vector_isa"] in ("avx512f", "avx2", "avx", "sse2", platform.machine())
    held = json.loads((tmp_path / "t" / "heldout.json").read_text())
    check_json(held, "tune (scenario): `heldout.json`")
    assert held["tuned"]["n"] == 8 and set(held["gains"]["tuned"]) == {"k1", "k2", "h1", "h2", "rho", "r"}
