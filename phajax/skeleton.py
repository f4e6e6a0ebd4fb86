"""The sampled-loop skeleton that every closed loop of phajax runs on.

A loop advances sample by sample, t_k = k·T_s. Each sample interval is a short chain of stages,

    measure → observe → control → hold → integrate → check → record

where each stage is a small pure function of (parameters, state) supplied by the loop kind:

* the **continuous-time** simulation (:mod:`phajax.simulate`) has ideal sensors, and its hold is
  *continuous*: measure, observe and control are evaluated inside every Runge–Kutta stage, so they
  are part of the right-hand side that the integrate stage advances (the paper's Simulink run);
* the **virtual rig** (:mod:`phajax.rig.loop`) measures through sensors and filters once per
  sample, observes with the discretised DOBs, holds u (zero-order hold, saturation) and
  integrates the plant alone under the held input.

What both share lives here, once: the fixed-step RK4 integrator, the state check (finite and
inside the model's domain; a failing interval is rejected and the state held), the running
statistics (:class:`Status`, :class:`Accum`, updated by :func:`record`), the assembly of
:class:`Metrics` (:func:`finish`) and the scan over samples with optional checkpointing
(:func:`scan`). A loop kind writes its ``sample`` function and calls these.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

SMOOTH_P = 16  # exponent of the p-norms used as smooth maxima (for tuning): ||x||_p >= max|x|


# --- integrate ----------------------------------------------------------------------------------


def _axpy(a, dx, x):
    return jax.tree.map(lambda xi, di: xi + a * di, x, dx)


def rk4_step(f: Callable, t, x, dt, refs):
    """One classical RK4 step of dx/dt = f(t, x, ref)[0]; also returns the outputs at (t, x).

    ``refs`` are whatever ``f`` takes as its third argument at t, t + dt/2 and t + dt (the
    reference samples in the continuous loop; ``None`` for a plant under a held input).
    """
    r0, rh, r1 = refs
    k1, sig = f(t, x, r0)
    k2, _ = f(t + 0.5 * dt, _axpy(0.5 * dt, k1, x), rh)
    k3, _ = f(t + 0.5 * dt, _axpy(0.5 * dt, k2, x), rh)
    k4, _ = f(t + dt, _axpy(dt, k3, x), r1)
    x_new = jax.tree.map(lambda xi, a, b, c, d: xi + dt / 6.0 * (a + 2.0 * b + 2.0 * c + d), x, k1, k2, k3, k4)
    return x_new, sig


# --- check --------------------------------------------------------------------------------------


def all_finite(tree) -> jnp.ndarray:
    """True where every leaf of ``tree`` is finite (a scalar bool)."""
    leaves = jax.tree.leaves(tree)
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(leaf)) for leaf in leaves]))


def in_domain(plant_constants, x1) -> jnp.ndarray:
    """Both chamber volumes positive at position ``x1``: V01 + A·x1 > 0 and V02 − A·x1 > 0."""
    c = plant_constants
    return (c.V01 + c.A * x1 > 0) & (c.V02 - c.A * x1 > 0)


def hold_if_bad(ok, new, old):
    """``new`` where ``ok``, else ``old``: a rejected interval leaves the state where it was."""
    return jax.tree.map(lambda a, b: jnp.where(ok, a, b), new, old)


# --- record -------------------------------------------------------------------------------------


class Status(NamedTuple):
    """Running checks, updated at every sample instant (times in s; +inf means never)."""

    first_violation: jnp.ndarray  # first t with |e1| ≥ kb
    first_breach: jnp.ndarray  # first t with |s| ≥ ρ (laws with a barrier)
    max_ratio: jnp.ndarray  # max |s|/ρ so far (laws with a barrier)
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


class Stats(NamedTuple):
    """The statistics a loop carries beside its evolving state."""

    status: Status
    accum: Accum


class Window(NamedTuple):
    """Where the metrics are taken: samples i with i0 < i ≤ i1, of period ``sample_dt`` [s]."""

    i0: int
    i1: int
    sample_dt: float


def start_stats(dtype) -> Stats:
    inf = jnp.asarray(jnp.inf, dtype)
    zero = jnp.zeros((), dtype)
    return Stats(Status(inf, inf, zero, jnp.asarray(True)),
                 Accum(zero, zero, zero, zero, zero, zero, (zero, zero), (zero, zero)))


def _pnorm_update(state, x):
    """Streaming ||x||_p: carry the running max m and Σ (x_i/m)^p, so nothing overflows."""
    m, acc = state
    m_new = jnp.maximum(m, x)
    safe = jnp.where(m_new > 0, m_new, 1.0)
    return m_new, acc * (m / safe) ** SMOOTH_P + (x / safe) ** SMOOTH_P


def _pnorm(state):
    m, acc = state
    return m * jnp.where(acc > 0, acc, 1.0) ** (1.0 / SMOOTH_P)


def _update_status(st: Status, t, e1, barrier_ratio, kb, ok) -> Status:
    viol = jnp.abs(e1) >= kb
    first_violation = jnp.where(viol & jnp.isinf(st.first_violation), t, st.first_violation)
    if barrier_ratio is None:
        first_breach, max_ratio = st.first_breach, st.max_ratio
    else:
        br = barrier_ratio
        first_breach = jnp.where((br >= 1.0) & jnp.isinf(st.first_breach), t, st.first_breach)
        max_ratio = jnp.maximum(st.max_ratio, br)
    return Status(first_violation, first_breach, max_ratio, st.finite & ok)


def _accumulate(acc: Accum, i, e1, u, barrier_ratio, window: Window, kb) -> Accum:
    i0, i1, ts = window
    w = (i > i0) & (i <= i1)
    ae = jnp.abs(e1)
    ratio_s = jnp.zeros_like(ae) if barrier_ratio is None else barrier_ratio
    return Accum(
        max_abs_e1=jnp.where(w, jnp.maximum(acc.max_abs_e1, ae), acc.max_abs_e1),
        ise=acc.ise + jnp.where(w, e1**2 * ts, 0.0),
        itae=acc.itae + jnp.where(w, ae * (i - i0).astype(ae.dtype) * ts * ts, 0.0),
        max_abs_u=jnp.maximum(acc.max_abs_u, jnp.abs(u)),
        peak_abs_e1=jnp.maximum(acc.peak_abs_e1, ae),
        effort=acc.effort + jnp.where(w, u**2 * ts, 0.0),
        pn_e1=_pnorm_update(acc.pn_e1, ae / kb),
        pn_s=_pnorm_update(acc.pn_s, ratio_s),
    )


def record(stats: Stats, i, t, sig, kb, ok, window: Window) -> Stats:
    """The statistics after sample ``i`` at time ``t`` with outputs ``sig`` (``e1``, ``u``,
    ``barrier_ratio``) and state check ``ok``."""
    return Stats(_update_status(stats.status, t, sig.e1, sig.barrier_ratio, kb, ok),
                 _accumulate(stats.accum, i, sig.e1, sig.u, sig.barrier_ratio, window, kb))


# --- finish -------------------------------------------------------------------------------------


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Metrics:
    """Per-trajectory results (SI; :func:`phajax.metrics.report` converts to the paper's mm).

    ``has_barrier`` (static) says whether the control law has a barrier (SPC); for a law without
    one the barrier fields are zeros and ``False``, and reports print them as null.
    """

    max_abs_e1: jnp.ndarray  # MAX, eq. (80) [m]
    ise: jnp.ndarray  # ISE, eq. (81) [m²·s]
    itae: jnp.ndarray  # ITAE, eq. (82) read as Σ|e1|·(i·Ts)·Ts [m·s²]
    max_abs_u: jnp.ndarray  # [V]
    peak_abs_e1: jnp.ndarray  # max |e1| over the whole run [m] (MAX is over the window only)
    effort: jnp.ndarray  # Σ u²·Ts over the window [V²·s]
    soft_e1_ratio: jnp.ndarray  # ||e1/kb||_p over the run's samples, p = SMOOTH_P (>= max |e1|/kb)
    soft_s_ratio: jnp.ndarray  # ||s/ρ||_p (0 without a barrier)
    violated: jnp.ndarray  # |e1| ≥ kb at some sample
    first_violation_s: jnp.ndarray  # +inf if never
    barrier_breached: jnp.ndarray  # |s| ≥ ρ at some sample (False without a barrier)
    first_breach_s: jnp.ndarray  # +inf if never
    max_s_over_rho: jnp.ndarray  # (0 without a barrier)
    finite: jnp.ndarray  # the state stayed finite and in the model's domain; if not, it was held
    has_barrier: bool = dataclasses.field(default=False, metadata=dict(static=True))
    burst: jnp.ndarray = None  # smooth max of the running FTLE over the window [1/s]; only with SimConfig.bursts

    FIELDS = ("max_abs_e1", "ise", "itae", "max_abs_u", "peak_abs_e1", "effort", "soft_e1_ratio", "soft_s_ratio",
              "violated", "first_violation_s", "barrier_breached", "first_breach_s", "max_s_over_rho", "finite")
    BARRIER_FIELDS = ("soft_s_ratio", "barrier_breached", "first_breach_s", "max_s_over_rho")

    def arrays(self) -> dict:
        """The array fields by name (the barrier fields only for a law that has a barrier)."""
        return {k: getattr(self, k) for k in self.FIELDS if self.has_barrier or k not in self.BARRIER_FIELDS}


def finish(stats: Stats, *, has_barrier: bool, finite=None) -> Metrics:
    """:class:`Metrics` from the statistics at the end of a run (``finite`` overrides the status's)."""
    status, accum = stats
    return Metrics(
        max_abs_e1=accum.max_abs_e1,
        ise=accum.ise,
        itae=accum.itae,
        max_abs_u=accum.max_abs_u,
        peak_abs_e1=accum.peak_abs_e1,
        effort=accum.effort,
        soft_e1_ratio=_pnorm(accum.pn_e1),
        soft_s_ratio=_pnorm(accum.pn_s),
        violated=~jnp.isinf(status.first_violation),
        first_violation_s=status.first_violation,
        barrier_breached=~jnp.isinf(status.first_breach),
        first_breach_s=status.first_breach,
        max_s_over_rho=status.max_ratio,
        finite=status.finite if finite is None else finite,
        has_barrier=has_barrier,
    )


# --- scan ---------------------------------------------------------------------------------------


def scan(sample: Callable, carry0, n: int, *, checkpoint: int = 0, adjoint: str = "fused"):
    """``n`` samples of ``sample(carry, None) -> (carry, out)`` as one ``lax.scan``.

    ``checkpoint`` > 0 prepares the scan for reverse-mode gradients, with checkpoints every
    ``checkpoint`` samples (memory ~ segments + samples per segment), in one of two ways:

    * ``adjoint="fused"`` (default): :func:`fused_scan`, a discrete adjoint written as a
      ``jax.custom_vjp`` on the sample interval: the backward pass runs one vjp of the whole
      sample function per sample, from the sample's stored start, so it is one loop body like the
      forward one. Reverse mode only (a ``custom_vjp`` has no forward mode).
    * ``adjoint="remat"``: ``jax.checkpoint`` on each segment, JAX's own transpose of the scan.
    """
    if checkpoint and adjoint == "fused":
        return fused_scan(sample, carry0, n, checkpoint)
    if checkpoint:
        segment = jax.checkpoint(lambda c, _: jax.lax.scan(sample, c, None, length=checkpoint))
        carry, outs = jax.lax.scan(segment, carry0, None, length=n // checkpoint)
        outs = jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), outs)
        return carry, outs
    return jax.lax.scan(sample, carry0, None, length=n)


ADJOINTS = ("fused", "remat")


# --- the fused discrete adjoint ------------------------------------------------------------------
#
# The loop is x_{k+1} = F(x_k, p) (F: one sample interval, its RK4 sub-steps, checks and
# statistics), with outputs o_k = O(x_k, p). Its exact discrete adjoint, for a scalar J of
# (x_N, o_0..o_{N-1}), runs backward:   λ_N = ∂J/∂x_N,
#     (λ_k, g_k) = vjp of (F, O) at (x_k, p) applied to (λ_{k+1}, ∂J/∂o_k),   ∂J/∂p = Σ_k g_k.
# The forward pass stores x at the start of every segment of ``segment`` samples; the backward
# pass recomputes a segment's x_k from its start, then runs the vjps in reverse. Each backward
# iteration is the vjp of the whole sample function, traced once: XLA compiles it as one loop
# body, with no per-sample residual arrays to stack and slice (what JAX's own scan transpose does).


def _is_diff(leaf) -> bool:
    return jnp.issubdtype(jnp.result_type(leaf), jnp.inexact)


def _split(tree):
    """The leaves of ``tree`` split into inexact (differentiable) ones and the rest, and a function
    putting them back."""
    leaves, treedef = jax.tree.flatten(tree)
    mask = [_is_diff(leaf) for leaf in leaves]
    d = [leaf for leaf, m in zip(leaves, mask) if m]
    o = [leaf for leaf, m in zip(leaves, mask) if not m]

    def join(d, o):
        d, o = iter(d), iter(o)
        return jax.tree.unflatten(treedef, [next(d) if m else next(o) for m in mask])

    return d, o, join


def _float0_zeros(leaf):
    """The (symbolic zero) cotangent of an integer or boolean leaf."""
    return np.zeros(np.shape(leaf), dtype=jax.dtypes.float0)


def fused_scan(sample: Callable, carry0, n: int, segment: int):
    """:func:`scan` with the fused discrete adjoint (see the comment above), checkpointed every
    ``segment`` samples; ``segment`` must divide ``n``."""
    if segment <= 0 or n % segment:
        raise ValueError(f"checkpoint segment {segment!r} must be > 0 and divide the {n} samples")
    conv, consts = jax.closure_convert(lambda c: sample(c, None), carry0)
    return _fused(conv, n, segment, carry0, *consts)


@partial(jax.custom_vjp, nondiff_argnums=(0, 1, 2))
def _fused(conv, n, segment, carry0, *consts):
    return jax.lax.scan(lambda c, _: conv(c, *consts), carry0, None, length=n)


def _fused_fwd(conv, n, segment, carry0, *consts):
    def run_segment(c, _):
        c_end, outs = jax.lax.scan(lambda cc, _: conv(cc, *consts), c, None, length=segment)
        return c_end, (c, outs)

    carry, (starts, outs) = jax.lax.scan(run_segment, carry0, None, length=n // segment)
    outs = jax.tree.map(lambda a: a.reshape((n,) + a.shape[2:]), outs)
    return (carry, outs), (starts, consts)


def _fused_bwd(conv, n, segment, res, ct):
    starts, consts = res
    ct_carry, ct_outs = ct
    kd, ko, kjoin = _split(list(consts))

    def vjp_sample(c, ct_next, ct_out):
        cd, co, cjoin = _split(c)

        def f(cd, kd):
            c2, out = conv(cjoin(cd, co), *kjoin(kd, ko))
            return _split(c2)[0], _split(out)[0]

        _, pullback = jax.vjp(f, cd, kd)
        return pullback((ct_next, _split(ct_out)[0]))

    def back_sample(acc, xs):
        lam, gk = acc
        c, ct_out = xs
        lam, g = vjp_sample(c, lam, ct_out)
        return (lam, jax.tree.map(jnp.add, gk, g)), None

    def back_segment(acc, xs):
        start, ct_out_seg = xs
        _, cs = jax.lax.scan(lambda c, _: (conv(c, *consts)[0], c), start, None, length=segment)
        acc, _ = jax.lax.scan(back_sample, acc, (cs, ct_out_seg), reverse=True)
        return acc, None

    ct_outs_seg = jax.tree.map(lambda a: a.reshape((n // segment, segment) + a.shape[1:]), ct_outs)
    lam0 = _split(ct_carry)[0]
    g0 = [jnp.zeros_like(k) for k in kd]
    (lam, g), _ = jax.lax.scan(back_segment, (lam0, g0), (starts, ct_outs_seg), reverse=True)
    # cotangents in the inputs' structure: float0 zeros for the integer and boolean leaves
    _, co, cjoin = _split(jax.tree.map(lambda a: a[0], starts))
    ct_c0 = cjoin(lam, [_float0_zeros(x) for x in co])
    ct_k = kjoin(g, [_float0_zeros(x) for x in ko])
    return (ct_c0, *ct_k)


_fused.defvjp(_fused_fwd, _fused_bwd)


def checkpoint_segment(n_samples: int) -> int:
    """The divisor of ``n_samples`` nearest √n_samples: segments × samples per segment ≈ minimal memory."""
    best = 1
    for d in range(1, n_samples + 1):
        if n_samples % d == 0 and abs(d - math.sqrt(n_samples)) < abs(best - math.sqrt(n_samples)):
            best = d
    return best
