"""Gradient-based gain tuning with optax through the differentiable closed loop.

One run:

* a **training batch** of plants drawn from the case's ``[uncertainty]`` (indices 0…S−1 of its
  seed) and a **validation batch** (indices 0…V−1 of seed + 1), both fixed for the whole run
  (common random numbers: every iterate is judged on the same plants); without ``[uncertainty]``
  both are the nominal plant;
* Adam with gradient clipping and a cosine learning-rate decay (optax), on θ of
  :mod:`tuning.parameterisation`;
* every candidate step is checked on the training batch, by its cost alone (one simulation per
  plant; the gradient is computed only at the candidate that is accepted): if any plant leaves kb,
  breaches the barrier or goes non-finite, the step is halved (up to ``max_halvings`` times), so an
  accepted iterate never breaches on the training batch. If the start breaches on some training
  plants, a candidate that lowers the mean constraint term is accepted. A step whose every
  candidate is rejected ends the run (``stopped = "stuck"``): θ and the optimiser state are
  unchanged, so the next step would retry the identical update;
* validation every ``val_every`` steps; the result is the validated iterate with the fewest
  validation plants breaching, then the lowest validation cost; early stop after ``patience``
  validations without improvement;
* the whole state is checkpointed atomically after every step, so ``resume`` continues a killed
  run and ends with the same gains as an uninterrupted one.

This is the tuner of issue 5, kept for comparison with the scenario tuner (:mod:`tuning.scenario`,
``phajax tune``'s default). Four acceptance rules added to it later were removed in issue 12, each
after its measurement (docs/tuning_study.md, section 1): ``breached = "carry"`` and the exploded-
gradient mask it used, screening with promotion into the training batch, and the screening
safeguard. None brought the held-out breaches of 10,000 plants to 0 (12–340 against the paper
gains' 0); the scenario tuner's constraints on every scenario, cutting planes and phase I do what
they were for, and reach 0.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from phajax import uncertainty as unc
from phajax.case import LoadedCase
from phajax.errors import CaseError, choice, nonneg_whole, number, positive, positive_whole
from phajax.io import write_npz
from phajax.batches import metrics_fn, noise_keys
from phajax.simulate import SimConfig, checkpoint_segment

from .objective import Objective, aggregate, breached, per_plant_cost, terms
from .parameterisation import Parameterisation


GRADS = ("auto", "fwd", "rev", "secant")

# Value + gradient of the 20 s objective as a multiple of one forward run, with 6 parameters, by
# batch size: (forward mode, reverse mode by the fused adjoint). Measured by
# ``python -m benchmarks.bench_grad`` (docs/performance.md, "The fused discrete adjoint");
# ``grad = "auto"`` picks from it.
GRAD_COST_6 = {1: (5.01, 28.0), 8: (15.1, 18.7), 16: (12.1, 15.7), 32: (12.4, 13.7), 64: (12.5, 11.1), 256: (11.6, 8.37)}


def pick_grad(plants: int, params: int) -> str:
    """``"fwd"`` or ``"rev"``, whichever :data:`GRAD_COST_6` makes cheaper for this many plants and
    parameters: forward mode's tangent part scaled by params/6 (one tangent per parameter),
    reverse mode's independent of the parameter count; linear in log(plants) between the measured
    batch sizes, the end rows beyond them."""
    ns = sorted(GRAD_COST_6)
    x = min(max(plants, ns[0]), ns[-1])
    hi = next(n for n in ns if n >= x)
    lo = max(n for n in ns if n <= x)
    w = 0.0 if hi == lo else (np.log(x) - np.log(lo)) / (np.log(hi) - np.log(lo))
    fwd, rev = ((1 - w) * a + w * b for a, b in zip(GRAD_COST_6[lo], GRAD_COST_6[hi]))
    fwd = 1.0 + (fwd - 1.0) * params / 6.0
    return "rev" if rev < fwd else "fwd"


@dataclass(frozen=True)
class Settings:
    steps: int = 30
    samples: int = 4
    val_samples: int = 8
    lr: float = 0.05
    clip: float = 1.0
    val_every: int = 5
    patience: int = 4
    max_halvings: int = 5
    grad: str = "auto"  # "auto" (fwd or rev by pick_grad's measured table), "fwd" (jacfwd), "rev" (the fused
    # adjoint, checkpointed) or "secant" (central differences of step secant_h in θ: the virtual rig's default, cheaper there per
    # step than fwd for the same gains, docs/tuning.md)
    secant_h: float = 0.03

    def __post_init__(self):  # checks only: the fields keep the types given (they enter the checkpoint's meta)
        nonneg_whole("tuning.max_halvings", self.max_halvings)
        for k in ("steps", "samples", "val_samples", "val_every", "patience"):
            positive_whole(f"tuning.{k}", getattr(self, k))
        positive("tuning.lr", self.lr)
        choice("tuning.grad", self.grad, GRADS)
        number("tuning.secant_h", self.secant_h, lo=0.0, hi=1.0, lo_open=True, what="a step in log gain")


def _uncertain(loaded: LoadedCase) -> bool:
    return bool(loaded.uncertainty) and bool(set(loaded.uncertainty) - {"seed", "method"})


def _members(n: int, seed_offset: int, extra=()) -> tuple:
    """The batch's plants as (seed offset, index) pairs: indices 0…n−1 of seed + seed_offset, then ``extra``."""
    return tuple((seed_offset, i) for i in range(n)) + tuple((int(o), int(i)) for o, i in extra)


def _batch(loaded: LoadedCase, members: tuple):
    if not _uncertain(loaded):
        one = jax.tree.map(lambda x: jnp.asarray(x)[None], loaded.case)
        return one, jax.tree.map(lambda _: 0, loaded.case), 1
    spec = unc.parse(loaded.uncertainty, loaded.case)
    parts = []
    for off in sorted({o for o, _ in members}):
        idx = np.asarray([i for o, i in members if o == off])
        parts.append((off, idx, unc.draw(unc.Spec(spec.dists, spec.seed + off, "random"), idx, len(idx))))
    # in the order of ``members`` (a random design's sample depends only on its seed and index)
    pos = {(off, int(i)): (k, j) for k, (off, idx, _) in enumerate(parts) for j, i in enumerate(idx)}
    values = {key: np.asarray([parts[pos[m][0]][2][key][pos[m][1]] for m in members]) for key in parts[0][2]}
    b = unc.apply(loaded.case, values)
    return b.case, b.in_axes, len(members)


def _runner(loaded: LoadedCase, config: SimConfig, grad: str):
    """(case, key) -> Metrics: the library's one entry (phajax.batches.metrics_fn), simulation or rig."""
    if loaded.rig is not None and grad == "rev":
        raise CaseError(f"tuning.grad = {grad!r}: the virtual rig has no checkpointed reverse mode; use 'fwd' or 'secant'")
    return metrics_fn(config, loaded.rig)


def _keys(loaded: LoadedCase, members: tuple):
    """The rig's noise key of each training plant (phajax.batches.noise_keys, per seed offset)."""
    seed = 0 if loaded.rig is None else loaded.rig.seed
    return jnp.concatenate([noise_keys(seed, [i], off) for off, i in members])


class Problem:
    """The differentiable cost of θ on a fixed batch of plants."""

    def __init__(self, loaded: LoadedCase, param: Parameterisation, obj: Objective, n: int, seed_offset: int,
                 grad: str = "fwd", secant_h: float = 0.03, extra: tuple = ()):
        self.loaded, self.param, self.obj = loaded, param, obj
        cfg = loaded.config
        self.members = _members(n, seed_offset, extra) if _uncertain(loaded) else ((seed_offset, 0),)
        if grad == "auto":
            grad = "fwd" if loaded.rig is not None else pick_grad(len(self.members), len(param.names))
        self.grad = grad
        self.config = dataclasses.replace(cfg, checkpoint=checkpoint_segment(cfg.n_samples) if grad == "rev" else 0)
        self.batch, self.axes, self.n = _batch(loaded, self.members)
        run = _runner(loaded, self.config, grad)
        # the noise seeds of a rig case, fixed per plant for the run (common random numbers);
        # the validation batch's are disjoint from the training batch's
        self.keys = _keys(loaded, self.members)
        c = loaded.case
        self.kb = c.kb
        self.e1_0 = c.x0.x1 - c.reference(jnp.asarray(0.0)).yd
        self.scale = None

        def metrics(theta):
            gains = param.to_gains(theta, self.kb, self.e1_0)
            case = dataclasses.replace(self.batch, gains=gains)
            axes = dataclasses.replace(self.axes, gains=jax.tree.map(lambda _: None, gains))
            return jax.vmap(run, in_axes=(axes, 0))(case, self.keys)

        def per_plant(theta, scale):
            m = metrics(theta)
            t = terms(m, obj.margin)
            return per_plant_cost(t, obj, scale), (t, m)

        def cost(theta, scale):
            c, aux = per_plant(theta, scale)
            return aggregate(c, obj), aux

        self._metrics = jax.jit(metrics)
        self._cost = jax.jit(cost)
        if grad == "rev":
            self._vg = jax.jit(jax.value_and_grad(cost, has_aux=True))
        elif grad == "secant":
            def vg(theta, scale):
                c0, aux = cost(theta, scale)
                steps = secant_h * jnp.eye(theta.size, dtype=theta.dtype)
                c = jax.vmap(lambda th: cost(th, scale)[0])(jnp.concatenate([theta + steps, theta - steps]))
                return (c0, aux), (c[: theta.size] - c[theta.size:]) / (2.0 * secant_h)
            self._vg = jax.jit(vg)
        else:
            def vg(theta, scale):
                val, aux = cost(theta, scale)
                return (val, aux), jax.jacfwd(lambda th: cost(th, scale)[0])(theta)
            self._vg = jax.jit(vg)

    @property
    def role(self) -> int:
        """The seed offset of the batch's first plant: 0 training, 1 validation."""
        return self.members[0][0]

    def _seen(self, kind, theta, out, on_eval):
        if on_eval is not None:
            on_eval(self, kind, theta, out)
        return out

    # Every evaluation takes ``on_eval``: a callable f(problem, kind, theta, out), kind one of "cost",
    # "vg", "scale", told of the evaluation and its result (tuning.baselines counts simulations
    # through it). None: nobody is told.

    def set_scale(self, theta, *, on_eval=None):
        out = self._cost(theta, {k: 1.0 for k in ("ise", "itae", "smooth_max", "effort")})
        t = self._seen("scale", theta, out, on_eval)[1][0]
        self.scale = {k: float(jnp.maximum(jnp.mean(t[k]), 1e-30)) for k in ("ise", "itae", "smooth_max", "effort")}
        return self.scale

    def value_and_grad(self, theta, *, on_eval=None):
        """The cost and its gradient."""
        return self._seen("vg", theta, self._vg(theta, self.scale), on_eval)

    def cost(self, theta, *, on_eval=None):
        return self._seen("cost", theta, self._cost(theta, self.scale), on_eval)


class Problems:
    """Compiled :class:`Problem` s by their inputs, owned by the caller: a study, a test module or
    one :func:`tune` call makes one and passes it on, so that the same batch asked for twice (a
    resumed run, a study that tunes and then evaluates) compiles once. Nothing is kept between
    callers; more than ``maxsize`` entries empty the store (each holds compiled functions)."""

    def __init__(self, maxsize: int = 8):
        self.maxsize = maxsize
        self._store: dict = {}

    def get(self, loaded, param, obj, n, seed_offset, grad, secant_h=0.03, extra=()) -> Problem:
        """The Problem for these inputs: the stored one, or a new one (then stored)."""
        extra = tuple((int(o), int(i)) for o, i in extra)
        key = (json.dumps(loaded.raw, sort_keys=True, default=str), param.controller,
               tuple(sorted(param.bounds.items())), tuple(sorted(obj.weights.items())), obj.margin, obj.aggregate,
               obj.alpha, n, seed_offset, grad, secant_h, extra)
        if key not in self._store:
            if len(self._store) > self.maxsize:
                self._store.clear()
            self._store[key] = Problem(loaded, param, obj, n, seed_offset, grad, secant_h, extra)
        return self._store[key]

    def __len__(self) -> int:
        return len(self._store)


def _summary(t) -> dict:
    return {k: float(jnp.mean(v)) for k, v in t.items()}


def tune(loaded: LoadedCase, param: Parameterisation, obj: Objective, settings: Settings, out: Path,
         *, resume: bool = False, progress=None, scale: dict | None = None, on_eval=None,
         problems: Problems | None = None) -> dict:
    """Run (or resume) the tuner; writes out/checkpoint.npz and returns the history and best θ.

    ``scale`` fixes the objective's normalisation (a term's divisor, by name); by default each
    term is divided by its mean at the starting gains on the training batch. Runs from different
    starts minimise the same function only with the same ``scale``. ``on_eval(problem, kind, theta,
    out)`` is told of every evaluation the run makes (:meth:`Problem.cost` and the others).
    ``problems``: where the run's Problems come from (a caller's :class:`Problems`, to reuse its
    compilations); by default a store of the run's own."""
    problems = Problems() if problems is None else problems
    train = problems.get(loaded, param, obj, settings.samples, 0, settings.grad, settings.secant_h)
    val = problems.get(loaded, param, obj, settings.val_samples, 1, settings.grad, settings.secant_h)
    theta0 = param.from_gains(loaded.case.gains, train.kb, train.e1_0)
    if scale is None:
        scale = train.set_scale(theta0, on_eval=on_eval)
    else:
        scale = train.scale = {k: float(scale[k]) for k in ("ise", "itae", "smooth_max", "effort")}
    val.scale = scale
    sched = optax.cosine_decay_schedule(settings.lr, settings.steps, alpha=0.1)
    opt = optax.chain(optax.clip_by_global_norm(settings.clip), optax.adam(sched))
    ckpt = Path(out) / "checkpoint.npz"
    meta = json.dumps({"controller": param.controller, "settings": settings.__dict__, "raw": loaded.raw,
                       "weights": obj.weights, "margin": obj.margin, "aggregate": obj.aggregate}, sort_keys=True,
                      default=str)
    stopped = None
    if resume and ckpt.exists():
        z = np.load(ckpt, allow_pickle=False)
        if str(z["meta"]) != meta:
            raise CaseError(f"--resume: {ckpt} belongs to a different case or settings; remove it or drop --resume")
        theta = jnp.asarray(z["theta"])
        with jax.numpy_dtype_promotion("standard"):
            structure = jax.tree.structure(opt.init(theta))
        opt_state = jax.tree.unflatten(structure, [jnp.asarray(z[f"opt_{i}"]) for i in range(int(z["n_opt"]))])
        step0 = int(z["step"])
        history = json.loads(str(z["history"]))
        best = (float(z["best_val"]), jnp.asarray(z["best_theta"]), int(z["best_step"]))
        since_best = int(z["since_best"])
        stopped = str(z["stopped"]) or None
    else:
        with jax.numpy_dtype_promotion("standard"):
            opt_state = opt.init(theta0)
        theta, step0, history = theta0, 0, []
        v0, (tv, vm0) = val.cost(theta0, on_eval=on_eval)
        best = (float(v0), theta0, 0)
        since_best = 0
        history.append({"step": 0, "val_cost": float(v0), "val_terms": _summary(tv),
                        "val_breached": int(jnp.sum(breached(vm0)))})
    best_breach = min([e["val_breached"] for e in history if e.get("step") == best[2] and "val_breached" in e] or [0])
    (cost, (t, m)), g = train.value_and_grad(theta, on_eval=on_eval)
    t_start = time.perf_counter()
    step = step0
    for step in range(step0 + 1, settings.steps + 1):
        if stopped:
            break
        gmax = float(jnp.max(jnp.abs(g)))
        gnorm = gmax * float(jnp.linalg.norm(g / gmax)) if 0 < gmax < np.inf else gmax  # no overflow
        cur_b = np.asarray(breached(m))
        cur_con = float(jnp.mean(t["constraint"]))
        with jax.numpy_dtype_promotion("standard"):  # optax mixes its int32 step count with floats
            updates, new_opt = opt.update(g, opt_state, theta)
        accepted, rejected_candidates = False, 0
        for h in range(settings.max_halvings + 1):
            cand = theta + 0.5 ** h * updates
            # the cost first (one simulation per plant); the gradient only for a candidate that passes
            c_cost, (c_t, c_m) = train.cost(cand, on_eval=on_eval)
            if _acceptable(c_cost, c_t, c_m, cur_b, cur_con):
                (c_cost, (c_t, c_m)), c_g = train.value_and_grad(cand, on_eval=on_eval)
                if _acceptable(c_cost, c_t, c_m, cur_b, cur_con) and bool(jnp.all(jnp.isfinite(c_g))):
                    accepted = True
                    break
            rejected_candidates += 1
        # an exploding gradient (the loop's tangents can grow without bound, docs/rig.md) is
        # recorded as null: JSON has no infinity
        entry = {"step": step, "cost": float(cost), "terms": _summary(t),
                 "grad_norm": gnorm if np.isfinite(gnorm) else None,
                 "gains": {k: float(v) for k, v in zip(param.names, param.to_gains(theta, train.kb, train.e1_0))},
                 "breached_candidates": rejected_candidates, "accepted": accepted}
        if accepted:
            theta, opt_state = cand, new_opt
            cost, t, m, g = c_cost, c_t, c_m, c_g
        else:
            # θ and the optimiser state are unchanged: the next step would retry the identical update
            stopped = entry["stopped"] = "stuck"
        if step % settings.val_every == 0 or step == settings.steps or stopped:
            vc, (vt, vm) = val.cost(theta, on_eval=on_eval)
            entry.update({"val_cost": float(vc), "val_terms": _summary(vt), "val_breached": int(jnp.sum(breached(vm)))})
            # best: fewest validation plants breaching, then the lowest validation cost
            if (entry["val_breached"], float(vc)) < (best_breach, best[0]):
                best, since_best, best_breach = (float(vc), theta, step), 0, entry["val_breached"]
            else:
                since_best += 1
        if since_best >= settings.patience and not stopped:
            stopped = entry["stopped"] = "patience"
        history.append(entry)
        _save(ckpt, theta, opt_state, step, history, best, since_best, meta, stopped)
        if progress is not None:
            progress(step, float(cost), float(jnp.mean(t["constraint"])), gnorm)
    return {"history": history, "best_theta": best[1], "best_val": best[0], "best_step": best[2],
            "theta": theta, "theta0": theta0, "scale": scale, "wall_s": time.perf_counter() - t_start, "last_step": step,
            "stopped": stopped, "train": train, "val": val}


def _acceptable(c_cost, c_t, c_m, cur_b, cur_con: float) -> bool:
    """A candidate is finite and breaches no training plant; from an iterate that breaches some, it
    lowers the mean constraint term."""
    if not bool(jnp.isfinite(c_cost)):
        return False
    c_b = np.asarray(breached(c_m))
    if not c_b.any():
        return True
    return bool(cur_b.any()) and float(jnp.mean(c_t["constraint"])) < cur_con


def _save(path, theta, opt_state, step, history, best, since_best, meta, stopped):
    leaves = jax.tree.leaves(opt_state)
    arrays = {"theta": np.asarray(theta), "step": np.asarray(step), "history": np.asarray(json.dumps(history)),
              "stopped": np.asarray(stopped or ""),
              "best_val": np.asarray(best[0]), "best_theta": np.asarray(best[1]), "best_step": np.asarray(best[2]),
              "since_best": np.asarray(since_best), "meta": np.asarray(meta), "n_opt": np.asarray(len(leaves))}
    arrays.update({f"opt_{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)})
    write_npz(path, arrays)
