"""A prepared benchmark for a machine with one GPU: batch throughput, gradients, one Monte-Carlo.

    python -m benchmarks.gpu [--out gpu.json]            # the full set, < 5 minutes on one GPU
    python -m benchmarks.gpu --small --out small.json    # the same code at small N (CPU check)

Writes one JSON (and prints it): the device, then

* ``batch``: plant-steps/s of vmapped batches at N = 10⁴, 10⁵, 10⁶ (``--sizes``), ``--T`` s each,
  m and β_e spread ±20 % (the leaves :func:`phajax.batch` varies), run in GPU-sized chunks of at
  most ``--chunk`` plants (one compiled shape per chunk size, compile time reported apart), with
  the ISE/MAX of the first plants checked finite;
* ``grad``: for 64 and 1,024 plants (``--grad-plants``), the forward run of a smooth tuning-like
  objective (mean over plants of ISE/kb² + the p-norm of |e1|/kb, a function of the 6 SPC gains
  through log-scale factors θ), its gradient in forward mode (``jax.jacfwd``, 6 tangents) and in
  checkpointed reverse mode (√N segments, the fused adjoint), each with XLA's memory figure and its ratio to the
  forward run; the two gradients' largest relative difference;
* ``montecarlo``: one Monte-Carlo of ``--mc-samples`` (10⁵) plants of the robustness study's
  uncertain case over ``--mc-T`` s through :class:`phajax.runner.Runner`, in chunks of
  ``--mc-chunk``, with its wall time and violation count.

The objective is written here from phajax's public metrics (not the tuner's), so the benchmark
does not move when the tuner does. A soft time budget (``--budget-s``, default 270 s) skips what
would start after it, and says so in the JSON. On the CPU it runs too (that is how ``--small`` and
the test check it); the numbers it was written for need a GPU: it has not met one yet
(docs/performance.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

import phajax
from phajax.case import case_file, paper_case, parse, read_case
from phajax.simulate import checkpoint_segment, simulate

GAINS = ("k1", "k2", "h1", "h2", "rho", "r")


def _timed(fn, repeats):
    ts, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return min(ts), out


def _plants(case, n, seed=0):
    rng = np.random.default_rng(seed)
    return phajax.batch(case, m=8.0 * rng.uniform(0.8, 1.2, n), beta_e=1e9 * rng.uniform(0.8, 1.2, n))


def bench_batch(n, chunk, T, repeats):
    lc = paper_case("spc", T=T)
    cfg = lc.config
    steps = cfg.n_samples * cfg.n_sub
    b = _plants(lc.case, n)
    c = min(chunk, n)
    fn = jax.jit(jax.vmap(lambda cs: simulate(cs, cfg, save=False).metrics, in_axes=(b.in_axes,)))
    parts = []
    for s in range(0, n, c):
        idx = np.arange(s, s + c) % n  # the last chunk padded with the first plants (same shape)
        parts.append(jax.device_put(jax.tree.map(lambda leaf, ax: leaf if ax is None else leaf[idx], b.case,
                                                 b.in_axes, is_leaf=lambda x: x is None)))
    t0 = time.perf_counter()
    jax.block_until_ready(fn(parts[0]))
    compile_s = time.perf_counter() - t0

    def run_all():
        return [fn(p) for p in parts]  # dispatched asynchronously, blocked on together

    wall, ms = _timed(run_all, repeats)
    done = len(parts) * c
    ise = np.concatenate([np.asarray(m.ise) for m in ms])[:n]
    return {"plants": n, "chunk": c, "chunks": len(parts), "T_s": T, "steps": steps,
            "compile_plus_first_chunk_s": compile_s, "wall_s": wall,
            "plant_steps_per_s": done * steps / wall, "all_finite": bool(np.all(np.isfinite(ise)))}


def objective(n, T, checkpoint):
    lc = paper_case("spc", T=T)
    b = _plants(lc.case, n, seed=1)
    cfg = dataclasses.replace(lc.config, checkpoint=checkpoint)
    g0 = lc.case.gains
    kb = lc.case.kb
    axes = dataclasses.replace(b.in_axes, gains=jax.tree.map(lambda _: None, g0))

    def cost(theta):
        gains = g0._replace(**{k: getattr(g0, k) * jnp.exp(theta[i]) for i, k in enumerate(GAINS)})
        case = dataclasses.replace(b.case, gains=gains)
        m = jax.vmap(lambda cs: simulate(cs, cfg, save=False).metrics, in_axes=(axes,))(case)
        return jnp.mean(m.ise / (kb**2 * T) + m.soft_e1_ratio)

    return cost, jnp.zeros(len(GAINS))


def _compiled(fn, theta, repeats):
    t0 = time.perf_counter()
    c = jax.jit(fn).lower(theta).compile()
    ma = c.memory_analysis()
    mem = None if ma is None else int(ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes)
    jax.block_until_ready(c(theta))
    first = time.perf_counter() - t0
    wall, out = _timed(lambda: c(theta), repeats)
    return {"wall_s": wall, "compile_plus_first_s": first, "memory_mib": None if mem is None else mem / 2**20}, out


def bench_grad(n, T, repeats):
    seg = checkpoint_segment(round(T / 1e-3))
    f, th = objective(n, T, 0)
    fc, _ = objective(n, T, seg)
    row = {"plants": n, "T_s": T, "checkpoint_segment_samples": seg}
    row["forward"], _ = _compiled(f, th, repeats)
    row["fwd_jacfwd"], gf = _compiled(jax.jacfwd(f), th, repeats)
    row["rev_checkpointed"], gr = _compiled(jax.grad(fc), th, repeats)
    for k in ("fwd_jacfwd", "rev_checkpointed"):
        row[k]["ratio_to_forward"] = row[k]["wall_s"] / row["forward"]["wall_s"]
    gf, gr = np.asarray(gf), np.asarray(gr)
    row["fwd_vs_rev_max_rel_diff"] = float(np.max(np.abs(gf - gr) / np.maximum(np.abs(gf), 1e-300)))
    return row


def bench_montecarlo(n, chunk, T):
    from phajax import runner as mc
    from phajax import uncertainty as unc

    lc = parse({**read_case(case_file("paper_sim_uncertain")), "sim": {"T": T}})
    spec = unc.parse(lc.uncertainty, lc.case)
    ndev = len(jax.local_devices())
    c = mc.normalise_chunk(max(1, min(chunk, -(-n // ndev))))
    r = mc.Runner(lc, spec, n, c, tuple(jax.local_devices()))
    t0 = time.perf_counter()
    mc.run(r, chunk_ids=[0])
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = mc.run(r)
    wall = time.perf_counter() - t0
    steps = lc.config.n_samples * lc.config.n_sub
    return {"samples": n, "T_s": T, "chunk_per_device": c, "devices": ndev, "compile_plus_first_chunk_s": first,
            "wall_s": wall, "plant_steps_per_s": n * steps / wall, "violations": int(np.sum(res["violated"])),
            "all_finite": bool(np.all(res["finite"]))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--small", action="store_true", help="small N, short horizons: a CPU check of the script")
    ap.add_argument("--sizes", default=None, help="batch sizes (default 10000,100000,1000000)")
    ap.add_argument("--chunk", type=int, default=None, help="plants per call of a batch (default 100000)")
    ap.add_argument("--T", type=float, default=None, help="batch horizon [s] (default 1.0)")
    ap.add_argument("--grad-plants", default=None, help="gradient batch sizes (default 64,1024)")
    ap.add_argument("--grad-T", type=float, default=None, help="gradient horizon [s] (default 20)")
    ap.add_argument("--mc-samples", type=int, default=None, help="Monte-Carlo samples (default 100000)")
    ap.add_argument("--mc-T", type=float, default=None, help="Monte-Carlo horizon [s] (default 20)")
    ap.add_argument("--mc-chunk", type=int, default=None, help="Monte-Carlo chunk per device (default 100000)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--budget-s", type=float, default=270.0, help="start nothing after this many seconds")
    ap.add_argument("--out", default="gpu_bench.json")
    a = ap.parse_args(argv)
    from phajax.runner import GPU_CHUNK

    full = dict(sizes="10000,100000,1000000", chunk=GPU_CHUNK, T=1.0, grad_plants="64,1024", grad_T=20.0,
                mc_samples=100000, mc_T=20.0, mc_chunk=GPU_CHUNK)  # montecarlo's own default chunk on a GPU
    small = dict(sizes="64,256,1024", chunk=512, T=0.1, grad_plants="4,16", grad_T=0.5,
                 mc_samples=256, mc_T=0.2, mc_chunk=64)
    preset = small if a.small else full
    for k, v in preset.items():
        if getattr(a, k) is None:
            setattr(a, k, v)

    t_start = time.perf_counter()
    dev = jax.devices()[0]
    out = {"device": {"backend": jax.default_backend(), "kind": dev.device_kind, "count": jax.device_count(),
                      "platform": platform.platform(), "jax": jax.__version__, "dtype": str(jnp.result_type(float)),
                      "xla_flags": os.environ.get("XLA_FLAGS", "")},
           "small": a.small, "args": vars(a), "batch": [], "grad": [], "montecarlo": None, "skipped": []}
    if jax.default_backend() != "gpu":
        out["note"] = "not run on a GPU: the numbers below check the script, they are not GPU numbers"

    def left():
        return a.budget_s - (time.perf_counter() - t_start)

    def save():
        out["total_wall_s"] = time.perf_counter() - t_start
        with open(a.out, "w") as f:
            json.dump(out, f, indent=2)

    for n in [int(x) for x in a.sizes.split(",")]:
        if left() <= 0:
            out["skipped"].append(f"batch {n}")
            continue
        out["batch"].append(bench_batch(n, a.chunk, a.T, a.repeats))
        print(json.dumps(out["batch"][-1]), flush=True)
        save()
    for n in [int(x) for x in a.grad_plants.split(",")]:
        if left() <= 0:
            out["skipped"].append(f"grad {n}")
            continue
        out["grad"].append(bench_grad(n, a.grad_T, a.repeats))
        print(json.dumps(out["grad"][-1]), flush=True)
        save()
    if left() > 0:
        out["montecarlo"] = bench_montecarlo(a.mc_samples, a.mc_chunk, a.mc_T)
        print(json.dumps(out["montecarlo"]), flush=True)
    else:
        out["skipped"].append(f"montecarlo {a.mc_samples}")
    save()
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
