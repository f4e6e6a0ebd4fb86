"""Plots for reports (matplotlib, Agg), in the one style of :mod:`phajax.plotstyle`: constrained layout,
a unit on every axis, ±kb named in the legend, log bins for heavy tails. Inputs in SI or in the
report's mm, as each says."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import plotstyle as ps


def _hist(ax, x, **kw):
    bins, log = ps.hist_bins(x)
    x = np.asarray(x, dtype=float)
    ax.hist(x[np.isfinite(x)], bins=bins, **kw)
    if log:
        ax.set_xscale("log")
    return log


def mc_histograms(res: dict, kb_mm: float, out: Path) -> list:
    """Histograms of peak |e1| and MAX against kb, and of ISE (log bins when the tail is heavy);
    finite samples only (a diverged sample's metrics are of its held state)."""
    ok = res["finite"].astype(bool)
    paths = []
    fig, ax = ps.figure(figsize=(6.5, 3.8))
    both = np.concatenate([res["peak_mm"][ok], res["max_mm"][ok]])
    bins, log = ps.hist_bins(both)  # one set of bins for both, so the two are comparable
    ax.hist(res["peak_mm"][ok], bins=bins, alpha=0.7, label="peak |e1| over the run")
    ax.hist(res["max_mm"][ok], bins=bins, alpha=0.7, label="MAX over the window")
    if log:
        ax.set_xscale("log")
    ps.kb_lines(ax, kb_mm, horizontal=False, both=False)
    ps.label(ax, x="tracking error [mm]", y="samples [count]", title="Tracking error across sampled plants"
             + (f" ({int((~ok).sum())} diverged, not shown)" if (~ok).any() else ""))
    ps.legend(ax)
    paths.append(ps.save(fig, out / "hist_max.png"))
    fig, ax = ps.figure(figsize=(6.5, 3.8))
    log = _hist(ax, res["ise_mm2s"][ok])
    ps.label(ax, x="ISE [mm²·s]" + (" (log bins)" if log else ""), y="samples [count]",
             title="ISE over the window across sampled plants")
    paths.append(ps.save(fig, out / "hist_ise.png"))
    return paths


def mc_envelope(t: np.ndarray, e1: np.ndarray, kb_m: float, out: Path, label: str) -> Path:
    """e1 (samples × time, in m) → min/max envelope and 5–95 % band against ±kb."""
    mm = 1e3
    fig, ax = ps.figure(figsize=(8, 3.8))
    ax.fill_between(t, e1.min(0) * mm, e1.max(0) * mm, color="C0", alpha=0.25, label="min–max")
    ax.fill_between(t, np.percentile(e1, 5, axis=0) * mm, np.percentile(e1, 95, axis=0) * mm, color="C0",
                    alpha=0.5, label="5–95 %")
    ps.kb_lines(ax, kb_m * mm)
    ps.label(ax, x="t [s]", y="e1 [mm]", title=f"Envelope of e1 over {label}")
    ps.legend(ax, loc="upper right")
    return ps.save(fig, out / "envelope.png")


def _param_label(name: str, rho: float) -> str:
    from .runner import PARAM_UNITS

    return f"{name} [{PARAM_UNITS.get(name, '?')}] (rank corr. {rho:+.2f})"


def mc_violation_map(res: dict, ranked: list, kb_mm: float, out: Path) -> Path | None:
    """The samples over the two most influential parameters, coloured by peak |e1|/kb."""
    if len(ranked) < 1:
        return None
    names = [ranked[0][0], ranked[1][0] if len(ranked) > 1 else None]
    x = res["param:" + names[0]]
    y = res["param:" + names[1]] if names[1] else res["peak_mm"]
    bad = res["violated"].astype(bool) | ~res["finite"].astype(bool)
    fig, ax = ps.figure(figsize=(6.5, 4.8))
    ratio = res["peak_mm"] / kb_mm
    sc = ax.scatter(x[~bad], y[~bad], c=ratio[~bad], s=6, cmap="viridis", vmin=0,
                    vmax=max(float(ratio[~bad].max()) if (~bad).any() else 1.0, 1e-12))
    if "barrier_breached" in res:
        br = res["barrier_breached"].astype(bool) & ~bad
        if br.any():
            ax.scatter(x[br], y[br], s=14, facecolors="none", edgecolors="C1", lw=0.6,
                       label=f"barrier |s| >= rho breached ({int(br.sum())})")
    if bad.any():
        ax.scatter(x[bad], y[bad], marker="x", color="r", s=20, label=f"violations ({int(bad.sum())})")
    fig.colorbar(sc, label="peak |e1| / kb [1] (a violation is >= 1)")
    ps.label(ax, x=_param_label(names[0], ranked[0][1]),
             y=_param_label(names[1], ranked[1][1]) if names[1] else "peak |e1| [mm]",
             title="Violation map over the two most influential parameters")
    ps.legend(ax, loc="upper right")
    return ps.save(fig, out / "violation_map.png")


def errors_against_kb(curves, kb_mm: float, title: str, path: Path, ylabel: str = "e1 [mm]") -> Path:
    """Tracking errors of several runs against ±kb. ``curves``: (t [s], e1 [mm], label, colour)."""
    fig, ax = ps.figure(figsize=(8, 3.8))
    for t, e1_mm, label, color in curves:
        ax.plot(t, e1_mm, color=color, lw=1, label=label)
    ps.kb_lines(ax, kb_mm)
    ps.label(ax, x="t [s]", y=ylabel, title=title)
    ps.legend(ax, loc="upper right")
    return ps.save(fig, path)


def tuning_rounds(rounds: list, path: Path) -> Path:
    """The scenario tuner per round: the measure F on the training plants and the pool plants that
    violate a constraint (the cutting planes' progress). Rows with a ``generation`` (``strategy =
    "population"``: one row per pool check) are drawn against the CMA-ES generation."""
    fig, ax = ps.figure(figsize=(6.5, 3.8))
    by_gen = all("generation" in e for e in rounds)
    r = [e["generation"] if by_gen else e["round"] for e in rounds]
    ax.plot(r, [e["set_f"] for e in rounds], "o-", ms=4, color="C0", label="F: mean of ln ISE on the training plants")
    ps.label(ax, x="CMA-ES generation at the pool check [count]" if by_gen else "round [count]", y="F [ln(mm²·s)]",
             title="Scenario tuning" + (" (one CMA-ES run with cutting planes)" if by_gen else ""))
    if any("pool_violating" in e for e in rounds):
        ax2 = ax.twinx()
        ax2.plot(r, [e.get("pool_violating", 0) for e in rounds], "s--", ms=4, color="C3", label="pool plants violating")
        ax2.set_ylabel("pool plants violating [count]")
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = ax2.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=8)
    else:
        ps.legend(ax)
    return ps.save(fig, path)


def tuning_cost(history: list, path: Path) -> Path:
    """Training and validation cost against the optimiser step."""
    h = [e for e in history if "cost" in e]
    v = [e for e in history if "val_cost" in e]
    fig, ax = ps.figure(figsize=(6.5, 3.8))
    ax.plot([e["step"] for e in h], [e["cost"] for e in h], "o-", ms=3, label="training cost")
    ax.plot([e["step"] for e in v], [e["val_cost"] for e in v], "s--", ms=4, label="validation cost")
    ax.set_yscale("log")
    ps.label(ax, x="optimiser step [count]", y="cost [1] (relative to the start)", title="Tuning")
    ps.legend(ax)
    return ps.save(fig, path)
