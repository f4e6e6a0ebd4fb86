"""Where the time goes: a profile per fused XLA kernel of one compiled phajax program.

    python -m benchmarks.profile_kernels --what batch --n 2048 --T 0.5   # a vmapped batch (one device)
    python -m benchmarks.profile_kernels --what single --T 2             # one trajectory
    python -m benchmarks.profile_kernels --what jacobian --n 16 --T 0.5  # the scenario tuner's value+Jacobian pass

Issue 15, item 1 asks, where 6× numba's ``prange`` is out of reach, for "a profile per fused kernel
and the ceiling it implies". This runs the program once to compile it, times ``--repeats`` runs,
then runs it once more under ``jax.profiler.trace`` and reads the trace back with
``jax.profiler.ProfileData``: XLA:CPU's thunk runtime records every kernel it launches (fusions,
copies, the while loops' own bookkeeping) on the threads that ran it. The kernels are summed by
name and joined with the optimised HLO (``compiled.as_text()``) for their kind, output shape and the
JAX operation they came from (``op_name``), so each row says what the kernel computes.

Reported per kernel: its share of all kernel time, its count and mean duration per launch, and the
time per plant and per RK4 step. The trace's own cost is in it (each launch is recorded), so the
traced run is slower than the timed ones (``traced_over_timed`` says by how much); shares are what
this reports, not absolute speeds. Prints one JSON object; ``--out`` also writes it.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import glob
import json
import os
import re
import tempfile
import time

import jax
import numpy as np

import phajax
from phajax.case import case_file, paper_case
from phajax.simulate import simulate

_FUSION = re.compile(r"^\s*(?:ROOT )?%(\S+) = (\S+) (fusion|copy|while|custom-call|sort|reduce|dot)\((.*)$")
_KIND = re.compile(r"kind=(\w+)")
_OP = re.compile(r'op_name="([^"]*)"')


def hlo_kernels(text: str) -> dict:
    """name -> {"op": HLO op, "kind": fusion kind, "shape": output shape, "op_name": the JAX op} for the
    instructions of an optimised HLO module that run as kernels of their own."""
    out = {}
    for line in text.splitlines():
        m = _FUSION.match(line)
        if not m:
            continue
        name, shape, op, rest = m.groups()
        kind, src = _KIND.search(rest), _OP.search(rest)
        out[name] = {"op": op, "kind": kind.group(1) if kind else "", "shape": shape,
                     "op_name": (src.group(1) if src else "").split("/", 1)[-1]}
    return out


def kernel_times(trace_dir: str) -> tuple[collections.Counter, collections.Counter, int, float]:
    """From the newest trace under ``trace_dir``: summed duration (ns) and launch count per kernel name, the
    thunk executor's own bookkeeping after each launch (its ``end: …`` events, ns in all), and the span (s)
    from the first kernel's start to the last one's end. Kernels are the events on XLA's threads (the
    client's and the compute pool's ``tf_XLAEigen…``) other than the executor's own and the while loops'
    (which contain their bodies' kernels)."""
    files = sorted(glob.glob(os.path.join(trace_dir, "**", "*.xplane.pb"), recursive=True), key=os.path.getmtime)
    if not files:
        raise RuntimeError(f"no trace was written under {trace_dir}")
    pd = jax.profiler.ProfileData.from_file(files[-1])
    dur, cnt, book = collections.Counter(), collections.Counter(), 0
    t0, t1 = float("inf"), 0.0
    for plane in pd.planes:
        for line in plane.lines:
            if not line.name.startswith(("tf_XLAEigen", "tf_XLAPjRtCpuClient")):
                continue
            for ev in line.events:
                if ev.name.startswith("end: "):
                    book += ev.duration_ns
                    continue
                if ev.name.startswith(("ThunkExecutor", "while")):
                    continue
                dur[ev.name] += ev.duration_ns
                cnt[ev.name] += 1
                t0, t1 = min(t0, ev.start_ns), max(t1, ev.start_ns + ev.duration_ns)
    return dur, cnt, book, (t1 - t0) / 1e9 if cnt else 0.0


def program(what: str, n: int, T: float):
    """(run: () -> result, compiled text, plants, RK4 steps per plant) for the program named ``what``."""
    if what == "single":
        lc = paper_case("spc", T=T)
        fn = jax.jit(lambda c: simulate(c, lc.config, save=False).metrics)
        args, plants = (lc.case,), 1
        steps = lc.config.n_samples * lc.config.n_sub
    elif what == "batch":
        lc = paper_case("spc", T=T)
        rng = np.random.default_rng(0)
        b = phajax.batch(lc.case, m=8.0 * rng.uniform(0.8, 1.2, n), beta_e=1e9 * rng.uniform(0.8, 1.2, n))
        fn = jax.jit(jax.vmap(lambda c: simulate(c, lc.config, save=False).metrics, in_axes=(b.in_axes,)))
        args, plants = (b.case,), n
        steps = lc.config.n_samples * lc.config.n_sub
    elif what == "jacobian":
        from phajax import uncertainty as unc
        from tuning import scenario as sc
        from tuning.parameterisation import Parameterisation

        lc = phajax.load_case(str(case_file("paper_sim_uncertain")))
        cfg = dataclasses.replace(lc.config, T=T, window=(0.8 * T, T))
        param = Parameterisation("spc")
        ev = sc.Evaluator(lc.case, param, cfg, sc.Settings(), pad=1, devices=jax.local_devices()[:1])
        theta = np.asarray(param.from_gains(lc.case.gains, ev.kb, ev.e1_0))
        vals, plants = ev._padded(sc.plant_values(unc.parse(lc.uncertainty, lc.case), 0, np.arange(n)))
        c, ax, keys = ev._batch(vals)
        lam, dlam = ev._lam("lam", theta, vals), ev._lam("lam_jac", theta, vals)
        fn = ev._fn("jac", ax)
        args = (jax.numpy.asarray(theta), c, keys, lam, dlam, np.eye(theta.size))
        steps = cfg.n_samples * cfg.n_sub
    else:
        raise ValueError(f"--what = {what!r}: one of single, batch, jacobian")
    text = fn.lower(*args).compile().as_text()
    return (lambda: jax.block_until_ready(fn(*args))), text, plants, steps


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--what", default="batch", choices=("batch", "single", "jacobian"))
    ap.add_argument("--n", type=int, default=2048, help="plants (batch, jacobian)")
    ap.add_argument("--T", type=float, default=0.5, help="simulated seconds")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--top", type=int, default=25, help="kernels listed (the rest are summed)")
    ap.add_argument("--out", default=None, help="also write the JSON here")
    a = ap.parse_args(argv)
    if a.n < 1 or a.T <= 0 or a.repeats < 1:
        ap.error(f"--n = {a.n}, --T = {a.T}, --repeats = {a.repeats}: each must be positive")
    run, text, plants, steps = program(a.what, a.n, a.T)
    run()
    wall = float("inf")
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        run()
        wall = min(wall, time.perf_counter() - t0)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        with jax.profiler.trace(d):
            run()
        traced = time.perf_counter() - t0
        dur, cnt, book, span = kernel_times(d)
    info = hlo_kernels(text)
    total = sum(dur.values())
    rows = []
    for name, ns in dur.most_common():
        h = info.get(name, {})
        rows.append({"kernel": name, "share": ns / total, "launches": cnt[name], "mean_us": ns / cnt[name] / 1e3,
                     "ns_per_plant_step": ns / (plants * steps), "op": h.get("op", ""), "kind": h.get("kind", ""),
                     "shape": h.get("shape", ""), "op_name": h.get("op_name", "")})
    by_op = collections.Counter()
    for r in rows:
        by_op[r["op_name"] or r["kernel"]] += r["share"]
    out = {"benchmark": "profile_kernels", "what": a.what, "plants": plants, "T": a.T, "rk4_steps": steps,
           "devices": 1,  # every program here runs on the first device
           "wall_s": wall, "ns_per_plant_step": wall * 1e9 / (plants * steps), "traced_wall_s": traced,
           "traced_over_timed": traced / wall, "kernel_busy_s": total / 1e9, "kernel_span_s": span,
           "executor_bookkeeping_s": book / 1e9,
           "kernels_launched": sum(cnt.values()), "kernels_per_step": sum(cnt.values()) / steps,
           "distinct_kernels": len(rows), "top": rows[:a.top],
           "rest_share": sum(r["share"] for r in rows[a.top:]),
           "by_op_name": [{"op_name": k, "share": v} for k, v in by_op.most_common(a.top)],
           "loadavg": list(os.getloadavg()), "cpus": os.cpu_count(), "jax": jax.__version__}
    s = json.dumps(out, indent=2)
    print(s)
    if a.out:
        from phajax.io import write_json

        write_json(a.out, out)
    return out


if __name__ == "__main__":
    main()
