"""The continuous-time closed loop: the skeleton of :mod:`phajax.skeleton` with ideal sensors and a
continuous hold, as one jit-compiled scan.

Public stages, for notebooks and analysis: :func:`init` (the loop state at t = 0), :func:`rhs`
(the closed loop's time derivative and signals at (t, x)), :func:`step` (one RK4 step) and
:func:`prepare` (a run's constants); :func:`simulate` runs the whole loop.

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
from .signals import Measurement, Signals
from .skeleton import (  # noqa: F401  (SMOOTH_P, Metrics, checkpoint_segment re-exported)
    ADJOINTS,
    SMOOTH_P,
    Metrics,
    Stats,
    Window,
    all_finite,
    checkpoint_segment,
    finish,
    hold_if_bad,
    in_domain,
    record,
    rk4_step,
    scan,
    start_stats,
)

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
    checkpoint: samples per checkpointed segment for reverse-mode gradients (0: none; see
    :func:`checkpoint_segment` for a √N choice); adjoint: how reverse mode runs backward with
    checkpoints, ``"fused"`` (the discrete adjoint of :func:`phajax.skeleton.fused_scan`, default)
    or ``"remat"`` (``jax.checkpoint`` segments, JAX's own scan transpose); bursts: carry a
    renormalised forward tangent of the loop state from 1 s before the window and report in
    ``Metrics.burst`` the smooth maximum over the window of its running finite-time Lyapunov exponent
    [1/s] (:func:`burst_stats`; forward mode only, so not with ``checkpoint``).
    """

    T: float = 20.0
    dt: float = DEFAULT_DT
    sample_dt: float = 1e-3
    window: tuple = (16.0, 20.0)
    observer: str = "derivative"
    checkpoint: int = 0  # samples per checkpointed segment for reverse-mode gradients (0: off)
    adjoint: str = "fused"  # with checkpoint > 0: "fused" discrete adjoint or "remat" (jax.checkpoint)
    bursts: bool = False  # also measure the loop's transient expansion over the window (Metrics.burst)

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
        if self.adjoint not in ADJOINTS:
            raise ValueError(f"sim.adjoint = {self.adjoint!r} is not known; allowed: {', '.join(ADJOINTS)}")
        if self.bursts and self.checkpoint:
            raise ValueError(f"sim.bursts = True carries a forward tangent; it cannot run with sim.checkpoint = "
                             f"{self.checkpoint!r} (reverse mode): use checkpoint = 0")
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


class LoopState(NamedTuple):
    """The state of the closed-loop ODE, integrated as one by RK4."""

    plant: PlantState
    observer: object  # observers.DerivativeState or PrintedState
    controller: object  # () or the law's own state (BDC: dynamic-surface filters)


class Prepared(NamedTuple):
    """What the loop needs that does not change along a run, computed once outside the scan."""

    plant: Constants  # the plant's true coefficient constants
    model: Constants  # the controller's (mismatched) ones
    l1: jnp.ndarray  # DOB gains [1/s], eq. (19)
    l2: jnp.ndarray


def prepare(case: Case) -> Prepared:
    """The run's constants: the plant's and the controller's coefficient constants, the DOB gains."""
    km = constants(case.model.nominal, case.model.mismatch)
    l1, l2 = observer_gains(coefficients_at(km, 0.0), case.gains.h1, case.gains.h2)
    return Prepared(constants(case.plant), km, l1, l2)


def _observer(observer):
    return OBSERVERS[observer] if isinstance(observer, str) else observer


# --- the stages, at one instant (continuous hold: all of them inside every RK4 stage) ----------


def measure(x: LoopState) -> Measurement:
    """Ideal sensors: the controller sees the plant state itself."""
    p = x.plant
    return Measurement(y=p.x1, v=p.x2, dp=p.x3)


def rhs(case: Case, t, x: LoopState, *, observer="derivative", ref=None, prep: Prepared | None = None):
    """Time derivative of the closed loop and its output signals at (t, x): measure → observe →
    control → plant, observer and controller derivatives.

    ``observer``: a name in :data:`phajax.observers.OBSERVERS` or an :class:`~phajax.observers.Observer`.
    ``ref`` is the reference sample at ``t`` and ``prep`` the run's constants; the scan passes both
    precomputed, a caller may leave them to be computed here.
    """
    observer = _observer(observer)
    law = for_gains(case.gains)
    if prep is None:
        prep = prepare(case)
    if ref is None:
        ref = case.reference(t)
    p = x.plant
    meas = measure(x)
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


def init(case: Case, *, observer="derivative") -> LoopState:
    """The loop's state at t = 0: the plant at ``case.x0``, d̂1 = d̂2 = 0, the law's own initial state."""
    observer = _observer(observer)
    law = for_gains(case.gains)
    prep = prepare(case)
    p = case.x0
    meas = measure(LoopState(p, None, None))
    c = coefficients_at(prep.model, meas.y)
    g = case.gains
    obs = observer.init(c, prep.l1, prep.l2, meas)
    est = observer.estimates(c, prep.l1, prep.l2, obs, meas)
    ctrl = law.init(g, c, meas, case.reference(jnp.zeros_like(p.x1)), est)
    return LoopState(p, obs, ctrl)


def step(case: Case, t, x: LoopState, dt, *, observer="derivative", prep: Prepared | None = None):
    """One RK4 step of the closed loop from (t, x): returns the state at t + dt and the signals at t."""
    if prep is None:
        prep = prepare(case)
    f = lambda tt, xx, _r: rhs(case, tt, xx, observer=observer, prep=prep)  # noqa: E731
    return rk4_step(f, t, x, dt, (None, None, None))


class Carry(NamedTuple):
    # evolving state
    k: jnp.ndarray  # RK4 step counter; t = k·dt
    x: jnp.ndarray  # LoopState, flattened
    # statistics
    stats: Stats
    tangent: object = ()  # BurstState while the run carries its tangent (config.bursts), else ()


# --- bursts: the loop's transient expansion, by a renormalised forward tangent of its state ---------

BURST_TAU = 0.2  # [s] time constant of the running FTLE (a first-order filter of the per-sample log growth)
BURST_BETA = 0.5  # [s] temperature of its smooth maximum over the window, (1/β)·log mean exp(β·rate)
BURST_LEAD = 1.0  # [s] the tangent starts this long before the window (it aligns and the filter settles)


class BurstState(NamedTuple):
    v: jnp.ndarray  # the tangent, unit length in the scaled norm
    rate: jnp.ndarray  # running FTLE [1/s]
    peak: jnp.ndarray  # running max of the rate over the window (the smooth maximum's shift)
    acc: jnp.ndarray  # Σ exp(β·(rate − peak)) over the window's samples
    count: jnp.ndarray  # window samples so far


def tangent_scale(case: Case, prep: Prepared, x0: jnp.ndarray) -> jnp.ndarray:
    """Typical size of each component of the flat loop state, for the tangent's norm: position kb,
    velocity 10·kb/s, pressure 1 MPa, the observer states at l1 and l2·ε times those (the cliff-indicator
    study's scale, docs/cliff_indicator.md); 1 for any further (controller) state."""
    v_s, p_s = 10.0 * case.kb, 1e6
    sc = [case.kb, v_s, p_s, prep.l1 * v_s, prep.l2 * prep.model.eps * p_s]
    n = x0.shape[0]
    return jnp.stack([jnp.asarray(a, x0.dtype) * jnp.ones((), x0.dtype) for a in sc[:n]] + [jnp.ones((), x0.dtype)] * (n - len(sc)))


def burst_stats(b: BurstState, dv, ok, in_window, scale, sample_dt) -> BurstState:
    """One sample's update: the tangent's log growth g over the interval, renormalised; the running
    FTLE rate += (g/Ts − rate)·Ts/τ; inside the window, the streaming log-sum-exp of β·rate. A
    non-finite or zero tangent keeps the old one and counts no growth."""
    nv = jnp.linalg.norm(dv / scale)
    good = ok & all_finite(dv) & (nv > 0)
    g = jnp.where(good, jnp.log(jnp.where(good, nv, 1.0)), 0.0)
    v = jnp.where(good, dv / jnp.where(good, nv, 1.0), b.v)
    rate = b.rate + (g / sample_dt - b.rate) * (sample_dt / BURST_TAU)
    z = BURST_BETA * rate
    peak = jnp.where(in_window, jnp.maximum(b.peak, z), b.peak)
    acc = jnp.where(in_window, b.acc * jnp.exp(b.peak - peak) + jnp.exp(z - peak), b.acc)
    return BurstState(v, rate, peak, acc, b.count + in_window.astype(b.count.dtype))


def burst_value(b: BurstState):
    """The smooth maximum of the running FTLE over the window [1/s] (≥ its mean, ≤ its max)."""
    return (b.peak + jnp.log(b.acc / b.count)) / BURST_BETA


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
    law = for_gains(case.gains)
    dt = config.dt
    prep = prepare(case)
    # RK4 runs on the loop state flattened into one vector: XLA then fuses each stage's update
    # into one multi-output kernel instead of recomputing the stage once per state component
    x0_tree = init(case, observer=observer)
    x0, unravel = ravel_pytree(x0_tree)

    def f(t, xv, ref=None):
        dx, sig = rhs(case, t, unravel(xv), observer=observer, ref=ref, prep=prep)
        return ravel_pytree(dx)[0], sig

    dtype = case.x0.x1.dtype
    n_sub = config.n_sub
    window = Window(*config.window_samples, config.sample_dt)

    # the fused adjoint's vjp body is the whole sample: unrolled sub-steps leave no inner loop in it
    unroll = bool(config.checkpoint) and config.adjoint == "fused"

    def sample(c: Carry, _):
        i = c.k // n_sub  # the sample index, from the step counter carried in the state
        # the reference at every RK4 stage time of this sample interval, in one vector evaluation
        stage_t = (c.k.astype(dtype) + 0.5 * jnp.arange(2 * n_sub + 1, dtype=dtype)) * dt
        refs = case.reference(stage_t)

        def substep(j, x):
            j = jnp.asarray(j)  # a Python int when jit is disabled
            pick = lambda m: jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, 2 * j + m, keepdims=False), refs)  # noqa: E731
            return rk4_step(f, stage_t[0] + j.astype(dtype) * dt, x, dt, (pick(0), pick(1), pick(2)))

        def advance(x_i):
            # integrate (first sub-step peeled: its stage-1 outputs are the sample at t = i·Ts)
            x, sig = substep(jnp.asarray(0), x_i)
            return jax.lax.fori_loop(1, n_sub, lambda j, xx: substep(j, xx)[0], x, unroll=unroll), sig

        x_i = c.x
        if not isinstance(c.tangent, BurstState):
            x, sig = advance(x_i)
        else:  # the tangent rides along: one forward-mode pass through the same interval
            x, dv, sig = jax.jvp(advance, (x_i,), (c.tangent.v,), has_aux=True)
        # check: a state that is non-finite or outside the model's domain is rejected
        ok = all_finite(x) & in_domain(prep.plant, unravel(x).plant.x1)
        x = hold_if_bad(ok, x, x_i)
        tangent = c.tangent
        if isinstance(tangent, BurstState):
            tangent = burst_stats(tangent, dv, ok, (i >= window.i0) & (i < window.i1), scale, config.sample_dt)
        # record
        stats = record(c.stats, i, c.k.astype(dtype) * dt, sig, case.kb, ok, window)
        out = (unravel(x_i).plant, sig) if save else None
        return Carry(c.k + config.n_sub, x, stats, tangent), out

    carry0 = Carry(jnp.asarray(0), x0, start_stats(dtype))
    if config.bursts:  # up to the tangent's start without it, then with it (two scans, one program)
        scale = tangent_scale(case, prep, x0)
        n_lead = max(0, window.i0 - round(BURST_LEAD / config.sample_dt))
        zero = jnp.zeros((), dtype)
        carry, outs_a = scan(sample, carry0, n_lead)
        b0 = BurstState(scale / jnp.sqrt(scale.shape[0]), zero, jnp.asarray(-1e300, dtype), zero, zero)
        carry, outs_b = scan(sample, carry._replace(tangent=b0), config.n_samples - n_lead)
        outs = None if not save else jax.tree.map(lambda a, b: jnp.concatenate([a, b]), outs_a, outs_b)
        burst = burst_value(carry.tangent)
    else:
        carry, outs = scan(sample, carry0, config.n_samples, checkpoint=config.checkpoint, adjoint=config.adjoint)
        burst = None
    # the final instant t = T: outputs and checks without a further step
    t_end = carry.k.astype(dtype) * dt
    _, sig_end = f(t_end, carry.x)
    stats = record(carry.stats, jnp.asarray(config.n_samples), t_end, sig_end, case.kb, jnp.asarray(True), window)
    metrics = finish(stats, has_barrier=law.has_barrier, finite=stats.status.finite & all_finite(sig_end))
    if burst is not None:
        metrics = dataclasses.replace(metrics, burst=burst)
    if not save:
        return Result(None, metrics)
    plants, sigs = outs
    plants = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), plants, unravel(carry.x).plant)
    sigs = jax.tree.map(lambda a, b: jnp.concatenate([a, b[None]]), sigs, sig_end)
    t = jnp.arange(config.n_samples + 1, dtype=dtype) * config.sample_dt
    traj = Trajectory(t=t, y=plants.x1, v=plants.x2, x3=plants.x3, signals=sigs)
    return Result(traj, metrics)
