"""SPC, RNC and BDC each tuned by the scenario tuner with the same settings, judged on the same unseen plants (issue 12).

    python -m experiments.controller_comparison --out out/controllers            # the measurement (≈ 20 min)
    python -m experiments.controller_comparison --out out/controllers_short --short   # tiny, for the tests

Each law starts from its paper gains (section 5.1) and runs ``phajax tune CASE --controller LAW`` as a
user would: the default case (phajax/cases/paper_sim_uncertain.toml: the paper's case with the
robustness study's uncertainty), the default ``[tuning]`` settings (the same rounds, training plants,
pool, SQP iterations and checks for every law; the simulation-equivalents each one used are
reported beside it, not forced equal), and the same 1,000 held-out plants (seed + 100). RNC and BDC
have no barrier, so their constraints are kb, the step's stability and the drive's range; SPC has
the barrier too. Writes ``comparison.json`` (per law: start and tuned gains, held-out summaries,
work), ``comparison.md`` (the table) and ``pareto.png``: median held-out ISE against median effort
Σu²·Ts, paper gains hollow, tuned filled, one marker per law, log axes, so nothing overlaps.
"""

from __future__ import annotations

import argparse
import json
import time
import tomllib
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from phajax import plotstyle as ps  # noqa: E402
from phajax.case import case_file  # noqa: E402
from phajax.cli import main as phajax_main  # noqa: E402
from phajax.io import save_figure, write_json, write_text  # noqa: E402

LAWS = ("spc", "rnc", "bdc")
COLORS = {"spc": "C3", "rnc": "C0", "bdc": "C2"}
MARKERS = {"spc": "o", "rnc": "s", "bdc": "^"}
SHORT = ["--set", "sim.T=0.2", "--set", "sim.window=[0.1, 0.2]", "--set", "tuning.samples=2", "--set", "tuning.pool=8",
         "--set", "tuning.heldout=8", "--set", "tuning.rounds=1", "--set", "tuning.maxiter=2", "--set", "tuning.chunk=8",
         "--set", "tuning.check_plants=2", "--set", "tuning.refine=0", "--set", "tuning.nudges=0"]


def run_law(law: str, out: Path, extra: list) -> dict:
    d = out / law
    t0 = time.time()
    rc = phajax_main(["tune", str(case_file("paper_sim_uncertain")), "--controller", law, "--out", str(d), "--quiet",
                      *extra])
    if rc != 0:
        raise RuntimeError(f"phajax tune --controller {law} exited {rc}")
    hist = json.loads((d / "history.json").read_text())
    held = json.loads((d / "heldout.json").read_text())
    return {"wall_s": time.time() - t0, "sim_equivalents": hist["work"]["sim_equivalents"],
            "rounds": len(hist["rounds"]), "set_size": hist["set_size"], "eval_dt": hist["eval_dt"],
            "step_check_passed": bool(hist["step_checks"][-1]["passed"]),
            "tuned_gains": tomllib.loads((d / "gains.toml").read_text())["controller"],  # the start: the law's paper gains
            "heldout": {"start": held["start"], "tuned": held["tuned"]}}


def table(res: dict) -> str:
    rows = ["| law | gains | median ISE (mm²·s) | p99 ISE (mm²·s) | median effort (V²·s) | max peak abs(e1) (mm) | "
            "kb violations | barrier breaches | sim-eq | wall (s) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for law, r in res["laws"].items():
        for which in ("start", "tuned"):
            h = r["heldout"][which]
            br = h["breached"] if law == "spc" else "—"
            rows.append(f"| {law.upper()} | {'paper' if which == 'start' else 'tuned'} | {h['median_ise_mm2s']:.4g} | "
                        f"{h['p99_ise_mm2s']:.4g} | {h['median_effort_V2s']:.4g} | {h['max_peak_e1_mm']:.4g} | "
                        f"{h['violated']} / {h['n']} | {br} | "
                        + (f"{r['sim_equivalents']:.0f} | {r['wall_s']:.0f} |" if which == "tuned" else "— | — |"))
    return "\n".join(rows) + "\n"


def figure(res: dict):
    """The Pareto plot (a figure; the caller saves it)."""
    fig, ax = plt.subplots(figsize=(6.5, 4.5), layout="constrained")
    xs = []
    for law, r in res["laws"].items():
        for which, face in (("start", "none"), ("tuned", COLORS[law])):
            h = r["heldout"][which]
            xs.append(h["median_effort_V2s"])
            ax.scatter(h["median_effort_V2s"], h["median_ise_mm2s"], s=70, marker=MARKERS[law], edgecolors=COLORS[law],
                       facecolors=face, linewidths=1.5,
                       label=f"{law.upper()} {'paper gains' if which == 'start' else 'tuned'}")
        a, b = r["heldout"]["start"], r["heldout"]["tuned"]
        ax.annotate("", (b["median_effort_V2s"], b["median_ise_mm2s"]), (a["median_effort_V2s"], a["median_ise_mm2s"]),
                    arrowprops={"arrowstyle": "->", "color": COLORS[law], "lw": 0.8})
    ax.set_yscale("log")
    if max(xs) > 10 * min(xs):  # a log axis only where the efforts span a decade
        ax.set_xscale("log")
    else:
        ax.ticklabel_format(axis="x", style="plain", useOffset=False)
    ps.label(ax, x="median control effort Σu²·Ts over the window [V²·s]", y="median ISE over the window [mm²·s]",
             title=f"{res['heldout_plants']} held-out plants: each law tuned by the scenario tuner")
    ax.legend(fontsize=8, ncols=3, loc="upper center", bbox_to_anchor=(0.5, -0.18))
    return fig


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--short", action="store_true", help="a tiny run (0.2 s horizon) for the tests")
    ap.add_argument("--laws", default=",".join(LAWS))
    ap.add_argument("--plot-only", action="store_true", help="redraw pareto.png and comparison.md from OUT/comparison.json")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    if a.plot_only:
        res = json.loads((out / "comparison.json").read_text())
        write_text(out / "comparison.md", table(res))
        fig = figure(res)
        save_figure(fig, out / "pareto.png")
        plt.close(fig)
        return res
    extra = SHORT if a.short else []
    res = {"case": "paper_sim_uncertain", "settings": "the [tuning] defaults" + (" (short)" if a.short else ""),
           "laws": {}}
    for law in a.laws.split(","):
        res["laws"][law] = run_law(law, out, extra)
    res["heldout_plants"] = next(iter(res["laws"].values()))["heldout"]["tuned"]["n"]
    write_json(out / "comparison.json", res)
    write_text(out / "comparison.md", table(res))
    fig = figure(res)
    save_figure(fig, out / "pareto.png")
    plt.close(fig)
    print(table(res))
    return res


if __name__ == "__main__":
    main()
