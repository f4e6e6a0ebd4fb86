"""Is the step's stability bound met along the whole run, not only at the initial state?

The scenario tuner constrains |λ|max·dt ≤ κ, where λ ranges over the eigenvalues of the closed loop's
frozen Jacobian at the initial state (``tuning.scenario.stiffest_mode``). This study integrates the
loop at the case's step and evaluates the same frozen Jacobian at every sample along the run. It
reports, per gains file, the largest |λ|·dt along the run against the largest at the initial state,
over the first ``--n`` plants of the case's [uncertainty] (its own seed). It also reports the
largest real part (the frozen loop's local instability, which the stick-slip friction creates).

    python -m experiments.stiffness_along_run GAINS.toml [GAINS.toml ...] [--n 32] [--T 20] [--out FILE]

A gains file named ``paper`` stands for the case's own gains. The measurement behind
docs/scenario_tuning.md, "From the naive start".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import phajax
from phajax import uncertainty as unc
from phajax.simulate import canonical, init, prepare, rhs, step

CASE = "phajax/cases/paper_sim_uncertain.toml"


def frozen_modes(case, t, xv, unravel, prep):
    """Eigenvalues of the frozen closed-loop Jacobian at (t, x) (x flattened)."""
    f = lambda xx: ravel_pytree(rhs(case, t, unravel(xx), prep=prep)[0])[0]  # noqa: E731
    return jnp.linalg.eigvals(jax.jacfwd(f)(xv))


def along_run(case, config):
    """Per sample: max |λ| and max Re λ of the frozen Jacobian, from t = 0 to the last sample."""
    case = canonical(case)
    prep = prepare(case)
    x0, unravel = ravel_pytree(init(case))
    dt, n_sub = config.dt, config.n_sub

    def sample(c, _):
        k, xv = c
        lam = frozen_modes(case, k * dt, xv, unravel, prep)
        xv = jax.lax.fori_loop(0, n_sub, lambda j, xx: ravel_pytree(step(case, (k + j) * dt, unravel(xx), dt,
                                                                           prep=prep)[0])[0], xv)
        return (k + n_sub, xv), (jnp.max(jnp.abs(lam)), jnp.max(lam.real))

    _, out = jax.lax.scan(sample, (jnp.asarray(0.0), x0), None, length=config.n_samples)
    return out


def _gains(case, name: str):
    if name == "paper":
        return case.gains
    raw = tomllib.loads(Path(name).read_text())["controller"]
    return type(case.gains)(**{k: float(raw[k]) for k in case.gains._fields})


def run(gains_files: list, n: int = 32, T: float = 20.0) -> dict:
    lc = phajax.load_case(CASE)
    spec = unc.parse(lc.uncertainty, lc.case)
    cfg = dataclasses.replace(lc.config, T=T, window=(0.8 * T, T))
    b = unc.apply(lc.case, unc.draw(spec, np.arange(n), n))
    fn = jax.jit(jax.vmap(lambda c: along_run(c, cfg), in_axes=(b.in_axes,)))
    res = {"case": CASE, "n": n, "T": T, "dt": cfg.dt, "sets": {}}
    for name in gains_files:
        lam, re = (np.asarray(a) for a in fn(dataclasses.replace(b.case, gains=_gains(lc.case, name))))
        peak = lam.max(axis=1) * cfg.dt
        res["sets"][name] = {
            "lam_dt_initial": (lam[:, 0] * cfg.dt).tolist(),  # the tuner's constraint (a plain max, not its smooth max)
            "lam_dt_along": peak.tolist(),
            "lam_dt_initial_max": float(lam[:, 0].max() * cfg.dt),
            "lam_dt_along_max": float(peak.max()),
            "along_over_initial_max": float(np.max(peak / (lam[:, 0] * cfg.dt))),
            "time_of_peak_median_s": float(np.median(lam.argmax(axis=1)) * cfg.sample_dt),
            "max_real_part_per_s": float(re.max()),
        }
    return res


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("gains", nargs="+", help="gains files (what `phajax tune` writes), or 'paper'")
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--T", type=float, default=20.0)
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    res = run(a.gains, a.n, a.T)
    brief = {k: {m: v for m, v in s.items() if not isinstance(v, list)} for k, s in res["sets"].items()}
    print(json.dumps(brief, indent=1))
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
