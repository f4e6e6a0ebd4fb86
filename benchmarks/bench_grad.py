"""Cost of one gradient of the tuning objective, as a ratio to one forward simulation, and its memory.

    python -m benchmarks.bench_grad [--plants 1,64] [--T 20]

For each batch size: the forward cost (no gradient); reverse mode by the fused discrete adjoint
(``sim.adjoint = "fused"``, the default, √N samples a segment); reverse mode with jax.checkpoint
segments (``"remat"``, JAX's own scan transpose, the same segments); reverse mode without
checkpointing; and forward mode (jacfwd over the 6 SPC parameters). Memory is XLA's own accounting of each compiled program (temporaries +
arguments + outputs), read from ``compiled.memory_analysis()``, so a variant too large to run
is still measured; a variant is timed only when that figure fits in half this machine's memory.
Prints JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import numpy as np

from phajax.case import parse
from phajax.simulate import checkpoint_segment, simulate
from tuning.objective import Objective, aggregate, per_plant_cost, terms
from tuning.parameterisation import Parameterisation

UNC = {"seed": 3, "m": {"dist": "uniform", "low": 6.4, "high": 9.6},
       "beta_e": {"dist": "uniform", "low": 0.8e9, "high": 1.2e9}}


def build(n, T, checkpoint, adjoint="fused"):
    from phajax import uncertainty as unc

    lc = parse({"sim": {"T": T}, "uncertainty": UNC})
    spec = unc.parse(lc.uncertainty, lc.case)
    b = unc.apply(lc.case, unc.draw(spec, np.arange(n), n))
    cfg = dataclasses.replace(lc.config, checkpoint=checkpoint, adjoint=adjoint)
    p = Parameterisation("spc")
    obj = Objective()
    theta = p.from_gains(lc.case.gains, lc.case.kb, 0.0)
    scale = {k: 1.0 for k in ("ise", "itae", "smooth_max", "effort")}
    axes = dataclasses.replace(b.in_axes, gains=jax.tree.map(lambda _: None, lc.case.gains))

    def cost(th):
        g = p.to_gains(th, lc.case.kb, 0.0)
        case = dataclasses.replace(b.case, gains=g)
        m = jax.vmap(lambda c: simulate(c, cfg, save=False).metrics, in_axes=(axes,))(case)
        return aggregate(per_plant_cost(terms(m, obj.margin), obj, scale), obj)

    return cost, theta


def measure(fn, theta, budget_bytes, repeats=2):
    c = jax.jit(fn).lower(theta).compile()
    ma = c.memory_analysis()
    mem = int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes) if ma else None
    row = {"memory_mib": None if mem is None else mem / 2**20}
    if mem is not None and mem > budget_bytes:
        row["wall_s"] = None
        row["note"] = "not run: XLA's memory figure exceeds half of this machine's memory"
        return row
    jax.block_until_ready(c(theta))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(c(theta))
        ts.append(time.perf_counter() - t0)
    row["wall_s"] = min(ts)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--plants", default="1,64")
    ap.add_argument("--T", type=float, default=20.0)
    ap.add_argument("--variants", default="rev_fused,rev_checkpointed,rev_plain,fwd_jacfwd",
                    help="which gradients to time, next to the forward run (comma-separated)")
    a = ap.parse_args(argv)
    variants = a.variants.split(",")
    known = ("rev_fused", "rev_checkpointed", "rev_plain", "fwd_jacfwd")
    for v in variants:
        if v not in known:
            ap.error(f"--variants: {v!r} is not one of {', '.join(known)}")
    budget = 0.5 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    out = {"T_s": a.T, "rows": []}
    for n in [int(x) for x in a.plants.split(",")]:
        n_samples = round(a.T / 1e-3)
        seg = checkpoint_segment(n_samples)
        f_fwd, th = build(n, a.T, 0)
        f_fused, _ = build(n, a.T, seg, "fused")
        f_ck, _ = build(n, a.T, seg, "remat")
        row = {"plants": n, "checkpoint_segment_samples": seg}
        row["forward"] = measure(f_fwd, th, budget)
        grads = {"rev_fused": lambda: jax.grad(f_fused), "rev_checkpointed": lambda: jax.grad(f_ck),
                 "rev_plain": lambda: jax.grad(f_fwd), "fwd_jacfwd": lambda: jax.jacfwd(f_fwd)}
        for k in variants:
            row[k] = measure(grads[k](), th, budget)
        base = row["forward"]["wall_s"]
        for k in variants:
            if row[k].get("wall_s") is not None:
                row[k]["ratio_to_forward"] = row[k]["wall_s"] / base
        out["rows"].append(row)
        print(json.dumps(row), flush=True)
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
