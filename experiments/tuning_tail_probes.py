"""Two probes of the tuned SPC gains' held-out failures (docs/tuning_study.md, section 1).

    python -m experiments.tuning_tail_probes --study out/tuning_study_v5 \
        --claim out/tuning_claim_guard1000_fixed --cache out/tuning_study_v3/heldout_cache \
        --out out/tuning_tail_probes

1. **Are the breaches numerical?** The held-out plants on which the study's tuned-from-naive pick
   breaches are rerun with RK4 steps dt, dt/2 and dt/4, and with the barrier term clipped at
   1 − 1e-6 instead of 1 − BARRIER_CLIP (docs/decisions.md §6).
2. **Can a step on the breaching plants fix them?** From the screening run's pick, the screening
   plants that still breach join its training batch, and secant-gradient Adam steps are taken,
   each accepted only if no training plant newly breaches, the training cost falls and the
   screening breaches do not rise (up to 4 halvings per step).

Writes probes.json into --out.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

import phajax.controllers.spc as spc
from experiments import tuning_study as ts
from phajax import uncertainty as unc
from phajax.case import default_window, parse
from phajax.io import write_json
from phajax.simulate import simulate
from tuning.objective import breached
from tuning.optimize import Problem
from tuning.parameterisation import Parameterisation

PICK = "SPC tuned from naive (gradient)"


def _metrics(gains: dict, values: dict, dt: float, T: float):
    lc = parse({"controller": {"kind": "spc", **gains}, "sim": {"T": T, "window": list(default_window(T)), "dt": dt}})
    b = unc.apply(lc.case, values)
    run = jax.jit(jax.vmap(lambda c: simulate(c, lc.config, save=False).metrics, in_axes=(b.in_axes,)))
    return run(b.case)


def breach_runs(gains: dict, values: dict, settings=((2.5e-4, None), (1.25e-4, None), (6.25e-5, None), (2.5e-4, 1e-6)),
                T: float = 20.0) -> list:
    """The plants ``values`` (uncertainty key -> array) under SPC ``gains``, once per (dt, barrier
    clip) in ``settings`` (clip None: phajax's BARRIER_CLIP)."""
    rows = []
    clip0 = spc.BARRIER_CLIP
    try:
        for dt, clip in settings:
            spc.BARRIER_CLIP = clip0 if clip is None else clip
            mm = _metrics(gains, values, dt, T)
            rows.append({"dt": dt, "barrier_clip": spc.BARRIER_CLIP,
                         "breached": int(np.sum(np.asarray(mm.barrier_breached))),
                         "left_kb": int(np.sum(np.asarray(mm.violated))),
                         "first_breach_s": np.asarray(mm.first_breach_s).round(4).tolist(),
                         "peak_mm_max": float(np.max(np.asarray(mm.peak_abs_e1))) * 1e3})
    finally:
        spc.BARRIER_CLIP = clip0
    return rows


def breach_probe(study: Path, cache: Path | None = None) -> dict:
    """:func:`breach_runs` on the held-out plants where the study's tuned-from-naive pick fails."""
    cfg = ts.Config()
    gains = json.loads((study / "study.json").read_text())["heldout"][PICK]["gains"]
    held = ts.HeldOut(cfg, cache=cache or study / "heldout_cache")
    lc = ts._loaded("spc", cfg)
    m = held.metrics("spc", lc.case.gains._replace(**{k: jnp.asarray(v) for k, v in gains.items()}))
    bad = np.where(m["violated"] | m["barrier_breached"] | ~m["finite"])[0]
    values = {k: v[bad] for k, v in held.values.items()}
    return {"gains": gains, "plants": bad.tolist(), "runs": breach_runs(gains, values)}


def tail_step(claim: Path, steps: int = 10, lr: float = 0.03) -> dict:
    """The secant-step probe from the pick of a screening claim run (written before the Adam tuner's
    screening was removed in issue 12): its ``config`` names the screening plants' count."""
    run = json.loads((claim / "claim.json").read_text())
    cfg = ts.Config(**{k: v for k, v in run["config"].items() if k in ts.Config.__dataclass_fields__})
    n_screen = int(run["config"]["screen"])
    obj, p = cfg.objective(), Parameterisation("spc")
    lc_paper, lc = ts._loaded("spc", cfg), ts._loaded("spc", cfg, ts.naive_gains())
    pp = Problem(lc_paper, p, obj, cfg.samples, 0, "fwd")
    scale = pp.set_scale(p.from_gains(lc_paper.case.gains, pp.kb, pp.e1_0))
    g = run["heldout"][PICK]["gains"]
    scr = Problem(lc, p, obj, n_screen, 2, "fwd")
    scr.scale = scale
    th = p.from_gains(lc.case.gains._replace(**{k: jnp.asarray(v) for k, v in g.items()}), scr.kb, scr.e1_0)

    def screen(t):
        b = np.asarray(breached(scr.cost(t)[1][1]))
        return int(b.sum()), [int(i) for i in np.where(b)[0]]

    n_scr, bad = screen(th)
    promoted = [tuple(pi) for e in run["run"]["tuner_history"] for pi in e.get("promoted", [])]
    extra = tuple(promoted) + tuple((2, i) for i in bad)
    out = {"start": {"screen_breached": n_scr, "added": bad}, "steps": []}
    for grad in ("fwd", "secant"):
        tr = Problem(lc, p, obj, cfg.samples, 0, grad, 0.03, extra)
        tr.scale = scale
        (c, (t, m)), gr = tr.value_and_grad(th)
        out[f"{grad}_grad_norm"] = float(np.linalg.norm(np.asarray(gr, dtype=float)))
        out["start"]["per_plant_constraint"] = np.asarray(t["constraint"]).tolist()
    # secant steps (tr is the secant problem now)
    opt = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(lr))
    with jax.numpy_dtype_promotion("standard"):
        state = opt.init(th)
    theta = th
    for k in range(1, steps + 1):
        with jax.numpy_dtype_promotion("standard"):
            up, new_state = opt.update(gr, state, theta)
        accepted = None
        for h in range(5):
            cand = theta + 0.5 ** h * up
            cc, (_, cm) = tr.cost(cand)
            if np.any(np.asarray(breached(cm)) & ~np.asarray(breached(m))) or not float(cc) < float(c):
                continue
            n2, _ = screen(cand)
            if n2 > n_scr:
                continue
            accepted = h
            break
        if accepted is None:
            out["steps"].append({"step": k, "accepted": False})
            break
        theta, state, n_scr = cand, new_state, n2
        (c, (t, m)), gr = tr.value_and_grad(theta)
        out["steps"].append({"step": k, "accepted": True, "halvings": accepted, "cost": float(c),
                             "training_breached": np.asarray(breached(m)).astype(int).tolist(),
                             "screen_breached": n_scr})
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", type=Path, default=Path("out/tuning_study_v5"))
    ap.add_argument("--claim", type=Path, default=Path("out/tuning_claim_guard1000_fixed"))
    ap.add_argument("--cache", type=Path, default=None, help="held-out cache (default STUDY/heldout_cache)")
    ap.add_argument("--out", type=Path, default=Path("out/tuning_tail_probes"))
    a = ap.parse_args(argv)
    res = {"breach_probe": breach_probe(a.study, a.cache)}
    print(json.dumps({k: {kk: vv for kk, vv in r.items() if kk != "first_breach_s"} for k, r in
                      enumerate(res["breach_probe"]["runs"])}, indent=1), flush=True)
    res["tail_step"] = tail_step(a.claim)
    print(json.dumps(res["tail_step"], indent=1))
    write_json(a.out / "probes.json", res)


if __name__ == "__main__":
    main()
