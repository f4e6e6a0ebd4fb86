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
# # Sensitivities of MAX, ISE and ITAE to the SPC gains and the plant
#
# Forward-mode derivatives (`jax.jacfwd`, one tangent per parameter) of the paper's three
# indices, eqs. (80)–(82), over the window (16–20 s at the full setting), with respect to
#
# * each SPC gain k1, k2, h1, h2, ρ, r, and
# * each constant of the **true plant**: m, A, D, Km, V01, V02, β_e, Ct, the friction γ1…γ6 and
#   the amplitude of the disturbance (73). The controller keeps its nominal model, so these are
#   sensitivities to a plant that differs from the model the controller was designed with.
#
# Everything is in log space, d metric / d log θ, and shown as the elasticity
# (d metric / d log θ) / metric: a value of −1 means "1 % more θ, 1 % less error".
# Two gain sets: the paper's, and the tuned gains of docs/tuning.md (taken from that document,
# not re-tuned here). Each derivative is checked against a central finite difference, and the
# time profile ∂e1(t)/∂θ of the most influential parameters is taken with `jax.jacfwd` through
# the saved trajectory of `simulate(..., save=True)`.

# %%
from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from experiments.notebooks import _common as C
from experiments.notebooks._common import plt
from phajax.simulate import simulate

METRICS = ("MAX", "ISE", "ITAE")
UNITS = {"MAX": "mm", "ISE": "mm²·s", "ITAE": "mm·s²"}
TO_PAPER_UNITS = np.array([C.MM, C.MM**2, C.MM])  # m → mm, m²·s → mm²·s, m·s² → mm·s²
NAMES = C.GAIN_NAMES + C.PLANT_NAMES
FD_STEP = 1e-4  # in log space: a relative change of 0.01 %
SOFT_BETA = 0.7e9  # [Pa] a softer true oil, near where the paper's gains start to breach (docs/robustness.md)

# %% [markdown]
# ## One forward-mode pass: e1(t) and ∂e1(t)/∂log θ for all 21 parameters
#
# The trajectory is an output of `simulate(..., save=True)`, so `jax.jacfwd` of the sampled
# e1(t) with respect to δ (θ·exp(δ), one entry per parameter) gives the whole time profile of
# every sensitivity in one forward pass with 21 tangents. MAX, ISE and ITAE are functions of
# those samples (eqs. 80–82 over the window samples t0 < t_i ≤ t1, as the simulator
# accumulates them), so their derivatives follow by the chain rule:
# dISE = Σ 2·e1·de1·Ts, dITAE = Σ sign(e1)·de1·(i − i0)·Ts², dMAX = sign(e1*)·de1* at the
# sample of the maximum. The finite differences below are taken on the simulator's own
# in-scan metrics, so they check the whole chain.

# %%
def _e1(case, delta, config):
    e1 = simulate(C.scaled(case, NAMES, delta), config, save=True).trajectory.signals.e1 * C.MM
    return e1, e1  # (output, aux): jacfwd with has_aux returns the primal beside the Jacobian


def _metrics(case, delta, config):
    """The simulator's [MAX, ISE, ITAE] in mm, mm²·s, mm·s² at θ·exp(δ)."""
    m = simulate(C.scaled(case, NAMES, delta), config, save=False).metrics
    return jnp.stack([m.max_abs_e1, m.ise, m.itae]) * TO_PAPER_UNITS


# jitted once per config; the case is an argument, so both gain sets share one compilation
e1_and_jac = jax.jit(jax.jacfwd(_e1, argnums=1, has_aux=True), static_argnums=2)
metrics_batch = jax.jit(jax.vmap(_metrics, in_axes=(None, 0, None)), static_argnums=2)


def window_metrics(e1, de1, config):
    """[MAX, ISE, ITAE] and their derivatives (3, n) from the samples e1 [mm] and de1 = ∂e1/∂δ [mm]."""
    i0, i1 = config.window_samples
    ts = config.sample_dt
    w = slice(i0 + 1, i1 + 1)
    e, de = e1[w], de1[w]
    k = np.arange(1, len(e) + 1) * ts  # (i − i0)·Ts
    j = int(np.argmax(np.abs(e)))
    val = np.array([abs(e[j]), np.sum(e**2) * ts, np.sum(np.abs(e) * k) * ts])
    jac = np.stack([np.sign(e[j]) * de[j], 2.0 * ts * (e @ de), ts * ((np.sign(e) * k) @ de)])
    return val, jac


def sensitivities(case, config) -> dict:
    """Values, forward-mode d metric/d log θ and central finite differences for every θ."""
    zero = jnp.zeros(len(NAMES))
    de1, e1 = map(np.asarray, e1_and_jac(case, zero, config))
    val, jac = window_metrics(e1, de1, config)
    # the simulator's metrics at 0 (first row) and at ±FD_STEP along each coordinate, one batch
    d = np.zeros((2 * len(NAMES) + 1, len(NAMES)))
    for i in range(len(NAMES)):
        d[2 * i + 1, i], d[2 * i + 2, i] = FD_STEP, -FD_STEP
    vals = np.asarray(metrics_batch(case, jnp.asarray(d), config))
    fd = ((vals[1::2] - vals[2::2]) / (2.0 * FD_STEP)).T  # (3, n)
    return {"value": val, "jac": jac, "fd": fd, "elasticity": jac / val[:, None], "fd_rel_err": C.rel_err(fd, jac),
            "scan_vs_trajectory": float(np.max(C.rel_err(vals[0], val))), "e1": e1, "de1": de1}


def proportionality(e1, de1, mask):
    """Least-squares c with ∂e1/∂θ ≈ c·e1 on ``mask``, and the share of ∂e1/∂θ it leaves unexplained."""
    a, b = e1[mask], de1[mask]
    c = float(np.dot(a, b) / np.dot(a, a))
    resid = float(np.linalg.norm(b - c * a) / max(np.linalg.norm(b), 1e-300))
    return c, resid


# %% [markdown]
# ## Figures

# %%
def bar_chart(results: dict, names, title: str):
    """Elasticities of the three metrics, ranked by |elasticity| at the paper's gains."""
    fig, axes = plt.subplots(1, 3, figsize=(13, 0.32 * len(names) + 1.6), sharey=False)
    cols = [NAMES.index(n) for n in names]
    for k, (ax, met) in enumerate(zip(axes, METRICS)):
        ref = results["paper"]["elasticity"][k, cols]
        order = np.argsort(np.abs(ref))  # largest at the top
        y = np.arange(len(cols))
        for off, (label, color) in zip((0.2, -0.2), (("paper", "C3"), ("tuned", "C0"))):
            e = results[label]["elasticity"][k, cols][order]
            ax.barh(y + off, e, height=0.38, color=color, label=f"{label} gains")
        ax.set_yticks(y, [C.LABELS[names[i]] for i in order])
        ax.axvline(0.0, color="k", lw=0.6)
        ax.set_title(f"{met}: d log {met} / d log θ")
        ax.grid(axis="x", alpha=0.3)
    axes[0].legend(loc="lower left", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def profile_figure(t, e1, de1, names, window):
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    axes[0].plot(t, e1, color="k", lw=0.8)
    axes[0].set_ylabel("e1 [mm]")
    for j, n in enumerate(names):
        axes[1].plot(t, de1[:, j], lw=0.8, label=f"∂e1/∂log {C.LABELS[n]}")
    axes[1].set_ylabel("∂e1/∂log θ [mm]")
    axes[1].set_xlabel("t [s]")
    axes[1].legend(fontsize=8)
    for ax in axes:
        ax.axvspan(*window, color="0.9", zorder=0)
        ax.grid(alpha=0.3)
    axes[0].set_title("tracking error and its sensitivity along the trajectory (window shaded)")
    fig.tight_layout()
    return fig


# %% [markdown]
# ## Run

# %%
def run(short: bool = False, out: Path | None = None) -> dict:
    """Sensitivities at the paper's and the tuned gains; FD check; e1 profiles. Returns the key numbers.

    short: T = 1 s, window (0.5, 1] s (for the tests); full: T = 20 s, window (16, 20] s.
    """
    T, window = (1.0, (0.5, 1.0)) if short else (20.0, (16.0, 20.0))
    lc = C.loaded(T, window)
    cases = {"paper": lc.case, "tuned": dataclasses.replace(lc.case, gains=C.tuned_gains(lc.case)),
             # the paper's gains on softer oil (model unchanged): how local is the nominal picture?
             "soft_oil": C.with_beta(lc.case, SOFT_BETA, model=False)}
    res = {label: sensitivities(case, lc.config) for label, case in cases.items()}

    out_res = {"setting": {"T": T, "window": list(window), "fd_step_log": FD_STEP,
                           "tuned_gains": {k: float(v) for k, v in zip(C.GAIN_NAMES, cases["tuned"].gains)}}}
    for label, r in res.items():
        block = {}
        for k, met in enumerate(METRICS):
            order = np.argsort(-np.abs(r["jac"][k]))
            block[met] = {
                "value": float(r["value"][k]),
                "unit": UNITS[met],
                "d_dlog": {n: float(r["jac"][k, i]) for i, n in enumerate(NAMES)},
                "elasticity": {n: float(r["elasticity"][k, i]) for i, n in enumerate(NAMES)},
                "fd_rel_err": {n: float(r["fd_rel_err"][k, i]) for i, n in enumerate(NAMES)},
                "ranked": [NAMES[i] for i in order],
                "ranked_gains": [n for n in (NAMES[i] for i in order) if n in C.GAIN_NAMES],
                "ranked_plant": [n for n in (NAMES[i] for i in order) if n in C.PLANT_NAMES],
            }
        out_res[label] = block

    # FD agreement of the three largest gain derivatives and of the three largest plant ones
    worst = {}
    for label in res:
        for met in METRICS:
            b = out_res[label][met]
            worst[f"{label}/{met}/gains"] = max(b["fd_rel_err"][n] for n in b["ranked_gains"][:3])
            worst[f"{label}/{met}/plant"] = max(b["fd_rel_err"][n] for n in b["ranked_plant"][:3])
    out_res["fd_worst_top3"] = {k: v for k, v in worst.items() if not k.startswith("soft_oil")}
    out_res["fd_worst_top3_soft_oil"] = max(v for k, v in worst.items() if k.startswith("soft_oil"))
    # the secant from the soft plant to the nominal one, against the local derivatives at both ends
    so, pa = out_res["soft_oil"]["MAX"], out_res["paper"]["MAX"]
    out_res["beta_e_secant_elasticity_MAX"] = float(np.log(pa["value"] / so["value"]) / np.log(1e9 / SOFT_BETA))

    # e1(t) sensitivity for the three parameters that move ISE most at the paper's gains
    top = out_res["paper"]["ISE"]["ranked"][:3]
    cols = [NAMES.index(n) for n in top]
    t = np.arange(lc.config.n_samples + 1) * lc.config.sample_dt
    e1, de1 = res["paper"]["e1"], res["paper"]["de1"][:, cols]
    mask = (t > window[0]) & (t <= window[1])
    prof = {}
    for j, n in enumerate(top):
        c, resid = proportionality(e1, de1[:, j], mask)
        prof[n] = {"max_abs_mm": float(np.max(np.abs(de1[mask, j]))), "c_vs_e1": c, "unexplained": resid}
    out_res["profile"] = {"names": top, "per_param": prof}
    out_res["scan_vs_trajectory_metrics"] = max(r["scan_vs_trajectory"] for r in res.values())

    figs = {}
    figs["gains"] = C.savefig(bar_chart(res, C.GAIN_NAMES, f"SPC gains, window {window[0]:g}–{window[1]:g} s"), out,
                              "sensitivity_gains.png")
    figs["plant"] = C.savefig(bar_chart(res, C.PLANT_NAMES, "true plant (controller keeps its nominal model)"), out,
                              "sensitivity_plant.png")
    figs["profile"] = C.savefig(profile_figure(t, e1, de1, top, window), out, "e1_sensitivity_profile.png")
    out_res["figures"] = figs
    out_res["conclusion"] = conclusion(out_res)
    print(out_res["conclusion"])
    return out_res


# %% [markdown]
# ## Conclusion (numbers printed by the cell below)

# %%
def conclusion(r: dict) -> str:
    p, tu = r["paper"], r["tuned"]
    lines = [f"Window {r['setting']['window'][0]:g}–{r['setting']['window'][1]:g} s, d log metric / d log θ:"]
    for met in METRICS:
        e = p[met]["elasticity"]
        g3 = ", ".join(f"{C.LABELS[n]} {e[n]:+.3f}" for n in p[met]["ranked_gains"][:3])
        p3 = ", ".join(f"{C.LABELS[n]} {e[n]:+.3f}" for n in p[met]["ranked_plant"][:3])
        lines.append(f"  {met} = {p[met]['value']:.4g} {UNITS[met]} (paper's gains): gains {g3}; plant {p3}")
    for met in METRICS:
        e = tu[met]["elasticity"]
        g3 = ", ".join(f"{C.LABELS[n]} {e[n]:+.3f}" for n in tu[met]["ranked_gains"][:3])
        lines.append(f"  {met} = {tu[met]['value']:.4g} {UNITS[met]} (tuned gains): gains {g3}")
    so = r["soft_oil"]
    lines.append(f"β_e of the true plant: elasticity of MAX {p['MAX']['elasticity']['beta_e']:+.4f} at the nominal plant, "
                 f"{so['MAX']['elasticity']['beta_e']:+.3f} at β_e = {SOFT_BETA / 1e9:g} GPa (MAX {so['MAX']['value']:.4g} mm "
                 f"against {p['MAX']['value']:.4g} mm), while the secant between the two plants gives "
                 f"{r['beta_e_secant_elasticity_MAX']:+.2f}; at the soft plant finite differences disagree with forward mode "
                 f"by up to {r['fd_worst_top3_soft_oil']:.2e} (relative) over the top derivatives.")
    ek1, er = p["MAX"]["elasticity"]["k1"], p["MAX"]["elasticity"]["r"]
    lines.append(f"MAX scales like k1^{ek1:.2f}·r^{er:.2f} at the paper's gains: the error is set by the slow loop's "
                 f"gains k1·r, while the fast gain k2 gives {p['MAX']['elasticity']['k2']:+.3f} and "
                 f"the DOB parameters h1, h2 give {p['MAX']['elasticity']['h1']:+.2e}, {p['MAX']['elasticity']['h2']:+.2e}.")
    worst = max(r["fd_worst_top3"].values())
    lines.append(f"Forward mode against central differences (step {r['setting']['fd_step_log']:g} in log θ), paper's and "
                 f"tuned gains on the nominal plant: worst relative disagreement over the three largest gain and plant "
                 f"derivatives of each metric = {worst:.2e}.")
    pr = r["profile"]
    for n in pr["names"]:
        q = pr["per_param"][n]
        lines.append(f"  ∂e1/∂log {C.LABELS[n]}: max {q['max_abs_mm']:.3g} mm in the window; ≈ {q['c_vs_e1']:+.3f}·e1(t) "
                     f"with {100 * q['unexplained']:.1f} % left unexplained")
    return "\n".join(lines)


# %% [markdown]
# **Reading.** Tracking error at these gains is a high-gain effect of the slow loop: MAX, ISE
# and ITAE fall roughly in inverse proportion to k1 and to r (ISE, a square, in inverse
# square), and the time profile of ∂e1/∂log k1 is almost a rescaled copy of e1 itself, which is
# what "e1 ∝ 1/k1" looks like along a trajectory. The fast gain k2, which the singular
# perturbation design relies on to make η1 converge, matters less at the paper's value (though
# far larger k2 pays off: see the stability_conditions and time_scales notebooks), and the
# observer parameters h1, h2 hardly at all at the nominal plant. Among plant constants, the ram
# area A (in a1 and b2, which the controller's model keeps nominal) and the Coulomb friction the
# DOB must follow lead the ranking (see the printed list). The tuned gains barely change the
# picture: they are a small step from the paper's. Forward mode is the right tool here: 21
# tangents cost a few forward runs, and on the nominal plant the derivatives agree with finite
# differences to the printed precision.
#
# The true plant's β_e, locally, barely matters at 1 GPa, yet the Monte-Carlo study
# (docs/robustness.md) found it the most influential parameter: its effect is a threshold (the
# hydraulic mode losing damping on soft oil), which a derivative at the nominal plant cannot
# see. On the softer plant the derivative is no better a guide: over the full horizon that loop
# is in the rough regime of the gradient_health notebook, finite differences disagree with
# forward mode, and the local derivative need not even share the sign of the secant to the
# nominal plant (both printed).

# %%
if __name__ == "__main__":
    if C.in_jupyter():
        RESULT = run(short=True, out=Path("out/notebooks/sensitivities"))
    else:
        C.cli("sensitivities", run, __doc__)
