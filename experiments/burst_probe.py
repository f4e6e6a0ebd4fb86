"""Where one plant's ISE comes from when neither the step nor a nudge leaves it alone: bursts.

For one held-out plant of a finished `phajax tune` run (the held-out sample's seed offset 100,
index ``--plant``), at the start or the tuned gains, at the case's step:

* the loop nudged: every mass scaled by 1 + ε for each ``--eps``; printed, per 1 s of the run, the
  largest |y_nudged − y| [m], and the relative change of the window ISE;
* the frozen linearisation along the run: the spectral abscissa (largest Re λ of the closed loop's
  Jacobian, :func:`experiments.cliff_indicator.frozen_jacobian`) every 10 ms, its largest value per
  1 s, the fraction of the run it is positive, and the frequency of the mode that is largest;
* the per-second RMS of e1 [m].

    python -m experiments.burst_probe OUT_DIR [--set KEY=VALUE ...] [--plant 0] [--gains tuned|start]
                                       [--eps 1e-12,1e-9] [--out FILE] [--plot FILE.png]

``--plot`` draws, per second of the run, the nudged runs' largest |Δy|, the RMS of e1, and the frozen
loop's largest Re λ (log scale for the first two).

OUT_DIR is the run's output folder or its ``history.json``. The question it answers: is the
sensitivity of a plant's ISE a positive Lyapunov exponent (growth all along), or growth confined
to parts of each period where the frozen loop is unstable, seeded by whatever perturbation is
there (round-off, the step's truncation error, a nudge) and damped again after?
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import phajax
from experiments.step_ladder import CASE, HELDOUT_OFFSET, load_run, run_arguments
from phajax import uncertainty as unc
from phajax.io import json_safe, write_json
from tuning import scenario as sc


def probe(out_dir: Path, sets=(), case_file: str = CASE, plant: int = 0, which: str = "tuned",
          eps=(1e-12, 1e-9), every: float = 0.01) -> dict:
    from experiments.cliff_indicator import BLOCK, frozen_jacobian, indicator_run, with_gains

    loaded, plan, hist = load_run(out_dir, sets, case_file)
    theta = jnp.asarray(hist["theta" if which == "tuned" else "theta0"])
    spec = unc.parse(loaded.uncertainty, loaded.case)
    values = sc.plant_values(spec, HELDOUT_OFFSET, np.arange(plant, plant + 1))
    e1_0 = loaded.case.x0.x1 - loaded.case.reference(jnp.asarray(0.0)).yd
    gains = plan.param.to_gains(theta, loaded.case.kb, e1_0)
    c, axes = with_gains(loaded.case, {k: np.asarray(v) for k, v in values.items()}, gains)
    c = jax.tree.map(lambda a, ax: a if ax is None else a[0], c, axes)
    cfg = loaded.config
    base = phajax.simulate(c, cfg)
    y0 = np.asarray(base.trajectory.y)
    e1 = np.asarray(base.trajectory.signals.e1)
    per = int(round(1.0 / cfg.sample_dt))  # samples per second
    secs = -(-len(y0) // per)  # the last second may be partial
    res = {"out_dir": str(out_dir), "set": list(sets), "plant": plant, "gains": which, "dt": cfg.dt,
           "window": list(cfg.window), "ise_mm2s": float(base.metrics.ise) * 1e6,
           "rms_e1_per_s_m": [float(np.sqrt(np.mean(e1[i * per:(i + 1) * per] ** 2))) for i in range(secs)],
           "nudges": []}
    for e in eps:
        c2 = dataclasses.replace(c, plant=c.plant._replace(m=c.plant.m * (1.0 + e)))
        r = phajax.simulate(c2, cfg)
        d = np.abs(np.asarray(r.trajectory.y) - y0)
        res["nudges"].append({"eps": e, "ise_rel_change": abs(float(r.metrics.ise) / float(base.metrics.ise) - 1.0),
                              "max_dy_per_s_m": [float(d[i * per:(i + 1) * per].max()) for i in range(secs)]})
    # the frozen loop along the run, at the states of an indicator run at the same step
    ind = jax.jit(lambda cc: indicator_run(cc, T=cfg.T, dt=cfg.dt))(c)
    xs = np.asarray(ind.states)  # every BLOCK samples
    stride = max(1, int(round(every / (BLOCK * cfg.sample_dt))))
    idx = np.arange(0, len(xs), stride)
    ts = idx * BLOCK * cfg.sample_dt
    J = np.asarray(jax.jit(jax.vmap(lambda t, x: frozen_jacobian(c, t, x)))(jnp.asarray(ts), jnp.asarray(xs[idx])))
    ev = np.linalg.eigvals(J)
    k = np.argmax(ev.real, axis=1)
    top = ev[np.arange(len(ev)), k]
    per_s = {}
    for t, a in zip(ts, top.real):
        per_s.setdefault(int(t), []).append(a)
    res["abscissa"] = {"every_s": float(ts[1] - ts[0]) if len(ts) > 1 else None,
                       "max_per_s": [float(max(per_s[s])) for s in sorted(per_s)],
                       "fraction_positive": float(np.mean(top.real > 0)),
                       "max": float(top.real.max()),
                       "freq_hz_at_max": float(abs(top[np.argmax(top.real)].imag) / (2 * np.pi))}
    return res


def plot(res: dict, path: Path) -> Path:
    from phajax import plotstyle as ps

    fig, (a1, a2) = ps.figure(2, 1, figsize=(7, 5.2), sharex=True)
    secs = np.arange(len(res["rms_e1_per_s_m"]))
    for n in res["nudges"]:
        a1.semilogy(secs + 0.5, np.maximum(n["max_dy_per_s_m"], 1e-18), "o-", ms=3, label=f"max abs(Δy) in the second, masses × (1 + {n['eps']:g})")
    a1.semilogy(secs + 0.5, res["rms_e1_per_s_m"], "k--", label="RMS e1 in the second (un-nudged)")
    a1.legend(fontsize=8)
    ps.label(a1, x="t [s]", y="per second [m]",
             title=f"held-out plant {res['plant']}, {res['gains']} gains, dt = {res['dt']:g} s")
    ab = res["abscissa"]["max_per_s"]
    a2.plot(np.arange(len(ab)) + 0.5, ab, "s-", ms=3)
    a2.axhline(0.0, color="grey", lw=0.8)
    a2.set_ylim(min(-5.0, min(ab)), max(ab[2:] + [1.0]) * 1.5)  # the first seconds' start transient off the scale
    ps.label(a2, x="t [s]", y="largest Re λ, frozen loop [1/s]",
             title=f"positive {100 * res['abscissa']['fraction_positive']:.0f} % of the time")
    return ps.save(fig, path)


def main(argv=None) -> dict:
    ap = run_arguments(argparse.ArgumentParser(description=__doc__.splitlines()[0]))
    ap.add_argument("--plant", type=int, default=0)
    ap.add_argument("--gains", choices=("tuned", "start"), default="tuned")
    ap.add_argument("--eps", default="1e-12,1e-9")
    ap.add_argument("--plot", type=Path, default=None)
    a = ap.parse_args(argv)
    if a.plant < 0:
        ap.error(f"--plant {a.plant}: a held-out index >= 0")
    res = probe(a.out_dir, a.set, a.case, a.plant, a.gains, tuple(float(x) for x in a.eps.split(",")))
    if a.out is not None:
        write_json(a.out, res)
    if a.plot is not None:
        plot(res, a.plot)
    print(json.dumps(json_safe(res), indent=1))
    return res


if __name__ == "__main__":
    main()
