"""Side-by-side A/B timing of source trees and XLA flags, alternated in one run.

    python -m benchmarks.bench_ab --variant base=/tmp/base: --variant new=.:--xla_cpu_prefer_vector_width=512 \
        --task batch --n 8192 --rounds 3 [--numba] [--out ab.json]

Each variant is ``name=TREE:XLA_FLAGS`` (a ``chunk=N`` token sets that variant's Monte-Carlo chunk; TREE a source tree of phajax put first on PYTHONPATH,
XLA_FLAGS added to the two host devices' flag; ``PHAJAX_XLA_DEFAULTS=0`` is set so phajax adds
none of its own unless the variant says ``+defaults``). Every round runs each variant once in a
fresh process (XLA reads its flags once per process), in turn, so that the machine's load falls on
all of them alike; the JSON gives each variant's best and median time, its ratio to the first
variant and to numba's ``prange`` (``--numba``, run in the same rounds), the largest relative
ISE / MAX difference of its batch against the first variant's, and the load average.

Tasks (one worker process each): ``batch`` — N plants × ``--T`` s, m and β_e spread ±20 %
(the leaves :func:`phajax.batch` varies), sharded over the host devices as
:class:`phajax.runner.Runner` does (one single-device program per device); ``single`` — one
20 s trajectory; ``mc`` — the robustness study's Monte-Carlo case through the Runner.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent.parent
# the worker runs as a script, not with -m from HERE: -m would put HERE first on sys.path, and HERE's
# phajax would then shadow the variant's tree (it did, until this was found: every tree A/B before ran HERE's code)
WORKER = str(Path(__file__).resolve())


def _load():
    with open("/proc/loadavg") as f:
        return [float(x) for x in f.read().split()[:3]]


def worker(a):
    import jax
    import numpy as np

    import phajax
    from phajax.case import paper_case
    from phajax.simulate import simulate

    out = {"phajax": phajax.__file__, "xla_flags": os.environ.get("XLA_FLAGS", ""), "devices": jax.device_count()}
    if a.task == "single":
        lc = paper_case(a.controller)
        run = lambda: jax.block_until_ready(simulate(lc.case, lc.config, save=False).metrics)  # noqa: E731
        steps = lc.config.n_samples * lc.config.n_sub
        n = 1
    elif a.task == "batch":
        lc = paper_case(a.controller, T=a.T)
        n = a.n
        rng = np.random.default_rng(0)
        b = phajax.batch(lc.case, m=8.0 * rng.uniform(0.8, 1.2, n), beta_e=1e9 * rng.uniform(0.8, 1.2, n))
        cfg = lc.config
        steps = cfg.n_samples * cfg.n_sub
        fn = jax.jit(jax.vmap(lambda c: simulate(c, cfg, save=False).metrics, in_axes=(b.in_axes,)))
        devs = jax.local_devices()
        per = n // len(devs)
        shards = []
        for d, dev in enumerate(devs):
            part = jax.tree.map(lambda leaf, ax: leaf if ax is None else leaf[d * per:(d + 1) * per],
                                b.case, b.in_axes, is_leaf=lambda x: x is None)
            shards.append(jax.device_put(part, dev))

        def run():
            ms = [fn(s) for s in shards]
            return jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *ms)
    elif a.task == "mc":
        from phajax import runner as mc
        from phajax import uncertainty as unc
        from phajax.case import case_file, parse, read_case

        lc = parse({**read_case(case_file("paper_sim_uncertain")), "sim": {"T": a.T}})
        spec = unc.parse(lc.uncertainty, lc.case)
        n = a.n
        r = mc.Runner(lc, spec, n, a.chunk, tuple(jax.local_devices()))
        steps = lc.config.n_samples * lc.config.n_sub
        run = lambda: mc.run(r)  # noqa: E731
        mc.run(r, chunk_ids=[0])
    t0 = time.perf_counter()
    m = run()
    out["compile_plus_first_s"] = time.perf_counter() - t0
    times = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        m = run()
        times.append(time.perf_counter() - t0)
    out["times_s"] = times
    out["plant_steps"] = n * steps
    if a.task == "mc":
        ise, mx = np.asarray(m["ise_mm2s"]), np.asarray(m["max_mm"])
    else:
        ise, mx = np.atleast_1d(np.asarray(m.ise)), np.atleast_1d(np.asarray(m.max_abs_e1))
    np.savez(a.save, ise=ise, max=mx)
    print("RESULT " + json.dumps(out), flush=True)


def numba_worker(a):
    import numpy as np

    from benchmarks import numba_loop as nl
    from phajax.case import paper_case
    from phajax.testing import scalar_model as sm

    lc = paper_case(a.controller, T=a.T)
    cfg = lc.config
    i0, i1 = cfg.window_samples
    kind = sm.KIND[a.controller]
    rng = np.random.default_rng(0)
    m_, be = 8.0 * rng.uniform(0.8, 1.2, a.n), 1e9 * rng.uniform(0.8, 1.2, a.n)
    P = np.stack([sm.pack(lc.case, a.controller)] * a.n)
    P[:, 0], P[:, 6] = m_, be
    X0 = np.stack([sm.initial_state(P[i], kind) for i in range(a.n)])
    nl.run_batch(X0[:2], P[:2], kind, cfg.dt, cfg.n_sub, cfg.n_samples, i0, i1)
    times = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        o = nl.run_batch(X0, P, kind, cfg.dt, cfg.n_sub, cfg.n_samples, i0, i1)
        times.append(time.perf_counter() - t0)
    np.savez(a.save, ise=o[:, 1], max=o[:, 0])
    print("RESULT " + json.dumps({"times_s": times, "plant_steps": a.n * cfg.n_samples * cfg.n_sub}), flush=True)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--variant", action="append", default=[], help="name=TREE:XLA_FLAGS (repeatable)")
    ap.add_argument("--task", default="batch", choices=("batch", "single", "mc"))
    ap.add_argument("--controller", default="spc")
    ap.add_argument("--n", type=int, default=8192)
    ap.add_argument("--T", type=float, default=2.0)
    ap.add_argument("--chunk", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--devices", type=int, default=os.cpu_count())
    ap.add_argument("--numba", action="store_true")
    ap.add_argument("--out", default=None)
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--save", default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker == "jax":
        return worker(a)
    if a.worker == "numba":
        return numba_worker(a)

    import numpy as np

    variants = []
    for v in a.variant:
        name, rest = v.split("=", 1)
        tree, _, flags = rest.partition(":")
        variants.append((name, str(Path(tree).resolve()), flags))
    if a.numba:
        variants.append(("numba", str(HERE), None))
    tmp = Path(tempfile.mkdtemp(prefix="bench_ab_"))
    common = ["--task", a.task, "--controller", a.controller, "--n", str(a.n), "--T", str(a.T),
              "--chunk", str(a.chunk), "--repeats", str(a.repeats)]
    res = {"argv": sys.argv[1:], "load_before": _load(), "rounds": []}
    runs = {name: [] for name, _, _ in variants}
    for r in range(a.rounds):
        for name, tree, flags in variants:
            env = dict(os.environ)
            env["PYTHONPATH"] = tree + (":" + str(HERE) if tree != str(HERE) else "")
            save = tmp / f"{name}_{r}.npz"
            if flags is None:
                cmd = [sys.executable, WORKER, "--worker", "numba", "--save", str(save)] + common
            else:
                toks = flags.split()
                defaults = "+defaults" in toks
                chunk = [t.split("=", 1)[1] for t in toks if t.startswith("chunk=")]
                flags = " ".join(t for t in toks if t != "+defaults" and not t.startswith("chunk="))
                env["PHAJAX_XLA_DEFAULTS"] = "1" if defaults else "0"
                env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={a.devices} {flags}".strip()
                cmd = [sys.executable, WORKER, "--worker", "jax", "--save", str(save)] + common
                if chunk:
                    cmd += ["--chunk", chunk[0]]
            p = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=str(HERE))
            line = [x for x in p.stdout.splitlines() if x.startswith("RESULT ")]
            if not line:
                raise SystemExit(f"{name} failed:\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}")
            o = json.loads(line[0][7:])
            if flags is not None and not Path(o["phajax"]).resolve().is_relative_to(tree):
                raise SystemExit(f"{name}: the worker imported {o['phajax']}, not the variant's tree {tree}")
            o.update(variant=name, round=r, load=_load())
            runs[name].append((o, save))
            res["rounds"].append(o)
            print(json.dumps({k: o[k] for k in ("variant", "round", "times_s", "load")}), flush=True)
    first = variants[0][0]
    ref = np.load(runs[first][0][1])
    summary = {}
    for name, _, _ in variants:
        ts = [t for o, _ in runs[name] for t in o["times_s"]]
        steps = runs[name][0][0]["plant_steps"]
        d = np.load(runs[name][0][1])
        summary[name] = {"best_s": min(ts), "median_s": float(np.median(ts)), "plant_steps_per_s_best": steps / min(ts),
                         "ise_max_rel_diff_vs_" + first: float(np.max(np.abs(d["ise"] - ref["ise"]) / np.abs(ref["ise"]))),
                         "max_max_rel_diff_vs_" + first: float(np.max(np.abs(d["max"] - ref["max"]) / np.abs(ref["max"])))}
    for name in summary:
        summary[name]["speedup_vs_" + first + "_best"] = summary[first]["best_s"] / summary[name]["best_s"]
        summary[name]["speedup_vs_" + first + "_median"] = summary[first]["median_s"] / summary[name]["median_s"]
        if "numba" in summary:
            summary[name]["throughput_over_numba_best"] = summary["numba"]["best_s"] / summary[name]["best_s"]
            summary[name]["throughput_over_numba_median"] = summary["numba"]["median_s"] / summary[name]["median_s"]
    res["summary"] = summary
    res["load_after"] = _load()
    print(json.dumps(summary, indent=2))
    if a.out:
        Path(a.out).write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
