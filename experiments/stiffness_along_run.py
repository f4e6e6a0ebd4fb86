"""Is the step's stability bound met along the whole run, not only at the initial state?

The scenario tuner constrains |λ|max·dt ≤ κ, where λ ranges over the eigenvalues of the closed loop's
frozen Jacobian at the initial state (``tuning.scenario.stiffest_mode``). This study integrates the
loop at the case's step and evaluates the same frozen Jacobian at every sample along the run. It
reports, per gains file, the largest |λ|·dt along the run against the largest at the initial state,
over the first ``--n`` plants of the case's [uncertainty] (its own seed, or ``--seed``), or over
the tuner's pool plants ``--pool I [I ...]`` (seed + 1, as ``phajax tune`` draws them). It also
reports the largest real part (the frozen loop's local instability, which the stick-slip friction
creates) and what RK4 does to the growing modes: RK4 multiplies a mode by R(λ·dt) = 1 + z + z²/2 +
z³/6 + z⁴/24 per step, where the loop multiplies it by exp(λ·dt). Where Re λ > 0 and |R| < 1, the
integrator damps a mode that grows.

    python -m experiments.stiffness_along_run GAINS.toml [GAINS.toml ...] [--n 32] [--T 20] [--seed S]
        [--pool I ...] [--out FILE]

A gains file named ``paper`` stands for the case's own gains. The measurement behind
docs/scenario_tuning.md, "From the naive start".
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

import phajax
from phajax import case as case_mod
from phajax import uncertainty as unc
from phajax.io import json_safe, write_json
from phajax.simulate import canonical, init, prepare, rhs, step

CASE = "phajax/cases/paper_sim_uncertain.toml"


def frozen_modes(case, t, xv, unravel, prep):
    """Eigenvalues of the frozen closed-loop Jacobian at (t, x) (x flattened)."""
    f = lambda xx: ravel_pytree(rhs(case, t, unravel(xx), prep=prep)[0])[0]  # noqa: E731
    return jnp.linalg.eigvals(jax.jacfwd(f)(xv))


def rk4_amplification(z):
    """RK4's factor on dx/dt = λx over one step, z = λ·dt."""
    return 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24


def along_run(case, config):
    """Per sample: max |λ| and max Re λ of the frozen Jacobian, from t = 0 to the last sample, and over
    its growing modes (Re λ > 0) the count damped by RK4 (|R(λ·dt)| < 1) and the smallest |R|/|exp(λ·dt)|."""
    case = canonical(case)
    prep = prepare(case)
    x0, unravel = ravel_pytree(init(case))
    dt, n_sub = config.dt, config.n_sub

    def sample(c, _):
        k, xv = c
        lam = frozen_modes(case, k * dt, xv, unravel, prep)
        xv = jax.lax.fori_loop(0, n_sub, lambda j, xx: ravel_pytree(step(case, (k + j) * dt, unravel(xx), dt,
                                                                           prep=prep)[0])[0], xv)
        r = jnp.abs(rk4_amplification(lam * dt))
        grows = lam.real > 0
        damped = jnp.sum(grows & (r < 1.0))
        worst = jnp.min(jnp.where(grows, r / jnp.exp(lam.real * dt), jnp.inf))
        return (k + n_sub, xv), (jnp.max(jnp.abs(lam)), jnp.max(lam.real), damped, worst)

    _, out = jax.lax.scan(sample, (jnp.asarray(0.0), x0), None, length=config.n_samples)
    return out


def _gains(case, name: str):
    """The gains of a gains file, read and validated as ``--gains`` reads them (or the case's own: ``paper``)."""
    if name == "paper":
        return case.gains
    return case_mod.parse(case_mod.with_gains(case_mod.read_case(CASE), case_mod.read_toml(name, "gains file"))).case.gains


def run(gains_files: list, n: int = 32, T: float = 20.0, seed: int | None = None, pool=None) -> dict:
    from tuning.scenario import POOL_OFFSET, plant_values  # noqa: PLC0415

    lc = phajax.load_case(CASE)
    spec = unc.parse(lc.uncertainty, lc.case)
    if seed is not None:
        spec = dataclasses.replace(spec, seed=seed)
    cfg = dataclasses.replace(lc.config, T=T, window=(0.8 * T, T))
    vals = plant_values(spec, POOL_OFFSET, np.asarray(pool)) if pool else unc.draw(spec, np.arange(n), n)
    n = len(next(iter(vals.values())))
    b = unc.apply(lc.case, vals)
    fn = jax.jit(jax.vmap(lambda c: along_run(c, cfg), in_axes=(b.in_axes,)))
    res = {"case": CASE, "n": n, "T": T, "dt": cfg.dt, "seed": spec.seed, "pool": list(pool or []), "sets": {}}
    for name in gains_files:
        lam, re, damped, worst = (np.asarray(a) for a in fn(dataclasses.replace(b.case, gains=_gains(lc.case, name))))
        peak = lam.max(axis=1) * cfg.dt
        res["sets"][name] = {
            "lam_dt_initial": (lam[:, 0] * cfg.dt).tolist(),  # the tuner's constraint (a plain max, not its smooth max)
            "lam_dt_along": peak.tolist(),
            "lam_dt_initial_max": float(lam[:, 0].max() * cfg.dt),
            "lam_dt_along_max": float(peak.max()),
            "along_over_initial_max": float(np.max(peak / (lam[:, 0] * cfg.dt))),
            "time_of_peak_median_s": float(np.median(lam.argmax(axis=1)) * cfg.sample_dt),
            "max_real_part_per_s": float(re.max()),
            "growing_modes_damped_by_rk4": damped.sum(axis=1).tolist(),  # per plant, (sample, mode) pairs
            "growing_modes_damped_by_rk4_total": int(damped.sum()),
            "min_rk4_over_exact_growth": float(worst.min()),
        }
    return res


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("gains", nargs="+", help="gains files (what `phajax tune` writes), or 'paper'")
    ap.add_argument("--n", type=int, default=32)
    ap.add_argument("--T", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=None, help="the [uncertainty] seed (default: the case's)")
    ap.add_argument("--pool", type=int, nargs="+", default=None, help="indices of the tuner's pool plants (seed + 1)")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args(argv)
    res = run(a.gains, a.n, a.T, a.seed, a.pool)
    brief = {k: {m: v for m, v in s.items() if not isinstance(v, list)} for k, s in res["sets"].items()}
    print(json.dumps(json_safe(brief), indent=1))
    if a.out is not None:
        write_json(a.out, res)  # atomic; a non-finite number becomes null
    return res


if __name__ == "__main__":
    main()
