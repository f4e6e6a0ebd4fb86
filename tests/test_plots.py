"""Every figure of phajax.plots, rendered: no text artist (title, labels, tick labels, legend, colour bar)
leaves the canvas, every axis has a unit, ±kb is named in the legend, a heavy-tailed histogram is
drawn on log bins, and no axis carries a bare offset such as "1e9"."""

import matplotlib
import numpy as np
import pytest

from phajax import plots
from phajax import plotstyle as ps


@pytest.fixture
def figs(monkeypatch):
    """The figures the plot functions save, kept open for inspection (then saved for real)."""
    from phajax.io import save_figure

    kept = []

    def keep(fig, path):
        kept.append(fig)
        return save_figure(fig, path)

    monkeypatch.setattr(ps, "save", keep)
    yield kept
    import matplotlib.pyplot as plt

    for f in kept:
        plt.close(f)


def _res(n=400, heavy=True, seed=0):
    rng = np.random.default_rng(seed)
    peak = rng.lognormal(np.log(0.3), 1.2 if heavy else 0.1, n)
    res = {"index": np.arange(n), "param:beta_e": rng.uniform(0.8e9, 1.2e9, n), "param:m": rng.uniform(6.4, 9.6, n),
           "peak_mm": peak, "max_mm": peak * 0.8, "ise_mm2s": peak**4 * 1e-3, "itae": peak,
           "max_abs_u": np.ones(n), "violated": peak >= 1.2, "finite": np.ones(n, bool),
           "first_violation_s": np.full(n, np.inf), "barrier_breached": peak > 1.0}
    res["finite"][:3] = False
    return res


def _check(fig):
    assert ps.text_outside(fig) == []
    for ax in fig.axes:
        for lab in (ax.get_xlabel(), ax.get_ylabel()):
            if lab:
                assert "[" in lab and "]" in lab, lab
        for axis in (ax.xaxis, ax.yaxis):
            off = axis.get_offset_text().get_text()
            assert not off or "times" in off or "×" in off or "10^" in off, off  # ×10^n, not "1e9"


def _legend_texts(fig):
    return [t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()]


def test_monte_carlo_figures_fit_and_say_their_units(tmp_path, figs):
    res = _res()
    plots.mc_histograms(res, 1.2, tmp_path)
    ranked = [("beta_e", -0.8), ("m", 0.3)]
    plots.mc_violation_map(res, ranked, 1.2, tmp_path)
    t = np.linspace(0, 4, 400)
    e1 = np.sin(t)[None, :] * np.linspace(0.5e-3, 1e-3, 8)[:, None]
    plots.mc_envelope(t, e1, 1.2e-3, tmp_path, "8 samples (the first 4 and the 4 worst)")
    assert len(figs) == 4
    for f in figs:
        _check(f)
    hist_max, hist_ise, vmap, env = figs
    assert any("kb = 1.2 mm" in s for s in _legend_texts(hist_max))
    assert any("±kb = 1.2 mm" in s for s in _legend_texts(env))
    assert hist_ise.axes[0].get_xscale() == "log"  # ISE spans decades here
    assert "[Pa]" in vmap.axes[0].get_xlabel() and "[kg]" in vmap.axes[0].get_ylabel()


def test_a_narrow_histogram_keeps_linear_bins(tmp_path, figs):
    plots.mc_histograms(_res(heavy=False), 1.2, tmp_path)
    assert figs[1].axes[0].get_xscale() == "linear"
    assert ps.hist_bins(np.array([1.0, 1.1, 1.2]))[1] is False
    assert ps.hist_bins(np.array([1e-3, 1.0, 1.0, 1e2]))[1] is True


def test_error_and_cost_figures_fit(tmp_path, figs):
    t = np.linspace(0, 20, 2000)
    curves = [(t, 0.05 * np.sin(t), "SPC", "C3"), (t, 0.1 * np.cos(t), "a rather long label for RNC", "C0")]
    plots.errors_against_kb(curves, 1.2, "Fig. 4: tracking errors against $\\pm k_b$ on the paper's case",
                            tmp_path / "e.png", ylabel="$e_1$ [mm]")
    hist = [{"step": k, "cost": 10.0 ** (-k / 3)} for k in range(30)] + \
           [{"step": k, "val_cost": 10.0 ** (-k / 4)} for k in range(0, 30, 5)]
    plots.tuning_cost(hist, tmp_path / "c.png")
    rounds = [{"round": k, "set_f": -8.0 - k, "pool_violating": 100 - 40 * k} for k in range(3)]
    plots.tuning_rounds(rounds, tmp_path / "r.png")
    assert len(figs) == 3
    for f in figs:
        _check(f)
    assert any("±kb = 1.2 mm" in s for s in _legend_texts(figs[0]))


def test_text_outside_finds_a_clipped_label():
    """The check itself can fail: a label pushed off the canvas is reported."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(3, 2))  # no constrained layout
    ax.set_xlabel("a long label that cannot fit in a figure three inches wide [mm]")
    ax.set_ylabel("e1 [mm]", labelpad=80)
    try:
        assert ps.text_outside(fig)
    finally:
        plt.close(fig)


def test_label_refuses_an_axis_without_a_unit():
    fig, ax = ps.figure()
    try:
        with pytest.raises(ValueError):
            ps.label(ax, x="time", y="e1 [mm]")
    finally:
        matplotlib.pyplot.close(fig)


def test_the_tuning_study_pareto_names_gain_sets_in_a_legend_and_fits():
    """experiments/tuning_study.py's Pareto figure (issue 14: it overlapped its labels and spanned
    1e0-1e16): every gain set in one legend, no annotations, medians on a plain axis, all text inside."""
    import matplotlib.pyplot as plt

    from experiments.tuning_study import pareto_figure

    def r(c, med, p99, eff):
        return {"controller": c, "ise_mm2s": {"median": med, "p99": p99}, "effort_V2s": {"median": eff}}

    res = {"heldout": {"SPC naive": r("spc", 1e-2, 1e-1, 3.385), "SPC paper": r("spc", 2e-4, 2e-2, 3.39),
                       "SPC tuned from paper (gradient)": r("spc", 2e-4, 2e-2, 3.39),
                       "RNC paper": r("rnc", 1.7e-3, 9e-3, 3.388), "BDC paper": r("bdc", 4e-3, 6e-3, 3.3905),
                       "SPC from naive, CMA-ES best": r("spc", 5e-7, 1e3, 3.393)},
           "iterates": [{"effort_V2s": {"median": 3.384}, "ise_mm2s": {"median": 1e-3, "p99": 1e-2}}],
           "config": {"heldout": 10000, "iterate_plants": 1000}}
    fig = pareto_figure(res)
    try:
        assert ps.text_outside(fig) == []
        assert not any(ax.texts for ax in fig.axes)  # no annotations that could overlap
        names = [t.get_text() for t in fig.legends[0].get_texts()]
        assert set(res["heldout"]) | {"iterates of the naive run"} == set(names)
        for ax in fig.axes:
            assert ax.get_xscale() == "linear" and "[" in ax.get_xlabel() and "[" in ax.get_ylabel()
    finally:
        plt.close(fig)
