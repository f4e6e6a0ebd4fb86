"""Speed of the core simulator against a compiled scalar loop (numba), side by side in one run.

    python -m benchmarks.bench_sim [--controller spc] [--batches 64,1024,8192] [--batch-T 2.0]

Prints JSON: plant-steps per second (RK4 steps × plants / wall time) and compile times for
one 20 s trajectory at the default dt, and for vmapped batches of plants (``save=False``), beside
numba's one-trajectory loop on one core and its ``prange`` batch on all cores. Each batch is run
twice: with every plant leaf batched (``jax``, the first measurement's setting) and as phajax itself
batches plants, only the varied leaves (``jax_varied_leaves``, docs/performance.md). Batches run a
shorter horizon (``--batch-T``) to bound the wall time; steps per second do not depend on it.
Needs the ``bench`` extra (numba).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time

# one XLA host device per core, so that a batch can be sharded over both (set before JAX starts)
from phajax import xla_flags  # noqa: E402

xla_flags.host_devices()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import NamedSharding, PartitionSpec  # noqa: E402

import phajax  # noqa: E402
from phajax.case import paper_case  # noqa: E402
from phajax.simulate import simulate  # noqa: E402


def _best(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def batch_of(case, n, seed=0):
    """n plants (mass and bulk modulus spread ±20 %), one controller: only ``plant`` is batched.

    Returns the batched case and the ``in_axes`` for ``jax.vmap``.
    """
    rng = np.random.default_rng(seed)
    plant = jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), case.plant)
    plant = plant._replace(m=jnp.asarray(8.0 * rng.uniform(0.8, 1.2, n)),
                           beta_e=jnp.asarray(1e9 * rng.uniform(0.8, 1.2, n)))
    batched = dataclasses.replace(case, plant=plant)
    axes = dataclasses.replace(jax.tree.map(lambda _: None, case), plant=jax.tree.map(lambda _: 0, case.plant))
    return batched, axes


def plant_i(batched, i):
    return dataclasses.replace(batched, plant=jax.tree.map(lambda x: x[i], batched.plant))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--controller", default="spc")
    ap.add_argument("--batches", default="64,1024,8192")
    ap.add_argument("--batch-T", type=float, default=2.0)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()

    from benchmarks import numba_loop as nl
    from phajax.testing import scalar_model as sm

    res = {"machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "jax": jax.__version__,
                       "backend": jax.default_backend(), "dtype": str(jnp.result_type(float))},
           "controller": a.controller}
    lc = paper_case(a.controller)
    cfg = lc.config
    steps = cfg.n_samples * cfg.n_sub
    i0, i1 = cfg.window_samples
    kind = sm.KIND[a.controller]

    # --- one trajectory ---------------------------------------------------------------------
    t0 = time.perf_counter()
    jax.block_until_ready(simulate(lc.case, cfg, save=False))
    compile_s = time.perf_counter() - t0
    jt, r = _best(lambda: jax.block_until_ready(simulate(lc.case, cfg, save=False)), a.repeats)
    p = sm.pack(lc.case, a.controller)
    x0 = sm.initial_state(p, kind)
    t0 = time.perf_counter()
    nl.run(x0, p, kind, cfg.dt, cfg.n_sub, cfg.n_samples, i0, i1)
    nb_compile = time.perf_counter() - t0
    nt, nr = _best(lambda: nl.run(x0, p, kind, cfg.dt, cfg.n_sub, cfg.n_samples, i0, i1), a.repeats)
    res["single"] = {
        "T_s": cfg.T, "dt_s": cfg.dt, "steps": steps,
        "jax": {"wall_s": jt, "steps_per_s": steps / jt, "compile_plus_first_run_s": compile_s},
        "numba": {"wall_s": nt, "steps_per_s": steps / nt, "compile_plus_first_run_s": nb_compile},
        "jax_over_numba_time": jt / nt,
        "ise_rel_diff_vs_numba": abs(float(r.metrics.ise) - nr[1]) / abs(nr[1]),
    }

    # --- batches ------------------------------------------------------------------------------
    lcb = paper_case(a.controller, T=a.batch_T)
    cb = lcb.config
    bsteps = cb.n_samples * cb.n_sub
    i0, i1 = cb.window_samples
    res["batches"] = []
    for n in [int(x) for x in a.batches.split(",")]:
        batch, axes = batch_of(lcb.case, n)
        run_b = jax.jit(jax.vmap(lambda c: simulate(c, cb, save=False).metrics, in_axes=(axes,)))
        dev0 = jax.devices()[0]
        batch1 = jax.device_put(batch, dev0)
        t0 = time.perf_counter()
        jax.block_until_ready(run_b(batch1))
        comp = time.perf_counter() - t0
        bt1, m = _best(lambda: jax.block_until_ready(run_b(batch1)), a.repeats)
        # the same jitted function on the batch sharded over every host device (one per core)
        ndev = len(jax.devices())
        mesh = jax.make_mesh((ndev,), ("batch",), axis_types=(jax.sharding.AxisType.Auto,))
        shard = NamedSharding(mesh, PartitionSpec("batch"))
        repl = NamedSharding(mesh, PartitionSpec())
        shardings = jax.tree.map(lambda ax: shard if ax == 0 else repl, axes, is_leaf=lambda x: x is None)
        batch_s = jax.device_put(batch, shardings) if n % ndev == 0 else batch1
        jax.block_until_ready(run_b(batch_s))
        bt, m_s = _best(lambda: jax.block_until_ready(run_b(batch_s)), a.repeats)
        # the same plants as phajax builds batches (phajax.batch, the Monte-Carlo runner, the tuner): only the
        # varied leaves (m, β_e) batched, the rest shared, so what does not depend on the plant (the
        # disturbance's sin(2π f t)) runs once per stage for the whole batch instead of once per plant
        vb = phajax.batch(lcb.case, m=np.asarray(batch.plant.m), beta_e=np.asarray(batch.plant.beta_e))
        run_v = jax.jit(jax.vmap(lambda c: simulate(c, cb, save=False).metrics, in_axes=(vb.in_axes,)))
        shardings_v = jax.tree.map(lambda ax: shard if ax == 0 else repl, vb.in_axes, is_leaf=lambda x: x is None)
        vb_s = jax.device_put(vb.case, shardings_v) if n % ndev == 0 else jax.device_put(vb.case, dev0)
        jax.block_until_ready(run_v(vb_s))
        vt, m_v = _best(lambda: jax.block_until_ready(run_v(vb_s)), a.repeats)
        P = np.stack([sm.pack(plant_i(batch, i), a.controller) for i in range(n)])
        X0 = np.stack([sm.initial_state(P[i], kind) for i in range(n)])
        nl.run_batch(X0[:2], P[:2], kind, cb.dt, cb.n_sub, cb.n_samples, i0, i1)  # compile
        nbt, out = _best(lambda: nl.run_batch(X0, P, kind, cb.dt, cb.n_sub, cb.n_samples, i0, i1), a.repeats)
        res["batches"].append({
            "plants": n, "T_s": cb.T, "steps": bsteps,
            "jax_one_device": {"wall_s": bt1, "plant_steps_per_s": n * bsteps / bt1, "compile_plus_first_run_s": comp},
            "jax": {"wall_s": bt, "plant_steps_per_s": n * bsteps / bt, "devices": ndev if n % ndev == 0 else 1},
            "numba_prange": {"wall_s": nbt, "plant_steps_per_s": n * bsteps / nbt,
                             "threads": int(__import__("numba").get_num_threads())},
            "jax_over_numba_throughput": nbt / bt,
            "ise_max_rel_diff_vs_numba": float(np.max(np.abs(np.asarray(m_s.ise) - out[:, 1]) / np.abs(out[:, 1]))),
            "jax_varied_leaves": {"wall_s": vt, "plant_steps_per_s": n * bsteps / vt,
                                  "over_numba_throughput": nbt / vt,
                                  "ise_max_rel_diff_vs_numba": float(np.max(np.abs(np.asarray(m_v.ise) - out[:, 1])
                                                                            / np.abs(out[:, 1])))},
            # one device runs shape (n,), each of the sharded ones (n/devices,): XLA's code for the two
            # shapes may round differently (phajax.runner fixes the per-device shape instead)
            "sharded_vs_one_device_max_rel_diff": float(np.max(np.abs(np.asarray(m.ise) - np.asarray(m_s.ise))
                                                             / np.abs(np.asarray(m.ise)))),
        })
        print(json.dumps(res["batches"][-1]), flush=True)
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
