"""Bounded nonlinear least squares on a JAX residual, with exact Jacobians and an identifiability report.

Generic: nothing here knows the rig. A problem is a JAX function ``residual(values) -> r`` of a
vector of parameter values in their natural units (a flat array of weighted residuals, each row
already divided by its channel's scale), the parameters' start values and bounds, and a channel
label for each row. :func:`fit` then

* **moves in a transformed space**: ``log`` parameters as x = ln(value) (a positive constant that
  may be anywhere in 1e-13…1e9, as the rig's are: a log step is a relative change, every column of
  the Jacobian is "residual per relative change", and a bound value > 0 can never be crossed),
  signed ones (offsets) as x = value / scale;
* **solves** with :func:`scipy.optimize.least_squares`, ``method="trf"`` (a trust-region reflective
  method that takes bounds natively, needs the Jacobian of a few columns and tolerates a
  rank-deficient one; Levenberg–Marquardt, ``"lm"``, takes no bounds), with ``jac=`` the exact
  Jacobian from :func:`jax.jacfwd` (forward mode: one tangent per parameter, cheap for the few
  parameters a calibration has, and exact through the whole scan);
* **falls back** to central secant differences (``2·p`` vmapped residual evaluations, relative step
  ``secant_step`` in x) wherever the exact Jacobian is unhealthy: a non-finite entry, or a column
  whose norm is more than ``explode`` times the residual's (tangents that explode over a long,
  unstable or chattering loop; docs/rig.md). Secant rather than multiple shooting: shooting over
  short windows needs every window's start state as a further unknown, and on the rig that state
  (observers, filters, controller, encoder history) is mostly unmeasured, so a 6-parameter fit would
  become a fit of thousands; the secant needs nothing but the residual, batches over the 2·p
  evaluations in one vmapped call, and is what the tuner already uses on the rig;
* **checks its tangents** at the optimum against the secant (2·p residuals): a gap over
  ``tangent_rtol`` means the residual is not smooth at that scale (a quantiser inside a closed loop),
  trf may have stalled, and the report is marked unreliable;
* **reports** standard errors from the linearised covariance at the optimum, the correlation
  matrix, the condition number of the column-scaled Jacobian and, from its singular value
  decomposition, which parameters the data cannot tell apart (see :class:`Fit`).

The covariance is the linearised one at the optimum, from the residual there: for white residuals
of one channel the textbook σ²(AᵀA)⁻¹ (σ² = RSS/(n − p)). Two generalisations, both reducing to it:
each channel's noise is taken from its own residual (so the scales given need not be the true noise
levels), and residuals correlated in time (a closed loop's response to its own sensor noise, the
20 Hz filters, model error) are allowed for by a Newey–West sandwich over each channel's
correlation length (``hac=True``, :func:`_covariance`); without it such residuals make the standard
errors optimistic by about the square root of the correlation length. The pseudo-inverse leaves
out directions whose singular value is below ``rank_rtol`` of the largest: a parameter with a
component there has no finite standard error (None).
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

JACOBIANS = ("auto", "exact", "secant")


@dataclasses.dataclass(frozen=True)
class Param:
    """One fitted parameter: ``start`` value, bounds ``[lo, hi]`` in its own units, and how it moves.

    ``log=True`` (a positive quantity): x = ln(value); else x = value/scale (``scale`` > 0, in the
    parameter's units, e.g. 1e4 Pa for a pressure offset)."""

    name: str
    start: float
    lo: float
    hi: float
    log: bool = True
    scale: float = 1.0

    def __post_init__(self):
        if not (self.lo < self.hi):
            raise ValueError(f"{self.name}: bounds [{self.lo!r}, {self.hi!r}] must satisfy lo < hi")
        if not (self.lo <= self.start <= self.hi):
            raise ValueError(f"{self.name} = {self.start!r}: the start lies outside its bounds [{self.lo!r}, {self.hi!r}]")
        if self.log and not (self.lo > 0 and self.start > 0):
            raise ValueError(f"{self.name} = {self.start!r}: a log-space parameter needs a start and bounds > 0")

    def to_x(self, v):
        return math.log(v) if self.log else v / self.scale

    def x_bounds(self):
        return (self.to_x(self.lo), self.to_x(self.hi))


def _to_values(params: Sequence[Param]):
    logs = np.array([p.log for p in params])
    scale = np.array([1.0 if p.log else p.scale for p in params])

    def values(x):
        return jnp.where(logs, jnp.exp(jnp.where(logs, x, 0.0)), x * scale)  # double where: no overflow leak

    return values


@dataclasses.dataclass
class Fit:
    """The result of :func:`fit`. Values and standard errors in each parameter's own units.

    ``stderr[k]`` is the delta-method standard error (value·stderr(ln value) for a log parameter),
    None where the data leave the parameter undetermined. ``identifiability`` holds the condition
    number of the column-scaled Jacobian, its singular values (largest first, relative), the
    near-null directions (relative singular value below ``null_rtol``) with the parameters they
    mix, and a per-parameter verdict ``{"identifiable": bool, "why": str}``.
    """

    names: list
    values: dict
    stderr: dict
    stderr_x: dict  # in the fit's own coordinates (ln value for a log parameter)
    corr: list  # p × p, None where a standard error is None
    cost: float  # ½ Σ r² at the optimum (weighted)
    rms: dict  # per channel label: RMS of the weighted residual at the optimum
    sigma: dict  # per channel label: the noise scale estimated at the optimum (weighted units)
    lags: dict  # per channel label: the residual's correlation length used by the covariance [rows]
    iterations: int  # Jacobian evaluations (trf: one per accepted step, + 1)
    nfev: int  # residual evaluations by the solver
    simulations: int  # residual evaluations of every kind (solver, Jacobians, secant columns)
    jacobian: dict  # how many Jacobians were exact and how many secant, and why
    status: int
    message: str
    success: bool
    identifiability: dict
    x: np.ndarray
    wall_s: float


def _acf_lag(r: np.ndarray) -> int:
    """The first lag at which the autocorrelation of ``r`` falls inside ±2/√n (white: 0), at most n/4."""
    n = r.size
    if n < 8:
        return 0
    x = r - r.mean()
    f = np.fft.rfft(x, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:n]
    if ac[0] <= 0:
        return 0
    ac = ac / ac[0]
    inside = np.flatnonzero(np.abs(ac[1:]) < 2.0 / math.sqrt(n))
    lag = int(inside[0]) if inside.size else n // 4  # ac[1:][i] is lag i + 1: lags 1..i are correlated
    return min(lag, n // 4)


def _covariance(A: np.ndarray, r: np.ndarray, groups: np.ndarray, p: int, rank_rtol: float, hac: bool,
                floor: float = 0.0):
    """(AᵀA)⁺ B (AᵀA)⁺ with B = Σ_c Σ_|l|<=L_c w_l Σ_t g_t g_{t−l}ᵀ, g_t = A_t·r_t, Bartlett weights
    w_l = 1 − |l|/(L_c + 1) (Newey–West), per channel c, times n/(n − p). L_c is the channel's
    residual correlation length (:func:`_acf_lag`; 0 without ``hac``: the heteroscedastic White form,
    which for white residuals of one channel is σ²(AᵀA)⁻¹). ``floor``: no row's residual counts as
    smaller than this in the covariance (a data set whose own resolution is known, e.g. a table's
    rounding: a fit that matches it exactly is not known better than that resolution)."""
    n = A.shape[0]
    if floor > 0:
        r = np.where(r < 0, -1.0, 1.0) * np.maximum(np.abs(r), floor)
    sigma, lags = {}, {}
    B = np.zeros((p, p))
    dof = n / max(n - p, 1)
    for g in np.unique(groups):
        m = groups == g
        rg, Ag = r[m], A[m]
        sigma[str(g)] = float(np.sqrt(np.sum(rg ** 2) / m.sum() * dof))
        G = Ag * rg[:, None]
        L = _acf_lag(rg) if hac else 0
        lags[str(g)] = L
        Bg = G.T @ G
        for lag in range(1, L + 1):
            w = 1.0 - lag / (L + 1.0)
            C = G[lag:].T @ G[:-lag]
            Bg += w * (C + C.T)
        B += Bg
    B *= dof
    U, s, Vt = np.linalg.svd(A, full_matrices=False)
    keep = s > rank_rtol * (s[0] if s.size and s[0] > 0 else 1.0)
    inv = np.where(keep, 1.0 / np.where(keep, s, 1.0) ** 2, 0.0)
    P = (Vt.T * inv) @ Vt  # (AᵀA)⁺
    cov = P @ B @ P
    # a parameter with a component along a dropped direction has no finite variance
    undetermined = np.any(np.abs(Vt[~keep]) > 1e-6, axis=0) if (~keep).any() else np.zeros(p, bool)
    return cov, undetermined, sigma, lags


def identifiability(A: np.ndarray, names: Sequence[str], stderr_x: np.ndarray, *, null_rtol: float = 1e-6,
                    zero_rtol: float = 1e-10, se_limit: float = 0.5) -> dict:
    """The identifiability report of a weighted Jacobian ``A`` (n × p) with standard errors ``stderr_x``.

    A parameter is unidentifiable when (a) its column is (numerically) zero: it has no effect on
    the recorded signals; (b) it carries weight in a near-null direction of the column-scaled
    Jacobian (relative singular value < ``null_rtol``): a combination of it and others leaves the
    residual unchanged (two keys entering only as a product give ln a − ln b); or (c) its standard
    error in its own coordinates exceeds ``se_limit`` (0.5 in ln value: not known within a factor
    1.6). The report names, for each, the parameters it cannot be told apart from.
    """
    names = list(names)
    p = len(names)
    cn = np.linalg.norm(A, axis=0)
    cmax = float(cn.max()) if p else 0.0
    zero = cn <= zero_rtol * max(cmax, 1e-300)
    As = A[:, ~zero] / cn[~zero]
    live = [n for n, z in zip(names, zero) if not z]
    if As.shape[1]:
        _, s, Vt = np.linalg.svd(As, full_matrices=False)
        srel = s / s[0]
    else:
        s, Vt, srel = np.zeros(0), np.zeros((0, 0)), np.zeros(0)
    cond = float(s[0] / s[-1]) if s.size and s[-1] > 0 and not zero.any() else math.inf
    nulls = []
    partners = {n: set() for n in names}
    for i in np.flatnonzero(srel < null_rtol):
        v = Vt[i]
        mix = {live[j]: float(v[j]) for j in range(len(live)) if abs(v[j]) > 0.2}
        nulls.append({"relative_singular_value": float(srel[i]), "direction": mix})
        for a in mix:
            partners[a] |= set(mix) - {a}
    # correlated partners for the statistically poor ones
    verdict = {}
    for j, n in enumerate(names):
        se = stderr_x[j]
        if zero[j]:
            verdict[n] = {"identifiable": False, "why": "no effect on the recorded signals (zero Jacobian column)"}
        elif partners[n]:
            verdict[n] = {"identifiable": False,
                          "why": f"cannot be told apart from {', '.join(sorted(partners[n]))} (a near-null direction of the Jacobian)"}
        elif not np.isfinite(se) or se > se_limit:
            verdict[n] = {"identifiable": False, "why": f"standard error {se:.3g} in its fit coordinate exceeds {se_limit:g}"}
        else:
            verdict[n] = {"identifiable": True, "why": ""}
    return {"condition_number": cond if math.isfinite(cond) else None,
            "singular_values_relative": [float(x) for x in srel],
            "near_null_directions": nulls, "keys": verdict}


def fit(residual: Callable, params: Sequence[Param], groups: Sequence, *, jacobian: str = "auto",
        secant_step: float = 1e-2, explode: float = 1e8, max_nfev: int = 50, ftol: float = 1e-10,
        xtol: float = 1e-10, gtol: float = 1e-10, rank_rtol: float = 1e-8, null_rtol: float = 1e-6,
        se_limit: float = 0.5, hac: bool = True, tangent_rtol: float = 0.2, residual_floor: float = 0.0,
        verbose: Optional[Callable] = None) -> Fit:
    """Minimise ½‖residual(values)‖² over the parameters ``params``.

    *Main arguments*: ``residual`` maps a jnp vector of values (natural units, order of ``params``)
    to a flat vector of weighted residuals (jit-compatible, differentiable); ``groups`` labels each
    residual row with its channel (noise scale estimated per label).

    *Options*: ``jacobian`` one of ``"auto"`` (exact, secant where unhealthy), ``"exact"``, ``"secant"``;
    ``secant_step`` the central-difference step in x; ``explode`` the column-norm ratio that counts
    as exploding; ``max_nfev`` the solver's budget of residual evaluations; ``ftol``, ``xtol``,
    ``gtol`` scipy's; ``rank_rtol``, ``null_rtol``, ``se_limit`` see :func:`identifiability`;
    ``hac`` the covariance allows for residuals correlated in time (Newey–West, :func:`_covariance`);
    ``tangent_rtol`` the largest relative gap between the exact and the secant Jacobian at the
    optimum for the fit to count as smooth (else ``identifiability["warning"]``); ``residual_floor`` the
    smallest residual a row counts with in the covariance (the data's resolution, :func:`_covariance`);
    ``verbose(i, cost)`` is called after each Jacobian.

    *Returns* a :class:`Fit`. *Raises* ``ValueError`` when the residual is not finite at the start.
    """
    from scipy.optimize import least_squares

    if jacobian not in JACOBIANS:
        raise ValueError(f"jacobian = {jacobian!r}: must be one of {', '.join(JACOBIANS)}")
    params = list(params)
    names = [p.name for p in params]
    groups = np.asarray(groups)
    p = len(params)
    to_values = _to_values(params)
    rx = lambda x: residual(to_values(x))  # noqa: E731
    r_fn = jax.jit(rx)
    j_fn = jax.jit(lambda x: (rx(x), jax.jacfwd(rx)(x)))
    r_batch = jax.jit(jax.vmap(rx))
    count = {"sims": 0, "exact": 0, "secant": 0, "why": []}
    cache = {}

    def fun(x):
        count["sims"] += 1
        r = np.asarray(r_fn(jnp.asarray(x)))
        return np.where(np.isfinite(r), r, np.nan)

    def secant(x):
        h = secant_step
        X = np.concatenate([x + h * np.eye(p), x - h * np.eye(p)])
        R = np.asarray(r_batch(jnp.asarray(X)))
        count["sims"] += 2 * p
        return ((R[:p] - R[p:]) / (2 * h)).T

    def jac(x):
        k = x.tobytes()
        if k in cache:
            return cache[k]
        if jacobian != "secant":
            r, J = j_fn(jnp.asarray(x))
            r, J = np.asarray(r), np.asarray(J)
            count["sims"] += 1 + p  # the value and p tangents: one forward pass each in cost terms
            rn = float(np.linalg.norm(r)) if np.all(np.isfinite(r)) else math.inf
            cn = np.linalg.norm(J, axis=0)
            healthy = bool(np.all(np.isfinite(J)) and np.all(cn <= explode * max(rn, 1.0)))
            if healthy or jacobian == "exact":
                count["exact"] += 1
                cache[k] = J
                if verbose:
                    verbose(count["exact"] + count["secant"], 0.5 * rn ** 2)
                return J
            count["why"].append("non-finite tangent" if not np.all(np.isfinite(J)) else
                                f"exploding column norm {float(np.nanmax(cn)):.3g} (residual norm {rn:.3g})")
        J = secant(x)
        count["secant"] += 1
        cache[k] = J
        if verbose:
            verbose(count["exact"] + count["secant"], float("nan"))
        return J

    t0 = time.perf_counter()
    x0 = np.array([q.to_x(q.start) for q in params], dtype=np.float64)
    lo, hi = np.array([q.x_bounds() for q in params]).T
    r0 = fun(x0)
    if not np.all(np.isfinite(r0)):
        raise ValueError("the residual is not finite at the start values")
    res = least_squares(fun, x0, jac=jac, bounds=(lo, hi), method="trf", x_scale=1.0, max_nfev=max_nfev,
                        ftol=ftol, xtol=xtol, gtol=gtol)
    x = res.x
    r = fun(x)
    A = jac(x)
    # the tangent check: the exact Jacobian at the optimum against the secant (2·p residuals). A
    # residual that is a staircase at the secant's scale (a quantiser in a closed loop) has exact
    # (straight-through) tangents that predict steps the residual does not take: trf then stalls, and
    # its standard errors describe a point that is not a minimum.
    check = {}
    if jacobian != "secant":
        Js = secant(x)
        na, ns = np.linalg.norm(A, axis=0), np.linalg.norm(Js, axis=0)
        floor = 1e-3 * float(np.nanmax(np.maximum(na, ns))) if p else 0.0  # a column with no effect is not judged
        for j, q in enumerate(params):
            den = max(na[j], ns[j], floor)
            check[q.name] = 0.0 if den == 0 else float(np.linalg.norm(A[:, j] - Js[:, j]) / den)
    smooth = all(g <= tangent_rtol for g in check.values())
    cov, undetermined, sigma, lags = _covariance(A, r, groups, p, rank_rtol, hac, residual_floor)
    se_x = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    se_x = np.where(undetermined, np.inf, se_x)
    vals = np.asarray(to_values(jnp.asarray(x)))
    values, stderr, stderr_x = {}, {}, {}
    for j, q in enumerate(params):
        values[q.name] = float(vals[j])
        fin = bool(np.isfinite(se_x[j]))
        stderr_x[q.name] = float(se_x[j]) if fin else None
        stderr[q.name] = (float(abs(vals[j]) * se_x[j]) if q.log else float(q.scale * se_x[j])) if fin else None
    d = np.where(np.isfinite(se_x) & (se_x > 0), se_x, np.nan)
    corr = cov / np.outer(d, d)
    corr = [[None if not np.isfinite(corr[i, j]) else float(corr[i, j]) for j in range(p)] for i in range(p)]
    rms = {str(g): float(np.sqrt(np.mean(r[groups == g] ** 2))) for g in np.unique(groups)}
    ident = identifiability(A, names, se_x, null_rtol=null_rtol, se_limit=se_limit)
    ident["tangent_check"] = {"relative_gap_exact_vs_secant": check, "secant_step": secant_step, "smooth": smooth}
    for v in ident["keys"].values():
        v["reliable"] = smooth  # the verdict and the standard error describe a minimum only when smooth
    if not smooth:
        worst = max(check, key=lambda k: check[k] if np.isfinite(check[k]) else math.inf)
        ident["warning"] = (f"the exact Jacobian and the secant differ by up to {check[worst]:.2g} ({worst}) at the "
                            "optimum: the residual is not smooth at this scale (a quantiser in the loop, or strong curvature); the fit may "
                            "have stalled short of the minimum and its standard errors are not reliable")
    return Fit(names=names, values=values, stderr=stderr, stderr_x=stderr_x, corr=corr, cost=float(0.5 * r @ r),
               rms=rms, sigma=sigma, lags=lags, iterations=int(res.njev or 0), nfev=int(res.nfev), simulations=count["sims"],
               jacobian={"exact": count["exact"], "secant": count["secant"], "fallback_reasons": count["why"]},
               status=int(res.status), message=str(res.message), success=bool(res.success), identifiability=ident,
               x=x, wall_s=time.perf_counter() - t0)
