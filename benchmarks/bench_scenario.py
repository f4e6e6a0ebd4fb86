"""The scenario tuner's gradient cost: one value+Jacobian pass against one cost-only pass on the same batch.

    python -m benchmarks.bench_scenario [--T 20] [--sizes 1,8,64,256] [--repeats 3] [--layouts]

Issue 12's target: value + Jacobian (6 gains, forward mode, every per-plant residual and constraint)
≤ 7× one cost evaluation, for 1 to 256 plants. Both passes are the tuner's own compiled functions
(tuning.scenario.Evaluator), compiled before timing; the two are alternated, and the minimum of
``--repeats`` is kept. Beside them, a cost-only pass on 7n plants (``value_7n_s``): as many lanes as
the Jacobian pass carries (the primal and 6 tangents per plant), so ``jacobian / value_7n`` is what a
tangent lane costs against a primal lane. Prints one JSON object (with the load average, since the
machine may be shared).

``--layouts`` also times three other ways of writing the same Jacobian on each batch: the tangent axis
first (``out_axes=0``), the primal broadcast to every tangent (one shape for primal and tangents), and
``jax.linearize`` with its linear map vmapped over the basis. Each row says whether its Jacobian is
bit-identical to the tuner's (docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import os
import time

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

import phajax
from phajax import uncertainty as unc
from phajax.case import case_file
from tuning import scenario as sc
from tuning.parameterisation import Parameterisation


def _variants(ev):
    """The alternative value+Jacobian programs: (theta, case, keys, lam, dlam, basis) -> (jac, aux), jac (n, ..., d)."""
    def lead(th, c, k, lam, dlam, basis):
        g = lambda x: ev._one(x, c, k, lam + jnp.dot(dlam, x - th))  # noqa: E731
        _, jac, aux = jax.vmap(lambda t: jax.jvp(g, (th,), (t,), has_aux=True), out_axes=(None, 0, None))(basis)
        return jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), jac), aux

    def broadcast(th, c, k, lam, dlam, basis):
        g = lambda x: ev._one(x, c, k, lam + jnp.dot(dlam, x - th))  # noqa: E731
        xs = jnp.broadcast_to(th, basis.shape)
        _, jac, aux = jax.vmap(lambda x, t: jax.jvp(g, (x,), (t,), has_aux=True), out_axes=(0, -1, 0))(xs, basis)
        return jac, jax.tree.map(lambda a: a[0], aux)

    def linearize(th, c, k, lam, dlam, basis):
        g = lambda x: ev._one(x, c, k, lam + jnp.dot(dlam, x - th))  # noqa: E731
        _, lin, aux = jax.linearize(g, th, has_aux=True)
        return jax.tree.map(lambda a: jnp.moveaxis(a, 0, -1), jax.vmap(lin)(basis)), aux

    return {"tangent_axis_first": lead, "primal_broadcast": broadcast, "linearize": linearize}


def layouts(ev, theta, plants, repeats: int) -> dict:
    """Wall time of each alternative Jacobian over the tuner's cost pass on the same batch, and bit identity."""
    vals, n = ev._padded(plants)
    c, ax, keys = ev._batch(vals)
    lam, dlam = ev._lam("lam", theta, vals), ev._lam("lam_jac", theta, vals)
    basis = np.eye(np.size(theta))
    th = jnp.asarray(theta, dtype=float)
    fv, fj = ev._fn("val", ax), ev._fn("jac", ax)
    fns = {"today": fj, **{k: jax.jit(jax.vmap(f, in_axes=(None, ax, 0, 0, 0, None))) for k, f in _variants(ev).items()}}

    def best(f, *args):
        jax.block_until_ready(f(*args))
        t = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter(); r = jax.block_until_ready(f(*args)); t = min(t, time.perf_counter() - t0)  # noqa: E702
        return t, r

    tv, _ = best(fv, th, c, keys, lam)
    out, ref = {}, None
    for name, f in fns.items():
        t, (jac, _) = best(f, th, c, keys, lam, dlam, basis)
        jac = {k: np.asarray(v) for k, v in jac.items()}
        ref = jac if ref is None else ref
        out[name] = {"s": t, "over_value": t / tv,
                     "identical_to_today": all(np.array_equal(jac[k], ref[k]) for k in ref)}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--T", type=float, default=20.0, help="horizon [s] (window: the last fifth)")
    ap.add_argument("--sizes", default="1,8,64,256")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--layouts", action="store_true", help="also time the other ways of writing the Jacobian")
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
        if a.layouts:
            rows[-1]["layouts"] = layouts(ev, theta, plants, a.repeats)
        print(json.dumps(rows[-1]), flush=True)
    out = {"benchmark": "scenario_jacobian", "T": a.T, "dt": cfg.dt, "gains": len(theta),
           "constraints": list(ev.constraint_names), "rows": rows, "target_ratio": 7.0,
           "loadavg": list(os.getloadavg()), "cpus": os.cpu_count()}
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
