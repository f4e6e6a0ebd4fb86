"""The scenario tuner's gradient cost: one value+Jacobian pass against one cost-only pass on the same batch.

    python -m benchmarks.bench_scenario [--T 20] [--sizes 1,8,64,256] [--repeats 3]

Issue 12's target: value + Jacobian (6 gains, forward mode, every per-plant residual and constraint)
≤ 7× one cost evaluation, for 1 to 256 plants. Both passes are the tuner's own compiled functions
(tuning.scenario.Evaluator), compiled before timing; the two are alternated, and the minimum of
``--repeats`` is kept. Beside them, a cost-only pass on 7n plants (``value_7n_s``): as many lanes as
the Jacobian pass carries (the primal and 6 tangents per plant), so ``jacobian / value_7n`` is what a
tangent lane costs against a primal lane. Prints one JSON object (with the load average, since the
machine may be shared).
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

import phajax
from phajax import uncertainty as unc
from phajax.case import case_file
from tuning import scenario as sc
from tuning.parameterisation import Parameterisation


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--T", type=float, default=20.0, help="horizon [s] (window: the last fifth)")
    ap.add_argument("--sizes", default="1,8,64,256")
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    lc = phajax.load_case(str(case_file("paper_sim_uncertain")))
    cfg = phajax.SimConfig(T=a.T, window=(0.8 * a.T, a.T))
    param = Parameterisation("spc")
    s = sc.Settings()
    ev = sc.Evaluator(lc.case, param, cfg, s, pad=1)
    theta = np.asarray(param.from_gains(lc.case.gains, ev.kb, ev.e1_0))
    spec = unc.parse(lc.uncertainty, lc.case)
    rows = []
    for n in (int(x) for x in a.sizes.split(",")):
        plants = sc.plant_values(spec, 0, np.arange(n))
        t0 = time.perf_counter()
        ev.values(theta, plants)
        tc_val = time.perf_counter() - t0
        t0 = time.perf_counter()
        ev.jacobian(theta, plants)
        tc_jac = time.perf_counter() - t0
        tv = tj = float("inf")
        for _ in range(a.repeats):
            t0 = time.perf_counter(); ev.values(theta, plants); tv = min(tv, time.perf_counter() - t0)  # noqa: E702
            t0 = time.perf_counter(); ev.jacobian(theta, plants); tj = min(tj, time.perf_counter() - t0)  # noqa: E702
        wide = sc.plant_values(spec, 0, np.arange((len(theta) + 1) * n))
        ev.values(theta, wide)
        t7 = float("inf")
        for _ in range(a.repeats):
            t0 = time.perf_counter(); ev.values(theta, wide); t7 = min(t7, time.perf_counter() - t0)  # noqa: E702
        rows.append({"plants": n, "value_s": tv, "value_and_jacobian_s": tj, "ratio": tj / tv,
                     "value_7n_s": t7, "ratio_7n": t7 / tv, "jacobian_over_value_7n": tj / t7,
                     "first_call_value_s": tc_val, "first_call_jacobian_s": tc_jac})
        print(json.dumps(rows[-1]), flush=True)
    out = {"benchmark": "scenario_jacobian", "T": a.T, "dt": cfg.dt, "gains": len(theta),
           "constraints": list(ev.constraint_names), "rows": rows, "target_ratio": 7.0,
           "loadavg": list(os.getloadavg()), "cpus": os.cpu_count()}
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
