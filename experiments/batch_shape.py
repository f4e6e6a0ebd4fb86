"""Does a plant's ISE depend on the shape of the batch it runs in? (issue 12, docs/scenario_tuning.md)

    python -m experiments.batch_shape [--n 1000] [--T 20] [--out batch_shape.json]

The same n pool plants of the default case (paper_sim_uncertain, the paper's SPC gains), through the
scenario tuner's evaluator on one device: as one batch of n, and as two batches of n/2. Prints (and
writes) the largest relative difference of per-plant ISE and whether the two are bit-identical. On a
short horizon nothing is chaotic and the two agree to round-off; over 20 s the loop's chaos grows
XLA's last-bit differences between vector loops of another length.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import numpy as np

import phajax
from phajax import uncertainty as unc
from phajax.case import case_file
from phajax.io import write_json
from tuning import scenario as sc
from tuning.parameterisation import Parameterisation


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=1000, help="plants (even)")
    ap.add_argument("--T", type=float, default=20.0, help="horizon [s] (window: its last fifth)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    if a.n < 2 or a.n % 2:
        raise SystemExit(f"--n = {a.n}: must be an even number >= 2")
    lc = phajax.load_case(str(case_file("paper_sim_uncertain")))
    config = dataclasses.replace(lc.config, T=a.T, window=(0.8 * a.T, a.T))
    param = Parameterisation("spc")
    ev = sc.evaluator(lc.case, param, config, sc.Settings())
    theta = np.asarray(param.from_gains(lc.case.gains, ev.kb, ev.e1_0))
    plants = sc.plant_values(lc.uncertainty and unc.parse(lc.uncertainty, lc.case), sc.POOL_OFFSET, np.arange(a.n))
    whole = ev.values(theta, plants, size=a.n)["ise"]
    half = a.n // 2
    parts = [ev.values(theta, sc._take(plants, np.arange(i, i + half)), size=half)["ise"] for i in (0, half)]
    halves = np.concatenate(parts)
    rel = np.abs(whole - halves) / np.abs(whole)
    res = {"n": a.n, "T_s": a.T, "bit_identical": bool(np.array_equal(whole, halves)),
           "max_rel_diff": float(rel.max()), "median_rel_diff": float(np.median(rel)),
           "plants_differing": int(np.sum(whole != halves))}
    print(json.dumps(res))
    if a.out:
        write_json(a.out, res)
    return res


if __name__ == "__main__":
    main()
