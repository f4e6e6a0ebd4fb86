"""Scenario tuning: the gains as a constrained problem over plants, solved by SQP (``method = "scenario"``).

The problem, as a user states it::

    minimise_θ   F(θ) = measure over the random training plants S0 of ISE_i(θ) + ISE_res   (logmean, mean or cvar;
                                  ISE_res = resolution²·window: errors below the sensor's resolution earn nothing)
    subject to   h_e,i = log(‖e1/kb‖_p,i / (1 − margin)) ≤ 0        every plant i of S ⊇ S0
                 h_s,i = log(‖s/ρ‖_p,i  / (1 − margin)) ≤ 0        (SPC, a law with a barrier)
                 h_λ,i = log(|λ|max,i · dt / κ)          ≤ 0        (stiffness: the run's RK4 step stays
                                                                     inside its stability region)
                 h_u,i = log(max|u|_i / u_max)           ≤ 0        (effort: the drive's range, 10 V)
                 run i finite                                      (else h = NONFINITE_H, infeasible)

θ are the unconstrained gains of :class:`tuning.parameterisation.Parameterisation`, so (38) holds by
construction. The peaks are the simulator's p-norm smooth maxima (``constraint = "soft"``, p = 16,
≥ the exact peak) or the exact peaks (``"exact"``, piecewise smooth only). |λ|max is a smooth maximum
of the eigenvalue magnitudes of the closed loop's frozen Jacobian at the initial state (the plant, the
observers and the law's own states): the fastest mode a candidate's gains create on that plant.

Why this method (issue 12): the breaches are a cliff, and part of the cliff is the integrator's.
Gains whose fastest mode reaches RK4's real-axis bound (|λ·dt| = 2.785) look excellent on most plants
and go non-finite on others, and a tuner that is not told exploits that (docs/scenario_tuning.md: the
first version's gains needed 62.5 µs and were non-finite on 49 % of plants at the case's 0.25 ms).
The stiffness constraint makes the integrator's stability region part of the problem, so every
iterate is judged where its numbers mean something; the quarter-step check at the end verifies it.

The loop, a few named functions on one typed :class:`State`:

* :func:`restore_finite` — a non-finite plant gives a flat constraint; back θ off toward the last
  iterate where all of S runs finite.
* :func:`phase1` — when θ breaches on S: minimise Σ max(h + slack, 0)² by CMA-ES in the run's box,
  one vmapped call per generation (derivative-free: the breached side is the cliff, where tangents
  carry no direction; SLSQP's own phase I stalled on incompatible linearisations).
* :func:`phase2` — SLSQP on F with every h ≤ 0 and their Jacobians, in the trust box around it.
* :func:`cut` — the result on a large pool (cost only, vmapped chunks); the most violating pool
  plants join S (cutting planes); stop when none violates.
* :func:`late_check` — where the rounds run a shorter horizon than the case's (``horizon``, 5 s: a quarter
  of the cost, the same rough plants as at 20 s, docs/decisions.md §22), the pool once more at the
  case's horizon when a round finds it clean; plants
  that leave kb or the barrier, or pass the effort bound, only later join S, and the rounds' horizon doubles.
* :func:`step_check` — the result at a quarter of the step; :func:`heldout` — an independent sample;
  both at the case's own horizon.

Values and Jacobians of every plant's residual and constraints come from one vmapped, jit-compiled
forward-mode pass (``jax.jvp`` vmapped over the basis, as ``jax.jacfwd(…, has_aux=True)`` builds it,
through :func:`phajax.batches.metrics_fn`, one tangent per gain). The stiffest mode comes from a pass
of its own (:meth:`Evaluator._lam`). Cost passes on many plants or many θ are dealt to every local
CPU device (the ``phajax`` command makes one per core); every value is that of one device.

What runs is a simulation (a :class:`~phajax.simulate.SimConfig`) or the virtual rig (a
:class:`~phajax.rig.case.RigSetup`: every plant its own noise key, no stiffness constraint since its
controller is sampled, and ``solver = "cma"`` there because its tangents explode); :func:`step_of`
and :func:`at_step` give and change the integration step of either.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize as so
from jax.flatten_util import ravel_pytree

from phajax import uncertainty as unc
from phajax.batches import metrics_fn, noise_keys
from phajax.case import default_window
from phajax.errors import CaseError
from phajax.rig.case import RigSetup
from phajax.simulate import SimConfig, init, prepare, rhs, simulate
from phajax.stability import RK4_REAL_BOUND
from phajax.stats import clopper_pearson, compression_bound

from .parameterisation import Parameterisation

MEASURES = ("mean", "logmean", "cvar")
CONSTRAINTS = ("soft", "exact")
SOLVERS = ("slsqp", "cma", "gn")
STRATEGIES = ("rounds", "population")
JACOBIANS = ("exact", "fd")
GN_ON_RIG = ('tuning.solver = "gn": its model is the per-sample error of the simulation; use "slsqp" or "cma" '
             "on a [rig] case")
NONFINITE_H = 10.0  # a non-finite run's constraint value: flat, and worse than any finite breach (log ratio
# 10 ≈ 2e4×; breached runs measured up to ~5), so no solver prefers a diverged run to a breached one
BURST_SCALE = 20.0  # [1/s]: the bursts constraint's h = (burst − μ)/BURST_SCALE (h = 0.05: 1 1/s above μ)
NONFINITE_LOGISE = 20.0  # a non-finite run's log(ISE in mm²·s)
LSE_BETA = 20.0  # sharpness of the smooth maximum over eigenvalue magnitudes (in log space)
CHAOS_EPS = 1e-9  # the step check's invisible plant change (relative, on the mass)
SET_OFFSET, POOL_OFFSET, HELDOUT_OFFSET = 0, 1, 100  # seed offsets of the plant samples (independent)


def _positive_int(key, v, low=1):
    if isinstance(v, bool) or not isinstance(v, int) or v < low:
        raise CaseError(f"tuning.{key} = {v!r}: must be a whole number >= {low}")


def _finite(key, v, low=None, high=None, low_open=False, high_open=False):
    ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    if ok and low is not None:
        ok = v > low if low_open else v >= low
    if ok and high is not None:
        ok = v < high if high_open else v <= high
    if not ok:
        lo = "" if low is None else f"{'(' if low_open else '['}{low}"
        hi = "" if high is None else f"{high}{')' if high_open else ']'}"
        raise CaseError(f"tuning.{key} = {v!r}: must be a finite number" + (f" in {lo}, {hi}" if lo or hi else ""))


@dataclass(frozen=True)
class Settings:
    """``[tuning]`` of ``method = "scenario"`` (every field is a key; see docs/tuning.md)."""

    measure: str = "logmean"  # F: mean of log ISE (a smooth stand-in for the median), log of mean ISE, CVaR
    resolution: float = 0.0  # [m] RMS tracking error below which F stops rewarding: ISE + resolution²·window
    # enters F (0, the default: ISE alone; 1e-6 measured in docs/scenario_tuning.md, "Resolution")
    alpha: float = 0.9  # CVaR level
    margin: float = 0.05  # keep ‖e1/kb‖ and ‖s/ρ‖ below 1 − margin on every scenario
    constraint: str = "soft"  # "soft" (p-norm smooth peaks) or "exact" (the peaks)
    stiffness: float = 2.0  # κ: |λ|max·dt ≤ κ on every scenario (RK4's real bound is 2.785); 0 turns it off
    u_max: float = 10.0  # effort: peak |u| ≤ u_max [V] on every scenario (the rig's drive range); 0 turns it off
    samples: int = 8  # S0: random training plants (the nominal plant when the case has no [uncertainty])
    pool: int = 1000  # cutting-plane pool (cost only)
    heldout: int = 1000  # independent plants of the final check (0: none)
    rounds: int = 4  # cutting-plane rounds
    add: int = 4  # pool plants added to S per round, at most
    maxiter: int = 30  # SQP (and phase I) iterations per round
    box: float = math.log(1000.0)  # half-width in θ (log gain) around the start, for the whole run
    step_box: float = math.log(10.0)  # trust region: half-width in θ around each round's start
    slack: float = 0.02  # phase I drives every h below −slack
    popsize: int = 16  # phase I: CMA-ES population (one vmapped call of popsize × |S| runs per generation)
    sigma: float = 1.0  # phase I: CMA-ES initial step in θ at most (log gain; 1.0 ≈ a factor e) ...
    sigma_min: float = 0.05  # ... and at least (σ0 = the start's largest h, clipped to these)
    solver: str = "slsqp"  # phase II: "slsqp" (exact Jacobians), "gn" (a trust-region SQP on the Gauss–Newton
    # model of every training plant's per-sample error: exact tangents of e1(t)) or "cma" (CMA-ES, cost-only populations)
    radius: float = 0.5  # phase II with solver = "gn": the trust region's first half-width in θ (log gain)
    explore: int = 0  # round 0: at most this many CMA-ES generations of a global search in the run's box before
    # phase II (feasible members ranked by F ahead of infeasible ones; 0: off, phase I stops at the first feasible)
    sigma_phase2: float = 0.3  # phase II with solver = "cma": the initial step in θ
    jacobian: str = "exact"  # phase II's derivatives: "exact" (forward mode) or "fd" (forward differences, one batch)
    fd_step: float = 1e-3  # the forward differences' step in θ (log gain)
    generations: int = 40  # phase I: at most this many CMA-ES generations per round
    ftol: float = 1e-4
    chunk: int = 250  # plants per vmapped call on the pool and held-out sets
    dt_tol: float = 0.01  # the quarter-step check: largest allowed relative change of a reported metric
    check_plants: int = 64  # most active pool plants re-simulated at a quarter step (besides S)
    refine: int = 1  # quarter-step refinements of the run's step, at most: by a round check or the final check
    nudges: int = 19  # the step check's chaos floor: invisible mass nudges (19: a joint rank test at 5 %; 0: none)
    ascent: int = 0  # worst-plant search: the most active pool plants ascended by gradient per round (0: off)
    ascent_steps: int = 4  # normalised gradient steps on the plant parameters (in the box's unit coordinates)
    horizon: float = 5.0  # [s] the rounds' runs last this long, their window its last fifth (case.default_window);
    # the step check and the held-out check run the case's own horizon. 0, or a horizon ≥ the case's: the case's
    # (docs/scenario_tuning.md, "A short training horizon"; a [rig] case defaults to 0)
    bursts: float | None = None  # μ [1/s]: the loop's burst statistic ≤ μ on every scenario (SimConfig.bursts:
    # the smooth max over the window of a 0.2 s running FTLE; None, the default: off; docs/scenario_tuning.md, "Roughness is bursts, and a constraint on them")

    strategy: str = "rounds"  # "rounds": the SQP rounds above; "population": one CMA-ES run over the whole budget
    # with cutting planes every `every` generations (tuning.population; docs/tuning.md)
    budget: float = 11000.0  # strategy = "population": simulation-equivalents of the search (the checks after it extra)
    every: int = 10  # strategy = "population": generations between pool checks of a new incumbent
    patience: int = 30  # strategy = "population": generations without a 0.01 gain in F before it stops
    archive: int = 16  # strategy = "population": best feasible members kept, re-judged on every plant that joins S
    search_seed: int = 1  # strategy = "population": CMA-ES's seed (>= 1; pycma reads 0 as "from the clock")
    k2_offset: bool = False  # SPC: search k2 as ln(k2 + b3), b3 of the controller's model at the start position
    # (the fast loop's rate, A_η of eq. (49)); False, the default: ln k2 (docs/scenario_tuning.md, "From the naive start, with k2 as the fast loop's rate")

    def __post_init__(self):
        if self.strategy not in STRATEGIES:
            raise CaseError(f"tuning.strategy = {self.strategy!r}: must be one of {', '.join(STRATEGIES)}")
        _finite("budget", self.budget, 0.0, low_open=True)
        for k in ("every", "patience", "archive", "search_seed"):
            _positive_int(k, getattr(self, k))
        if self.measure not in MEASURES:
            raise CaseError(f"tuning.measure = {self.measure!r}: must be one of {', '.join(MEASURES)}")
        if self.solver not in SOLVERS:
            raise CaseError(f"tuning.solver = {self.solver!r}: must be one of {', '.join(SOLVERS)}")
        if self.jacobian not in JACOBIANS:
            raise CaseError(f"tuning.jacobian = {self.jacobian!r}: must be one of {', '.join(JACOBIANS)}")
        if self.constraint not in CONSTRAINTS:
            raise CaseError(f"tuning.constraint = {self.constraint!r}: must be one of {', '.join(CONSTRAINTS)}")
        _finite("margin", self.margin, 0.0, 1.0, high_open=True)
        _finite("alpha", self.alpha, 0.0, 1.0, low_open=True, high_open=True)
        _finite("stiffness", self.stiffness, 0.0, RK4_REAL_BOUND)
        _finite("u_max", self.u_max, 0.0)
        _finite("resolution", self.resolution, 0.0)
        if not isinstance(self.k2_offset, bool):
            raise CaseError(f"tuning.k2_offset = {self.k2_offset!r}: must be true or false")
        if self.solver == "gn" and self.measure != "logmean":
            raise CaseError(f"tuning.measure = {self.measure!r}: solver = \"gn\" models the mean log ISE only; "
                            "use measure = \"logmean\" or solver = \"slsqp\"")
        for k in ("box", "step_box", "dt_tol", "sigma", "sigma_min", "sigma_phase2", "fd_step", "radius"):
            _finite(k, getattr(self, k), 0.0, low_open=True)
        _finite("slack", self.slack, 0.0, 1.0)
        _finite("horizon", self.horizon, 0.0)
        if self.bursts is not None:
            _finite("bursts", self.bursts)
        _finite("ftol", self.ftol, 0.0, low_open=True)
        for k in ("samples", "pool", "rounds", "maxiter", "chunk", "popsize", "generations"):
            _positive_int(k, getattr(self, k))
        for k in ("heldout", "add", "check_plants", "refine", "ascent", "ascent_steps", "nudges", "explore"):
            _positive_int(k, getattr(self, k), 0)

    @classmethod
    def keys(cls) -> set:
        return {f.name for f in dataclasses.fields(cls)}


# --- what runs: a simulation step (SimConfig) or the virtual rig (RigSetup) ---------------------------------


def step_of(config) -> float:
    """The integration step of a run: a simulation's dt, or the rig's plant sub-step rig.dt."""
    return config.config.dt if isinstance(config, RigSetup) else config.dt


def at_step(config, dt: float):
    """The same run at integration step ``dt`` (the rig's controller keeps its sampling rig.Ts)."""
    if isinstance(config, RigSetup):
        return dataclasses.replace(config, config=dataclasses.replace(config.config, dt=dt))
    return dataclasses.replace(config, dt=dt)


# --- plants ------------------------------------------------------------------------------------------


def training_config(config, settings: Settings, horizon: float | None = None):
    """The rounds' runs: ``config`` shortened to ``tuning.horizon`` (or ``horizon``, where the late check
    lengthened it) with the window rule of :func:`phajax.case.default_window` (the paper's 16–20 s
    becomes 4–5 s at 5 s); ``config`` itself when the horizon is 0 or not shorter than the case's."""
    sim = config.config if isinstance(config, RigSetup) else config
    h = settings.horizon if horizon is None else horizon
    if h <= 0 or h >= sim.T:
        return config
    try:
        short = dataclasses.replace(sim, T=h, window=default_window(h, sim.window))
    except ValueError as e:
        raise CaseError(f"tuning.horizon = {h!r}: the training runs would be invalid ({e})") from None
    return dataclasses.replace(config, config=short) if isinstance(config, RigSetup) else short


def horizon_of(config) -> float:
    """The horizon [s] of a run: a simulation's T, or the rig's."""
    return (config.config if isinstance(config, RigSetup) else config).T


def plant_values(spec: unc.Spec | None, seed_offset: int, idx, rig: RigSetup | None = None) -> dict:
    """Uncertainty values {key: array} for sample indices ``idx`` of seed + ``seed_offset`` (random
    design); without an uncertainty, the nominal plant repeated (a ``_nominal`` marker column). On the
    rig each plant also gets its sensor-noise key (a ``_key`` column: noise_keys(rig.seed, idx, offset)),
    fixed for the run (common random numbers)."""
    idx = np.asarray(idx, dtype=int)
    if spec is None or not spec.dists:
        out = {"_nominal": np.zeros(idx.size)}
    else:
        out = unc.draw(unc.Spec(spec.dists, spec.seed + seed_offset, "random"), idx, max(1, len(idx)))
    if rig is not None:
        out["_key"] = np.asarray(noise_keys(rig.seed, idx, seed_offset)) if idx.size else np.zeros((0, 2), np.uint32)
    return out


def _take(values: dict, rows) -> dict:
    return {k: np.asarray(v)[np.asarray(rows, dtype=int)] for k, v in values.items()}


def _cat(a: dict, b: dict) -> dict:
    return {k: np.concatenate([np.asarray(a[k]), np.asarray(b[k])]) for k in a}


def _n(values: dict) -> int:
    return len(next(iter(values.values())))


# --- values and Jacobians ----------------------------------------------------------------------------


def stiffest_mode(case, observer: str = "derivative"):
    """A smooth maximum of |λ| over the eigenvalues of the closed loop's frozen Jacobian at the initial
    state [1/s]: the fastest mode the gains and the plant create (differentiable in both)."""
    prep = prepare(case)
    x0, unravel = ravel_pytree(init(case, observer=observer))
    f = lambda xx: ravel_pytree(rhs(case, 0.0, unravel(xx), observer=observer, prep=prep)[0])[0]  # noqa: E731
    lam = jnp.linalg.eigvals(jax.jacfwd(f)(x0))
    return jnp.exp(jax.scipy.special.logsumexp(LSE_BETA * jnp.log(jnp.abs(lam) + 1e-300)) / LSE_BETA)


class Evaluator:
    """Per-plant log ISE (mm²·s), constraints h (≤ 0 feasible) and their θ-Jacobians for one case and step.

    ``values(θ, plants)`` → dict of numpy arrays per plant (cost only);
    ``jacobian(θ, plants)`` → (values, {"logise": (n, d), "h": (n, c, d)}).
    Batches are padded to a multiple of ``pad`` so that a growing set compiles rarely.
    """

    def __init__(self, case, param: Parameterisation, config, settings: Settings, pad: int = 8, devices=None,
                 stiffness_dt: float | None = None):
        """``config``: a :class:`~phajax.simulate.SimConfig` (the simulation at its step) or a
        :class:`~phajax.rig.case.RigSetup` (the virtual rig: each plant needs its ``_key``).
        ``devices``: where the batches run (default :func:`compute_devices`: every local CPU device).
        ``stiffness_dt``: the step the stiffness constraint holds the gains to (default ``config``'s):
        the case's own step when the training step has been refined, since the gains are used there."""
        self.case, self.param, self.config, self.s, self.pad = case, param, config, settings, pad
        self.devices = tuple(devices) if devices is not None else compute_devices()
        self.rig = isinstance(config, RigSetup)
        self.kb = case.kb
        self.e1_0 = case.x0.x1 - case.reference(jnp.asarray(0.0)).yd
        bursts = settings.bursts
        if self.rig and bursts is not None:
            raise CaseError(f"tuning.bursts = {bursts!r}: the burst statistic is measured by the simulation only "
                            "(SimConfig.bursts); leave it out on a [rig] case")
        sim = metrics_fn(SimConfig(), config) if self.rig else metrics_fn(
            dataclasses.replace(config, bursts=True) if bursts is not None else config)
        if settings.solver == "gn" and self.rig:
            raise CaseError(GN_ON_RIG)
        if not self.rig:  # the run with e1 at the window's samples: solver = "gn"'s Jacobian (compiled only if used)
            sim_cfg = dataclasses.replace(config, bursts=True) if bursts is not None else config
            w0, w1 = sim_cfg.window_samples
            self._ts = sim_cfg.sample_dt

            def sim_e(c, _key):
                """The metrics and e1 at the samples the ISE sums (i0 < i ≤ i1: skeleton._accumulate)."""
                r = simulate(c, sim_cfg, save=True)
                return r.metrics, r.trajectory.signals.e1[w0 + 1: w1 + 1]
        else:
            sim_e = None
        lim = 1.0 - settings.margin
        kappa, dt = settings.stiffness, stiffness_dt or step_of(config)
        observer = config.config.observer if self.rig else config.observer
        t0, t1 = (config.config if self.rig else config).window
        # the resolution floor of F, in mm²·s: the ISE of an RMS error of ``resolution`` over the window
        floor = (settings.resolution * 1e3) ** 2 * (t1 - t0)
        self.floor = floor
        if self.rig and kappa > 0:
            raise CaseError(f"tuning.stiffness = {kappa!r}: the rig's controller is sampled at rig.Ts, so the "
                            "continuous loop's fastest mode does not bound its step; use 0 on a [rig] case "
                            "(its default there)")

        def lam_of(theta, plant_case):
            c = dataclasses.replace(plant_case, gains=param.to_gains(theta, self.kb, self.e1_0))
            return stiffest_mode(c, observer) if kappa > 0 else jnp.zeros(())

        def one(theta, plant_case, key, lam, with_e=False):
            """One plant's outputs; ``lam`` its :func:`stiffest_mode` at θ (computed apart: see _lam);
            ``with_e``: also e1 at the window's samples (``"e1w"``, for solver = "gn")."""
            gains = param.to_gains(theta, self.kb, self.e1_0)
            c = dataclasses.replace(plant_case, gains=gains)
            m, e1w = sim_e(c, key) if with_e else (sim(c, key), None)
            if settings.constraint == "soft":
                ge, gs = m.soft_e1_ratio, m.soft_s_ratio
            else:
                ge, gs = m.peak_abs_e1 / plant_case.kb, m.max_s_over_rho
            ratios = [ge / lim] + ([gs / lim] if m.has_barrier else [])
            if kappa > 0:
                ratios.append(lam * dt / kappa)
            if settings.u_max > 0:
                ratios.append(m.max_abs_u / settings.u_max)
            ratios = jnp.stack(ratios)
            ok = m.finite & jnp.isfinite(m.ise) & jnp.all(jnp.isfinite(ratios))
            if bursts is not None:
                ok = ok & jnp.isfinite(m.burst)
            h = jnp.where(ok, jnp.log(jnp.maximum(ratios, 1e-300)), NONFINITE_H)
            if bursts is not None:  # not a ratio: the excess over μ in units of BURST_SCALE
                h = jnp.concatenate([h, jnp.where(ok, (m.burst - bursts) / BURST_SCALE, NONFINITE_H)[None]])
            if floor > 0:
                logise = jnp.where(ok, jnp.log(jnp.where(ok, m.ise * 1e6 + floor, 1.0)), NONFINITE_LOGISE)
            else:  # written as before the floor existed: the same expression compiles to the same bits
                logise = jnp.where(ok, jnp.log(jnp.maximum(m.ise, 1e-300) * 1e6), NONFINITE_LOGISE)
            out = {"logise": logise, "h": h}
            if with_e:
                out["e1w"] = jnp.where(ok, e1w, 0.0)
            aux = {**out, "ise": jnp.where(ok, m.ise, jnp.inf), "peak_e1": m.peak_abs_e1,
                   "s_ratio": m.max_s_over_rho if m.has_barrier else jnp.zeros(()), "lam_dt": lam * dt,
                   "max_abs_u": m.max_abs_u, "effort": m.effort,
                   "burst": m.burst if bursts is not None else jnp.full((), jnp.nan),
                   "violated": m.violated | ~ok, "breached": (m.barrier_breached if m.has_barrier else m.violated) | ~ok,
                   "finite": ok}
            return out, aux

        self._one = one
        self._lam_of = lam_of
        self._one_full = lambda th, c, k: one(th, c, k, lam_of(th, c))  # noqa: E731 (one device, as a whole)
        self._fns = {}

    @property
    def constraint_names(self) -> tuple:
        from phajax.controllers import get

        names = ("e1",) + (("s",) if get(self.param.controller).has_barrier else ())
        return (names + (("stiffness",) if self.s.stiffness > 0 else ()) + (("effort",) if self.s.u_max > 0 else ())
                + (("bursts",) if self.s.bursts is not None else ()))

    def _padded(self, values: dict, size: int | None = None):
        n = _n(values)
        size = size or self.pad * math.ceil(n / self.pad)
        rows = np.r_[np.arange(n), np.full(size - n, n - 1)]
        return _take(values, rows), n

    def _fn(self, kind, in_axes):
        key = (kind, jax.tree.structure(in_axes), tuple(jax.tree.leaves(in_axes)))
        if key not in self._fns:
            if kind in ("jac", "jac_gn"):  # the tangents along the rows of `basis`: jax.jacfwd's own construction
                with_e = kind == "jac_gn"

                def cols(th, c, k, lam, dlam, basis):
                    # λ enters as its value plus its θ-gradient times the step: exactly λ at θ, tangent dλ·t
                    g = lambda x: self._one(x, c, k, lam + jnp.dot(dlam, x - th), with_e)  # noqa: E731
                    push = partial(jax.jvp, g, (th,), has_aux=True)
                    out, jac, aux = jax.vmap(lambda t: push((t,)), out_axes=(None, -1, None))(basis)
                    if with_e:  # the Gauss–Newton terms of the ISE: Ts·JᵀJ and Ts·Jᵀe, J = ∂e1(t_k)/∂θ
                        je = jac.pop("e1w")  # (samples, d)
                        jac["gram"] = self._ts * je.T @ je
                        jac["ejt"] = self._ts * je.T @ out["e1w"]
                        aux = {**aux, "ise_w": self._ts * jnp.sum(out["e1w"] ** 2)}
                        aux.pop("e1w")
                    return jac, aux

                f = jax.vmap(cols, in_axes=(None, in_axes, 0, 0, 0, None))
            elif kind in ("lam", "lam_many", "lam_jac"):
                f = jax.vmap(jax.jacfwd(self._lam_of) if kind == "lam_jac" else self._lam_of, in_axes=(None, in_axes))
                if kind == "lam_many":
                    f = jax.vmap(f, in_axes=(0, None))
            else:
                f = jax.vmap(lambda th, c, k, lam: self._one(th, c, k, lam)[1], in_axes=(None, in_axes, 0, 0))
                if kind == "many":  # a population of θ on the same plants: one call of P·n runs
                    f = jax.vmap(f, in_axes=(0, None, None, 0))
            self._fns[key] = jax.jit(f)
        return self._fns[key]

    def _lam(self, kind, theta, vals: dict):
        """The stiffest mode of every plant at θ (``"lam"``: (n,); ``"lam_many"``: (P, n) for P θ;
        ``"lam_jac"``: its θ-gradient (n, d)), in a pass of its own on the first device, with nothing
        else in flight. Why apart: this is the only LAPACK call (the eigenvalues), and XLA:CPU hung
        when passes containing it ran on two host devices while a third was dispatched (measured:
        every thread idle, the result never signalled); the simulation passes that run split
        between the devices are then pure XLA. Zeros without a stiffness constraint."""
        n = _n(vals)
        if self.s.stiffness <= 0:
            shape = {"lam": (n,), "lam_many": (len(theta), n), "lam_jac": (n, np.size(theta))}[kind]
            return np.zeros(shape)
        _drain()
        with jax.default_device(self.devices[0]):
            c, ax, _ = self._batch(vals)
            return np.asarray(self._fn(kind, ax)(jnp.asarray(theta, dtype=float), c))

    def _launch(self, kind, theta, vals: dict, device, *extra):
        """Dispatch one compiled pass on ``device`` (asynchronous: the result is a device array)."""
        if device in _IN_FLIGHT:  # at most one pass in flight per device
            jax.block_until_ready(_IN_FLIGHT.pop(device))
        # the batch is built on the device that runs it: built on the first device, its small array ops
        # queued behind that device's pass, and two passes took as long as one after the other (measured)
        with jax.default_device(device):
            c, ax, keys = self._batch(vals)
            out = self._fn(kind, ax)(jnp.asarray(theta, dtype=float), c, keys, *extra)
        _IN_FLIGHT[device] = out
        return out

    def _batch(self, values: dict):
        """(batched case, its in_axes, the plants' noise keys: zeros for a simulation, which has none)."""
        vals = {k: v for k, v in values.items() if k not in ("_nominal", "_key")}
        if not vals:  # no uncertainty: the nominal plant, as a batch along the mass
            vals = {"m": np.full(_n(values), float(self.case.plant.m))}
        if self.rig and "_key" not in values:
            raise ValueError("Evaluator on the rig: the plants need their noise keys (plant_values(..., rig=...))")
        keys = jnp.asarray(values["_key"], jnp.uint32) if self.rig else jnp.zeros((_n(values), 2), jnp.uint32)
        b = unc.apply(self.case, vals)
        return b.case, b.in_axes, keys

    def values(self, theta, values: dict, size: int | None = None) -> dict:
        """Cost-only values on one device (a batch split between devices would put other plants in XLA's
        vector-loop remainder and change their values: measured on 16 plants, 5e-6 in ISE at 2 s)."""
        vals, n = self._padded(values, size)
        out = self._launch("val", theta, vals, self.devices[0], self._lam("lam", theta, vals))
        return {k: np.asarray(v)[:n] for k, v in out.items()}

    def values_many(self, thetas, values: dict) -> dict:
        """Cost-only values of P gain vectors (P, d) on the same plants, in one vmapped call per device
        (the population split between the devices): (P, n, …)."""
        vals, n = self._padded(values)
        thetas = np.asarray(thetas, dtype=float)
        parts = np.array_split(np.arange(len(thetas)), min(len(self.devices), len(thetas)))
        lam = self._lam("lam_many", thetas, vals)
        outs = [self._launch("many", thetas[rows], vals, d, lam[rows]) for rows, d in zip(parts, self.devices)]
        return {k: np.concatenate([np.asarray(o[k]) for o in outs])[:, :n] for k in outs[0]}

    def jacobian(self, theta, values: dict, gn: bool = False):
        """Values and θ-Jacobians on ``values``, in one forward-mode pass on the first device.

        Not split between devices, on purpose: each device running the primal and half the tangents
        was 1.6× faster on two cores, but its tangents differ from one pass's in the last bit (a
        share of 3 tangents is vectorised otherwise than 6), and SLSQP on this chaotic objective
        amplifies that: the default run then took 4 rounds and 529 s instead of 3 and 297 s, and its
        gains failed the quarter-step check (measured, docs/performance.md). The cost passes, which
        split between devices bit for bit, are split instead."""
        vals, n = self._padded(values)
        lam, dlam = self._lam("lam", theta, vals), self._lam("lam_jac", theta, vals)
        jac, aux = self._launch("jac_gn" if gn else "jac", theta, vals, self.devices[0], lam, dlam,
                                np.eye(np.size(theta)))
        return {k: np.asarray(v)[:n] for k, v in aux.items()}, {k: np.asarray(v)[:n] for k, v in jac.items()}

    def jacobian_gn(self, theta, values: dict):
        """As :meth:`jacobian`, plus each plant's Gauss–Newton terms of its ISE from the exact tangents
        of e1 at every window sample: ``"gram"`` = Ts·JᵀJ (n, d, d) and ``"ejt"`` = Ts·Jᵀe (n, d), in m²·s
        (so ∂ISE/∂θ = 2·ejt); the values get ``"ise_w"`` = Ts·Σe1², the ISE recomputed from the samples."""
        if self.rig:
            raise CaseError(GN_ON_RIG)
        return self.jacobian(theta, values, gn=True)

    def jacobian_fd(self, theta, values: dict, step: float):
        """As :meth:`jacobian`, by forward differences of step ``step`` in each θ direction: θ and its
        d neighbours in one vmapped call of (d + 1)·n runs. A plant that runs non-finite at θ or at a
        neighbour gets a zero difference (as the exact tangent of the flat value it then has)."""
        theta = np.asarray(theta, dtype=float)
        out = self.values_many(np.vstack([theta, theta + step * np.eye(theta.size)]), values)
        ok = out["finite"].all(axis=0)  # (n,)
        jac = {}
        for k in ("logise", "h"):
            d = np.moveaxis((out[k][1:] - out[k][:1]) / step, 0, -1)  # (n, d) or (n, c, d)
            jac[k] = np.where(ok.reshape((-1,) + (1,) * (d.ndim - 1)), d, 0.0)
        return {k: v[0] for k, v in out.items()}, jac

    def pool_start(self, theta, values: dict, chunk: int) -> list:
        """Dispatch cost-only passes on a large set, one vmapped call of ``chunk`` plants per chunk (the
        last one padded), the chunks dealt round the devices; :func:`pool_finish` collects them."""
        n = _n(values)
        chunks = [self._padded(_take(values, np.arange(a, min(a + chunk, n))), chunk) for a in range(0, n, chunk)]
        lams = [self._lam("lam", theta, vals) for vals, _ in chunks]  # before any chunk is in flight
        handles, done = [], 0
        for (vals, m), lam in zip(chunks, lams):
            done += m
            handles.append((self._launch("val", theta, vals, _next_device(self.devices), lam), m, done, n))
        return handles

    def pool(self, theta, values: dict, chunk: int, progress=None) -> dict:
        """Cost-only values on a large set, one vmapped call per chunk of ``chunk`` plants."""
        return pool_finish(self.pool_start(theta, values, chunk), progress)


def pool_finish(handles: list, progress=None) -> dict:
    """The values of :meth:`Evaluator.pool_start`'s chunks, in order (``progress(done, total)`` after each)."""
    parts = []
    for out, m, done, n in handles:
        parts.append({k: np.asarray(v)[:m] for k, v in out.items()})
        if progress:
            progress(done, n)
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def compute_devices() -> tuple:
    """The devices the tuner spreads its batches over: every local device if they are CPU devices
    (``phajax`` makes one per core, :func:`phajax.xla_flags.host_devices`), else the first one (a
    GPU runs a whole batch)."""
    devs = jax.local_devices()
    return tuple(devs) if all(d.platform == "cpu" for d in devs) else (devs[0],)


_IN_FLIGHT: dict = {}  # device -> the last pass dispatched to it


def _drain():
    """Wait for every pass in flight."""
    while _IN_FLIGHT:
        jax.block_until_ready(_IN_FLIGHT.popitem()[1])


_DEALT = itertools.count()  # chunks dealt so far (round robin over the devices; the values do not depend on it)


def _next_device(devices: tuple):
    return devices[next(_DEALT) % len(devices)]


_EVALUATORS: dict = {}


def evaluator(case, param: Parameterisation, config, settings: Settings, stiffness_dt: float | None = None) -> Evaluator:
    """A shared :class:`Evaluator` per (case, parameterisation, step, settings that shape it): compiled once."""
    stiffness_dt = stiffness_dt or step_of(config)
    shape = (settings.margin, settings.constraint, settings.stiffness, settings.u_max, settings.resolution, stiffness_dt,
             settings.bursts)
    run = (id(config.params), config.config, config.seed) if isinstance(config, RigSetup) else config
    key = (id(case), param.controller, repr(sorted(param.bounds.items())), repr(sorted(param.offsets.items())), run, shape)
    if key not in _EVALUATORS:
        _EVALUATORS[key] = Evaluator(case, param, config, settings, stiffness_dt=stiffness_dt)
    return _EVALUATORS[key]


# --- the measure ---------------------------------------------------------------------------------------


def measure_value(logise: np.ndarray, settings: Settings) -> float:
    """F over plants from per-plant log ISE (mm²·s)."""
    if settings.measure == "logmean":
        return float(np.mean(logise))
    ise = np.exp(logise)
    if settings.measure == "mean":
        return float(np.log(np.mean(ise)))
    k = max(1, int(round((1 - settings.alpha) * logise.shape[0])))
    return float(np.log(np.mean(np.sort(ise)[-k:])))


def measure_grad(logise, jl, settings: Settings):
    """dF/dθ from per-plant log ISE and its Jacobian (n, d)."""
    n = logise.shape[0]
    if settings.measure == "logmean":
        return np.full(n, 1.0 / n) @ jl
    ise = np.exp(logise - logise.max())
    if settings.measure == "cvar":
        k = max(1, int(round((1 - settings.alpha) * n)))
        mask = np.zeros(n)
        mask[np.argsort(ise)[-k:]] = 1.0
        ise = ise * mask
    return (ise / ise.sum()) @ jl


# --- the state ------------------------------------------------------------------------------------------


@dataclass
class Counter:
    """Work done, in simulation-equivalents: a cost pass on n plants counts n, a value+Jacobian pass
    counts ``jac_ratio``·n (the measured wall-time ratio of the two passes on the same batch)."""

    value_plants: int = 0
    jac_plants: int = 0
    value_calls: int = 0
    jac_calls: int = 0
    jac_ratio: float = float("nan")
    weight: float = 1.0  # runs of the case (its step and horizon) per plant-run of the rounds: 4 per refinement,
    # times the rounds' horizon over the case's (a 5 s run of a 20 s case counts a quarter)

    def sim_equivalents(self) -> float:
        r = self.jac_ratio if math.isfinite(self.jac_ratio) else 7.0
        return self.value_plants + r * self.jac_plants

    def as_dict(self) -> dict:
        return {**dataclasses.asdict(self), "sim_equivalents": self.sim_equivalents()}


@dataclass
class State:
    """Everything the loop carries between rounds; :meth:`save` / :meth:`load` make ``--resume`` exact
    (floats are written as their shortest round-trip repr)."""

    theta0: list
    theta: list
    added: list = field(default_factory=list)  # pool indices that joined S, in order
    found: dict = field(default_factory=dict)  # plants found by the worst-plant search: {key: [values]}
    round: int = 0  # rounds done
    done: bool = False
    anchors: list = field(default_factory=list)  # each round's finite start (for restore_finite)
    counter: Counter = field(default_factory=Counter)
    log: list = field(default_factory=list)  # one entry per phase solve
    rounds: list = field(default_factory=list)  # one entry per cutting-plane round
    dt: float = 0.0  # the training step (0: the case's); a quarter of it after each refinement
    refinements: list = field(default_factory=list)  # the round checks that refined it
    T: float = 0.0  # the rounds' horizon (0: tuning.horizon's); doubled by each late check that finds plants
    late: list = field(default_factory=list)  # the late checks that lengthened it
    # strategy = "population" (tuning.population): the CMA-ES run's own state (its distribution is pickled beside)
    gen: int = 0  # generations done
    archive: list = field(default_factory=list)  # [θ, F] of the best members feasible on S, best first
    checked: list | None = None  # the incumbent the pool last saw
    clean: bool = False  # ... and whether the pool was clean there
    last_gain: int = 0  # the last generation that lowered the incumbent's F by more than 0.01
    least: list | None = None  # [θ, V] of the least violating member seen (returned if none is ever feasible)
    gens: list = field(default_factory=list)  # one row per generation
    stopped: str = ""  # "" while the search runs, then "converged" or "budget"

    def save(self, path: Path, meta: dict):
        d = dataclasses.asdict(self)
        tmp = Path(str(path) + ".tmp")
        tmp.write_text(json.dumps({"meta": meta, "state": d}))
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path, meta: dict) -> "State":
        d = json.loads(Path(path).read_text())
        if d.get("meta") != meta:
            raise CaseError(f"--resume: {path} was written by another case or [tuning] setting; "
                            "remove it or use another --out")
        s = d["state"]
        s["counter"] = Counter(**s["counter"])
        return cls(**s)


# --- the problem on one scenario set ---------------------------------------------------------------------


class SetProblem:
    """F, h and their derivatives on one scenario set S, memoised per θ for the solvers' callbacks."""

    def __init__(self, ev: Evaluator, plants: dict, settings: Settings, counter: Counter, n_obj: int):
        self.ev, self.plants, self.s, self.count = ev, plants, settings, counter
        self.n = _n(plants)
        # the measure is over the random sample only: plants added for violating would bias it
        self.n_obj = min(n_obj, self.n)
        self._v, self._j = {}, {}
        self.nonfinite_tangents = 0

    def vals(self, theta) -> dict:
        if not np.all(np.isfinite(theta)):
            raise FloatingPointError(f"a solver proposed a non-finite θ = {np.asarray(theta).tolist()}")
        k = np.asarray(theta, dtype=float).tobytes()
        if k in self._j:
            return self._j[k][0]
        if k not in self._v:
            self._v[k] = self.ev.values(theta, self.plants)
            self.count.value_plants += self.n * self.count.weight
            self.count.value_calls += 1
        return self._v[k]

    def jac(self, theta):
        k = np.asarray(theta, dtype=float).tobytes()
        if k not in self._j and self.s.jacobian == "fd":
            v, j = self.ev.jacobian_fd(theta, self.plants, self.s.fd_step)
            self._j[k] = (v, j)
            self.count.value_plants += self.n * (len(theta) + 1) * self.count.weight
            self.count.value_calls += 1
        if k not in self._j:
            v, j = (self.ev.jacobian_gn if self.s.solver == "gn" else self.ev.jacobian)(theta, self.plants)
            # a non-finite tangent (a run that explodes along θ) carries no direction: 0, and counted
            bad = sum(int(np.sum(~np.isfinite(x))) for x in j.values())
            self.nonfinite_tangents += bad
            self._j[k] = (v, {name: np.where(np.isfinite(x), x, 0.0) for name, x in j.items()})
            self.count.jac_plants += self.n * self.count.weight
            self.count.jac_calls += 1
        return self._j[k]

    def f(self, th):
        return measure_value(self.vals(th)["logise"][: self.n_obj], self.s)

    def df(self, th):
        v, j = self.jac(th)
        return measure_grad(v["logise"][: self.n_obj], j["logise"][: self.n_obj], self.s)

    def h(self, th):  # flat, ≤ 0 is feasible
        return self.vals(th)["h"].reshape(-1)

    def dh(self, th):
        return self.jac(th)[1]["h"].reshape(-1, len(th))

    def hmax(self, th) -> float:
        return float(self.h(th).max())

    def best_feasible(self):
        """The evaluated θ with every h ≤ 0 and the lowest F (None if none): a solver that ends on an
        infeasible iterate has often passed feasible, better points on the way."""
        best, fb = None, math.inf
        for k, v in list(self._v.items()) + [(k, vj[0]) for k, vj in self._j.items()]:
            if float(np.max(v["h"])) <= 0:
                f = measure_value(v["logise"][: self.n_obj], self.s)
                if f < fb:
                    best, fb = np.frombuffer(k, dtype=float).copy(), f
        return best

    def many(self, thetas, slack: float | None = None):
        """(V, F, max h) of a population (P, d) on S in one vmapped call: V = :func:`violation` of each
        member's constraints (with ``slack``, default the setting's), F its measure."""
        thetas = np.asarray(thetas, dtype=float)
        v = self.ev.values_many(thetas, self.plants)
        self.count.value_plants += self.n * len(thetas) * self.count.weight
        self.count.value_calls += 1
        viol = violation(v["h"].reshape(len(thetas), -1), self.s.slack if slack is None else slack)
        f = np.array([measure_value(row[: self.n_obj], self.s) for row in v["logise"]])
        return viol, f, v["h"].reshape(len(thetas), -1).max(axis=1)


def restore_finite(prob: SetProblem, theta, anchors: list, log: list, halvings: int = 6) -> np.ndarray:
    """θ, or if a plant of S runs non-finite there (a flat constraint nothing can act on), the point
    nearest θ on the segment to the latest anchor at which every plant of S is finite (bisection)."""
    theta = np.asarray(theta, float)
    if bool(np.all(prob.vals(theta)["finite"])):
        return theta
    for j, anchor in enumerate(reversed(anchors)):
        anchor = np.asarray(anchor, float)
        if not bool(np.all(prob.vals(anchor)["finite"])):
            continue
        good, bad = 0.0, 1.0
        for _ in range(halvings):
            mid = 0.5 * (good + bad)
            good, bad = (mid, bad) if bool(np.all(prob.vals(anchor + mid * (theta - anchor))["finite"])) else (good, mid)
        log.append({"phase": 0, "n": prob.n, "anchor": len(anchors) - j - 1, "fraction_kept": good})
        return anchor + good * (theta - anchor)
    log.append({"phase": 0, "n": prob.n, "anchor": None})
    return theta


def violation(h, slack: float) -> np.ndarray:
    """Phase I's measure of infeasibility: Σ max(h + slack, 0)² over the last axis (0: feasible with slack)."""
    r = np.maximum(np.asarray(h) + slack, 0.0)
    return np.sum(r * r, axis=-1)


def phase1(prob: SetProblem, theta, lo, hi, settings: Settings, log: list, seed: int = 0) -> np.ndarray:
    """Restore feasibility: minimise V(θ) = Σ max(h + slack, 0)² over S by CMA-ES (the ``cma``
    package) in the box [lo, hi], one vmapped call of popsize × |S| runs per generation.

    Members are ranked by V, and the feasible ones (V = 0) among themselves by F, ahead of every
    infeasible one; the search ends with the first generation that has a feasible member and
    returns its best. The initial step is σ0 = clip(max h, sigma_min, sigma): h is a log ratio and θ
    a log gain, and at unit elasticity a violation of h needs a step of about h, so a start 100×
    off searches widely while a point that a new scenario breaches by 1 % is repaired nearby
    (keeping most of what the last phase II won; measured in docs/scenario_tuning.md).

    Why derivative-free (docs/decisions.md §16): the breached side of the constraints is the cliff.
    A plant past its barrier chatters on the clipped barrier term, and its tangents describe that
    chatter, not the way back: L-BFGS-B on V with exact gradients ended "ABNORMAL" or stalled after
    0–2 iterations in 6 of 8 phase I solves measured (docs/scenario_tuning.md), and the Powell
    search that took over evaluated one θ at a time on 8–20 plants, a batch too small to use the
    machine. A population ranks candidates by V only, so a cliff costs it nothing, and a generation
    is one large batch. Returns θ itself if no member beats it."""
    import cma  # noqa: PLC0415 (a runtime dependency; imported here so the library loads without the tuner)

    t0 = time.time()
    theta = np.clip(np.asarray(theta, float), lo, hi)
    v0, f0, h0 = (x[0] for x in prob.many(theta[None]))
    best = (theta, v0, f0, h0)
    sigma0 = float(np.clip(h0, settings.sigma_min, settings.sigma))
    entry = {"phase": 1, "n": prob.n, "h_start": float(h0), "sigma0": sigma0, "generations": 0, "evaluations": 0}
    if v0 > 0:
        es = cma.CMAEvolutionStrategy(theta, sigma0, {
            "bounds": [list(lo), list(hi)], "popsize": settings.popsize, "seed": 1 + seed,
            "maxiter": settings.generations, "verbose": -9, "tolfun": 0, "tolx": 1e-6})
        while not es.stop():
            pop = np.asarray(es.ask())
            v, f, hm = prob.many(pop)
            rank = np.where(v > 0, v, f - (np.max(f) + 1.0))  # feasible members first, by F
            es.tell(list(pop), rank.tolist())
            entry["generations"] += 1
            entry["evaluations"] += len(pop)
            i = int(np.argmin(rank))
            if v[i] < best[1] or (v[i] == 0 and f[i] < best[2]):
                best = (pop[i].copy(), v[i], f[i], hm[i])
            if best[1] == 0:
                break
        entry["stop"] = "feasible" if best[1] == 0 else ",".join(sorted(es.stop()))
    log.append({**entry, "h_end": float(best[3]), "v_end": float(best[1]), "f_end": float(best[2]),
                "wall_s": time.time() - t0})
    return best[0]


def explore(prob: SetProblem, theta, lo, hi, settings: Settings, log: list, seed: int = 0, check=None) -> np.ndarray:
    """``explore`` > 0, round 0 only: a global CMA-ES search in the run's box [lo, hi] before phase II.
    Members are ranked as in phase I (feasible ones by F ahead of every infeasible one, those by V
    at no slack); σ0 = ``sigma``; it runs ``explore`` generations, or stops earlier when the best
    feasible F has gained less than 0.01 in 30 generations (measured from the paper's gains: a
    plateau of 15 generations, then a gain of 10 in ln ISE).

    ``check(θ) -> bool`` (the round check: the constraints at a quarter of the step) vets every
    feasible member that would become the best so far, at most 2 per generation, before it is
    believed; a member that fails ranks behind every infeasible one, so the search learns to leave
    that region. Without it a population search finds the gains that only the integrator makes
    feasible (measured from the naive start: the 8 best members of an unvetted search all failed
    the check, docs/scenario_tuning.md, "Explore first"). Returns the best vetted feasible member,
    else the least violating member (phase I goes on from it), else θ.

    Why: phase I stops at the first feasible point and SLSQP then descends into the basin nearest
    it; from a start 100× off that basin is a poor one (the naive start's result: median ISE 0.74×
    the paper gains')."""
    import cma  # noqa: PLC0415

    t0 = time.time()
    theta = np.clip(np.asarray(theta, float), lo, hi)
    v0, f0, _ = (x[0] for x in prob.many(theta[None], slack=0.0))
    best = (theta.copy(), float(f0)) if v0 == 0 else (None, math.inf)
    best_v = (theta.copy(), float(v0))
    es = cma.CMAEvolutionStrategy(theta, settings.sigma, {
        "bounds": [list(lo), list(hi)], "popsize": settings.popsize, "seed": 201 + seed,
        "maxiter": settings.explore, "verbose": -9, "tolfun": 0, "tolx": 1e-9, "tolstagnation": 10**9})
    trace, gens, vetted, refused = [], 0, 0, 0
    while not es.stop():
        pop = np.asarray(es.ask())
        v, f, _ = prob.many(pop, slack=0.0)
        rank = np.where(v > 0, 1e3 + v, f - (np.max(f) + 1.0))
        tries = 0
        for i in np.flatnonzero(v == 0)[np.argsort(f[v == 0], kind="stable")]:
            if f[i] >= best[1] or tries == 2:
                break
            tries += 1
            vetted += 1
            if check is None or check(pop[i]):
                best = (pop[i].copy(), float(f[i]))
                break
            refused += 1
            rank[i] = 2e3 + np.max(v)  # behind every infeasible member
        es.tell(list(pop), rank.tolist())
        gens += 1
        if best[0] is None and v.min() < best_v[1]:
            best_v = (pop[int(np.argmin(v))].copy(), float(v.min()))
        trace.append(best[1])
        if len(trace) > 30 and np.isfinite(trace[-31]) and trace[-31] - trace[-1] < 0.01:
            break
    out = best[0] if best[0] is not None else best_v[0]
    log.append({"phase": "explore", "n": prob.n, "f_start": float(f0), "f_end": best[1] if best[0] is not None else None,
                "v_end": None if best[0] is not None else best_v[1], "vetted": vetted, "refused": refused,
                "generations": gens, "evaluations": gens * settings.popsize, "best_f_by_generation": trace,
                "wall_s": time.time() - t0})
    return out


def phase2(prob: SetProblem, theta, lo, hi, settings: Settings, log: list) -> np.ndarray:
    """Lower F with every h ≤ 0: SLSQP with the objective gradient and the constraints' Jacobian, in the
    box. SLSQP judges steps by an ℓ1 merit function, so a step that breaches is shortened by its line
    search. Returns its result if it is feasible and no worse; else the best feasible point it
    evaluated (an SQP iterate may end 3e-4 outside after 30 feasible-side iterations: measured);
    else θ."""
    t0 = time.time()
    f0 = prob.f(theta)
    res = so.minimize(prob.f, theta, jac=prob.df, method="SLSQP", bounds=list(zip(lo, hi)),
                      constraints=[{"type": "ineq", "fun": lambda th: -prob.h(th), "jac": lambda th: -prob.dh(th)}],
                      options={"maxiter": settings.maxiter, "ftol": settings.ftol})
    cand = np.asarray(res.x, float)
    if prob.hmax(cand) > 0 or prob.f(cand) > f0:  # ended infeasible or worse: the best feasible point it evaluated
        seen = prob.best_feasible()
        cand = cand if seen is None else seen
    ok = prob.hmax(cand) <= 0 and prob.f(cand) <= f0
    log.append({"phase": 2, "n": prob.n, "f_start": f0, "f_end": prob.f(cand), "h_end": prob.hmax(cand),
                "nit": int(res.nit), "message": str(res.message), "accepted": bool(ok), "wall_s": time.time() - t0})
    return cand if ok else np.asarray(theta, float)


def gn_model(prob: SetProblem, theta):
    """The Gauss–Newton model of F = mean ln ISE at θ: (c, B, I), each plant's ISE modelled as
    ISE_i(θ + d) ≈ I_i + 2·c_i·d + dᵀB_i·d = Ts·Σ_k (e_ik + J_ik·d)² (+ the floor), with J_ik = ∂e1(t_k)/∂θ
    the exact tangents at every window sample; F's model is then mean_i ln(ISE_i model / I_i)."""
    v, j = prob.jac(theta)
    n = prob.n_obj
    ise = np.exp(v["logise"][:n]) * 1e-6  # m²·s, the floor included as in F
    return j["ejt"][:n], 0.5 * (j["gram"][:n] + np.swapaxes(j["gram"][:n], 1, 2)), ise


def gn_step(model, h, dh, lo, hi):
    """The step d minimising the model F(θ + d) − F(θ) = mean_i ln(1 + (2c_i·d + dᵀB_i·d)/I_i) subject to
    h + dh·d ≤ 0 and lo ≤ d ≤ hi (SLSQP on the model itself, d unknowns, no simulation), and the
    decrease the model predicts."""
    c, b, ise = model
    cw, bw = c / ise[:, None], b / ise[:, None, None]

    def m(d):
        q = 1.0 + 2.0 * cw @ d + np.einsum("i,nij,j->n", d, bw, d)
        return float(np.mean(np.log(np.maximum(q, 1e-300))))

    def dm(d):
        q = 1.0 + 2.0 * cw @ d + np.einsum("i,nij,j->n", d, bw, d)
        return np.mean((2.0 * cw + 2.0 * np.einsum("nij,j->ni", bw, d)) / np.maximum(q, 1e-300)[:, None], axis=0)

    res = so.minimize(m, np.zeros(c.shape[1]), jac=dm, method="SLSQP", bounds=list(zip(lo, hi)),
                      constraints=[{"type": "ineq", "fun": lambda d: -(h + dh @ d), "jac": lambda d: -dh}],
                      options={"maxiter": 200, "ftol": 1e-12})
    d = np.clip(np.asarray(res.x, float), lo, hi)
    return d, -m(d)


def phase2_gn(prob: SetProblem, theta, lo, hi, settings: Settings, log: list) -> np.ndarray:
    """``solver = "gn"``: lower F with every h ≤ 0 by a feasible trust-region SQP on the Gauss–Newton
    model of :func:`gn_model`, with the constraints linearised by their exact Jacobians.

    Each iteration solves the model's QP in the box ∩ {‖d‖∞ ≤ Δ}, runs the trial point on S (cost
    only) and accepts it only if every h ≤ 0 there and F is lower; then one value+Jacobian pass at
    the new point. A trial that breaches is corrected once on the same model (a second-order
    correction: each linearised constraint backed off by the curvature error it showed at the trial,
    Nocedal & Wright §18.3), so a step along an active constraint is not lost to that constraint's
    curvature. Δ doubles when the step reached it and F fell by ≥ 3/4 of the predicted decrease and is
    quartered on a rejected or poor step (Moré's rule). What SLSQP learns by BFGS over many Jacobians
    is in the model from the first: the exact tangent of every window sample of every training plant.
    Stops when the predicted decrease is below ``ftol``, Δ below 1e-3, or after ``maxiter`` Jacobians."""
    t0 = time.time()
    th = np.asarray(theta, float)
    f = f0 = prob.f(th)
    delta, nit, trials, accepted, corrections, msg = settings.radius, 0, 0, 0, 0, "iteration limit"
    steps = []  # every trial: the model's predicted decrease of F against the one measured
    while nit < settings.maxiter and msg == "iteration limit":
        model = gn_model(prob, th)
        h, dh = prob.h(th), prob.dh(th)
        nit += 1
        back, corrected = np.zeros_like(h), False
        while True:
            d, pred = gn_step(model, h + back, dh, np.maximum(lo - th, -delta), np.minimum(hi - th, delta))
            if pred < settings.ftol:
                msg = "predicted decrease below ftol"
                break
            trials += 1
            ft, ht = prob.f(th + d), prob.h(th + d)
            size = float(np.max(np.abs(d)))
            steps.append({"jacobian": nit, "radius": delta, "size": size, "predicted": pred, "actual": f - ft,
                          "hmax": float(ht.max())})
            if ht.max() <= 0 and ft < f:
                ratio = (f - ft) / pred
                th, f, accepted = th + d, ft, accepted + 1
                if ratio >= 0.75 and size >= 0.99 * delta:
                    delta = min(2.0 * delta, settings.step_box)
                elif ratio < 0.25:
                    delta = 0.25 * size
                break
            if ht.max() > 0 and not corrected:  # the second-order correction, on the same model
                back = np.maximum(back, ht - (h + dh @ d))
                corrected, corrections = True, corrections + 1
                continue
            delta, corrected = 0.25 * size, False
            if delta < 1e-3:
                msg = "trust region below 1e-3"
                break
    log.append({"phase": 2, "solver": "gn", "n": prob.n, "f_start": f0, "f_end": f, "h_end": prob.hmax(th),
                "nit": nit, "trials": trials, "accepted_steps": accepted, "corrections": corrections,
                "steps": steps, "message": msg, "accepted": bool(f < f0), "wall_s": time.time() - t0})
    return th


def phase2_cma(prob: SetProblem, theta, lo, hi, settings: Settings, log: list, seed: int = 0) -> np.ndarray:
    """``solver = "cma"``: lower F with every h ≤ 0 by CMA-ES in the trust box, feasible members ranked
    by F ahead of every infeasible one (by V), ``maxiter`` generations of ``popsize`` (at the measured
    Jacobian ratio of about 16, the same simulation budget as ``maxiter`` SLSQP iterations).
    Returns the best feasible member seen, or θ if none beats it."""
    import cma  # noqa: PLC0415

    t0 = time.time()
    theta = np.asarray(theta, float)
    f0 = prob.f(theta)
    best = (theta, f0)
    es = cma.CMAEvolutionStrategy(theta, settings.sigma_phase2, {
        "bounds": [list(lo), list(hi)], "popsize": settings.popsize, "seed": 101 + seed,
        "maxiter": settings.maxiter, "verbose": -9, "tolfun": 1e-6, "tolx": 1e-6})
    gens = 0
    while not es.stop():
        pop = np.asarray(es.ask())
        v, f, _ = prob.many(pop, slack=0.0)
        es.tell(list(pop), np.where(v > 0, 1e3 + v, f).tolist())
        gens += 1
        ok = np.flatnonzero(v == 0)
        if ok.size and f[ok].min() < best[1]:
            i = ok[np.argmin(f[ok])]
            best = (pop[i].copy(), float(f[i]))
    log.append({"phase": 2, "solver": "cma", "n": prob.n, "f_start": f0, "f_end": best[1], "h_end": prob.hmax(best[0]),
                "generations": gens, "message": ",".join(sorted(es.stop())), "accepted": best[1] < f0,
                "wall_s": time.time() - t0})
    return best[0]


def solve_round(prob: SetProblem, theta, lower, upper, settings: Settings, log: list, seed: int = 0) -> np.ndarray:
    """Phase I in the run's whole box if θ breaches on S, then phase II, if feasible, in the trust box
    (half-width ``step_box``) around phase I's result: the trust region is for SQP's linearisation,
    not for the search of a feasible point."""
    if prob.hmax(theta) > 0:
        theta = phase1(prob, theta, lower, upper, settings, log, seed=seed)
    if prob.hmax(theta) <= 0:
        lo = np.maximum(lower, theta - settings.step_box)
        hi = np.minimum(upper, theta + settings.step_box)
        solve = {"slsqp": phase2, "gn": phase2_gn}.get(settings.solver) or partial(phase2_cma, seed=seed)
        theta = solve(prob, theta, lo, hi, settings, log)
    return theta


def cut(ev: Evaluator, theta, pool: dict, in_set: np.ndarray, settings: Settings, counter: Counter):
    """The pool's values at θ and the pool plants to add to S: the ``add`` most violating ones not in S."""
    pm = ev.pool(theta, pool, settings.chunk)
    counter.value_plants += _n(pool) * counter.weight
    counter.value_calls += math.ceil(_n(pool) / settings.chunk)
    hmax = pm["h"].max(axis=1)
    order = np.argsort(-hmax, kind="stable")
    pick = [int(i) for i in order if hmax[i] > 0 and not in_set[i]][: settings.add]
    return pm, hmax, pick


def late_check(ev_case: Evaluator, theta, pool: dict, in_set: np.ndarray, settings: Settings, counter: Counter):
    """The pool at the case's own horizon, where the rounds run a shorter one and found the pool clean:
    the plants whose exact peak |e1|/kb or |s|/ρ passes 1 − margin, whose peak drive passes ``u_max``
    (where there is an effort bound), or that diverge, later than the rounds see. Returns (their count,
    the ``add`` worst of them not in S, the largest of those values: log(peak/(1 − margin)) and
    log(max |u|/u_max), as the rounds' constraints measure them).

    Exact peaks, not the constraints' p-norms: ‖x‖₁₆ over the samples grows with the run's length
    (by up to 4^(1/16) = 1.09 from 5 to 20 s for a stationary x) where the peak does not, so the
    p-norm would call every plant near its margin late. The effort bound is checked too: a result
    whose 5 s runs kept 10 V needed 48 V at 20 s and breached the barrier on 3 held-out plants
    (population strategy, CMA-ES seed 3, docs/scenario_tuning.md)."""
    pm = ev_case.pool(theta, pool, settings.chunk)
    counter.value_plants += _n(pool)  # at the case's horizon and the case's step: one run each
    counter.value_calls += math.ceil(_n(pool) / settings.chunk)
    peak = np.maximum(pm["peak_e1"] / ev_case.kb, pm["s_ratio"])
    h = np.log(np.maximum(peak, 1e-300) / (1.0 - settings.margin))
    if settings.u_max > 0:  # the effort constraint has no margin (Evaluator: max |u| / u_max)
        h = np.maximum(h, np.log(np.maximum(np.asarray(pm["max_abs_u"], float), 1e-300) / settings.u_max))
    hs = np.where(pm["finite"], h, NONFINITE_H)
    bad = hs > 0
    order = np.argsort(-hs, kind="stable")
    pick = [int(i) for i in order if bad[i] and not in_set[i]][: settings.add]
    return int(bad.sum()), pick, float(hs.max())


def lengthen(st: State, config, settings: Settings, train, late: tuple, where: dict, say, label: str, who: str):
    """After a :func:`late_check` that found plants: they join S, the training horizon doubles (up to the
    case's) and the run's weight with it; ``late`` = (count, picks, largest h), ``where`` the keys that
    place the event in ``st.late``. Returns the new training configuration."""
    n_late, late_pick, late_h = late
    t_old = horizon_of(train)
    t_new = min(2 * t_old, horizon_of(config))
    st.late.append({**where, "T": t_old, "T_new": t_new, "plants": n_late, "hmax": late_h, "added": late_pick})
    st.added = st.added + late_pick  # (late_check picks only plants not yet in S)
    st.T = t_new
    st.counter.weight *= t_new / t_old
    say(f"[tune] {label}: {n_late} pool plants leave kb or the barrier or pass the effort bound within the case's "
        f"{horizon_of(config):g} s but not within {t_old:g} s; {who} {t_new:g} s from now on")
    return training_config(config, settings, t_new)


def box(spec: unc.Spec) -> dict:
    """The uncertainty box {key: (low, high)}: uniform at its ends, normal at ±4 sd (its truncation),
    lognormal at ±4 sd of ln; fixed keys are left out (nothing to search)."""
    out = {}
    for key, d in spec.dists:
        if d.kind == "uniform":
            out[key] = (d.a, d.b)
        elif d.kind == "normal":
            out[key] = (d.a - unc.TRUNCATE_SD * d.b, d.a + unc.TRUNCATE_SD * d.b)
        elif d.kind == "lognormal":
            out[key] = (math.exp(d.a - unc.TRUNCATE_SD * d.b), math.exp(d.a + unc.TRUNCATE_SD * d.b))
    return out


def worst_plants(ev: Evaluator, theta, starts: dict, spec: unc.Spec, steps: int, counter: Counter,
                 step: float = 0.1) -> tuple[dict, np.ndarray]:
    """Search the uncertainty box for the plants where the gains θ come closest to (or past) a constraint:
    normalised gradient ascent on a smooth maximum of the plant's constraints h, in the box's unit
    coordinates (the simulator is differentiable in the plant too), from each plant of ``starts``,
    clipped to the box; keeps each start's best point. Returns (values, their largest h)."""
    bx = box(spec)
    keys = sorted(k for k in bx if k in starts)
    lo = np.array([bx[k][0] for k in keys])
    hi = np.array([bx[k][1] for k in keys])
    fixed = {k: v for k, v in starts.items() if k not in keys and k != "_key"}
    noise = jnp.asarray(starts["_key"], jnp.uint32) if "_key" in starts else jnp.zeros((_n(starts), 2), jnp.uint32)
    if "_fn_ascent" not in ev._fns:
        def hsmooth(th, u, rest, key):
            vals = {**rest, **{k: lo[i] + u[i] * (hi[i] - lo[i]) for i, k in enumerate(keys)}}
            c = unc.apply(ev.case, {k: jnp.asarray(v) for k, v in vals.items()}).case
            h = ev._one_full(th, c, key)[0]["h"]
            v = jax.scipy.special.logsumexp(LSE_BETA * h) / LSE_BETA
            return v, v

        # forward mode: one tangent per uncertain key (≈ 10), no stored trajectory
        jf = jax.jacfwd(hsmooth, argnums=1, has_aux=True)
        ev._fns["_fn_ascent"] = jax.jit(jax.vmap(lambda th, u, rest, key: jf(th, u, rest, key)[::-1],
                                                 in_axes=(None, 0, 0, 0)))
    fn = ev._fns["_fn_ascent"]
    n = _n(starts)
    u = np.stack([(np.asarray(starts[k], float) - lo[i]) / (hi[i] - lo[i]) for i, k in enumerate(keys)], axis=1)
    u = np.clip(u, 0.0, 1.0)
    rest = {k: np.asarray(v, float) for k, v in fixed.items()}
    best_u, best_h = u.copy(), np.full(n, -np.inf)
    for _ in range(steps + 1):
        hv, g = fn(jnp.asarray(theta), jnp.asarray(u), {k: jnp.asarray(v) for k, v in rest.items()}, noise)
        counter.jac_plants += n * counter.weight
        counter.jac_calls += 1
        hv, g = np.asarray(hv), np.asarray(g)
        better = hv > best_h
        best_u[better], best_h[better] = u[better], hv[better]
        norm = np.linalg.norm(g, axis=1, keepdims=True)
        u = np.clip(u + step * np.where(norm > 0, g / np.maximum(norm, 1e-300), 0.0), 0.0, 1.0)
    vals = {**{k: lo[i] + best_u[:, i] * (hi[i] - lo[i]) for i, k in enumerate(keys)}, **rest}
    if "_key" in starts:
        vals["_key"] = starts["_key"]
    return {k: vals[k] for k in starts}, best_h


def measure_jac_ratio(ev: Evaluator, theta, plants: dict, reps: int = 2, solver: str = "slsqp") -> float:
    """Wall time of value+Jacobian over cost-only on the same batch (both compiled first; both run on
    the first device)."""
    jac = ev.jacobian_gn if solver == "gn" else ev.jacobian
    ev.values(theta, plants), jac(theta, plants)
    tv = tj = float("inf")
    for _ in range(reps):
        t = time.perf_counter(); ev.values(theta, plants); tv = min(tv, time.perf_counter() - t)  # noqa: E702
        t = time.perf_counter(); jac(theta, plants); tj = min(tj, time.perf_counter() - t)  # noqa: E702
    return tj / tv


# --- checks ------------------------------------------------------------------------------------------------


def summary(v: dict, names: tuple | None = None) -> dict:
    """Reported metrics of a set of plants: median / p99 ISE (mm²·s) over finite runs, the largest
    peak |e1| (mm) and |s|/ρ, kb violations and barrier breaches with their 95 % Clopper–Pearson
    intervals, non-finite runs; where the values carry the constraints ``h``, the plants outside the
    tuner's own constraints (any h > 0, or non-finite), with their interval, and with the constraints'
    ``names`` the finite plants outside each one (``outside_by``)."""
    n = len(v["ise"])
    fin = np.asarray(v["finite"], bool)
    ise = np.asarray(v["ise"], float)[fin] * 1e6
    out = {"n": n, "nonfinite": int(n - fin.sum()),
           "median_ise_mm2s": float(np.median(ise)) if ise.size else float("nan"),
           "p99_ise_mm2s": float(np.quantile(ise, 0.99)) if ise.size else float("nan"),
           "max_peak_e1_mm": float(np.max(np.asarray(v["peak_e1"])[fin])) * 1e3 if fin.any() else float("nan"),
           "max_s_over_rho": float(np.max(np.asarray(v["s_ratio"])[fin])) if fin.any() else float("nan"),
           "max_lam_dt": float(np.max(np.asarray(v["lam_dt"])[fin])) if fin.any() else float("nan"),
           "max_abs_u_V": float(np.max(np.asarray(v["max_abs_u"])[fin])) if fin.any() else float("nan")}
    if "burst" in v and np.isfinite(np.asarray(v["burst"], float)[fin]).any():  # only with [tuning] bursts
        out["max_burst_per_s"] = float(np.max(np.asarray(v["burst"], float)[fin]))
    if "effort" in v:  # Σu²·Ts over the window: what a law spends for its error (the Pareto plot's x)
        out["median_effort_V2s"] = float(np.median(np.asarray(v["effort"])[fin])) if fin.any() else float("nan")
    outside = {}
    if "h" in v:  # the tuner's own constraints (kb and barrier with their margin, effort, stiffness): h > 0
        h = np.asarray(v["h"], float).reshape(n, -1)
        outside = {"outside_constraints": ~fin | np.any(h > 0, axis=1)}
        if names is not None and len(names) == h.shape[1]:
            out["outside_by"] = {name: int(np.sum(fin & (h[:, i] > 0))) for i, name in enumerate(names)}
    for k, flags in (("violated", v["violated"]), ("breached", v["breached"]), *outside.items()):
        c = int(np.sum(flags))
        out[k] = c
        out[f"{k}_ci95"] = list(clopper_pearson(c, n)) if n else [0.0, 1.0]
    return out


STEP_METRICS = ("median_ise_mm2s", "p99_ise_mm2s", "max_peak_e1_mm", "max_s_over_rho")


def nudged(case, values: dict, eps: float) -> dict:
    """The same plants with their mass scaled by (1 + eps): an invisible change, for the chaos floor."""
    m = np.asarray(values["m"], float) if "m" in values else np.full(_n(values), float(case.plant.m))
    return {**values, "m": m * (1.0 + eps)}


def nudges(k: int) -> list:
    """The k relative mass nudges of the chaos floor: ±1e-9, ±2e-9, … (alternating signs)."""
    return [CHAOS_EPS * (j // 2 + 1) * (-1) ** j for j in range(k)]


def step_check(case, param, config, settings: Settings, theta, plants: dict) -> dict:
    """The reported metrics at the run's step (``config.dt``, or the rig's plant sub-step) and at a
    quarter of it on ``plants``, against the
    **chaos floor**: the same metrics at ``config.dt`` on the same plants with every plant's mass
    scaled by 1 + ε, for ``nudges`` (19) invisible ε of about 1e-9. Passes if the step moves the
    metrics no more than the nudges do, judged over all metrics at once by :func:`joint_rank_test`
    (with 19 nudges, a rank test at 5 % for the 4 metrics together), and no breach, kb violation or
    non-finite run appears or vanishes. ``nudges = 0``: the plain ``dt_tol`` rule. The per-metric
    view (``allowed`` = max(``dt_tol``, the largest nudge change), ``per_metric_passed``) is
    reported beside it.

    Why a floor (docs/scenario_tuning.md, "The step check and chaos"): the closed loop on these
    plants is chaotic in its 16–20 s window. A 1e-12 relative change of one plant's mass moves its
    ISE by 1.2 % (median over the 32 most active plants, gains tuned from the naive start; 0.07 % for
    the paper's), and the per-plant ISE does not settle as the step shrinks to 7.8 µs. No step makes
    such a number converge to 1 %; what a user can check is that the step changes the reported
    statistics by no more than an invisible change of the plant does. A change above the floor is the
    integrator's, and fails."""
    fine = at_step(config, step_of(config) / 4)
    s0 = dataclasses.replace(settings, stiffness=0.0)  # the stiffness is a constraint, not a metric
    coarse_ev = evaluator(case, param, config, s0)
    eps = nudges(settings.nudges)
    n = _n(plants)
    copies = [nudged(case, plants, e) for e in eps]
    # every pass dispatched before any is collected, so the devices share them
    # the two unnudged passes in one chunk of the set's own size (a multiple of 8), not padded to `chunk`:
    # 80 plants padded to 250 made the quarter-step pass cost 3x what it computes
    own = min(settings.chunk, 8 * math.ceil(n / 8))
    started = [coarse_ev.pool_start(theta, plants, own), evaluator(case, param, fine, s0).pool_start(theta, plants, own)]
    if eps:  # every nudged copy of the plants in one batched pass, then one summary per nudge
        started.append(coarse_ev.pool_start(
            theta, {k: np.concatenate([c[k] for c in copies]) for k in copies[0]}, settings.chunk))
    a, b, *rest = [pool_finish(h) for h in started]
    sa, sb = summary(a), summary(b)
    rel = {k: abs(sa[k] - sb[k]) / max(abs(sb[k]), 1e-300) for k in STEP_METRICS}
    moved = []  # each nudge's relative change of each metric
    if eps:
        allv = rest[0]
        for j in range(len(eps)):
            sn = summary({k: v[j * n:(j + 1) * n] for k, v in allv.items()})
            moved.append({k: abs(sn[k] - sa[k]) / max(abs(sa[k]), 1e-300) for k in STEP_METRICS})
    floor = {k: max([m[k] for m in moved], default=0.0) for k in STEP_METRICS}
    allowed = {k: max(settings.dt_tol, floor[k]) for k in STEP_METRICS}
    joint = joint_rank_test(rel, moved, settings.dt_tol)
    both = np.asarray(a["finite"], bool) & np.asarray(b["finite"], bool)
    with np.errstate(invalid="ignore", divide="ignore"):
        per = np.abs(a["ise"] - b["ise"]) / np.abs(b["ise"])
    worst = max(rel.values())
    same = all(sa[k] == sb[k] for k in ("violated", "breached", "nonfinite"))
    return {"dt": step_of(config), "dt_fine": step_of(fine), "T": horizon_of(config), "n": _n(plants),
            "rel_change": rel, "worst": worst,
            "nudges": settings.nudges, "chaos_floor": floor, "allowed": allowed,
            "worst_over_allowed": max(rel[k] / allowed[k] for k in STEP_METRICS),
            "counts_coarse": {k: sa[k] for k in ("violated", "breached", "nonfinite")},
            "counts_fine": {k: sb[k] for k in ("violated", "breached", "nonfinite")},
            "per_plant_ise_worst": float(np.max(per[both])) if both.any() else float("nan"),
            "per_metric_passed": bool(all(rel[k] <= allowed[k] for k in STEP_METRICS)),
            "joint_statistic": joint[1], "joint_nudge_max": joint[2],
            "passed": bool(joint[0] and same)}


def round_check(case, param, config, settings: Settings, theta, plants: dict) -> dict:
    """Does a round's result keep its constraints where the integrator has converged? Its constraints on
    the scenario set at a quarter of the training step: every plant finite, and every constraint but
    the stiffness (a property of the gains and the step, not of the run) at most ``-ln(1 - margin)``, i.e.
    within kb, ρ and u_max / (1 - margin) themselves. The margin is what the run keeps for what it does
    not see: the loop's chaos moves a plant's peaks by several % with any change, so the finer step is
    held to the bounds, not to the margin. What it catches is the optimiser using the integrator: on
    seed 2028 of the default run, RK4 at the case's step damped a growing 536 Hz mode of the loop, and
    the last round's result needed 89 V at a quarter step where it needed 3.7 V at the case's
    (docs/scenario_tuning.md, "The default run on other seeds")."""
    fine = at_step(config, step_of(config) / 4)
    ev = evaluator(case, param, fine, dataclasses.replace(settings, stiffness=0.0))
    v = ev.values(theta, plants)
    limit = -math.log1p(-settings.margin)
    hmax = v["h"].max(axis=0)
    return {"dt": step_of(config), "dt_fine": step_of(fine), "n": _n(plants), "limit": limit,
            "hmax_by": dict(zip(ev.constraint_names, hmax.tolist())), "nonfinite": int(np.sum(~v["finite"])),
            "max_abs_u": float(np.max(v["max_abs_u"])),
            "passed": bool(np.all(v["finite"]) and float(hmax.max()) <= limit)}


def joint_rank_test(step: dict, nudges: list, dt_tol: float) -> tuple:
    """Does the step move the metrics more than invisible nudges do, over all metrics at once?

    ``step``: each metric's relative change with the step; ``nudges``: the same per nudge. Every change
    is first raised to ``dt_tol`` (what moves less than 1 % is fine, whoever moved it), then divided by
    that metric's median over the step and the nudges, and each perturbation is scored by its largest
    scaled change. The check fails only if the step's score is strictly the largest. If the step were
    one more invisible perturbation, the k + 1 scores would be exchangeable, so it fails with
    probability at most 1/(k + 1): 5 % with 19 nudges, **over all metrics together**.

    The earlier rule tested each of the 4 metrics at 5 %, and so failed up to 1 − 0.95⁴ = 19 % of
    sound results. Every result that rule passed passes this one too. Without nudges this is the
    plain rule: every change ≤ ``dt_tol``. Returns (passed, the step's score, the nudges' largest)."""
    keys = list(step)
    if not nudges:
        return all(step[k] <= dt_tol for k in keys), max(step.values()), float("nan")
    rows = [step] + list(nudges)
    capped = np.array([[max(r[k], dt_tol) for k in keys] for r in rows])
    score = (capped / np.median(capped, axis=0)).max(axis=1)
    return bool(score[0] <= score[1:].max()), float(score[0]), float(score[1:].max())


def heldout(case, param, config, settings: Settings, thetas: dict, plants: dict, progress=None,
            stiffness_dt: float | None = None) -> dict:
    """:func:`summary` of each named θ on an independent sample (cost only); ``stiffness_dt`` as in
    :class:`Evaluator`."""
    ev = evaluator(case, param, config, settings, stiffness_dt)
    started = {name: ev.pool_start(th, plants, settings.chunk) for name, th in thetas.items()}  # the devices share them
    return {name: summary(pool_finish(h, progress), ev.constraint_names) for name, h in started.items()}


# --- the loop -----------------------------------------------------------------------------------------------


@dataclass
class Result:
    theta: np.ndarray
    theta0: np.ndarray
    gains: dict
    state: State
    step_checks: list  # the quarter-step checks, from the training step down to the first that passed
    heldout: dict
    eval_dt: float  # the step of the reported (held-out) numbers: the case's, or finer where it did not converge
    set_size: int
    wall_s: float
    scenario_bound: dict | None = None  # Campi–Garatti compression bound, where the run allows it
    train_dt: float = 0.0  # the step the last round solved at: the case's, or finer where a round check refined it
    train_T: float = 0.0  # the rounds' horizon [s] (tuning.horizon, or the case's); the checks run the case's


def bound_for(st: State, n_set: int, pool: int, settings: Settings, horizon: float | None = None) -> dict | None:
    """The scenario-theory bound for a finished run: the result satisfies all n = |S0| + pool i.i.d.
    scenarios (the pool's last pass found none violating) and the run is reproduced from the k plants
    of S (running it with the pool cut to the added plants picks the same plants in the same rounds,
    the solvers being deterministic). None when that does not hold: the run stopped with pool
    plants violating, or the worst-plant search added plants that are not i.i.d. draws. ``horizon``: the
    rounds' runs [s], whose constraints it bounds (with a training horizon shorter than the case's, the
    event on those runs, not on the case's)."""
    if not st.done or st.found or pool == 0 or n_set <= 1:
        return None
    n, k = n_set + pool, n_set + len(st.added)
    return {"n": n, "k": k, "beta": 0.05, "epsilon": compression_bound(n, k, 0.05),
            "kind": "compression (Campi & Garatti 2018; Margellos, Prandini & Lygeros 2015)", "horizon_s": horizon}


def _scenarios(base: dict, pool: dict | None, st: State) -> dict:
    """S: the random sample, the pool plants added by the cutting planes, the plants the search found."""
    plants = _cat(base, _take(pool, st.added)) if pool is not None and st.added else base
    if st.found:
        plants = _cat(plants, {k: np.asarray(st.found[k]) for k in plants})
    return plants


def gains_dict(param, theta, ev) -> dict:
    g = param.to_gains(jnp.asarray(theta), ev.kb, ev.e1_0)
    return {k: float(v) for k, v in zip(param.names, g)}


@dataclass
class Run:
    """What every strategy sets up once from θ0 and the case: the state (new or resumed), the box, the
    training sample S0 and the pool, the rounds' horizon and step and their evaluator."""

    state: State
    theta0: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    n_set: int
    rig: RigSetup | None
    base: dict
    pool: dict | None
    train: object  # the rounds' configuration (tuning.horizon, or the case's)
    run_cfg: object  # ... at the training step
    ev: Evaluator
    t_start: float


def open_run(case, param: Parameterisation, config, spec: unc.Spec | None, theta0, settings: Settings,
             checkpoint: Path | None, resume: bool, meta: dict, say) -> Run:
    t_start = time.time()
    theta0 = np.asarray(theta0, dtype=float)
    if resume and checkpoint is not None and Path(checkpoint).exists():
        st = State.load(checkpoint, meta)
        say(f"[tune] resumed after {'generation ' + str(st.gen) if st.gen else 'round ' + str(st.round)}")
    else:
        st = State(theta0=theta0.tolist(), theta=theta0.tolist(), anchors=[theta0.tolist()])
        st.counter.weight = horizon_of(training_config(config, settings)) / horizon_of(config)
    n_set = settings.samples if spec is not None and spec.dists else 1
    rig = config if isinstance(config, RigSetup) else None
    base = plant_values(spec, SET_OFFSET, np.arange(n_set), rig)
    pool = plant_values(spec, POOL_OFFSET, np.arange(settings.pool), rig) if n_set > 1 else None
    st.dt = st.dt or step_of(config)
    train = training_config(config, settings, st.T or None)  # the rounds' horizon: tuning.horizon, or the case's
    run_cfg = train if st.dt == step_of(config) else at_step(train, st.dt)  # the training step
    ev = evaluator(case, param, run_cfg, settings, stiffness_dt=step_of(config))  # the gains keep the case's step
    # the box: ±box around the start, and not below where an offset gain would reach 0 (Parameterisation.theta_floor)
    lower = np.minimum(theta0, np.maximum(theta0 - settings.box, np.asarray(param.theta_floor(), float)))
    return Run(st, theta0, lower, theta0 + settings.box, n_set, rig, base, pool, train, run_cfg,
               ev, t_start)


def tune(case, param: Parameterisation, config, spec: unc.Spec | None, theta0, *,
         settings: Settings = Settings(), checkpoint: Path | None = None, resume: bool = False,
         meta: dict | None = None, progress=None, log=print) -> Result:
    """Scenario tuning from θ0: rounds of (restore finite → phase I → phase II → round check → cut) on
    a growing scenario set, then the quarter-step check and the held-out check. A round whose result
    fails :func:`round_check` is solved again at a quarter of the training step, which stays the
    run's from then on (at most ``refine`` times); the stiffness stays at the case's step.
    ``strategy = "population"`` is :func:`tuning.population.tune` (one CMA-ES run with cutting
    planes), which ends in the same checks (:func:`close_run`).

    ``checkpoint``: a JSON file written after every round; with ``resume`` the run continues from it
    and ends with the same numbers as an uninterrupted run. ``progress(done, total, text)`` is called
    after each round and check; ``log(text)`` gets one line per round (``None``: silent).
    ``config``: the simulation's :class:`~phajax.simulate.SimConfig`, or a
    :class:`~phajax.rig.case.RigSetup` to tune on the virtual rig."""
    if settings.strategy != "rounds":  # tuning.population builds on this module, not the other way round
        raise ValueError(f"tuning.scenario.tune runs strategy = \"rounds\"; strategy = {settings.strategy!r} is "
                         "tuning.population.tune")
    say = log or (lambda *_: None)
    meta = meta or {}
    r = open_run(case, param, config, spec, theta0, settings, checkpoint, resume, meta, say)
    st, theta0, lower, upper, n_set, base, pool = r.state, r.theta0, r.lower, r.upper, r.n_set, r.base, r.pool
    train, run_cfg, ev, t_start = r.train, r.run_cfg, r.ev, r.t_start
    counter = st.counter
    total = settings.rounds + 2
    if not math.isfinite(counter.jac_ratio) and settings.jacobian == "fd":
        counter.jac_ratio = float(theta0.size + 1)  # by construction: d + 1 cost runs per plant
    if not math.isfinite(counter.jac_ratio) and settings.solver in ("slsqp", "gn"):  # no Jacobian is taken otherwise
        counter.jac_ratio = measure_jac_ratio(ev, np.asarray(st.theta), base, solver=settings.solver)
        counter.value_plants += 3 * n_set * counter.weight  # the timing passes count too
        counter.jac_plants += 3 * n_set * counter.weight
    last_pool = None  # the pool's values at the last round's result (the step check reuses them)
    while not st.done and st.round < settings.rounds:
        plants = _scenarios(base, pool, st)
        prob = SetProblem(ev, plants, settings, counter, n_obj=n_set)
        theta = restore_finite(prob, np.asarray(st.theta), [np.asarray(a) for a in st.anchors], st.log)
        st.anchors.append(theta.tolist())
        if st.round == 0 and settings.explore:
            def vet(th, prob=prob, plants=plants, run_cfg=run_cfg):
                counter.value_plants += 4 * prob.n * counter.weight
                return round_check(case, param, run_cfg, settings, th, plants)["passed"]

            theta = explore(prob, theta, lower, upper, settings, st.log, check=vet if settings.refine else None)
        theta = solve_round(prob, theta, lower, upper, settings, st.log, seed=st.round)
        # the step follows the candidate: a result that leaves its constraints at a quarter step is the
        # integrator's, so the round is solved again, from its start, at that step (at most `refine` times)
        rc = None
        if len(st.refinements) < settings.refine:
            rc = round_check(case, param, run_cfg, settings, theta, plants)
            counter.value_plants += 4 * prob.n * counter.weight
        if rc is not None and not rc["passed"]:
            st.refinements.append({"round": st.round, **rc})
            st.dt, counter.weight = rc["dt_fine"], 4 * counter.weight
            run_cfg = at_step(train, st.dt)
            ev = evaluator(case, param, run_cfg, settings, stiffness_dt=step_of(config))
            st.anchors.pop()  # the round starts again from where it started
            say(f"[tune] round {st.round}: at dt = {rc['dt_fine']:g} s its result leaves its constraints "
                f"(largest h {max(rc['hmax_by'].values()):.3g} > {rc['limit']:.3g}, {rc['nonfinite']} non-finite); "
                f"solving it again at that step")
            if checkpoint is not None:
                st.save(checkpoint, meta)
            continue
        hs = prob.vals(theta)["h"]
        row = {"round": st.round, "set_size": prob.n, "set_hmax": prob.hmax(theta), "set_f": prob.f(theta),
               "set_hmax_by": dict(zip(ev.constraint_names, hs.max(axis=0).tolist())),
               "nonfinite_tangents": prob.nonfinite_tangents, "dt": st.dt, "T": horizon_of(train), "round_check": rc}
        if pool is not None:
            in_set = np.zeros(settings.pool, bool)
            in_set[st.added] = True
            pm, hmax, pick = cut(ev, theta, pool, in_set, settings, counter)
            last_pool = (theta.copy(), pm)
            row.update(pool_violating=int(np.sum(hmax > 0)), pool_breached=int(pm["breached"].sum()),
                       pool_left_kb=int(pm["violated"].sum()), pool_hmax=float(hmax.max()),
                       pool_hmax_by=dict(zip(ev.constraint_names, pm["h"].max(axis=0).tolist())),
                       pool_median_ise_mm2s=float(np.median(pm["ise"][pm["finite"]])) * 1e6 if pm["finite"].any()
                       else float("nan"), added=pick)
            st.added = st.added + pick
            n_found = 0
            if settings.ascent:
                top = np.argsort(-hmax, kind="stable")[: settings.ascent]
                vals, hv = worst_plants(ev, theta, _take(pool, top), spec, settings.ascent_steps, counter)
                new = np.flatnonzero(hv > 0)
                n_found = int(new.size)
                if n_found:
                    got = _take(vals, new)
                    st.found = {k: list(st.found.get(k, [])) + [float(x) for x in got[k]] for k in got}
                row.update(ascent_hmax=float(hv.max()), ascent_found=n_found)
            st.done = row["pool_violating"] == 0 and row["set_hmax"] <= 0 and n_found == 0
            if st.done and horizon_of(train) < horizon_of(config):
                # the rounds' horizon is shorter than the case's: does a plant leave kb, the barrier or u_max later?
                ev_case = evaluator(case, param, at_step(config, st.dt), settings, stiffness_dt=step_of(config))
                n_late, late_pick, late_h = late_check(ev_case, theta, pool, in_set, settings, counter)
                row.update(late_plants=n_late, late_hmax=late_h, late_added=late_pick)
                if n_late:  # they join S, and the rounds run twice as long from the next one on
                    st.done = False
                    train = lengthen(st, config, settings, train, (n_late, late_pick, late_h), {"round": st.round},
                                     say, f"round {st.round}", "the rounds run")
                    run_cfg = at_step(train, st.dt)
                    ev = evaluator(case, param, run_cfg, settings, stiffness_dt=step_of(config))
        else:
            st.done = True
        row.update(gains=gains_dict(param, theta, ev), sim_equivalents=counter.sim_equivalents(),
                   wall_s=time.time() - t_start)
        st.rounds.append(row)
        st.theta = theta.tolist()
        st.round += 1
        say(f"[tune] round {row['round']}: |S| = {row['set_size']}, F = {row['set_f']:.4g}, "
            f"max h on S = {row['set_hmax']:.3g}"
            + (f", pool: {row['pool_violating']} violating, {row['pool_breached']} breached" if pool is not None else "")
            + f", {row['sim_equivalents']:.0f} sim-eq, {row['wall_s']:.0f} s")
        if checkpoint is not None:
            st.save(checkpoint, meta)
        if progress:
            progress(st.round, total, f"F {row['set_f']:.4g} max h {row['set_hmax']:.3g}")
    r.train, r.run_cfg, r.ev = train, run_cfg, ev
    return close_run(case, param, config, spec, settings, r, last_pool, progress, settings.rounds + 1, total, say)


def check_set(ev: Evaluator, theta, base: dict, pool: dict | None, st: State, settings: Settings, last_pool):
    """The plants of the quarter-step check: S and the ``check_plants`` pool plants nearest their
    constraints at θ (from ``last_pool`` = (θ, the pool's values there) where it is at θ)."""
    plants = _scenarios(base, pool, st)
    if pool is None or not settings.check_plants:
        return plants
    if last_pool is not None and np.array_equal(last_pool[0], theta):
        pm = last_pool[1]  # computed by the last cut at this θ
    else:  # resumed after the last cut: not in memory
        pm = ev.pool(theta, pool, settings.chunk)
        st.counter.value_plants += settings.pool * st.counter.weight
    top = np.argsort(-pm["h"].max(axis=1), kind="stable")[: settings.check_plants]
    return _cat(plants, _take(pool, top))


def counted_step_check(case, param, config, cfg, settings: Settings, theta, plants: dict, counter: Counter) -> dict:
    """:func:`step_check` at ``cfg`` (the case's ``config`` at the run's step), its runs counted."""
    chk = step_check(case, param, cfg, settings, theta, plants)
    counter.value_plants += round((5 + settings.nudges) * chk["n"] * step_of(config) / step_of(cfg))
    return chk


def close_run(case, param: Parameterisation, config, spec, settings: Settings, r: Run, last_pool, progress, done: int,
              total: int, say, first_check: dict | None = None) -> Result:
    """The checks every strategy ends with, at θ = the state's: the quarter-step check on S and the pool's
    most active plants, refined down to the step where it passes (at most ``refine`` quarter steps, less
    those the search took), and the held-out check (start against tuned) at that step, on the case's
    own horizon. ``last_pool``: (θ, the pool's values there) if the search has them; ``first_check``:
    the step check at θ and the run's step if the search has run it already."""
    st, pool, ev, counter = r.state, r.pool, r.ev, r.state.counter
    theta = np.asarray(st.theta)
    plants = _scenarios(r.base, pool, st)
    chk_plants = None  # (check_set's plants, chosen where a step check first needs them)
    # the step check and the held-out check run the case's own horizon, at the step the rounds ended at
    checks, cfg = [], config if st.dt == step_of(config) else at_step(config, st.dt)
    for _ in range(1 + settings.refine - len(st.refinements)):  # the reported numbers are taken where they have converged
        if first_check is not None and not checks and first_check["dt"] == step_of(cfg):
            chk = first_check
        else:
            if chk_plants is None:
                chk_plants = check_set(ev, theta, r.base, pool, st, settings, last_pool)
            chk = counted_step_check(case, param, config, cfg, settings, theta, chk_plants, counter)
        checks.append(chk)
        say(f"[tune] step check on {chk['n']} plants, dt = {step_of(cfg):g} s against {chk['dt_fine']:g} s: largest change "
            f"{chk['worst']:.3g} ({'passed' if chk['passed'] else 'failed'}; joint rank score {chk['joint_statistic']:.3g} "
            f"against the nudges' {chk['joint_nudge_max']:.3g}, counts {chk['counts_coarse']} vs {chk['counts_fine']})")
        if chk["passed"]:
            break
        cfg = at_step(cfg, step_of(cfg) / 4)
    if progress:
        progress(done, total, "step check")
    held = {}
    eval_cfg = at_step(config, checks[-1]["dt"])
    if settings.heldout and r.n_set > 1:
        hp = plant_values(spec, HELDOUT_OFFSET, np.arange(settings.heldout), r.rig)
        held = heldout(case, param, eval_cfg, settings, {"start": r.theta0, "tuned": theta}, hp,
                       stiffness_dt=step_of(config))
        counter.value_plants += round(2 * settings.heldout * step_of(config) / step_of(eval_cfg))
    if progress:
        progress(total, total, "held-out check")
    return Result(theta, r.theta0, gains_dict(param, theta, ev), st, checks, held, step_of(eval_cfg), _n(plants),
                  time.time() - r.t_start, bound_for(st, r.n_set, settings.pool if pool is not None else 0, settings,
                                                     horizon_of(r.train)),
                  train_dt=st.dt, train_T=horizon_of(r.train))
