"""Cost of one calibration iteration against one simulation of the same runs (issue 13).

    python -m benchmarks.bench_calibrate [--T 2] [--runs 2] [--keys friction.4,friction.6,rig.motor_tau]
                                         [--open-loop] [--repeats 5]
    python -m benchmarks.bench_calibrate --table [--T 20] [--keys ...]   # calibrate --table on Table 1

Timed in turn, round by round, best of ``--repeats``. The runs are rig Case 1 of ``--T``, ``--T`` + 0.1, … seconds (the data's values do not change the
cost, so the runs are flat ones; two closed-loop runs of the same length would be the same
simulation, which XLA computes once). Each jit-compiled and timed after compilation:

* ``simulation``: the residual r(θ), i.e. one simulation of every run (the fit's simulation);
* ``exact_jacobian``: r and its Jacobian by ``jax.jacfwd`` (p tangents, tuning/lsq.py);
* ``secant_jacobian``: the fallback, 2·p residuals vmapped.

One trust-region iteration of ``scipy.optimize.least_squares`` (trf) evaluates r at the trial point
and, when the step is accepted, the Jacobian there: ``iteration = simulation + exact_jacobian``,
reported as a ratio to ``simulation``. With ``--table`` the fit is ``calibrate --table`` on the
paper's Table 1 (tuning/table_fit.py): one "simulation" is rig Case 1 of ``--T`` for each of the
table's three laws, and the table's own default Jacobian is the secant (step 0.05). Prints JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from phajax.case import case_file
from phajax.runs import write_run
from tuning import calibrate as cal


def _interleaved(fns: dict, repeats: int) -> dict:
    """Best of ``repeats`` for each function, the three timed in turn in every round (so that a change
    of the machine's load during the run hits all of them alike), after compiling each."""
    for fn in fns.values():
        jax.block_until_ready(fn())
    best = {k: float("inf") for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            best[k] = min(best[k], time.perf_counter() - t0)
    return best


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--T", type=float, default=2.0, help="length of each run [s]")
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--keys", default="friction.4,friction.6,rig.motor_tau")
    ap.add_argument("--open-loop", action="store_true")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--table", action="store_true", help="calibrate --table on phajax/cases/paper_table1.toml")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        case = d / "case.toml"
        case.write_text(f'include = "{case_file("rig_case1")}"\n[sim]\nT = {a.T}\nwindow = [0.0, {a.T}]\n')
        runs = []
        for i in range(a.runs):  # lengths T, T + 0.1 s, …: runs of one length would be one simulation to XLA (CSE)
            n = int(round((a.T + 0.1 * i) / 1e-3)) + 1
            runs.append(str(write_run(d / f"r{i}.csv", np.arange(n) * 1e-3, np.zeros(n), np.zeros(n),
                                      p1=np.full(n, 1e6), p2=np.full(n, 1e6))))
        if a.table:
            from tuning import table_fit

            prob = table_fit.problem(str(case), case_file("paper_table1"), a.keys)
        else:
            prob = cal.problem(str(case), runs, a.keys, open_loop=a.open_loop)
        params = prob.params()
        x0 = jnp.asarray([q.to_x(q.start) for q in params])
        from tuning.lsq import _to_values

        to_v = _to_values(params)
        rx = lambda x: prob.residual(to_v(x))  # noqa: E731
        p = len(params)
        r_fn = jax.jit(rx)
        j_fn = jax.jit(lambda x: (rx(x), jax.jacfwd(rx)(x)))
        s_fn = jax.jit(jax.vmap(rx))
        h = 0.05 if a.table else 1e-2
        X = jnp.concatenate([x0 + h * jnp.eye(p), x0 - h * jnp.eye(p)])
        fns = {"sim": lambda: r_fn(x0), "jac": lambda: j_fn(x0), "sec": lambda: s_fn(X)}
        best = _interleaved(fns, a.repeats)
        t_sim, t_jac, t_sec = best["sim"], best["jac"], best["sec"]
    out = {
        "what": "one calibration iteration (residual + exact Jacobian) against one simulation of the same runs",
        "mode": "table (three laws)" if a.table else "open loop" if a.open_loop else "closed loop", "runs": a.runs, "T_s": a.T, "keys": a.keys.split(","),
        "simulation_s": t_sim, "exact_jacobian_s": t_jac, "secant_jacobian_s": t_sec,
        "iteration_over_simulation": (t_sim + t_jac) / t_sim,
        "exact_jacobian_over_simulation": t_jac / t_sim,
        "secant_iteration_over_simulation": (t_sim + t_sec) / t_sim,
        "repeats": a.repeats, "device": str(jax.devices()[0]), "machine": platform.machine(),
    }
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
