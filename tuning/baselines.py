"""Derivative-free baselines for the tuner, and one accounting of cost for all three methods.

CMA-ES (the ``cma`` package, a runtime dependency: the scenario tuner's phase I uses it too) and random search minimise exactly the
gradient tuner's function: the same θ (:mod:`tuning.parameterisation`), the same objective and the
same fixed training batch (:meth:`tuning.optimize.Problem.cost`). :func:`gradient` runs the
gradient tuner itself (:func:`tuning.optimize.tune`, unchanged) and records what it evaluates.

**Accounting.** A cost evaluation on a batch of S plants counts as S simulations. A gradient
(``Problem.value_and_grad``) counts as ``ratio``·S, where ``ratio`` is the measured wall time of
one value-and-gradient over one cost on the same batch in the same process
(:func:`grad_ratio`; forward mode over 6 SPC parameters is several forward runs, not one). The
gradient tuner's count includes every evaluation it makes: each candidate step (a cost; the
accepted one also a value-and-gradient), the normalisation run, every validation run (V plants
each) and, with screening, every screening run. Compilation is done before the clock starts and is not counted.

**Best so far.** Every method is judged by the same rule as the gradient tuner's acceptance: the
lowest training cost among evaluated θ whose training plants all stay inside kb, do not breach
SPC's barrier and stay finite (``tuning.objective.breached``); +inf until such a θ is seen.
CMA-ES is told the cost of a breaching candidate plus ``INFEASIBLE`` (ranks: every feasible
candidate before every breaching one, then by cost, the tuner's own order).

A history is a list of rows ``{"sims", "wall_s", "cost", "feasible", "best_cost", "best_theta"}``, one per
evaluation, ``best_cost`` non-increasing.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .objective import breached
from .optimize import Problem, Problems, Settings, tune

INFEASIBLE = 1e6  # added to a breaching candidate's cost for CMA-ES's ranking (not to what is reported)


class Recorder:
    """Running count of simulation-equivalents, wall time and the best feasible training cost."""

    def __init__(self):
        self.sims = 0.0
        self.best_cost = math.inf
        self.best_theta = None
        self.rows: list = []
        self.t0 = time.perf_counter()

    def start(self):
        self.t0 = time.perf_counter()

    def add(self, sims: float, theta=None, cost=None, feasible: bool = False):
        self.sims += sims
        c = None if cost is None else float(cost)
        if c is not None and feasible and math.isfinite(c) and c < self.best_cost:
            self.best_cost, self.best_theta = c, np.asarray(theta, dtype=float).copy()
        self.rows.append({"sims": self.sims, "wall_s": time.perf_counter() - self.t0, "cost": c,
                          "feasible": bool(feasible),
                          "best_cost": self.best_cost,
                          "best_theta": None if self.best_theta is None else self.best_theta.tolist()})

    def result(self, method: str, **extra) -> dict:
        return {"method": method, "history": self.rows, "best_cost": self.best_cost,
                "best_theta": None if self.best_theta is None else self.best_theta.tolist(),
                "sims": self.sims, "wall_s": self.rows[-1]["wall_s"] if self.rows else 0.0, **extra}


def _feasible(m) -> bool:
    return not bool(np.any(np.asarray(breached(m))))


def _block(x):
    return jax.block_until_ready(x)


def grad_ratio(pr: Problem, theta, *, repeats: int = 3) -> dict:
    """Wall time of one value-and-gradient over one cost evaluation, on ``pr``'s batch (compiled first)."""
    _block(pr.cost(theta))
    _block(pr.value_and_grad(theta))

    def timed(f):
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            _block(f(theta))
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts))

    c, g = timed(pr.cost), timed(pr.value_and_grad)
    return {"cost_s": c, "grad_s": g, "ratio": g / c, "plants": pr.n, "repeats": repeats}


def default_box(pr: Problem, theta0, half_width: float = math.log(1000.0)):
    """A box in θ around ``theta0``: ±``half_width`` on every log-gain (×1000 either way by default);
    SPC's ρ coordinate (a logit of ρ over its (38) limit) spans σ ∈ [1e-3, 1 − 1e-6] and contains the start."""
    th = np.asarray(theta0, dtype=float)
    lo, hi = th - half_width, th + half_width
    names = pr.param.names
    if "rho" in names:
        i = names.index("rho")
        lo[i] = min(math.log(1e-3 / (1 - 1e-3)), th[i])
        hi[i] = max(math.log((1 - 1e-6) / 1e-6), th[i])
    return lo, hi


def _evaluate(pr: Problem, rec: Recorder, theta):
    val, (_, m) = _block(pr.cost(theta))
    feas = _feasible(m)
    rec.add(pr.n, theta, val, feas)
    return float(val), feas


def random_search(pr: Problem, theta0, budget_sims: float, *, seed: int = 0, box=None) -> dict:
    """Uniform draws of θ in ``box`` (default :func:`default_box`; log-uniform in every gain), the
    start evaluated first, until the next evaluation would pass ``budget_sims``. Deterministic for a seed."""
    lo, hi = default_box(pr, theta0) if box is None else (np.asarray(box[0], float), np.asarray(box[1], float))
    rng = np.random.default_rng(seed)
    _block(pr.cost(np.asarray(theta0, float)))  # compile outside the clock
    rec = Recorder()
    rec.start()
    _evaluate(pr, rec, np.asarray(theta0, float))
    while rec.sims + pr.n <= budget_sims:
        _evaluate(pr, rec, rng.uniform(lo, hi))
    return rec.result("random", seed=seed, box=[lo.tolist(), hi.tolist()])


def cmaes(pr: Problem, theta0, budget_sims: float, *, sigma0: float = 2.0, seed: int = 0, popsize=None,
          box=None) -> dict:
    """CMA-ES from ``theta0`` (step ``sigma0`` in θ, i.e. a factor e^σ0 on a gain) inside ``box``,
    whole generations only, until the next generation would pass ``budget_sims``."""
    try:
        import cma
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("tuning.baselines.cmaes needs the 'cma' package: pip install -e '.[bench]'") from err
    lo, hi = default_box(pr, theta0) if box is None else (np.asarray(box[0], float), np.asarray(box[1], float))
    x0 = np.clip(np.asarray(theta0, float), lo, hi)
    opts = {"seed": seed + 1, "bounds": [lo.tolist(), hi.tolist()], "verbose": -9}  # cma: seed 0 = random
    if popsize is not None:
        opts["popsize"] = popsize
    es = cma.CMAEvolutionStrategy(x0.tolist(), sigma0, opts)
    lam = es.popsize
    _block(pr.cost(x0))  # compile outside the clock
    rec = Recorder()
    rec.start()
    _evaluate(pr, rec, x0)
    generations = 0
    while rec.sims + lam * pr.n <= budget_sims and not es.stop():
        xs = es.ask()
        fs = []
        for x in xs:
            c, feas = _evaluate(pr, rec, np.asarray(x))
            c = c if math.isfinite(c) else INFEASIBLE
            fs.append(c if feas else c + INFEASIBLE)
        es.tell(xs, fs)
        generations += 1
    return rec.result("cmaes", seed=seed, sigma0=sigma0, popsize=lam, generations=generations,
                      stop=dict(es.stop()))


class _Stop(Exception):
    pass


def _recording(rec: Recorder, ratio: float):
    """An ``on_eval`` callback (:func:`tuning.optimize.tune`) that counts every evaluation in ``rec``;
    training evaluations also enter the best-so-far."""

    def seen(pr, kind, theta, out):
        _block(out)
        if kind == "scale":
            rec.add(pr.n)
            return
        if kind == "pg":  # per-plant gradients: as costly as one value-and-gradient
            rec.add(ratio * pr.n)
            return
        c, (_, m) = out[0] if kind == "vg" else out
        sims = (ratio if kind == "vg" else 1.0) * pr.n
        if pr.role == 0:
            rec.add(sims, theta, c, _feasible(m))
        else:
            rec.add(sims)

    return seen


def gradient(loaded, param, obj, settings: Settings, out: Path, *, budget_sims: float | None = None,
             scale: dict | None = None, ratio: float | None = None, problems: Problems | None = None) -> dict:
    """:func:`tuning.optimize.tune` with the accounting above.

    It stops after the last step that fits in ``budget_sims`` (a step costs at least one gradient);
    the result is then read from the tuner's checkpoint after that step, as a resumed run would
    see it. ``tune`` itself stops at a step whose every candidate was rejected (``stopped =
    "stuck"``). ``scale`` fixes the objective's normalisation (so runs from different starts
    minimise the same function); ``ratio`` defaults to :func:`grad_ratio` measured here on the
    training batch. ``problems``: the caller's store of compiled Problems (:class:`tuning.optimize.Problems`),
    shared with ``tune``; by default one of this call's own.
    """
    problems = Problems() if problems is None else problems
    train = problems.get(loaded, param, obj, settings.samples, 0, settings.grad, settings.secant_h)  # tune()'s own
    val = problems.get(loaded, param, obj, settings.val_samples, 1, settings.grad, settings.secant_h)
    theta0 = param.from_gains(loaded.case.gains, train.kb, train.e1_0)
    train.scale = dict(scale) if scale is not None else train.set_scale(theta0)
    val.scale = train.scale
    if ratio is None:
        timing = grad_ratio(train, theta0)
    else:
        timing = {"ratio": float(ratio)}
        _block(train.value_and_grad(theta0))  # compile outside the clock
    _block(val.cost(theta0))
    rec = Recorder()
    out = Path(out)
    stopped = None

    def stop(step, cost, con, gnorm):
        nonlocal stopped
        if budget_sims is not None and rec.sims + timing["ratio"] * train.n > budget_sims:
            stopped = "budget"
            raise _Stop

    seen = _recording(rec, timing["ratio"])
    rec.start()
    try:
        res = tune(loaded, param, obj, settings, out, progress=stop, scale=scale, on_eval=seen, problems=problems)
        stopped = res["stopped"]
    except _Stop:
        res = _from_checkpoint(out / "checkpoint.npz")
        last_entry = res["history"][-1]
        if "val_cost" not in last_entry:  # validate the last iterate, as tune() does at its last step
            vc, (_, vm) = val.cost(jnp.asarray(res["theta"]), on_eval=seen)
            nb = int(np.sum(np.asarray(breached(vm))))
            best_nb = next((e["val_breached"] + e.get("screen_breached", 0) for e in res["history"]
                            if e["step"] == res["best_step"] and "val_breached" in e), 0)
            if (nb, float(vc)) < (best_nb, res["best_val"]):
                res.update(best_theta=res["theta"], best_val=float(vc), best_step=last_entry["step"])
    return rec.result("gradient", timing=timing, stopped=stopped, stopped_by_budget=stopped == "budget",
                      tuner_best_theta=np.asarray(res["best_theta"]).tolist(), tuner_best_val=float(res["best_val"]),
                      tuner_best_step=int(res["best_step"]), tuner_history=res["history"],
                      theta0=np.asarray(theta0).tolist(), scale=train.scale)


def _from_checkpoint(path: Path) -> dict:
    import json

    with np.load(path, allow_pickle=False) as z:
        return {"theta": z["theta"], "best_theta": z["best_theta"], "best_val": float(z["best_val"]),
                "best_step": int(z["best_step"]),
                "history": json.loads(str(z["history"]))}
