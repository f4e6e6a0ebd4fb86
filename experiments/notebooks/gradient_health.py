# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Gradient health: when do d cost / d gains mean something?
#
# The tuner (`tuning/optimize.py`) follows forward-mode gradients of a cost over a simulated
# horizon. This notebook asks how trustworthy those gradients are as the horizon grows from
# 0.1 s to 20 s, on three loops:
#
# * **paper**: the paper's gains on the nominal plant (well inside the barrier);
# * **soft oil**: the same gains on a plant with β_e = 0.5 GPa (the controller's model keeps
#   1 GPa), where SPC's velocity error oscillates at about 60 Hz and breaches the barrier after
#   about 2 s (docs/robustness.md);
# * **r = 150**: the nominal plant with r three times the paper's, past the end of the range
#   where increasing r helps (see the remark6 notebook), which also breaches after about 2 s;
# * **β_e 0.7 GPa**: a plant a little less soft, whose oscillation grows during the fast
#   motion but never reaches the barrier.
#
# One forward-mode pass (`jax.jacfwd`, six tangents: the gains in log space) through
# `simulate(..., save=True)` gives e1(t) and s(t) and their sensitivities at every sample, so
# every horizon T is read from one long run: ISE(T) = Σ_{t_i ≤ T} e1²·Ts, the tuner's smooth
# maximum ‖e1/kb‖₁₆ and barrier term over [0, T], and their derivatives by the chain rule. Each is
# checked against central finite differences of the same quantities at four step sizes, and the
# cost's own noise floor is measured: the same gains run by a differently compiled program (the
# vmapped batch against the forward-mode pass) should give the same numbers to round-off.

# %%
from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.notebooks import _common as C
from experiments.notebooks._common import plt
from phajax.simulate import SMOOTH_P, simulate
from tuning.objective import Objective
from tuning.optimize import Settings

NAMES = C.GAIN_NAMES
FD_STEPS = (1e-2, 1e-3, 1e-4, 1e-5)
OBJ = Objective()  # the tuner's default weights and margin
SET = Settings()  # the tuner's default learning rate, clipping, halvings


# %% [markdown]
# ## One pass: e1(t), s(t) and their sensitivities to the six log-gains

# %%
def _signals(case, delta, config):
    tr = simulate(C.scaled(case, NAMES, delta), config, save=True).trajectory
    out = jnp.stack([tr.signals.e1, tr.signals.parts["s"]])
    return out, out


signals_and_jac = jax.jit(jax.jacfwd(_signals, argnums=1, has_aux=True), static_argnums=2)
signals_batch = jax.jit(jax.vmap(lambda case, d, config: _signals(case, d, config)[0], in_axes=(None, 0, None)),
                        static_argnums=2)


# %% [markdown]
# ## Costs over every horizon from the samples
#
# For the horizon ending at sample k: ISE_k = Σ_{i=1..k} e1_i²·Ts, the smooth maximum
# pn_k = (Σ_{i=0..k} (|e1_i|/kb)^p)^{1/p} and the same for |s|/ρ, and the tuner's cost with its
# default weights, J = ISE/ISE₀ + 0.5·pn_e1/pn_e1₀ + 10·(relu(pn_e1 − 0.8)² + relu(pn_s − 0.8)²)
# (`tuning/objective.py`; ISE over the whole horizon here instead of its last fifth).

# %%
def horizon_costs(sig, kb, rho, ts, ks):
    """ISE [mm²·s], pn_e1, pn_s at the sample counts ``ks`` from sig = (e1, s) samples (…, 2, n)."""
    e1, s = sig[..., 0, :], sig[..., 1, :]
    ise = np.cumsum(e1**2, axis=-1) * ts * C.MM**2
    ise = ise - ise[..., :1]  # the sample at t = 0 is not in (0, T]
    pe = np.cumsum((np.abs(e1) / kb) ** SMOOTH_P, axis=-1) ** (1.0 / SMOOTH_P)
    ps = np.cumsum((np.abs(s) / rho) ** SMOOTH_P, axis=-1) ** (1.0 / SMOOTH_P)
    return ise[..., ks], pe[..., ks], ps[..., ks]


def horizon_grads(sig, dsig, kb, rho, ts, ks):
    """d ISE, d pn_e1, d pn_s / d log gains at the sample counts ``ks`` (chain rule on the samples)."""
    e1, s = sig[0], sig[1]
    de1, ds = dsig[0], dsig[1]  # (n, 6)
    dise = np.cumsum(2.0 * e1[:, None] * de1, axis=0) * ts * C.MM**2
    dise = dise - dise[:1]

    def dpn(x, dx, scale):
        a = np.abs(x) / scale
        acc = np.cumsum(a**SMOOTH_P, axis=0)
        dacc = np.cumsum((SMOOTH_P * a ** (SMOOTH_P - 1) * np.sign(x) / scale)[:, None] * dx, axis=0)
        safe = np.where(acc > 0, acc, 1.0)
        return (safe ** (1.0 / SMOOTH_P - 1.0) / SMOOTH_P)[:, None] * dacc

    return dise[ks], dpn(e1, de1, kb)[ks], dpn(s, ds, rho)[ks]


def tuner_cost(ise, pe, ps, ref):
    w = OBJ.weights
    relu2 = lambda x: np.maximum(x, 0.0) ** 2  # noqa: E731
    return (w["ise"] * ise / ref[0] + w["smooth_max"] * pe / ref[1]
            + w["constraint"] * (relu2(pe - OBJ.margin) + relu2(ps - OBJ.margin)))


def tuner_grad(dise, dpe, dps, pe, ps, ref):
    w = OBJ.weights
    return (w["ise"] * dise / ref[0][:, None] + w["smooth_max"] * dpe / ref[1][:, None]
            + w["constraint"] * 2.0 * (np.maximum(pe - OBJ.margin, 0.0)[:, None] * dpe
                                       + np.maximum(ps - OBJ.margin, 0.0)[:, None] * dps))


# %% [markdown]
# ## The study for one loop

# %%
def study(case, config, horizons) -> dict:
    ts, kb, rho = config.sample_dt, float(case.kb), float(case.gains.rho)
    ks = np.array([round(T / ts) for T in horizons])
    zero = jnp.zeros(len(NAMES))
    dsig, sig = map(np.asarray, signals_and_jac(case, zero, config))  # dsig (2, n, 6)
    ise, pe, ps = horizon_costs(sig, kb, rho, ts, ks)
    dise, dpe, dps = horizon_grads(sig, dsig, kb, rho, ts, ks)
    ref = (ise, pe)  # the tuner divides each term by its value at the start
    J0 = tuner_cost(ise, pe, ps, ref)
    gJ = tuner_grad(dise, dpe, dps, pe, ps, ref)
    # finite differences at every step size and the tuner's first step, in one batch of runs
    n = len(NAMES)
    rows = []
    for h in FD_STEPS:
        for j in range(n):
            d = np.zeros(n)
            d[j] = h
            rows += [d, -d]
    # Adam's first update is −lr·g/|g| elementwise (clipping by the global norm does not change signs)
    steps = -SET.lr * np.sign(gJ)
    batch = np.concatenate([np.array(rows), steps, np.zeros((1, n))])  # last row: the same gains again
    sb = np.asarray(signals_batch(case, jnp.asarray(batch), config))  # (rows, 2, n)
    bi, bp, bs = horizon_costs(sb, kb, rho, ts, ks)
    nfd = len(rows)
    fd = {}
    for a, h in enumerate(FD_STEPS):
        sl = slice(2 * n * a, 2 * n * (a + 1))
        ci = bi[sl]
        fd[h] = ((ci[0::2] - ci[1::2]) / (2 * h)).T  # (horizons, 6) d ISE / d log gain
    gi = dise  # (horizons, 6)
    gnorm = np.linalg.norm(gi, axis=1)
    err = {h: np.linalg.norm(fd[h] - gi, axis=1) / np.where(gnorm > 0, gnorm, 1.0) for h in FD_STEPS}
    cos = {h: np.sum(fd[h] * gi, axis=1) / np.maximum(np.linalg.norm(fd[h], axis=1) * gnorm, 1e-300) for h in FD_STEPS}
    # the candidate of the tuner's first step at each horizon k is row nfd + k, judged at the same horizon
    cand = np.arange(len(horizons))
    Jc = tuner_cost(bi[nfd + cand, cand], bp[nfd + cand, cand], bs[nfd + cand, cand], (ise, pe))
    s_max = np.maximum.accumulate(np.abs(sig[1]) / rho)[ks]
    # the noise floor: the same θ through the vmapped batch and through the jacfwd pass
    again = sb[-1]
    repro_ise = np.abs(bi[-1] - ise) / ise
    de1 = np.maximum.accumulate(np.abs(again[0] - sig[0]))[ks]
    repro_e1 = de1 / np.maximum.accumulate(np.abs(sig[0]))[ks]
    s_max_c = np.array([np.max(np.abs(sb[nfd + k, 1, : ks[k] + 1])) / rho for k in cand])
    return {
        "horizons": list(horizons),
        "ise_mm2s": ise.tolist(), "grad_log_ise_norm": (gnorm / ise).tolist(),
        "grad_ise": gi.tolist(),
        "fd_rel_err": {f"{h:g}": err[h].tolist() for h in FD_STEPS},
        "fd_best_rel_err": np.min(np.stack([err[h] for h in FD_STEPS]), axis=0).tolist(),
        "fd_cos_1e-3": cos[1e-3].tolist(),
        "fd_err_grows_as_h_shrinks": (err[1e-5] > 3 * err[1e-3]).tolist(),  # roughness, not truncation
        "max_s_over_rho": s_max.tolist(),
        "repro_rel_ise": repro_ise.tolist(), "repro_rel_e1": repro_e1.tolist(),
        # what that noise alone does to a central difference with step h: ≈ noise·ISE/(h·‖dISE‖)
        "fd_noise_bound_1e-5": (repro_ise * ise / (1e-5 * np.maximum(gnorm, 1e-300))).tolist(),
        "tuner": {
            "cost": J0.tolist(), "grad_norm": np.linalg.norm(gJ, axis=1).tolist(),
            "clipped": (np.linalg.norm(gJ, axis=1) > SET.clip).tolist(),
            "predicted_change": np.sum(gJ * steps, axis=1).tolist(),
            "actual_change": (Jc - J0).tolist(),
            "candidate_max_s_over_rho": s_max_c.tolist(),
            "candidate_breaches": (s_max_c >= 1.0).tolist(),
        },
    }


# %% [markdown]
# ## Figures

# %%
def figure(res: dict):
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for (name, r), col in zip(res.items(), ("C0", "C3", "C2", "C1")):
        T = np.array(r["horizons"])
        axes[0].loglog(T, r["grad_log_ise_norm"], "o-", color=col, label=name)
        for h, ls in zip(FD_STEPS, ("-", "--", "-.", ":")):
            axes[1].loglog(T, np.maximum(r["fd_rel_err"][f"{h:g}"], 1e-12), ls, color=col, lw=1,
                           label=f"{name}, h = {h:g}" if h in (1e-3, 1e-5) else None)
        pc = np.array(r["tuner"]["predicted_change"])
        ac = np.array(r["tuner"]["actual_change"])
        axes[2].semilogx(T, ac / np.abs(pc), "o-", color=col, label=name)
    axes[0].set_ylabel("‖d log ISE / d log gains‖")
    axes[1].set_ylabel("‖FD − AD‖ / ‖AD‖ (d ISE / d log gains)")
    axes[1].set_title("FD step h: 1e-2 solid, 1e-3 dashed, 1e-4 dash-dot, 1e-5 dotted", fontsize=8)
    axes[2].set_ylabel("actual / |predicted| cost change, first Adam step")
    axes[2].axhline(-1.0, color="k", lw=0.6, ls="--")
    axes[2].axhline(0.0, color="k", lw=0.6)
    for a in axes:
        a.set_xlabel("horizon T [s]")
        a.grid(alpha=0.3, which="both")
        a.legend(fontsize=7)
    fig.tight_layout()
    return fig


# %% [markdown]
# ## Run

# %%
def run(short: bool = False, out: Path | None = None) -> dict:
    """Gradient norm, FD agreement and the tuner's first step against the horizon. Returns the key numbers.

    short: horizons 0.1 … 3 s (one 3 s run per loop); full: 0.1 … 20 s.
    """
    if short:
        horizons = [0.1, 0.2, 0.5, 1.0, 1.5, 2.0, 3.0]
    else:
        horizons = [0.1, 0.2, 0.5, 1.0, 1.5, 2.0, 3.0, 5.0, 10.0, 20.0]
    T = horizons[-1]
    lc = C.loaded(T, window=(0.0, T))
    loops = {"paper": lc.case, "soft oil": C.with_beta(lc.case, 0.5e9, model=False), "r = 150": C.with_gains(lc.case, r=150.0),
             "β_e 0.7 GPa": C.with_beta(lc.case, 0.7e9, model=False)}
    res = {name: study(case, lc.config, horizons) for name, case in loops.items()}

    def first(cond, r):
        idx = [i for i, c in enumerate(cond) if c]
        return r["horizons"][idx[0]] if idx else None

    summary = {}
    for name, r in res.items():
        best = np.array(r["fd_best_rel_err"])
        summary[name] = {
            "first_T_fd_best_above_1e-3": first(best > 1e-3, r),
            "first_T_breached": first(np.array(r["max_s_over_rho"]) >= 1.0, r),
            "first_T_step_increases_cost": first(np.array(r["tuner"]["actual_change"]) > 0, r),
            "max_fd_best_rel_err_up_to_1s": float(max(b for b, t in zip(best, r["horizons"]) if t <= 1.0)),
            "grad_norm_range": [float(min(r["grad_log_ise_norm"])), float(max(r["grad_log_ise_norm"]))],
            "max_repro_rel_e1": float(max(r["repro_rel_e1"])), "max_repro_rel_ise": float(max(r["repro_rel_ise"])),
        }
    out_res = {"setting": {"horizons": horizons, "fd_steps": list(FD_STEPS), "lr": SET.lr, "clip": SET.clip,
                           "max_halvings": SET.max_halvings},
               "loops": res, "summary": summary}
    out_res["figures"] = {"health": C.savefig(figure(res), out, "gradient_health.png")}
    out_res["conclusion"] = conclusion(out_res)
    print(out_res["conclusion"])
    return out_res


# %% [markdown]
# ## Conclusion (numbers printed by the cell below)

# %%
def conclusion(r: dict) -> str:
    lines = []
    fmt = lambda v: "never in the run" if v is None else f"{v:g} s"  # noqa: E731
    for name, lp in r["loops"].items():
        sm = r["summary"][name]
        lo, hi = sm["grad_norm_range"]
        lines.append(f"{name}: ‖d log ISE/d log gains‖ from {lo:.3g} to {hi:.3g}; "
                     f"best FD agreement up to 1 s: {sm['max_fd_best_rel_err_up_to_1s']:.1e}; FD disagrees by more than 1e-3 "
                     f"from {fmt(sm['first_T_fd_best_above_1e-3'])}; barrier first breached by {fmt(sm['first_T_breached'])}; "
                     f"the tuner's first step raises the cost from {fmt(sm['first_T_step_increases_cost'])}; the same gains "
                     f"run by another compiled program differ by up to {sm['max_repro_rel_e1']:.1e} of max |e1| and "
                     f"{sm['max_repro_rel_ise']:.1e} of ISE. At T = {lp['horizons'][-1]:g} s the FD error at h = 1e-5 is "
                     f"{lp['fd_rel_err']['1e-05'][-1]:.1e}, that noise alone would make it {lp['fd_noise_bound_1e-5'][-1]:.1e}.")
        rows = []
        for i, T in enumerate(lp["horizons"]):
            e = {h: lp["fd_rel_err"][h][i] for h in lp["fd_rel_err"]}
            rows.append(f"T={T:g}: FD err " + "/".join(f"{e[h]:.0e}" for h in e) + f", cos {lp['fd_cos_1e-3'][i]:+.2f}, "
                        f"step {lp['tuner']['actual_change'][i]:+.3g} (pred {lp['tuner']['predicted_change'][i]:+.3g})"
                        + (", clipped" if lp["tuner"]["clipped"][i] else ""))
        lines.append("   " + "; ".join(rows))
    s = r["setting"]
    lines.append(f"(FD errors at steps {'/'.join(f'{h:g}' for h in s['fd_steps'])} in log gains; the tuner: lr = {s['lr']:g}, "
                 f"global-norm clip {s['clip']:g}, up to {s['max_halvings']} halvings on a breach.)")
    return "\n".join(lines)


# %% [markdown]
# **Reading.** On the paper's loop the gradient is healthy at every horizon: its norm hardly
# changes from 0.1 s to the end, finite differences agree to truncation error (shrinking as h²)
# and the tuner's first step lowers the cost by about what the gradient predicts.
#
# On the marginal loops the trouble is not an exploding gradient. During each fast-motion phase
# the hydraulic mode is unstable (the stability_conditions notebook), and it amplifies whatever
# seeds it — round-off included — by many orders of magnitude before the rod slows and the mode
# is damped again. The same gains, run by a differently compiled program, then give visibly
# different e1 (printed above), even on the plant that never reaches the barrier, so the barrier
# clip is not the only cause. The simulated cost carries that amplified round-off as noise: central
# differences measure the noise (their error grows as h shrinks, roughly as the printed noise
# floor divided by h), while forward mode still returns the derivative of the underlying smooth
# map — a parameter change seeds the unstable mode far less than round-off does. Neither is then
# a reliable predictor of what a finite step does; the tuner's first step can raise the cost.
# Where the noise floor is too small to explain the disagreement (compare the two printed FD
# errors at h = 1e-5), the second mechanism is the barrier: after a breach the law runs on the
# clipped barrier term (docs/decisions.md §6), whose slope changes abruptly at the clip, and the
# cost stops being smooth in the gains from the first breach on.
#
# What the tuner does about it: Adam's first step depends only on the gradient's signs, and the
# global-norm clip bounds later steps (it is active here from the first step, as the printed
# "clipped" says), so a large gradient cannot throw θ far; but nothing checks that a step lowers
# the cost. Backtracking halves a step only when the candidate breaches the barrier or kb or goes
# non-finite — the soft-oil and r = 150 runs breach, so there it acts, but the noisy plant that
# stays inside passes unguarded — and the result is the validated iterate with the fewest
# breaches and the lowest validation cost, so a bad step wastes an iteration rather than
# spoiling the answer. The optimiser loop itself does not detect the regime; a finite-difference
# check at the start and the end of a run (as here), or repeating a run through a second
# compiled program, would.

# %%
if __name__ == "__main__":
    if C.in_jupyter():
        RESULT = run(short=True, out=Path("out/notebooks/gradient_health"))
    else:
        C.cli("gradient_health", run, __doc__)
