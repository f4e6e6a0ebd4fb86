"""Robustness study: the paper's gains for SPC, RNC and BDC under a realistic plant uncertainty.

    python -m experiments.robustness --out out/robustness [--samples 10000] [--T 20]

Uncertainty (uniform unless said): m ±20 %, β_e 0.5–1.5 GPa, Ct ×0.5–2 (log-uniform through a
lognormal would hide the ends, so uniform in Ct), every friction coefficient ±30 %, disturbance
amplitude ±50 % (the ``[uncertainty]`` of the shipped ``phajax/cases/paper_sim_uncertain.toml``, read
here, not copied). The controllers keep the nominal model (and the paper's b-mismatch). Same seed,
so the three controllers see the same plants. Writes per controller samples.npz, summary.json
and plots, and a comparison table robustness.md / robustness.json. Rig Case 1 is not available
yet (issue 3), so only the paper's simulation case is run.

Runs on every local device; for two CPU cores start it with
XLA_FLAGS=--xla_force_host_platform_device_count=2 (the script sets it when not set).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

if __name__ == "__main__":  # one XLA host device per core (a count in XLA_FLAGS wins), before JAX starts
    from phajax import xla_flags

    xla_flags.host_devices()

import jax  # noqa: E402

from phajax import runner as mc  # noqa: E402
from phajax import plots  # noqa: E402
from phajax import uncertainty as unc  # noqa: E402
from phajax.case import case_file, parse, read_case  # noqa: E402
from phajax.io import write_json, write_npz, write_text  # noqa: E402
from phajax.progress import Progress  # noqa: E402

CASE = "paper_sim_uncertain"  # the shipped case file: the paper's plant and the study's uncertainty


def uncertainty() -> dict:
    """The study's ``[uncertainty]`` table, read from the shipped case file (its one copy)."""
    return dict(read_case(case_file(CASE))["uncertainty"])


def loaded_case(name: str, T: float):
    """The study's case for controller ``name`` at horizon ``T``: the shipped uncertain case, that law's
    paper preset, and the default window for ``T`` ((16, 20) s at T = 20 s)."""
    raw = read_case(case_file(CASE))
    return parse({**raw, "controller": {"kind": name}, "sim": {"T": T}})


def run(out: Path, samples: int = 10000, T: float = 20.0, chunk: int = 256, controllers=("spc", "rnc", "bdc")):
    rows = {}
    for name in controllers:
        loaded = loaded_case(name, T)
        spec = unc.parse(loaded.uncertainty, loaded.case, require=True)
        runner = mc.Runner(loaded, spec, samples, mc.normalise_chunk(chunk), tuple(jax.local_devices()))
        bar = Progress(samples, label=f"robustness {name}", unit="samples")
        t0 = time.perf_counter()
        res = mc.run(runner, on_progress=bar.update)
        bar.close()
        wall = time.perf_counter() - t0
        kb_mm = float(loaded.case.kb) * 1e3
        summary = mc.summarize(res, spec, kb_mm)
        ranked = mc.influence(res)
        summary.update({"controller": name, "wall_s": wall, "devices": len(jax.local_devices()),
                        "influence_spearman_peak": dict(ranked)})
        d = out / name
        write_npz(d / "samples.npz", res)
        write_json(d / "summary.json", summary)
        plots.mc_histograms(res, kb_mm, d)
        plots.mc_violation_map(res, ranked, kb_mm, d)
        rows[name] = summary
        print(f"{name}: {samples} samples in {wall:.1f} s, violations {summary['violations']}, "
              f"peak p99 {summary['peak_mm']['p99']:.4f} mm, max {summary['peak_mm']['max']:.4f} mm", flush=True)
    write_json(out / "robustness.json", rows)
    write_text(out / "robustness.md", table(rows))
    return rows


def _fmt(x, f="{:.4f}"):
    return "–" if x is None else f.format(x)


def table(rows: dict) -> str:
    lines = ["| controller | samples | violations | P(violation) 95 % CI | scenario bound (β = 1e-3) | "
             "peak abs(e1) median / p99 / max (mm) | MAX 16–20 s median / p99 (mm) | ISE median (mm²·s) | "
             "barrier breaches | most influential |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in rows.items():
        infl = max(s["influence_spearman_peak"].items(), key=lambda kv: abs(kv[1]))
        lines.append(
            f"| {name.upper()} | {s['samples']} | {s['violations']} | [{s['ci_low']:.2g}, {s['ci_high']:.2g}] | "
            f"{_fmt(s['scenario_bound'], '{:.2g}')} | {s['peak_mm']['median']:.4f} / {s['peak_mm']['p99']:.4f} / "
            f"{s['peak_mm']['max']:.4f} | {s['max_mm']['median']:.4f} / {s['max_mm']['p99']:.4f} | "
            f"{s['ise_mm2s']['median']:.3g} | {s.get('barrier_breaches', '–')} | {infl[0]} ({infl[1]:+.2f}) |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", type=Path, default=Path("out/robustness"))
    ap.add_argument("--samples", type=int, default=10000)
    ap.add_argument("--T", type=float, default=20.0)
    ap.add_argument("--chunk", type=int, default=256)
    a = ap.parse_args()
    run(a.out, a.samples, a.T, a.chunk)
