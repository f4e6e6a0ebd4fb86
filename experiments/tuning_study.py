"""Tuning study (issue 5): does gradient tuning beat the paper's hand tuning, and the baselines?

    python -m experiments.tuning_study --out out/tuning_study [--budget 3000] [--samples 4]
        [--val-samples 8] [--heldout 10000] [--T 20] [--smoke]

On the paper's simulation case (section 5.1) with the robustness study's plant uncertainty
(the ``[uncertainty]`` of ``phajax/cases/paper_sim_uncertain.toml``, ``experiments.robustness.uncertainty``):

1. **Naive start.** Every SPC gain 100× away from the paper's, each in the direction that keeps
   the loop stable but poor; all 32 directions are screened on the nominal plant and the screen
   is written out. The gradient tuner starts there.
2. **Equal budget.** SPC, RNC and BDC tuned from their paper gains with the same budget of
   simulation-equivalents and the same objective (one normalisation for every run: the terms of
   the paper's SPC gains on the training batch).
3. **Baselines.** CMA-ES and random search from the naive start on the same training batch and
   the same budget (``tuning.baselines``).
4. **Gradient health.** Gradient against central differences, at the start and the end of the
   naive run (``tuning.health.fd_check``).

Every gain set is then evaluated on held-out plants (a different seed: never trained or
validated on). Writes study.json, study.md and the figures tuning_*.png into --out.

Runs the held-out batches on every local device; the script sets
XLA_FLAGS=--xla_force_host_platform_device_count to the CPU count when not set.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import itertools
import json
import math
import time
from pathlib import Path

if __name__ == "__main__":  # one XLA host device per core (a count in XLA_FLAGS wins), before JAX starts
    from phajax import xla_flags

    xla_flags.host_devices()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from experiments.robustness import uncertainty as study_uncertainty  # noqa: E402
from phajax import runner as mc  # noqa: E402
from phajax import uncertainty as unc  # noqa: E402
from phajax.case import default_window, parse  # noqa: E402
from phajax.controllers import get as get_controller  # noqa: E402
from phajax.io import save_figure, write_json, write_npz, write_text  # noqa: E402
from phajax.simulate import simulate  # noqa: E402
from phajax.stats import clopper_pearson, describe  # noqa: E402
from tuning import baselines as bl  # noqa: E402
from tuning.health import fd_check  # noqa: E402
from tuning.objective import Objective, breached, per_plant_cost, terms  # noqa: E402
from tuning.optimize import Problems, Settings  # noqa: E402
from tuning.parameterisation import Parameterisation  # noqa: E402

# The naive start: each SPC gain 100× off the paper's, in the one direction of the screen (below)
# that keeps the nominal loop stable but poor. ρ moves with r, so σ = ρ/(r·kb) stays at (38)'s edge.
NAIVE = {"k1": 1e-2, "k2": 1e-2, "h1": 1e2, "h2": 1e2, "r": 1e-2, "rho": 1e-2}
CONTROLLERS = ("spc", "rnc", "bdc")
HELDOUT_SEED_OFFSET = 100  # training: seed, validation: seed + 1, held-out: seed + 100


@dataclasses.dataclass(frozen=True)
class Config:
    T: float = 20.0
    budget: float = 3000.0  # simulation-equivalents per tuning run
    samples: int = 4  # training plants (8 was tried: the naive start then breaches on them and the tuner stalls)
    val_samples: int = 32  # validation is cheap (no gradient), and picks the result
    heldout: int = 10000
    chunk: int = 256  # held-out samples per device per call
    lr: float = 0.3  # Adam; 100× is ln(100) = 4.6 in θ, so larger than the CLI's default 0.05
    val_every: int = 2
    ise: float = 1.0
    smooth_max: float = 0.5
    constraint: float = 10.0  # the CLI's objective ([tuning] defaults)
    margin: float = 0.8
    sigma0: float = 2.0  # CMA-ES initial step in θ (a factor e² ≈ 7.4 on a gain)
    seed: int = 0  # CMA-ES and random search
    fd_h: float = 1e-4
    grad: str = "fwd"  # the tuner's gradient: "fwd" (exact, forward mode) or "secant" (tuning.optimize)
    iterates: int = 4  # intermediate iterates of the naive run shown on the Pareto plot
    iterate_plants: int = 1000  # … evaluated on the first this many held-out plants
    ratios: str = ""  # "spc=21.2,rnc=12.6,bdc=14.7": fix the gradient/cost time ratios instead of measuring
    # them (they set each run's step count, hence its cosine schedule: fixing them makes a rerun repeat a run)

    @property
    def window(self):
        return list(default_window(self.T))

    def objective(self) -> Objective:
        return Objective({"ise": self.ise, "smooth_max": self.smooth_max, "constraint": self.constraint},
                         margin=self.margin)


SMOKE = Config(T=0.3, budget=60.0, samples=2, val_samples=2, heldout=16, chunk=8, val_every=2, iterates=2,
               iterate_plants=8)


def _loaded(controller: str, cfg: Config, gains: dict | None = None, uncertainty=True):
    raw = {"controller": {"kind": controller, **(gains or {})}, "sim": {"T": cfg.T, "window": cfg.window}}
    if uncertainty:
        raw["uncertainty"] = study_uncertainty()
    return parse(raw)


def naive_gains() -> dict:
    g = get_controller("spc").preset()
    out = {k: float(getattr(g, k)) * f for k, f in NAIVE.items()}
    return out


def naive_screen(cfg: Config) -> list:
    """All 2⁵ directions (k1, k2, h1, h2, r with ρ) of a 100× change, simulated on the nominal plant."""
    lc = _loaded("spc", cfg, uncertainty=False)
    g0 = lc.case.gains
    combos = list(itertools.product((-1, 1), repeat=5))
    gs = [g0._replace(k1=g0.k1 * 100.0 ** a, k2=g0.k2 * 100.0 ** b, h1=g0.h1 * 100.0 ** c, h2=g0.h2 * 100.0 ** d,
                      r=g0.r * 100.0 ** e, rho=g0.rho * 100.0 ** e) for a, b, c, d, e in combos]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *gs)
    run = jax.jit(jax.vmap(lambda g: simulate(dataclasses.replace(lc.case, gains=g), lc.config,
                                              save=False).metrics))
    m = run(batch)
    p = jax.jit(lambda: simulate(lc.case, lc.config, save=False).metrics)()
    rows = [{"factors": "paper", "finite": True, "violated": bool(p.violated), "breached": bool(p.barrier_breached),
             "ise_mm2s": float(p.ise) * 1e6, "max_mm": float(p.max_abs_e1) * 1e3,
             "max_s_over_rho": float(p.max_s_over_rho)}]
    for i, c in enumerate(combos):
        fac = dict(zip(("k1", "k2", "h1", "h2", "r"), ("×100" if s > 0 else "/100" for s in c)))
        rows.append({"factors": fac, "finite": bool(m.finite[i]), "violated": bool(m.violated[i]),
                     "breached": bool(m.barrier_breached[i]), "ise_mm2s": float(m.ise[i]) * 1e6,
                     "max_mm": float(m.max_abs_e1[i]) * 1e3, "max_s_over_rho": float(m.max_s_over_rho[i]),
                     "chosen": fac == {k: ("×100" if NAIVE[k] > 1 else "/100") for k in fac}})
    return rows


# --- held-out evaluation ---------------------------------------------------------------------------


class HeldOut:
    """N plants of the uncertainty under a seed never used for training or validation, one
    compiled chunk program per controller (montecarlo.Runner), gains swapped in as arguments."""

    def __init__(self, cfg: Config, cache: Path | None = None):
        self.cfg = cfg
        self.cache = cache
        self.runners = {}
        lc = _loaded("spc", cfg)
        spec = unc.parse(lc.uncertainty, lc.case, require=True)
        self.spec = unc.Spec(spec.dists, spec.seed + HELDOUT_SEED_OFFSET, "random")
        self.values = unc.draw(self.spec, np.arange(cfg.heldout), cfg.heldout)

    def _runner(self, controller):
        if controller not in self.runners:
            lc = _loaded(controller, self.cfg)
            self.runners[controller] = (lc, mc.Runner(lc, self.spec, self.cfg.heldout,
                                                      mc.normalise_chunk(self.cfg.chunk), tuple(jax.local_devices())))
        return self.runners[controller]

    def metrics(self, controller: str, gains, n: int | None = None) -> dict:
        """Per-plant Metrics fields (numpy) of the first n held-out plants (all by default); with a
        cache folder, a gain set already run (same controller, gains, horizon, plants) is loaded."""
        n = self.cfg.heldout if n is None else n
        path = None
        if self.cache is not None:
            key = json.dumps([controller, [float(v) for v in gains], self.cfg.T, self.cfg.window, n, self.spec.seed,
                              mc.normalise_chunk(self.cfg.chunk), len(jax.local_devices())])
            path = Path(self.cache) / (hashlib.sha256(key.encode()).hexdigest()[:16] + ".npz")
            if path.exists():
                with np.load(path) as z:
                    return {k: z[k] for k in z.files}
        lc, r = self._runner(controller)
        parts = []
        for start in range(0, n, r.per_call):
            idx = np.arange(start, min(start + r.per_call, n))
            pad = np.concatenate([idx, np.full(r.per_call - idx.size, idx[-1])])
            batch = unc.apply(lc.case, {k: v[pad] for k, v in self.values.items()})
            case = dataclasses.replace(batch.case, gains=gains)
            m = r.evaluate(case)
            parts.append({k: np.asarray(v)[: idx.size] for k, v in m.arrays().items()})
        out = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        if path is not None:
            write_npz(path, out)
        return out


def _metrics_tuple(d: dict):
    from phajax.simulate import Metrics

    zeros = np.zeros_like(np.asarray(d["ise"]))  # the barrier fields of a law without a barrier
    return Metrics(**{k: d.get(k, zeros) for k in Metrics.FIELDS}, has_barrier="barrier_breached" in d)


def summarize(d: dict, obj: Objective, scale: dict) -> dict:
    """Robust cost and the tracking, effort and constraint statistics of one gain set's held-out run."""
    m = _metrics_tuple(d)
    t = terms(m, obj.margin)
    c = np.asarray(per_plant_cost(t, obj, scale))
    n = c.size
    k90 = max(1, int(round(0.1 * n)))
    viol = d["violated"].astype(bool) | ~d["finite"].astype(bool)
    row = {"plants": n, "cost_mean": float(np.mean(c)), "cost_median": float(np.median(c)),
           "cost_cvar90": float(np.mean(np.sort(c)[-k90:])),
           "ise_mm2s": describe(d["ise"] * 1e6), "max_mm": describe(d["max_abs_e1"] * 1e3),
           "peak_mm": describe(d["peak_abs_e1"] * 1e3), "effort_V2s": describe(d["effort"]),
           "kb_violations": int(viol.sum()), "kb_ci95": list(clopper_pearson(int(viol.sum()), n)),
           "nonfinite": int((~d["finite"].astype(bool)).sum()),
           "breached_any": int(np.asarray(breached(m)).sum())}
    if "barrier_breached" in d:
        k = int(d["barrier_breached"].astype(bool).sum())
        row.update({"barrier_breaches": k, "breach_ci95": list(clopper_pearson(k, n)),
                    "max_s_over_rho": describe(d["max_s_over_rho"])})
    return row


# --- the study ---------------------------------------------------------------------------------------


def _gains_dict(param, theta, pr) -> dict:
    g = param.to_gains(jnp.asarray(theta), pr.kb, pr.e1_0)
    return {k: float(v) for k, v in zip(g._fields, g)}


def steps_for(budget, ratio, samples, val_samples, val_every) -> int:
    """The number of optimiser steps, which sets the cosine schedule's length: the steps that fit the
    budget if a step cost one gradient and the validation runs. This is the first
    study's rule, kept so that its runs repeat step for step; since the tuner judges a candidate by
    its cost first, an accepted step costs one gradient and one cost, and the budget stop
    (``tuning.baselines.gradient``) may end a run a step or two early."""
    per_step = ratio * samples + val_samples / val_every
    return max(1, int((budget - samples - val_samples - ratio * samples) // per_step))


def _settings(cfg: Config, ratio: float) -> Settings:
    return Settings(steps=steps_for(cfg.budget, ratio, cfg.samples, cfg.val_samples, cfg.val_every),
                    samples=cfg.samples, val_samples=cfg.val_samples, lr=cfg.lr, val_every=cfg.val_every,
                    patience=10 ** 6, grad=cfg.grad)


def first_reaching(history: list, target: float):
    for row in history:
        if row["best_cost"] <= target:
            return row
    return None


def _finite(x):
    """JSON-safe: +-inf and NaN to None, recursively."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def run(out: Path, cfg: Config = Config(), *, log=print, cache: Path | None = None,
        problems: Problems | None = None) -> dict:
    """The whole study into ``out``. ``problems``: a store of compiled Problems to reuse (a test's);
    by default the study's own, shared by all its runs."""
    out = Path(out)
    t_all = time.perf_counter()
    problems = Problems() if problems is None else problems
    obj = cfg.objective()
    seed = study_uncertainty()["seed"]
    res = {"config": dataclasses.asdict(cfg), "devices": len(jax.local_devices()),
           "heldout_seed": seed + HELDOUT_SEED_OFFSET, "training_seed": seed}

    # 1. the naive start, screened
    t0 = time.perf_counter()
    res["screen"] = naive_screen(cfg)
    naive = naive_gains()
    res["naive_gains"] = naive
    log(f"screen: {time.perf_counter() - t0:.1f} s")

    # one normalisation for every run: the paper's SPC gains on the training batch
    param = {c: Parameterisation(c) for c in CONTROLLERS}
    lc_paper = {c: _loaded(c, cfg) for c in CONTROLLERS}
    lc_naive = _loaded("spc", cfg, naive)
    pr_paper = problems.get(lc_paper["spc"], param["spc"], obj, cfg.samples, 0, cfg.grad)
    scale = pr_paper.set_scale(param["spc"].from_gains(lc_paper["spc"].case.gains, pr_paper.kb, pr_paper.e1_0))
    res["scale"] = scale

    train = problems.get(lc_naive, param["spc"], obj, cfg.samples, 0, cfg.grad)
    train.scale = dict(scale)
    theta_naive = param["spc"].from_gains(lc_naive.case.gains, train.kb, train.e1_0)
    fixed = {k: float(v) for k, v in (kv.split("=") for kv in cfg.ratios.split(",") if kv)}

    def ratio_of(c, pr, th):
        t = bl.grad_ratio(pr, th)
        return {**t, "measured_ratio": t["ratio"], "ratio": fixed[c]} if c in fixed else t

    timing = {"spc": ratio_of("spc", train, theta_naive)}
    log(f"gradient/cost time ratio spc: {timing['spc']['ratio']:.2f}")

    def settings(ratio):
        return _settings(cfg, ratio)

    runs = {}
    t0 = time.perf_counter()
    runs["spc_naive"] = bl.gradient(lc_naive, param["spc"], obj, settings(timing["spc"]["ratio"]),
                                    out / "runs" / "spc_naive", budget_sims=cfg.budget, scale=scale,
                                    ratio=timing["spc"]["ratio"], problems=problems)
    log(f"gradient from naive: {time.perf_counter() - t0:.1f} s, {runs['spc_naive']['sims']:.0f} sims")

    # 3. baselines on the same problem (train) and start
    t0 = time.perf_counter()
    runs["cmaes"] = bl.cmaes(train, theta_naive, cfg.budget, sigma0=cfg.sigma0, seed=cfg.seed)
    log(f"cma-es: {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    runs["random"] = bl.random_search(train, theta_naive, cfg.budget, seed=cfg.seed)
    log(f"random: {time.perf_counter() - t0:.1f} s")

    # 2. equal budget from each controller's paper gains
    for c in CONTROLLERS:
        pr = problems.get(lc_paper[c], param[c], obj, cfg.samples, 0, cfg.grad)
        pr.scale = dict(scale)
        th = param[c].from_gains(lc_paper[c].case.gains, pr.kb, pr.e1_0)
        timing[c] = ratio_of(c, pr, th) if c != "spc" else timing["spc"]
        t0 = time.perf_counter()
        runs[f"{c}_paper"] = bl.gradient(lc_paper[c], param[c], obj, settings(timing[c]["ratio"]),
                                         out / "runs" / f"{c}_paper", budget_sims=cfg.budget, scale=scale,
                                         ratio=timing[c]["ratio"], problems=problems)
        log(f"gradient {c} from paper: {time.perf_counter() - t0:.1f} s, ratio {timing[c]['ratio']:.2f}")
    res["timing"] = timing

    # 4. gradient health at the start and the end of the naive run
    t0 = time.perf_counter()
    theta_end = np.asarray(runs["spc_naive"]["tuner_best_theta"])
    res["health"] = {"start": fd_check(train, theta_naive, cfg.fd_h), "end": fd_check(train, theta_end, cfg.fd_h)}
    # the start on twice the training plants (a batch on which the naive start breaches: why larger
    # batches stall, see docs/tuning_study.md)
    big = problems.get(lc_naive, param["spc"], obj, 2 * cfg.samples, 0, cfg.grad)
    big.scale = dict(scale)
    res["health"][f"start, {2 * cfg.samples} plants"] = fd_check(big, theta_naive, cfg.fd_h)
    for k, pr_ in (("start", train), ("end", train), (f"start, {2 * cfg.samples} plants", big)):
        th_ = theta_end if k == "end" else theta_naive
        res["health"][k]["per_plant_breached"] = np.asarray(breached(pr_.cost(th_)[1][1])).astype(bool).tolist()
    log(f"health: {time.perf_counter() - t0:.1f} s")

    # held-out evaluation of every gain set
    sets = {
        "SPC naive": ("spc", lc_naive.case.gains),
        "SPC paper": ("spc", lc_paper["spc"].case.gains),
        "SPC tuned from naive (gradient)": ("spc", theta_end),
        "SPC from naive, CMA-ES best": ("spc", runs["cmaes"]["best_theta"]),
        "SPC from naive, random best": ("spc", runs["random"]["best_theta"]),
        "SPC tuned from paper (gradient)": ("spc", runs["spc_paper"]["tuner_best_theta"]),
        "RNC paper": ("rnc", lc_paper["rnc"].case.gains),
        "RNC tuned from paper (gradient)": ("rnc", runs["rnc_paper"]["tuner_best_theta"]),
        "BDC paper": ("bdc", lc_paper["bdc"].case.gains),
        "BDC tuned from paper (gradient)": ("bdc", runs["bdc_paper"]["tuner_best_theta"]),
    }
    held = HeldOut(cfg, cache or out / "heldout_cache")
    rows = {}
    for name, (c, g) in sets.items():
        if g is None:  # a baseline that never saw a feasible θ
            continue
        run_key = {"SPC tuned from paper (gradient)": "spc_paper", "RNC tuned from paper (gradient)": "rnc_paper",
                   "BDC tuned from paper (gradient)": "bdc_paper"}.get(name)
        if run_key is not None and runs[run_key]["tuner_best_step"] == 0:
            rows[name] = {**rows[f"{c.upper()} paper"], "note": "the tuner returned its start (paper gains)"}
            log(f"held-out {name}: the tuner returned its start")
            continue
        if not hasattr(g, "_fields"):
            g = param[c].to_gains(jnp.asarray(g), train.kb, train.e1_0)
        t0 = time.perf_counter()
        row = summarize(held.metrics(c, g), obj, scale)
        row.update({"controller": c, "gains": {k: float(v) for k, v in zip(g._fields, g)},
                    "wall_s": time.perf_counter() - t0})
        rows[name] = row
        log(f"held-out {name}: cost {row['cost_mean']:.4g}, breaches {row.get('barrier_breaches', '-')}, "
            f"{row['wall_s']:.1f} s")
    res["heldout"] = rows

    # intermediate iterates of the naive run, on the first held-out plants (Pareto plot)
    its = [e for e in runs["spc_naive"]["tuner_history"] if "gains" in e]
    pick = sorted({int(round(x)) for x in np.linspace(0, len(its) - 1, cfg.iterates + 2)[1:-1]}) if its else []
    res["iterates"] = []
    for i in pick:
        e = its[i]
        g = lc_naive.case.gains._replace(**{k: jnp.asarray(v) for k, v in e["gains"].items()})
        row = summarize(held.metrics("spc", g, min(cfg.iterate_plants, cfg.heldout)), obj, scale)
        res["iterates"].append({"iterate": e["step"] - 1, **row})  # entry k holds the gains before step k

    # targets
    cma_final = runs["cmaes"]["best_cost"]
    hit = first_reaching(runs["spc_naive"]["history"], cma_final)
    res["target"] = {"cmaes_final_cost": cma_final, "cmaes_sims": runs["cmaes"]["sims"],
                     "gradient_sims_to_reach": None if hit is None else hit["sims"],
                     "gradient_wall_to_reach": None if hit is None else hit["wall_s"],
                     "ratio": None if hit is None else runs["cmaes"]["sims"] / hit["sims"],
                     "cmaes_wall_s": runs["cmaes"]["wall_s"]}
    hit_r = first_reaching(runs["spc_naive"]["history"], runs["random"]["best_cost"])
    res["target"]["gradient_sims_to_reach_random_final"] = None if hit_r is None else hit_r["sims"]
    p, tnd = rows["SPC paper"], rows["SPC tuned from naive (gradient)"]
    res["claim"] = {"tuned_cost": tnd["cost_mean"], "paper_cost": p["cost_mean"],
                    "lower_cost": tnd["cost_mean"] < p["cost_mean"], "tuned_breaches": tnd["barrier_breaches"],
                    "tuned_kb_violations": tnd["kb_violations"],
                    "holds": tnd["cost_mean"] < p["cost_mean"] and tnd["breached_any"] == 0}
    for k in ("spc_naive", "cmaes", "random", "spc_paper", "rnc_paper", "bdc_paper"):
        r = runs[k]
        if "best_theta" in r and r["best_theta"] is not None:
            c = "spc" if k in ("spc_naive", "cmaes", "random") else k.split("_")[0]
            r["best_gains"] = _gains_dict(param[c], r["best_theta"], train)
        if "tuner_best_theta" in r:
            c = k.split("_")[0]
            r["tuner_best_gains"] = _gains_dict(param[c], r["tuner_best_theta"], train)
    res["runs"] = runs
    res["wall_s"] = time.perf_counter() - t_all
    write_json(out / "study.json", _finite(res))
    figures(res, out)
    write_text(out / "study.md", report(res))
    log(f"study: {res['wall_s']:.1f} s -> {out}")
    return res


# --- figures and tables ---------------------------------------------------------------------------


def _steps(h, key):
    ok = [r for r in h if r["best_cost"] is not None and math.isfinite(r["best_cost"])]
    return [r[key] for r in ok], [r["best_cost"] for r in ok]


def pareto_figure(res: dict):
    """Median and p99 held-out ISE against the median effort: one legend entry per gain set (no
    annotations to overlap), the naive run's iterates as small dots, medians so that a gain set whose
    tail diverges does not stretch an axis over 16 decades (issue 14)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), layout="constrained")
    colors = {"spc": "C3", "rnc": "C0", "bdc": "C2"}
    xs = []
    for k, (name, r) in enumerate(res["heldout"].items()):
        mk = ("o" if name.endswith("paper") else "*" if "gradient" in name else "x" if name.endswith("naive")
              else "sPD^v<>"[k % 7])
        for ax, stat in ((axes[0], "median"), (axes[1], "p99")):
            x, y = r["effort_V2s"]["median"], r["ise_mm2s"][stat]
            xs.append(x)
            ax.scatter(x, y, color=colors[r["controller"]], marker=mk, s=60, label=name if stat == "median" else None)
    for j, it in enumerate(res["iterates"]):
        for ax, stat in ((axes[0], "median"), (axes[1], "p99")):
            ax.scatter(it["effort_V2s"]["median"], it["ise_mm2s"][stat], color="C3", marker=".", alpha=0.6,
                       label="iterates of the naive run" if stat == "median" and j == 0 else None)
    for ax, stat in ((axes[0], "median"), (axes[1], "p99")):
        ax.set_yscale("log")
        if xs and max(xs) > 10 * min(xs):
            ax.set_xscale("log")
        else:
            ax.ticklabel_format(axis="x", style="plain", useOffset=False)
        ax.set(xlabel="control effort Σu²Ts over the window, median [V²·s]",
               ylabel=f"ISE over the window, {stat} [mm²·s]", title=f"{stat} ISE over the held-out plants")
    fig.legend(loc="outside lower center", ncols=4, fontsize=7)
    fig.suptitle(f"Held-out plants ({res['config']['heldout']}); dots: iterates of the naive run "
                 f"(on the first {res['config']['iterate_plants']})")
    return fig


def figures(res: dict, out: Path) -> list:
    paths = []
    runs = res["runs"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for key, lab, col in (("spc_naive", "gradient (Adam, fwd-mode)", "C3"), ("cmaes", "CMA-ES", "C0"),
                          ("random", "random search", "C2")):
        for ax, x in zip(axes, ("sims", "wall_s")):
            xs, ys = _steps(runs[key]["history"], x)
            ax.step(xs, ys, where="post", color=col, label=lab)
    for ax in axes:
        ax.axhline(res["target"]["cmaes_final_cost"] or np.nan, color="C0", ls=":", lw=1)
        ax.set(yscale="log", ylabel="best feasible training cost")
    axes[0].set(xlabel="simulation-equivalents (gradient = measured time ratio × plants)", xscale="log")
    axes[1].set(xlabel="wall time [s] (compilation excluded)", xscale="log")
    axes[0].legend()
    fig.suptitle("SPC from the naive start: same objective, same training plants")
    fig.tight_layout()
    paths.append(save_figure(fig, out / "tuning_baselines.png"))
    plt.close(fig)

    fig = pareto_figure(res)
    paths.append(save_figure(fig, out / "tuning_pareto.png"))
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.5, 4))
    for key, col in (("spc_naive", "C3"), ("spc_paper", "C1"), ("rnc_paper", "C0"), ("bdc_paper", "C2")):
        xs, ys = _steps(runs[key]["history"], "sims")
        lab = key.replace("_", " from ") + ("" if xs else " (no feasible iterate)")
        ax.step(xs, ys, where="post", color=col, label=lab)
    ax.set(xscale="log", yscale="log", xlabel="simulation-equivalents", ylabel="best feasible training cost",
           title="Gradient tuner, equal budget")
    ax.legend()
    fig.tight_layout()
    paths.append(save_figure(fig, out / "tuning_equal_budget.png"))
    plt.close(fig)
    return paths


def reach_table(runs: dict, keys, levels=(1.0, 0.1, 0.03, 0.01, 0.005)) -> list:
    """Markdown rows: for each run, the first (sims, wall) at which the best cost is <= each level."""
    grad_final = runs[keys[0]]["best_cost"]
    levels = [*levels, grad_final] if grad_final is not None else list(levels)
    head = " | ".join(f"≤ {x:.4g}" for x in levels)
    out = [f"| method | {head} |", "|---|" + "---|" * len(levels)]
    for k in keys:
        cells = []
        for x in levels:
            hit = first_reaching([r for r in runs[k]["history"] if r["best_cost"] is not None], x)
            cells.append("–" if hit is None else f"{hit['sims']:.0f} ({hit['wall_s']:.1f} s)")
        out.append(f"| {k} | " + " | ".join(cells) + " |")
    return out


def _g(x, f="{:.3g}"):
    return "–" if x is None else f.format(x)


def _ci(ci):
    return f"[{ci[0]:.2g}, {ci[1]:.2g}]"


def report(res: dict) -> str:
    L = []
    cfg = res["config"]
    window = "16–20 s" if cfg["T"] >= 20 else "the last 20 %"
    L.append(f"Case: paper's simulation case, T = {cfg['T']} s, window {window}; "
             f"budget {cfg['budget']:.0f} simulation-equivalents per run; {cfg['samples']} training plants "
             f"(seed {res['training_seed']}), {cfg['val_samples']} validation plants (seed + 1), "
             f"{cfg['heldout']} held-out plants (seed {res['heldout_seed']}). Wall {res['wall_s']:.0f} s.\n")
    L.append("### Naive-start screen (nominal plant)\n")
    L.append("| k1 | k2 | h1 | h2 | r, ρ | finite | leaves kb | breaches | ISE (mm²·s) | MAX (mm) | max abs(s)/ρ |")
    L.append("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in res["screen"]:
        f = r["factors"]
        cells = ["paper"] * 5 if f == "paper" else [f[k] for k in ("k1", "k2", "h1", "h2", "r")]
        mark = " **(chosen)**" if r.get("chosen") else ""
        L.append(f"| {' | '.join(cells)}{mark} | {r['finite']} | {r['violated']} | {r['breached']} | "
                 f"{r['ise_mm2s']:.3g} | {r['max_mm']:.3g} | {r['max_s_over_rho']:.3g} |")
    L.append("\n### Held-out plants\n")
    L.append("| gain set | cost mean | cost median | cost CVaR₉₀ | ISE mean / p99 (mm²·s) | MAX mean / p99 (mm) | "
             "peak max (mm) | "
             "effort mean (V²·s) | barrier breaches (95 % CI) | kb violations (95 % CI) |")
    L.append("|---|---|---|---|---|---|---|---|---|---|")
    for name, r in res["heldout"].items():
        br = f"{r['barrier_breaches']} {_ci(r['breach_ci95'])}" if "barrier_breaches" in r else "–"
        L.append(f"| {name} | {r['cost_mean']:.4g} | {r['cost_median']:.4g} | {r['cost_cvar90']:.4g} | "
                 f"{r['ise_mm2s']['mean']:.3g} / "
                 f"{r['ise_mm2s']['p99']:.3g} | {r['max_mm']['mean']:.4g} / {r['max_mm']['p99']:.4g} | "
                 f"{r['peak_mm']['max']:.4g} | {r['effort_V2s']['mean']:.4g} | {br} | "
                 f"{r['kb_violations']} {_ci(r['kb_ci95'])} |")
    L.append("\n### Tuning runs (training cost; simulation-equivalents)\n")
    L.append("| run | sims used | wall (s) | start cost | best feasible training cost | "
             "tuner's pick: validation cost, step | gains |")
    L.append("|---|---|---|---|---|---|---|")
    for k, r in res["runs"].items():
        h = [x for x in r["history"] if x["cost"] is not None]
        pick = f"{r['tuner_best_val']:.4g}, step {r['tuner_best_step']}" if "tuner_best_val" in r else "–"
        gains = r.get("tuner_best_gains") or r.get("best_gains") or {}
        L.append(f"| {k} | {r['sims']:.0f} | {r['wall_s']:.1f} | {_g(h[0]['cost'] if h else None, '{:.4g}')} | "
                 f"{_g(r['best_cost'], '{:.4g}')} | {pick} | "
                 f"{', '.join(f'{a}={b:.3g}' for a, b in gains.items())} |")
    L.append("\n### Gradient cost per controller (training batch)\n")
    L.append("| controller | cost (s) | value+gradient (s) | measured ratio | ratio used |")
    L.append("|---|---|---|---|---|")
    for c, t in res["timing"].items():
        L.append(f"| {c} | {t['cost_s']:.4g} | {t['grad_s']:.4g} | {t.get('measured_ratio', t['ratio']):.2f} | "
                 f"{t['ratio']:.4g} |")
    t = res["target"]
    L.append("\n### Target: gradient reaches CMA-ES's final cost with ≥ 10× fewer simulation-equivalents\n")
    L.append(f"CMA-ES final best cost {_g(t['cmaes_final_cost'], '{:.4g}')} after {t['cmaes_sims']:.0f} sims "
             f"({t['cmaes_wall_s']:.1f} s); gradient reaches it after {_g(t['gradient_sims_to_reach'], '{:.0f}')} "
             f"sims ({_g(t['gradient_wall_to_reach'], '{:.1f}')} s): ratio {_g(t['ratio'], '{:.2f}')}.\n")
    L.append("Simulation-equivalents (and wall seconds) each method needed to first reach a training cost:\n")
    L.extend(reach_table(res["runs"], ("spc_naive", "cmaes", "random")))
    L.append("")
    L.append("### Gradient health (naive run, training batch)\n")
    L.append("| where | cost | ‖g‖ | cos(g, FD) | rel. error per component ("
             + ", ".join(res["health"]["start"]["names"]) +
             ") | FD h vs 10h | per-plant ‖g‖ | per-plant cos with batch g | plants breaching |")
    L.append("|---|---|---|---|---|---|---|---|---|")
    for w, h in res["health"].items():
        L.append(f"| {w} | {h['cost']:.4g} | {h['grad_norm']:.3g} | {h['cosine_grad_fd']:.6f} | "
                 f"{', '.join(f'{x:.1e}' for x in h['rel_err'])} | "
                 f"{', '.join(f'{x:.1e}' for x in h['rel_err_fd_h_vs_10h'])} | "
                 f"{', '.join(f'{x:.3g}' for x in h.get('per_plant_grad_norm', []))} | "
                 f"{', '.join(f'{x:.3f}' for x in h.get('per_plant_cosine_with_batch', []))} | "
                 f"{sum(h.get('per_plant_breached', []))} of {len(h.get('per_plant_breached', []))} |")
    c = res["claim"]
    L.append(f"\nClaim (tuned from naive: lower held-out cost than the paper's gains and no breach): "
             f"cost {c['tuned_cost']:.4g} vs {c['paper_cost']:.4g}, breaches {c['tuned_breaches']}, "
             f"kb violations {c['tuned_kb_violations']} → **{'holds' if c['holds'] else 'does not hold'}**.\n")
    return "\n".join(L) + "\n"


def claim_only(out: Path, cfg: Config = Config(), *, log=print, cache: Path | None = None,
               problems: Problems | None = None) -> dict:
    """Part 1 alone (for objective ablations): the naive run and its pick against the paper's gains
    on the held-out plants. Writes claim.json and claim.md."""
    out = Path(out)
    problems = Problems() if problems is None else problems
    obj = cfg.objective()
    p = Parameterisation("spc")
    lc_paper, lc_naive = _loaded("spc", cfg), _loaded("spc", cfg, naive_gains())
    pr_paper = problems.get(lc_paper, p, obj, cfg.samples, 0, cfg.grad)
    scale = pr_paper.set_scale(p.from_gains(lc_paper.case.gains, pr_paper.kb, pr_paper.e1_0))
    train = problems.get(lc_naive, p, obj, cfg.samples, 0, cfg.grad)
    train.scale = dict(scale)
    theta0 = p.from_gains(lc_naive.case.gains, train.kb, train.e1_0)
    fixed = {k: float(v) for k, v in (kv.split("=") for kv in cfg.ratios.split(",") if kv)}
    timing = bl.grad_ratio(train, theta0)  # measured; the step count depends on it unless --ratios fixes it
    if "spc" in fixed:
        timing = {**timing, "measured_ratio": timing["ratio"], "ratio": fixed["spc"]}
    s = _settings(cfg, timing["ratio"])
    t0 = time.perf_counter()
    run_ = bl.gradient(lc_naive, p, obj, s, out / "runs" / "spc_naive", budget_sims=cfg.budget, scale=scale,
                       ratio=timing["ratio"], problems=problems)
    log(f"gradient from naive: {time.perf_counter() - t0:.1f} s, {run_['sims']:.0f} sims, stopped {run_['stopped']}")
    held = HeldOut(cfg, cache or out / "heldout_cache")
    rows = {}
    for name, g in (("SPC naive", lc_naive.case.gains), ("SPC paper", lc_paper.case.gains),
                    ("SPC tuned from naive (gradient)", p.to_gains(jnp.asarray(run_["tuner_best_theta"]), train.kb,
                                                                   train.e1_0))):
        rows[name] = {**summarize(held.metrics("spc", g), obj, scale),
                      "gains": {k: float(v) for k, v in zip(g._fields, g)}}
        log(f"held-out {name}: cost {rows[name]['cost_mean']:.4g}, breaches {rows[name]['barrier_breaches']}")
    res = {"config": dataclasses.asdict(cfg), "timing": timing, "heldout": rows,
           "run": run_}
    write_json(out / "claim.json", _finite(res))
    L = [("| gain set | cost mean | cost median | ISE mean / median (mm²·s) | MAX median / p99 (mm) | peak max (mm) | "
          "barrier breaches (95 % CI) | kb violations |"), "|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        L.append(f"| {name} | {r['cost_mean']:.4g} | {r['cost_median']:.4g} | {r['ise_mm2s']['mean']:.3g} / "
                 f"{r['ise_mm2s']['median']:.3g} | {r['max_mm']['median']:.3g} / {r['max_mm']['p99']:.3g} | "
                 f"{r['peak_mm']['max']:.3g} | {r['barrier_breaches']} {_ci(r['breach_ci95'])} | "
                 f"{r['kb_violations']} |")
    write_text(out / "claim.md", "\n".join(L) + "\n")
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/tuning_study"))
    ap.add_argument("--smoke", action="store_true", help="a tiny setting (seconds), for the test suite")
    ap.add_argument("--claim-only", action="store_true", help="part 1 alone (naive run, held-out against the paper)")
    ap.add_argument("--cache", type=Path, default=None, help="held-out results cache (default OUT/heldout_cache)")
    d = Config()
    for f in dataclasses.fields(Config):
        ap.add_argument("--" + f.name.replace("_", "-"), type=type(getattr(d, f.name)), default=None)
    a = ap.parse_args(argv)
    base = SMOKE if a.smoke else d
    cfg = dataclasses.replace(base, **{f.name: getattr(a, f.name) for f in dataclasses.fields(Config)
                                       if getattr(a, f.name) is not None})
    return (claim_only if a.claim_only else run)(a.out, cfg, cache=a.cache)


if __name__ == "__main__":
    main()
