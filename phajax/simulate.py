"""The closed loop as one jit-compiled scan: measure → observe → control → integrate.

Continuous-time semantics (as the paper's Simulink run): the control law is evaluated inside
every stage of a fixed-step classical RK4, and the observer and controller states are integrated
with the plant as one ODE. The outer scan runs over the output samples (every
``config.sample_dt``, the paper's T_s = 1 ms); each sample interval holds ``n_sub`` RK4 steps.

Written for one trajectory; batch with ``jax.vmap`` over a :class:`Case` whose varying leaves
carry a leading batch axis (``in_axes`` a Case of 0 / None, so that what is shared stays unbatched).

Speed notes (docs/performance.md): RK4 runs on the loop state flattened into one vector, the
run's constants and observer gains are computed once outside the scan, the reference is
evaluated once per sample interval for all its stage times, and the step counter is carried in
the scan state.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from . import plant as plant_mod
from .controllers import for_gains
from .observers import OBSERVERS, observer_gains
from .params import Constants, ModelParams, PlantParams, coefficients_at, constants
from .plant import PlantState
from .references import Reference
from .signals import Measurement

SMOOTH_P = 16  # exponent of the p-norms used as smooth maxima (for tuning): ||x||_p >= max|x|
DEFAULT_DT = 2.5e-4  # [s]; chosen by the convergence study in docs/convergence.md


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Case:
    """Everything numeric that defines one closed-loop run: a pytree, so it vmaps and differentiates.

    ``gains`` is the Gains NamedTuple of one controller (its type picks the control law).
    ``kb`` [m] is the tracking-error bound of eq. (11); ``x0`` the plant's initial state.
    """

    plant: PlantParams
    model: ModelParams
    reference: Reference
    gains: object
    kb: jnp.ndarray
    x0: PlantState


@dataclasses.dataclass(frozen=True)
class SimConfig:
    """Static settings: changing one recompiles.

    T: horizon [s]; dt: RK4 step [s]; sample_dt: output and metric sampling period [s], a whole
    multiple of dt; window: (t0, t1) [s] over which MAX, ISE and ITAE are taken, samples with
    t0 < t ≤ t1; observer: ``"derivative"`` (default) or ``"printed"`` reading of eq. (16);
    checkpoint: samples per rematerialised segment for reverse-mode gradients (0: none; see
    :func:`checkpoint_segment` for a √N choice).
    """

    T: float = 20.0
    dt: float = DEFAULT_DT
    sample_dt: float = 1e-3
    window: tuple = (16.0, 20.0)
    observer: str = "derivative"
    checkpoint: int = 0  # samples per jax.checkpoint segment for reverse-mode gradients (0: off)

    def __post_init__(self):
        for key in ("T", "dt", "sample_dt"):
            v = getattr(self, key)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"sim.{key} = {v!r} must be a finite number > 0")
        if self.dt > self.sample_dt * (1 + 1e-12):
            raise ValueError(f"sim.dt = {self.dt!r} must not exceed sim.sample_dt = {self.sample_dt!r}")
        if abs(self.n_sub * self.dt - self.sample_dt) > 1e-9 * self.sample_dt:
            raise ValueError(f"sim.dt = {self.dt!r} must divide sim.sample_dt = {self.sample_dt!r} into whole steps")
        if abs(self.n_samples * self.sample_dt - self.T) > 1e-9 * self.T:
            raise ValueError(f"sim.T = {self.T!r} must be a whole number of samples of {self.sample_dt!r} s")
        t0, t1 = self.window
        if not (0.0 <= t0 < t1 <= self.T * (1 + 1e-12)):
            raise ValueError(f"sim.window = {list(self.window)!r} must satisfy 0 <= t0 < t1 <= T = {self.T!r}")
        if not (isinstance(self.checkpoint, int) and self.checkpoint >= 0
                and (self.checkpoint == 0 or self.n_samples % self.checkpoint == 0)):
            raise ValueError(f"sim.checkpoint = {self.checkpoint!r} must be 0 or divide the {self.n_samples} samples")
        if self.observer not in OBSERVERS:
            raise ValueError(f"sim.observer = {self.observer!r} is not known; allowed: {', '.join(OBSERVERS)}")

    @property
    def n_sub(self) -> int:
        return max(1, round(self.sample_dt / self.dt))

    @property
    def n_samples(self) -> int:
        return round(self.T / self.sample_dt)

    @property
    def window_samples(self) -> tuple[int, int]:
        return round(self.window[0] / self.sample_dt), round(self.window[1] / self.sample_dt)


def checkpoint_segment(n_samples: int) -> int:
    """The divisor of ``n_samples`` nearest √n_samples: segments × samples per segment ≈ minimal memory."""
    best = 1
    for d in range(1, n_samples + 1):
        if n_samples % d == 0 and abs(d - math.sqrt(n_samples)) < abs(best - math.sqrt(n_samples)):
            best = d
    return best


class LoopState(NamedTuple):
    """The state of the closed-loop ODE, integrated as one by RK4."""

    plant: PlantState
    observer: object  # observers.DerivativeState or PrintedState
    controller: object  # () or the law's own state (BDC: dynamic-surface filters)


class Signals(NamedTuple):
    """Outputs of the loop at one instant (all SI)."""

    yd: jnp.ndarray
    e1: jnp.ndarray  # y − y_d [m]
    e2: jnp.ndarray  # ẏ − ẏ_d [m/s]
    u: jnp.ndarray  # [V]
    d1: jnp.ndarray  # mismatched uncertainty as the DOB's model sees it, ẋ2 − a1·x3 [m/s²]
    d1_hat: jnp.ndarray
    d2: jnp.ndarray  # matched uncertainty as the DOB's model sees it, ε·ẋ3 − (b1u − b2x2 − b3x3) [1/s]
    d2_hat: jnp.ndarray
    parts: dict  # the law's named internal signals
    barrier_ratio: Optional[jnp.ndarray]  # |s|/ρ for SPC, None otherwise


class Prepared(NamedTuple):
    """What the loop needs that does not change along a run, computed once outside the scan."""

    plant: Constants  # the plant's true coefficient constants
    model: Constants  # the controller's (mismatched) ones
    l1: jnp.ndarray  # DOB gains [1/s], eq. (19)
    l2: jnp.ndarray


def prepare(case: Case) -> Prepared:
    km = constants(case.model.nominal, case.model.mismatch)
    l1, l2 = observer_gains(coefficients_at(km, 0.0), case.gains.h1, case.gains.h2)
    return Prepared(constants(case.plant), km, l1, l2)


def loop_rhs(case: Case, observer, t, x: LoopState, ref=None, prep: Prepared | None = None):
    """Time derivative of the closed loop and its output signals at (t, x).

    ``ref`` is the reference sample at ``t`` and ``prep`` the run's constants; the scan passes both
    precomputed, a caller may leave them to be computed here.
    """
    law = for_gains(case.gains)
    if prep is None:
        prep = prepare(case)
    if ref is None:
        ref = case.reference(t)
    p = x.plant
    meas = Measurement(y=p.x1, v=p.x2, dp=p.x3)  # full-state measurement in the core
    c = coefficients_at(prep.model, meas.y)
    g = case.gains
    est = observer.estimates(c, prep.l1, prep.l2, x.observer, meas)
    out = law.law(g, c, x.controller, meas, ref, est)
    dplant = plant_mod.rhs(case.plant, t, p, out.u, coefficients_at(prep.plant, p.x1))
    dobs = observer.rhs(c, prep.l1, prep.l2, x.observer, meas, out.u, est)
    sig = Signals(
        yd=ref.yd,
        e1=meas.y - ref.yd,
        e2=meas.v - ref.yd1,
        u=out.u,
        d1=dplant.x2 - c.a1 * p.x3,
        d1_hat=est.d1_hat,
        d2=c.eps * dplant.x3 - (c.b1 * out.u - c.b2 * p.x2 - c.b3 * p.x3),
        d2_hat=est.d2_hat,
        parts=out.parts,
        barrier_ratio=out.barrier_ratio,
    )
    return LoopState(dplant, dobs, out.state_dot), sig


def initial_state(case: Case, observer) -> LoopState:
    law = for_gains(case.gains)
    prep = prepare(case)
    p = case.x0
    meas = Measurement(y=p.x1, v=p.x2, dp=p.x3)
    c = coefficients_at(prep.model, meas.y)
    g = case.gains
    obs = observer.init(c, prep.l1, prep.l2, meas)
    est = observer.estimates(c, prep.l1, prep.l2, obs, meas)
    ctrl = law.init(g, c, meas, case.reference(jnp.zeros_like(p.x1)), est)
    return LoopState(p, obs, ctrl)


def _axpy(a, dx, x):
    return jax.tree.map(lambda xi, di: xi + a * di, x, dx)


def rk4_step(f, t, x, dt, refs):
    """One classical RK4 step of dx/dt = f(t, x, ref)[0]; also returns the outputs at (t, x).

    ``refs`` are the reference samples at t, t + dt/2 and t + dt.
    """
    r0, rh, r1 = refs
    k1, sig = f(t, x, r0)
    k2, _ = f(t + 0.5 * dt, _axpy(0.5 * dt, k1, x), rh)
    k3, _ = f(t + 0.5 * dt, _axpy(0.5 * dt, k2, x), rh)
    k4, _ = f(t + dt, _axpy(dt, k3, x), r1)
    x_new = jax.tree.map(lambda xi, a, b, c, d: xi + dt / 6.0 * (a + 2.0 * b + 2.0 * c + d), x, k1, k2, k3, k4)
    return x_new, sig


class Status(NamedTuple):
    """Running checks, updated at every sample instant (times in s; +inf means never)."""

    first_violation: jnp.ndarray  # first t with |e1| ≥ kb
    first_breach: jnp.ndarray  # first t with |s| ≥ ρ (SPC)
    max_ratio: jnp.ndarray  # max |s|/ρ so far (SPC)
    finite: jnp.ndarray  # every state so far finite and in the model's domain (chamber volumes > 0);
    # a sample interval that ends otherwise is rejected and the state held from then on


class Accum(NamedTuple):
    """Metrics over the window, accumulated at the sample instants (SI)."""

    max_abs_e1: jnp.ndarray  # [m]
    ise: jnp.ndarray  # Σ e1²·Ts [m²·s]
    itae: jnp.ndarray  # Σ |e1|·(i·Ts)·Ts, i counted from the window start [m·s²]
    max_abs_u: jnp.ndarray  # over the whole run [V]
    peak_abs_e1: jnp.ndarray  # max |e1| over the whole run [m]
    effort: jnp.ndarray  # Σ u²·Ts over the window [V²·s]
    pn_e1: tuple  # streaming p-norm of |e1|/kb over the run: (running max, Σ (x/max)^p)
    pn_s: tuple  # the same for |s|/ρ (zeros for a law without a barrier)


def _pnorm_update(state, x):
    """Streaming ||x||_p: carry the running max m and Σ (x_i/m)^p, so nothing overflows."""
    m, acc = state
    m_new = jnp.maximum(m, x)
    safe = jnp.where(m_new > 0, m_new, 1.0)
    return m_new, acc * (m / safe) ** SMOOTH_P + (x / safe) ** SMOOTH_P


def _pnorm(state):
    m, acc = state
    return m * jnp.where(acc > 0, acc, 1.0) ** (1.0 / SMOOTH_P)


class Carry(NamedTuple):
    # evolving state
    k: jnp.ndarray  # RK4 step counter; t = k·dt
    x: LoopState
    # statistics
    status: Status
    accum: Accum


class Metrics(NamedTuple):
    """Per-trajectory results (SI; :func:`phajax.metrics.report` converts to the paper's mm)."""

    max_abs_e1: jnp.ndarray  # MAX, eq. (80) [m]
    ise: jnp.ndarray  # ISE, eq. (81) [m²·s]
    itae: jnp.ndarray  # ITAE, eq. (82) read as Σ|e1|·(i·Ts)·Ts [m·s²]
    max_abs_u: jnp.ndarray  # [V]
    peak_abs_e1: jnp.ndarray  # max |e1| over the whole run [m] (MAX is over the window only)
    effort: jnp.ndarray  # Σ u²·Ts over the window [V²·s]
    soft_e1_ratio: jnp.ndarray  # ||e1/kb||_p over the run's samples, p = SMOOTH_P (>= max |e1|/kb)
    soft_s_ratio: Optional[jnp.ndarray]  # ||s/ρ||_p (SPC only)
    violated: jnp.ndarray  # |e1| ≥ kb at some sample
    first_violation_s: jnp.ndarray  # +inf if never
    barrier_breached: Optional[jnp.ndarray]  # |s| ≥ ρ at some step (SPC only, else None)
    first_breach_s: Optional[jnp.ndarray]
    max_s_over_rho: Optional[jnp.ndarray]
    finite: jnp.ndarray  # the state stayed finite and in the model's domain; if not, it was held


class Trajectory(NamedTuple):
    """Signals at the sample instants t = 0, Ts, …, T (SI)."""

    t: jnp.ndarray
    y: jnp.ndarray
    v: jnp.ndarray
    x3: jnp.ndarray
    signals: Signals


class Result(NamedTuple):
    trajectory: Optional[Trajectory]
    metrics: Metrics


def _all_finite(tree) -> jnp.ndarray:
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in leaves]))


def _update_status(st: Status, t, sig: Signals, kb, ok) -> Status:
    viol = jnp.abs(sig.e1) >= kb
    first_violation = jnp.where(viol & jnp.isinf(st.first_violation), t, st.first_violation)
    if sig.barrier_ratio is None:
        first_breach, max_ratio = st.first_breach, st.max_ratio
    else:
        br = sig.barrier_ratio
        first_breach = jnp.where((br >= 1.0) & jnp.isinf(st.first_breach), t, st.first_breach)
        max_ratio = jnp.maximum(st.max_ratio, br)
    return Status(first_violation, first_breach, max_ratio, st.finite & ok)


def _accumulate(acc: Accum, i, sig: Signals, config: SimConfig, kb) -> Accum:
    i0, i1 = config.window_samples
    ts = config.sample_dt
    w = (i > i0) & (i <= i1)
    ae = jnp.abs(sig.e1)
    ratio_s = jnp.zeros_like(ae) if sig.barrier_ratio is None else sig.barrier_ratio
    return Accum(
        max_abs_e1=jnp.where(w, jnp.maximum(acc.max_abs_e1, ae), acc.max_abs_e1),
        ise=acc.ise + jnp.where(w, sig.e1**2 * ts, 0.0),
        itae=acc.itae + jnp.where(w, ae * (i - i0).astype(ae.dtype) * ts * ts, 0.0),
        max_abs_u=jnp.maximum(acc.max_abs_u, jnp.abs(sig.u)),
        peak_abs_e1=jnp.maximum(acc.peak_abs_e1, ae),
        effort=acc.effort + jnp.where(w, sig.u**2 * ts, 0.0),
        pn_e1=_pnorm_update(acc.pn_e1, ae / kb),
        pn_s=_pnorm_update(acc.pn_s, ratio_s),
    )


def canonical(case: Case) -> Case:
    """Every leaf as a strongly typed float array (the default float: float64 with x64 on).

    Python floats and weakly typed arrays would otherwise each compile their own version.
    """
    dtype = jnp.result_type(float)
    return jax.tree.map(lambda x: jnp.asarray(x, dtype=dtype), case)


def simulate(case: Case, config: SimConfig = SimConfig(), *, save: bool = True) -> Result:
    """Simulate one closed loop (jit-compiled; ``config`` and ``save`` are static).

    ``save=False`` keeps only the metrics, for large batches. Batch with ``jax.vmap``.
    """
    return _simulate(canonical(case), config, save=save)


@partial(jax.jit, static_argnames=("config", "save"))
def _simulate(case: Case, config: SimConfig, *, save: bool) -> Result:
    observer = OBSERVERS[config.observer]
    dt = config.dt
    prep = prepare(case)
    # RK4 runs on the loop state flattened into one vector: XLA then fuses each stage's update
    # into one multi-output kernel instead of recomputing the stage once per state component
    x0_tree = initial_state(case, observer)
    x0, unravel = ravel_pytree(x0_tree)

    def f(t, xv, ref=None):
        dx, sig = loop_rhs(case, observer, t, unravel(xv), ref, prep)
        return ravel_pytree(dx)[0], sig

    dtype = case.x0.x1.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    zero = jnp.zeros((), dtype)
    status0 = Status(inf, inf, zero, jnp.asarray(True))
    accum0 = Accum(zero, zero, zero, zero, zero, zero, (zero, zero), (zero, zero))

    n_sub = config.n_sub

    def sample(c: Carry, _):
        i = c.k // n_sub  # the sample index, from the step counter carried in the state
        # the reference at every RK4 stage time of this sample interval, in one vector evaluation
        stage_t = (c.k.astype(dtype) + 0.5 * jnp.arange(2 * n_sub + 1, dtype=dtype)) * dt
        refs = case.reference(stage_t)

        def step(j, x):
            j = jnp.asarray(j)  # a Python int when jit is disabled
            pick = lambda m: jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, 2 * j + m, keepdims=False), refs)  # noqa: E731
            return rk4_step(f, stage_t[0] + j.astype(dtype) * dt, x, dt, (pick(0), pick(1), pick(2)))

        # first sub-step peeled: its stage-1 outputs are the sample at t = i·Ts
        x_i = c.x
        x, sig = step(jnp.asarray(0), x_i)
        x = jax.lax.fori_loop(1, n_sub, lambda j, xx: step(j, xx)[0], x)
        # a state that is non-finite or outside the model's domain (a chamber volume <= 0) is
        # rejected: the loop holds the last good sample from then on and says so
        x1 = unravel(x).plant.x1
        ok = _all_finite(x) & (prep.plant.V01 + prep.plant.A * x1 > 0) & (prep.plant.V02 - prep.plant.A * x1 > 0)
        x = jax.tree.map(lambda a, b: jnp.where(ok, a, b), x, x_i)
        t_i = c.k.astype(dtype) * dt
        status = _update_status(c.status, t_i, sig, case.kb, ok)
        accum = _accumulate(c.accum, i, sig, config, case.kb)
        out = (unravel(x_i).plant, sig) if save else None
        return Carry(c.k + config.n_sub, x, status, accum), out

    carry0 = Carry(jnp.asarray(0), x0, status0, accum0)
    k = config.checkpoint
    if k:
        # reverse-mode memory ~ (segments + samples per segment) instead of samples: each
        # segment's inner scan is recomputed in the backward pass (jax.checkpoint)
        segment = jax.checkpoint(lambda c, _: jax.lax.scan(sample, c, None, length=k))
        carry, outs = jax.lax.scan(segment, carry0, None, length=config.n_samples // k)
        outs = jax.tree.map(lambda a: a.reshape((config.n_samples,) + a.shape[2:]), outs)
    else:
        carry, outs = jax.lax.scan(sample, carry0, None, length=config.n_samples)
    # the final instant t = T: outputs and checks without a further step
    t_end = carry.k.astype(dtype) * dt
    _, sig_end = f(t_end, carry.x)
    status = _update_status(carry.status, t_end, sig_end, case.kb, jnp.asarray(True))
    accum = _accumulate(carry.accum, jnp.asarray(config.n_samples), sig_end, config, case.kb)

    has_barrier = sig_end.barrier_ratio is not None
    metrics = Metrics(
        max_abs_e1=accum.max_abs_e1,
        ise=accum.ise,
        itae=accum.itae,
        max_abs_u=accum.max_abs_u,
        peak_abs_e1=accum.peak_abs_e1,
        effort=accum.effort,
        soft_e1_ratio=_pnorm(accum.pn_e1),
        soft_s_ratio=_pnorm(accum.pn_s) if has_barrier else None,
        violated=~jnp.isinf(status.first_violation),
        first_violation_s=status.first_violation,
        barrier_breached=~jnp.isinf(status.first_breach) if has_barrier else None,
        first_breach_s=status.first_breach if has_barrier else None,
        max_s_over_rho=status.max_ratio if has_barrier else None,
        finite=status.finite & _all_finite(sig_end),
    )
    if not save:
        return Result(None, metrics)
    plants, sigs = outs
    plants = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), plants, unravel(carry.x).plant)
    sigs = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), sigs, sig_end)
    t = jnp.arange(config.n_samples + 1, dtype=dtype) * config.sample_dt
    traj = Trajectory(t=t, y=plants.x1, v=plants.x2, x3=plants.x3, signals=sigs)
    return Result(traj, metrics)
