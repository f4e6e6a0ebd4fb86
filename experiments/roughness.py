"""Does the tangent describe the function? Forward-mode Jacobian against central differences, per plant.

For each gains file, on the first ``--n`` plants of the tuner's pool (the robustness uncertainty,
``[uncertainty]`` seed + 1, i.i.d.) and on the nominal plant, the scenario tuner's own evaluator gives
per plant the exact tangent of ln ISE in the tuner's coordinates θ (``Evaluator.jacobian``, what
SLSQP is handed) and central differences of half-width ``--eps`` in each θ direction (one vmapped
call of 2d + 1 gain vectors). Where the loop is smooth at that scale the two agree to the
differences' truncation error (about 1e-8 here); where a 1e-12 change of the plant already moves the
ISE by 1e-5 (docs/scenario_tuning.md, "Where the tangent does not describe the function"), the tangent
is exact but describes a neighbourhood far smaller than any optimiser step. Beside it, each plant's
ln ISE at a quarter of the step: is the roughness what makes the step check fail?

    python -m experiments.roughness GAINS.toml|paper [GAINS.toml …] [--n 64] [--eps 1e-3] [--T 20] [--dt DT] [--out FILE]

(``paper``: the case's own gains, the paper's.)

Per plant: ``mismatch`` = ‖FD − J‖ / (‖J‖ + 1) (ln ISE per unit θ), ``step_change`` = |Δ ln ISE| at dt/4.
Summary per gains file: the share of plants with mismatch > 0.1 ("rough"), the nominal plant's
numbers, and how well the mismatch ranks the plants whose ISE moves more than 1 % at dt/4 (AUC).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import tomllib
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import phajax
from phajax import uncertainty as unc
from experiments.cliff_indicator import roc
from tuning import scenario as sc
from tuning.parameterisation import Parameterisation

CASE = "phajax/cases/paper_sim_uncertain.toml"
ROUGH = 0.1  # mismatch above which a plant counts as rough (ln ISE per unit θ; smooth plants: ~1e-8)
STEP_MOVED = 0.01  # |Δ ln ISE| at a quarter step above which a plant's ISE has not converged


def auc(score: np.ndarray, label: np.ndarray) -> float | None:
    """Probability that a random positive outranks a random negative (ties count one half), by the
    cliff-indicator study's ROC; None if one class is empty."""
    a = roc(score, label)[2]
    return None if math.isnan(a) else a


def per_plant(ev, ev_fine, theta, plants: dict, eps: float) -> dict:
    """Tangent, central differences and the quarter-step change of ln ISE for each plant of ``plants``."""
    vals, jac = ev.jacobian(theta, plants)
    d = theta.size
    thetas = np.vstack([theta, theta + eps * np.eye(d), theta - eps * np.eye(d)])
    many = ev.values_many(thetas, plants)["logise"]  # (2d + 1, n)
    fd = ((many[1:d + 1] - many[d + 1:]) / (2 * eps)).T  # (n, d)
    tangent = jac["logise"]
    mismatch = np.linalg.norm(fd - tangent, axis=1) / (np.linalg.norm(tangent, axis=1) + 1.0)
    fine = ev_fine.values(theta, plants)["logise"]
    finite = vals["finite"] & np.all(np.isfinite(many), axis=0) & np.isfinite(fine)
    return {"mismatch": np.where(finite, mismatch, np.nan), "step_change": np.where(finite, np.abs(fine - vals["logise"]), np.nan),
            "tangent_norm": np.linalg.norm(tangent, axis=1), "fd_norm": np.linalg.norm(fd, axis=1),
            "ise_mm2s": np.exp(vals["logise"]), "finite": finite}


def run(gains_files, n: int = 64, eps: float = 1e-3, T: float = 20.0, dt: float | None = None) -> dict:
    lc = phajax.load_case(CASE)
    spec = unc.parse(lc.uncertainty, lc.case)
    param = Parameterisation(lc.controller)
    cfg = dataclasses.replace(lc.config, T=T, window=(0.8 * T, T), dt=dt or lc.config.dt)
    s = dataclasses.replace(sc.Settings(), stiffness=0.0)
    ev = sc.evaluator(lc.case, param, cfg, s)
    ev_fine = sc.evaluator(lc.case, param, dataclasses.replace(cfg, dt=cfg.dt / 4), s)
    plants = sc.plant_values(spec, sc.POOL_OFFSET, np.arange(n))
    nominal = {k: np.array([unc.nominal_value(lc.case, k)]) for k in plants}  # the case's own plant
    out, scores, labels = [], [], []
    for path in gains_files:
        if path == "paper":  # the case's own gains
            g = {k: float(getattr(lc.case.gains, k)) for k in param.names}
        else:
            g = tomllib.loads(Path(path).read_text())["controller"]
        gains = type(lc.case.gains)(**{k: jnp.asarray(float(g[k])) for k in param.names})
        theta = np.asarray(param.from_gains(gains, ev.kb, ev.e1_0))
        p = per_plant(ev, ev_fine, theta, plants, eps)
        nom = per_plant(ev, ev_fine, theta, nominal, eps)
        ok = p["finite"]
        rough, moved = p["mismatch"][ok] > ROUGH, p["step_change"][ok] > STEP_MOVED
        scores.append(p["mismatch"][ok])
        labels.append(moved)
        out.append({"gains_file": str(path), "gains": {k: float(g[k]) for k in param.names}, "n": int(n),
                    "finite": int(ok.sum()), "rough": int(rough.sum()), "moved_at_quarter_step": int(moved.sum()),
                    "rough_and_moved": int((rough & moved).sum()),
                    "median_mismatch": float(np.median(p["mismatch"][ok])),
                    "median_step_change": float(np.median(p["step_change"][ok])),
                    "median_ise_mm2s": float(np.median(p["ise_mm2s"][ok])),
                    "auc_mismatch_predicts_moved": auc(p["mismatch"][ok], moved),
                    "nominal": {k: float(v[0]) for k, v in nom.items() if k != "finite"},
                    "plants": {k: np.asarray(v).tolist() for k, v in p.items()}})
    allscore, alllab = np.concatenate(scores), np.concatenate(labels)
    return {"case": CASE, "T": T, "dt": cfg.dt, "eps": eps, "rough_above": ROUGH, "moved_above": STEP_MOVED,
            "gains": out, "auc_all": auc(allscore, alllab),
            "pooled": {"rough": int((allscore > ROUGH).sum()), "moved": int(alllab.sum()),
                       "rough_and_moved": int(((allscore > ROUGH) & alllab).sum()), "n": int(alllab.size)}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("gains", nargs="+")
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--eps", type=float, default=1e-3)
    ap.add_argument("--T", type=float, default=20.0)
    ap.add_argument("--dt", type=float, default=None, help="the step (default: the case's; a result tuned at a refined step)")
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    res = run(a.gains, a.n, a.eps, a.T, a.dt)
    for r in res["gains"]:
        nm = r["nominal"]
        print(f"{r['gains_file']}: rough {r['rough']}/{r['finite']}, ISE moved >1 % at dt/4 {r['moved_at_quarter_step']}, "
              f"both {r['rough_and_moved']}; median mismatch {r['median_mismatch']:.3g}; AUC "
              f"{r['auc_mismatch_predicts_moved']}; nominal mismatch {nm['mismatch']:.3g}, step change {nm['step_change']:.3g}")
    print(f"pooled: {res['pooled']}, AUC {res['auc_all']}")
    if a.out:
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
