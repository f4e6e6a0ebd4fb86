"""What batching a leaf costs: the same plants with more of the case's leaves batched, one device.

    python -m benchmarks.bench_leaves [--n 2048] [--T 1] [--repeats 3]

``phajax.batch`` batches only the leaves that vary, so what does not depend on a batched leaf runs
once per RK4 stage for the whole batch. This times one batch (m and β_e varied, as
``bench_sim``'s) four ways: as phajax builds it; with the disturbance frequency batched too (every
plant the same value, so the same numbers: only where sin(2π f t) is evaluated changes); with the
13 other plant leaves batched (A, C_t, D, K_m, V01, V02, the disturbance amplitude, γ1…γ6); and
with both. Compiled first, the variants alternated, best of ``--repeats``. Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import numpy as np

import phajax
from phajax.case import paper_case
from phajax.simulate import simulate
from phajax.uncertainty import nominal_value

OTHER = ["A", "Ct", "D", "Km", "V01", "V02", "disturbance.amplitude"] + [f"friction.{i}" for i in range(1, 7)]


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=2048)
    ap.add_argument("--T", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args(argv)
    if a.n < 1 or a.T <= 0 or a.repeats < 1:
        ap.error(f"--n = {a.n}, --T = {a.T}, --repeats = {a.repeats}: each must be positive")
    lc = paper_case("spc", T=a.T)
    rng = np.random.default_rng(0)
    varied = {"m": 8.0 * rng.uniform(0.8, 1.2, a.n), "beta_e": 1e9 * rng.uniform(0.8, 1.2, a.n)}

    def same(key):
        return np.full(a.n, nominal_value(lc.case, key))

    freq = {"disturbance.frequency": same("disturbance.frequency")}
    other = {k: same(k) for k in OTHER}
    variants = {"varied_leaves": varied, "plus_frequency": {**varied, **freq},
                "plus_13_plant_leaves": {**varied, **other}, "plus_both": {**varied, **freq, **other}}
    fns = {}
    for name, vals in variants.items():
        b = phajax.batch(lc.case, vals)
        f = jax.jit(jax.vmap(lambda c: simulate(c, lc.config, save=False).metrics, in_axes=(b.in_axes,)))
        jax.block_until_ready(f(b.case))
        fns[name] = (f, b.case)
    times = {k: [] for k in fns}
    for _ in range(a.repeats):
        for name, (f, c) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(f(c))
            times[name].append(time.perf_counter() - t0)
    steps = lc.config.n_samples * lc.config.n_sub
    ref = np.asarray(fns["varied_leaves"][0](fns["varied_leaves"][1]).ise)
    rows = {}
    for name, (f, c) in fns.items():
        ise = np.asarray(f(c).ise)
        best = min(times[name])
        rows[name] = {"best_s": best, "plant_steps_per_s": a.n * steps / best,
                      "slowdown_vs_varied_leaves": best / min(times["varied_leaves"]),
                      "ise_max_rel_diff": float(np.max(np.abs(ise - ref) / np.abs(ref)))}
    out = {"benchmark": "bench_leaves", "plants": a.n, "T": a.T, "rk4_steps": steps, "devices": 1, "rows": rows,
           "loadavg": list(os.getloadavg()), "cpus": os.cpu_count(), "jax": jax.__version__}
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
