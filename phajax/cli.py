"""The ``phajax`` command: thin wrappers over the library (``phajax``) and the tuner (``tuning``).

The one composition root: it may import both ``phajax`` and ``tuning``; it imports nothing of
``experiments/`` or ``benchmarks/`` (the paper's reproductions are :mod:`phajax.reproduce`, the
default case a shipped file, :func:`phajax.case.case_file`).

Exit status (docs/decisions.md §15): 0 on success (a run that leaves kb is a result, not an
error); 2 on bad input, one line on stderr naming the key, the value and what is allowed, with
nothing written; 3 when ``simulate``'s run diverged (its outputs are written, ``finite: false``).

Conventions shared by every command: ``--out DIR`` (default ``out/<command>``), checked before
anything is computed; ``--set KEY=VALUE`` on every command that reads a case, applied to the
case's tables before validation; ``--quiet``; a progress bar on stderr for every long run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import xla_flags
from .errors import CaseError, positive_whole, whole

EXIT_OK, EXIT_BAD_INPUT, EXIT_DIVERGED = 0, 2, 3
MAX_MC_SAMPLES = 2**32  # sample i's key folds in i as 32 bits: beyond this, samples would repeat
MAX_LHS_SAMPLES = 2**24  # a Latin hypercube permutes all N per parameter per chunk
SEED_HI = 2**32


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions as written; each option's default shown (ArgumentDefaultsHelpFormatter's rule,
    without the noise of "default: None" for options that have none)."""

    def _get_help_string(self, action):
        h = action.help or ""
        d = action.default
        if "%(default)" in h or d is None or d is False or d == [] or d is argparse.SUPPRESS:
            return h
        if action.option_strings or action.nargs in ("?", "*"):
            return h + " (default: %(default)s)"
        return h


class _Parser(argparse.ArgumentParser):
    def __init__(self, *a, **kw):
        kw.setdefault("formatter_class", _Formatter)
        super().__init__(*a, **kw)

    def error(self, message):  # one line, exit 2, as for a bad case
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _raw(args) -> dict:
    """The case's tables as the command will validate them: the file (its ``include`` merged), the
    ``--gains`` file's [controller] in place of the case's, then each ``--set KEY=VALUE``."""
    from . import case as case_mod

    raw = case_mod.read_case(args.case)
    if getattr(args, "gains", None):
        raw = case_mod.with_gains(raw, case_mod.read_toml(args.gains, "gains file"))
    return case_mod.override(raw, getattr(args, "set", None))


def _load(args, *, check_step: bool = True):
    """The validated case of a command (:func:`_raw`, then :func:`phajax.case.parse`)."""
    from . import case as case_mod

    return case_mod.parse(_raw(args), check_step=check_step)


def _out(args) -> Path:
    """``--out``, checked (a folder that can be written) before anything is computed."""
    from .io import check_out

    return check_out(args.out)


def _say(args, *lines):
    if not getattr(args, "quiet", False):
        print(*lines)


class _NoBar:
    def update(self, *a, **kw):
        pass

    def close(self):
        pass


def _bar(args, total, label, unit):
    """A progress bar on stderr, or nothing with ``--quiet``."""
    if getattr(args, "quiet", False):
        return _NoBar()
    from .progress import Progress

    return Progress(total, label=label, unit=unit)


def _seed(key: str, v):
    return None if v is None else whole(key, v, lo=0, hi=SEED_HI)


def provenance(loaded, raw: dict, *, seed=None) -> dict:
    """Where an output came from: the case as run (TOML text: includes, --gains and --set applied),
    its controller and gains, the seed, the phajax, jax and Python versions. (Not the command line: it
    names paths, and a resumed run must write the same files as an uninterrupted one.)"""
    from .case import to_toml
    from .provenance import versions

    g = loaded.case.gains
    return {**versions(), "controller": loaded.controller, "gains": {k: float(v) for k, v in zip(g._fields, g)},
            "seed": seed, "case_toml": to_toml(raw)}


def _cmd_simulate(args) -> int:
    import jax

    from .case import parse
    from .io import write_json
    from .metrics import TRAJECTORY_UNITS, UNITS, report, trajectory_arrays
    from .simulate import simulate

    raw = _raw(args)
    loaded = parse(raw)
    if args.sample is not None:
        return _replay(args, loaded, raw)
    if args.samples is not None or args.seed is not None:
        raise CaseError("--samples and --seed belong to --sample I (replaying a Monte-Carlo sample); give --sample")
    out = _out(args)
    t0 = time.perf_counter()
    if loaded.rig is not None:
        from .rig import RigCase, simulate_rig
        from .rig.loop import trajectory_arrays as rig_arrays

        key = jax.random.PRNGKey(loaded.rig.seed)
        res = jax.block_until_ready(simulate_rig(RigCase(loaded.case, loaded.rig.params), loaded.rig.config, key))
        arrays = rig_arrays(res.trajectory)
        if args.export_csv:  # a run file as a data logger records it (phajax/runs.py)
            from .runs import rig_run_columns

            csv_cols = rig_run_columns(res.trajectory, loaded.rig.params, key)
        where = f"virtual rig (Ts = {loaded.rig.config.Ts:g} s, seed {loaded.rig.seed})"
        seed = loaded.rig.seed
    else:
        res = jax.block_until_ready(simulate(loaded.case, loaded.config))
        arrays = trajectory_arrays(res.trajectory)
        csv_cols = {k: arrays[k] for k in ("t", "y", "u", "yd")}
        where = "simulation"
        seed = None
    wall = time.perf_counter() - t0
    rep = report(res.metrics)
    diverged_at = None
    if not rep["finite"]:
        diverged_at = _diverged_at(arrays)
        rep["diverged_at_s"] = diverged_at
    units = {k: TRAJECTORY_UNITS.get(k, "?") for k in arrays}
    prov = provenance(loaded, raw, seed=seed)
    # everything is computed and serialised before the first file is written: no half-written output
    write_json(out / "metrics.json", {**rep, "window_s": list(loaded.config.window), "units": UNITS,
                                      "provenance": prov})
    _write_table(out / "trajectory", arrays, units, prov, args.format)
    if args.export_csv:
        from .runs import write_run

        write_run(args.export_csv, **csv_cols)
    if diverged_at is not None:
        _say(args, f"{loaded.controller} on the {where}: diverged at t = {diverged_at:.6g} s (the state left the "
                   f"model's finite domain and is held from then; its metrics are of the held state) -> {out}")
        return EXIT_DIVERGED
    flag = "VIOLATED" if rep["violated"] else "within kb"
    _say(args, f"{loaded.controller} on the {where}: MAX {rep['max_mm']:.4f} mm, ISE {rep['ise_mm2s']:.4g} mm^2*s, "
               f"ITAE {rep['itae']:.4g} mm*s^2 over {list(loaded.config.window)} s; {flag}; "
               f"{wall:.1f} s (compile included) -> {out}")
    return EXIT_OK


def _diverged_at(arrays) -> float:
    """The first sample instant at which a diverged run's state was rejected and held (docs/decisions.md
    §7): the sample after the last one at which y, v or x3 still changed."""
    import numpy as np

    t = arrays["t"]
    moving = np.zeros(t.size, dtype=bool)
    for k in ("y", "v", "x3"):
        x = arrays[k]
        moving[1:] |= x[1:] != x[:-1]
    idx = np.flatnonzero(moving)
    first_held = (idx[-1] + 1) if idx.size else 1
    return float(t[min(first_held, t.size - 1)])


def _write_table(stem: Path, arrays: dict, units: dict, prov: dict, fmt: str):
    """``stem``.npz (arrays, ``units_json``, ``case_toml``, ``provenance_json``) or ``stem``.csv (one
    column per array, the unit in the header; the provenance then is the JSON file beside it)."""
    import json

    import numpy as np

    from .io import write_csv, write_npz

    if fmt == "csv":
        write_csv(stem.with_suffix(".csv"), arrays, units)
        return
    meta = {"units_json": np.array(json.dumps(units)), "case_toml": np.array(prov["case_toml"]),
            "provenance_json": np.array(json.dumps({k: v for k, v in prov.items() if k != "case_toml"}))}
    write_npz(stem.with_suffix(".npz"), {**arrays, **meta})


def _replay(args, loaded, raw) -> int:
    """simulate --sample I: re-run Monte-Carlo sample I alone, bit-identically."""
    import json

    from . import runner as mc
    from . import uncertainty as unc
    from .io import write_json

    n = whole("--samples", args.samples, lo=1, hi=MAX_MC_SAMPLES + 1) if args.samples is not None else None
    if n is None:
        raise CaseError(f"--samples = {args.samples!r}: give the Monte-Carlo run's N (> 0) with --sample")
    spec = unc.parse(loaded.uncertainty, loaded.case, require=True)
    seed = _seed("--seed", args.seed)
    if seed is not None:
        spec = unc.Spec(spec.dists, seed, spec.method)
    chunk = mc.normalise_chunk(args.chunk)
    if not 0 <= args.sample < n:
        raise CaseError(f"--sample = {args.sample!r}: must be in 0 … {n - 1} for --samples {n}")
    out_dir = _out(args)
    out = mc.replay(loaded, spec, n, args.sample, chunk)
    out["index"] = args.sample
    out["provenance"] = provenance(loaded, raw, seed=spec.seed)
    write_json(out_dir / "metrics.json", out["metrics"])
    write_json(out_dir / "sample.json", out)
    if not args.quiet:
        print(json.dumps({k: v for k, v in out.items() if k != "provenance"}, indent=2))
    return EXIT_OK


def _cmd_montecarlo(args) -> int:
    import jax

    from .case import parse as case_parse
    from . import runner as mc
    from . import uncertainty as unc

    n = whole("--samples", args.samples, lo=1, hi=MAX_MC_SAMPLES + 1)
    if not 0 < args.beta < 1:  # NaN fails this too
        raise CaseError(f"--beta = {args.beta!r}: must be in (0, 1)")
    envelope = whole("--envelope", args.envelope, lo=0, hi=10_001)
    seed = _seed("--seed", args.seed)
    if args.distributed_auto and (args.coordinator is not None or args.num_processes is not None):
        raise CaseError("--distributed-auto: the cluster gives the coordinator and ranks; do not also give "
                        "--coordinator/--num-processes")
    multi = args.num_processes is not None and args.num_processes > 1
    if args.chunk is not None:
        mc.normalise_chunk(args.chunk)
    if args.num_processes is not None:
        positive_whole("--num-processes", args.num_processes)
    if multi:
        if args.coordinator is None or args.process_id is None:
            raise CaseError("--num-processes > 1 needs --coordinator host:port and --process-id")
        whole("--process-id", args.process_id, lo=0, hi=args.num_processes)
    ids = _device_ids(args.local_device_ids)
    out = _out(args)
    raw = _raw(args)  # reads files only; nothing of JAX yet
    if multi or args.distributed_auto:  # before anything touches a JAX backend (building the case does)
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        if args.distributed_auto:  # SLURM, Open MPI, Kubernetes, Cloud TPU: jax finds the peers itself
            jax.distributed.initialize(local_device_ids=ids)
        else:
            jax.distributed.initialize(args.coordinator, args.num_processes, args.process_id, local_device_ids=ids)
        multi = jax.process_count() > 1
    devices = _local_devices(ids)
    loaded = case_parse(raw)
    spec = unc.parse(loaded.uncertainty, loaded.case, require=True)
    if seed is not None:
        spec = unc.Spec(spec.dists, seed, spec.method)
    if args.method is not None:
        spec = unc.Spec(spec.dists, spec.seed, args.method)
    if spec.method == "lhs" and n > MAX_LHS_SAMPLES:
        raise CaseError(f"--samples = {n}: a Latin hypercube of more than 2^24 samples is refused (it permutes all "
                        f"N per parameter); use --method random")
    chunk = mc.normalise_chunk(args.chunk if args.chunk is not None else mc.default_chunk(devices[0]))
    runner = mc.Runner(loaded, spec, n, chunk, devices)
    need, have, where = _memory(runner)
    if need > 0.7 * have:
        raise CaseError(f"--chunk = {chunk}: one chunk needs {need / 2**30:.1f} GiB, more than 70 % of "
                        f"{where}'s {have / 2**30:.1f} GiB; use a smaller --chunk")
    from .io import OutputLock

    with OutputLock(out, f"montecarlo_p{jax.process_index()}of{jax.process_count()}"):
        return _montecarlo_run(args, loaded, raw, spec, n, chunk, runner, out, envelope, multi)


def _device_ids(text):
    """``--local-device-ids 0,2`` as a tuple of ints (None when not given)."""
    if text is None:
        return None
    try:
        ids = tuple(int(x) for x in text.split(","))
    except ValueError:
        raise CaseError(f"--local-device-ids = {text!r}: must be device numbers separated by commas, e.g. 0,1") from None
    if not ids or min(ids) < 0 or len(set(ids)) != len(ids):
        raise CaseError(f"--local-device-ids = {text!r}: must be distinct device numbers >= 0, e.g. 0,1")
    return ids


def _local_devices(ids) -> tuple:
    """This process's devices: all local ones, or those ``--local-device-ids`` names (one process per
    GPU: ``--local-device-ids I``)."""
    import jax

    have = jax.local_devices()
    if ids is None:
        return tuple(have)
    by_id = {d.id: d for d in have}
    missing = [i for i in ids if i not in by_id]
    if missing:
        raise CaseError(f"--local-device-ids: no local device {missing[0]}; this process has "
                        f"{', '.join(str(d.id) for d in have)} ({have[0].platform})")
    return tuple(by_id[i] for i in ids)


def _memory(runner) -> tuple:
    """(bytes a call needs, bytes available, what holds them): host RAM for CPU devices (they share it:
    all devices' chunks together), one device's memory limit for an accelerator (its own chunk)."""
    import os

    need = runner.memory_bytes()
    dev = runner.devices[0]
    if dev.platform != "cpu":
        stats = dev.memory_stats() or {}
        limit = stats.get("bytes_limit")
        if limit:
            return need / len(runner.devices), float(limit), f"{dev.platform} device {dev.id}"
    return need, float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")), "this machine"


def _montecarlo_run(args, loaded, raw, spec, n, chunk, runner, out, envelope, multi) -> int:
    import shutil

    import jax
    import numpy as np

    from . import plots
    from . import runner as mc
    from .io import write_json

    me, procs = jax.process_index(), jax.process_count()
    suffix = f"_p{me}of{procs}"
    tag = mc.fingerprint(loaded.raw, n, chunk, spec) + suffix
    chunk_dir = out / "chunks"
    if not args.resume and chunk_dir.exists():  # this process's chunks only: a peer's stay
        for f in chunk_dir.glob(f"chunk_*{suffix}.npz"):
            f.unlink()
    ids = range(me, runner.n_chunks, procs)
    total = sum(min(runner.per_call, n - c * runner.per_call) for c in (ids[-1:] if len(ids) else ())) \
        + runner.per_call * max(len(ids) - 1, 0)
    bar = _bar(args, total, f"montecarlo {loaded.controller}", "samples")
    res = mc.run(runner, chunk_dir, tag, ids, on_progress=bar.update)
    bar.close()
    if multi:
        from jax.experimental import multihost_utils

        sizes = multihost_utils.process_allgather(np.array([res["index"].size]))
        width = int(np.max(sizes))
        gathered = {}
        for k, v in res.items():
            pad = np.concatenate([v, np.zeros(width - v.size, dtype=v.dtype)])
            allv = multihost_utils.process_allgather(pad)
            gathered[k] = np.concatenate([allv[p][: int(sizes[p][0])] for p in range(len(sizes))])
        order = np.argsort(gathered["index"], kind="stable")
        res = {k: v[order] for k, v in gathered.items()}
        if me != 0:
            return EXIT_OK
    kb_mm = float(loaded.case.kb) * 1e3
    summary = mc.summarize(res, spec, kb_mm, beta=args.beta)
    summary.update({"controller": loaded.controller, "chunk_per_device": chunk,
                    "devices_per_process": len(runner.devices), "processes": procs})
    ranked = mc.influence(res)
    summary["influence_spearman_peak"] = dict(ranked)
    prov = provenance(loaded, raw, seed=spec.seed)
    summary["units"] = mc.summary_units(res)
    summary["provenance"] = prov
    _write_table(out / "samples", res, mc.sample_units(res), prov, args.format)
    write_json(out / "summary.json", summary)
    plots.mc_histograms(res, kb_mm, out)
    plots.mc_violation_map(res, ranked, kb_mm, out)
    _envelope(loaded, spec, n, res, out, envelope)
    shutil.rmtree(chunk_dir, ignore_errors=True)
    peak = summary["peak_mm"]
    _say(args, f"{loaded.controller}: {n} samples, {summary['violations']} violations "
               f"(p = {summary['violation_probability']:.4g}, {summary['confidence']:.0%} CI "
               f"[{summary['ci_low']:.3g}, {summary['ci_high']:.3g}]"
               + (f", scenario bound {summary['scenario_bound']:.3g} at beta {args.beta:g}"
                  if summary["scenario_bound"] is not None else "")
               + (f"; {summary['nonfinite']} diverged, kept out of the statistics" if summary["nonfinite"] else "")
               + (f"); peak |e1| p99 {peak['p99']:.4f} mm, max {peak['max']:.4f} mm" if peak.get("p99") is not None
                  else "); no finite sample")
               + f" -> {out}")
    return EXIT_OK


def _envelope(loaded, spec, n, res, out, k):
    """e1(t) for the first k samples and the 4 worst, for the envelope plot."""
    import jax
    import numpy as np

    from . import plots
    from . import uncertainty as unc
    from .simulate import simulate

    if k <= 0:
        return
    worst = np.argsort(-res["peak_mm"], kind="stable")[:4]
    idx = np.unique(np.concatenate([res["index"][: min(k, n)], res["index"][worst]]))
    batch = unc.apply(loaded.case, unc.draw(spec, idx, n))
    if loaded.rig is None:
        cfg = loaded.config
        f = jax.jit(jax.vmap(lambda c: simulate(c, cfg).trajectory.signals.e1, in_axes=(batch.in_axes,)))
        e1 = np.asarray(f(batch.case))
    else:  # the measured error of each sample's own noise (phajax.batches.noise_keys), as in the run
        from .batches import noise_keys
        from .rig import RigCase, simulate_rig

        cfg, rp = loaded.rig.config, loaded.rig.params
        f = jax.jit(jax.vmap(lambda c, key: simulate_rig(RigCase(c, rp), cfg, key).trajectory.signals.e1,
                             in_axes=(batch.in_axes, 0)))
        e1 = np.asarray(f(batch.case, noise_keys(loaded.rig.seed, idx)))
    t = np.arange(e1.shape[1]) * cfg.sample_dt
    plots.mc_envelope(t, e1, float(loaded.case.kb), out, f"{idx.size} samples (the first {min(k, n)} and the 4 worst)")


def _default_case() -> Path:
    from .case import case_file

    return case_file("paper_sim_uncertain")


def _cmd_calibrate(args) -> int:
    if args.table is not None:  # the command's body: runs or a table (docs/calibration.md)
        from tuning.table_fit import run_cli
    else:
        from tuning.calibrate import run_cli

    from . import case as case_mod

    _out(args)  # checked before any work, as for every command
    changed = case_mod.override({}, args.set)  # what the command line changed, for calibrated.toml
    if args.gains:
        changed["controller"] = case_mod.with_gains({}, case_mod.read_toml(args.gains, "gains file"))["controller"]
    return run_cli(args, _raw(args), changed)


def _cmd_tune(args) -> int:

    from . import case as case_mod

    from tuning import config as tcfg

    if args.case is None:
        args.case = _default_case()
    raw = _raw(args)
    if args.controller is not None:
        ctl = dict(raw.get("controller", {}))
        if ctl.get("kind", "spc") != args.controller:
            ctl = {"kind": args.controller}  # that law's paper preset as the start
        raw = {**raw, "controller": ctl}
    if args.steps is not None and args.steps <= 0:
        raise CaseError(f"--steps = {args.steps!r}: the budget must be a whole number > 0")
    if args.samples is not None and args.samples <= 0:
        raise CaseError(f"--samples = {args.samples!r}: must be a whole number > 0")
    loaded = case_mod.parse(raw)
    plan = tcfg.plan(raw.get("tuning"), loaded.controller, steps=args.steps, samples=args.samples,
                     rig=loaded.rig is not None, case=loaded.case)
    plan.param.from_gains(loaded.case.gains, loaded.case.kb, 0.0)  # starting gains valid, before anything is written
    out = _out(args)
    if plan.method == "scenario":
        return _tune_scenario(args, loaded, raw, plan, out)
    return _tune_adam(args, loaded, plan, out)


def _tune_scenario(args, loaded, raw, plan, out: Path) -> int:
    """``method = "scenario"`` (tuning.scenario): rounds of SQP on a growing scenario set, the
    quarter-step check, the held-out check printed as a table with one verdict line."""
    import numpy as np

    from . import case as case_mod
    from . import uncertainty as unc
    from .io import write_json, write_text
    from .provenance import numerics

    from tuning import scenario

    s = plan.settings
    spec = unc.parse(loaded.uncertainty, loaded.case) if loaded.uncertainty else None
    out.mkdir(parents=True, exist_ok=True)
    theta0 = np.asarray(plan.param.from_gains(loaded.case.gains, loaded.case.kb, 0.0))
    import hashlib
    import json

    meta = {"case": hashlib.sha256(json.dumps(loaded.raw, sort_keys=True, default=repr).encode()).hexdigest(),
            "settings": repr(s), "theta0": theta0.tolist()}
    target = loaded.rig if loaded.rig is not None else loaded.config  # the virtual rig, or the simulation
    bar = (_bar(args, 100, f"tune {loaded.controller}", "% of budget") if s.strategy == "population"
           else _bar(args, s.rounds + 2, f"tune {loaded.controller}", "rounds"))
    if s.strategy == "population":
        from tuning import population as strategy
    else:
        strategy = scenario
    res = strategy.tune(loaded.case, plan.param, target, spec, theta0, settings=s,
                        checkpoint=out / "checkpoint.json", resume=args.resume, meta=meta,
                        progress=lambda k, n, txt: bar.update(k, txt), log=None)
    bar.close()
    ev = scenario.evaluator(loaded.case, plan.param, target, s)
    g0 = plan.param.to_gains(res.theta0, ev.kb, ev.e1_0)
    g1 = plan.param.to_gains(res.theta, ev.kb, ev.e1_0)
    write_text(out / "gains.toml", case_mod.gains_toml(loaded.controller, g1))
    st = res.state
    write_json(out / "history.json", {"controller": loaded.controller, "method": "scenario",
                                       "dt": scenario.step_of(target), "rig": loaded.rig is not None,
                                       "settings": {k: getattr(s, k) for k in sorted(s.keys())},
                                       "rounds": st.rounds, "solves": st.log, "work": st.counter.as_dict(),
                                       "step_checks": res.step_checks, "eval_dt": res.eval_dt,
                                       "train_dt": res.train_dt, "train_T": res.train_T, "late": st.late,
                                       "refinements": st.refinements,
                                       "strategy": s.strategy, "generations": st.gens,
                                       "set_size": res.set_size, "theta0": res.theta0.tolist(),
                                       "theta": res.theta.tolist(), "found": st.found, "added": st.added,
                                       "provenance": numerics()})
    write_json(out / "heldout.json", {"seed_offset": scenario.HELDOUT_OFFSET, "dt": res.eval_dt,
                                       "gains": {"start": _gd(g0), "tuned": _gd(g1)}, **res.heldout,
                                       "scenario_bound": res.scenario_bound})
    _tune_plots(loaded, None, g0, g1, out, rounds=st.rounds)
    (out / "checkpoint.json").unlink(missing_ok=True)
    (out / "checkpoint.json.cma.pkl").unlink(missing_ok=True)  # strategy = "population": its distribution
    _print_heldout(res, s, loaded, lambda *lines: _say(args, *lines))
    _say(args, "tuned gains:", ", ".join(f"{k}={float(v):.4g}" for k, v in zip(g1._fields, g1)), f"-> {out}")
    return 0


def _gd(g) -> dict:
    return {k: float(v) for k, v in zip(g._fields, g)}


def _print_heldout(res, s, loaded, say=print):
    from tuning.scenario import HELDOUT_OFFSET

    for chk in res.step_checks:
        k = max(chk["rel_change"], key=lambda m: chk["rel_change"][m] / chk["allowed"][m])
        if chk["nudges"]:
            why = (f"judged over all metrics against {chk['nudges']} nudges of 1e-9 to each plant's mass, a rank test at "
                   f"{1 / (chk['nudges'] + 1):.0%}: the step's score {chk['joint_statistic']:.3g} against the nudges' "
                   f"largest {chk['joint_nudge_max']:.3g}; on this metric the nudges moved it by up to "
                   f"{chk['chaos_floor'][k]:.2%}, changes under {s.dt_tol:.0%} count as none")
        else:
            why = f"limit {s.dt_tol:.0%}"
        say(f"step check (dt = {chk['dt']:g} s against {chk['dt_fine']:g} s, {chk['n']} plants): {k} moved "
              f"{chk['rel_change'][k]:.2%}, {'passed' if chk['passed'] else 'failed'} ({why})")
    from tuning.scenario import horizon_of, step_of

    chk = res.step_checks[-1]
    target = loaded.rig if loaded.rig is not None else loaded.config  # the virtual rig, or the simulation
    dt0, case_T = step_of(target), horizon_of(target)
    for r in res.state.refinements:
        if r.get("kind") == "step_check":  # strategy = "population": the search went on a quarter step finer
            say(f"note: at generation {r['generation']} the incumbent failed the quarter-step check at dt = {r['dt']:g} s "
                f"(largest change {r['worst']:.3g}), so the search went on at dt = {r['dt_fine']:g} s with a fresh budget")
            continue
        if r.get("kind") == "round_check":
            say(f"note: at generation {r['generation']} the incumbent left its constraints at dt = {r['dt_fine']:g} s "
                f"(largest h {max(r['hmax_by'].values()):.3g} against {r['limit']:.3g}), so the search went on at that "
                "step with a fresh budget")
            continue
        say(f"note: round {r['round']}'s result left its constraints at dt = {r['dt_fine']:g} s (largest h "
            f"{max(r['hmax_by'].values()):.3g} against {r['limit']:.3g}: the integrator's doing at dt = {r['dt']:g} s), "
            f"so the run was solved from that round on at dt = {r['dt_fine']:g} s")
    last = res.state.rounds[-1] if res.state.rounds else {}
    if not res.state.done and last.get("pool_violating"):
        by = last.get("pool_hmax_by") or {}
        worst = max(by, key=by.get) if by else "?"
        limit = (f"its budget ({s.budget:g} simulation-equivalents)" if s.strategy == "population"
                 else f"its round limit ({s.rounds})")
        more = "a larger budget (--set tuning.budget=...)" if s.strategy == "population" else \
            "more rounds (--set tuning.rounds=...)"
        say(f"note: the run stopped at {limit} with {last['pool_violating']} of the pool's "
            f"{s.pool} plants outside the tuner's own constraints (largest h {last['pool_hmax']:.3g}, on {worst}; "
            "h > 0 is past (1 - margin) x the bound); the verdict below rests on the held-out plants' kb and barrier, "
            f"and {more} would go on cutting")
    if res.eval_dt != dt0:
        where = "where they have converged" if chk["passed"] else "the finest step checked, and they have NOT converged there"
        why = (("the step the search ended at" if s.strategy == "population" else "the step the last rounds were solved at")
               if res.eval_dt == res.train_dt
               else f"at dt = {res.train_dt:g} s they move by more than {s.dt_tol:.0%}")
        say(f"note: the numbers below are at dt = {res.eval_dt:g} s, {where}; {why}")
    for lt in res.state.late:  # strategy = "population" places its late checks by generation
        when, whose, who = ((f"generation {lt['generation']}", "search's", "search") if "generation" in lt
                            else (f"round {lt['round']}", "rounds'", "rounds"))
        say(f"note: after {when}, {lt['plants']} pool plants left kb or the barrier, passed the effort bound or diverged within "
            f"the case's {case_T:g} s but not within the {whose} {lt['T']:g} s; they joined the scenario set and the "
            f"{who} ran {lt['T_new']:g} s from then on")
    if res.train_T and res.train_T != case_T:
        say(f"note: the {'search' if s.strategy == 'population' else 'rounds'} ran {res.train_T:g} s (tuning.horizon, a quarter of the cost: docs/scenario_tuning.md); "
            f"the step check and the held-out check ran the case's {case_T:g} s")
    h = res.heldout
    if not h:
        return
    n = h["tuned"]["n"]
    rows = [("median ISE [mm²·s]", "median_ise_mm2s", "{:.4g}"), ("p99 ISE [mm²·s]", "p99_ise_mm2s", "{:.4g}"),
            ("max peak |e1| [mm]", "max_peak_e1_mm", "{:.4g}")]
    if loaded.controller == "spc":
        rows.append(("max |s|/rho", "max_s_over_rho", "{:.4g}"))
    if "max_burst_per_s" in h["tuned"] and "max_burst_per_s" in h["start"]:  # [tuning] bursts
        rows.append(("max burst [1/s]", "max_burst_per_s", "{:.4g}"))
    say(f"held-out check on {n} unseen plants ([uncertainty] seed + {HELDOUT_OFFSET}, dt = {res.eval_dt:g} s):")
    say(f"{'':22s} {'start':>26s} {'tuned':>26s}")
    for label, k, fmt in rows:
        say(f"{label:22s} {fmt.format(h['start'][k]):>26s} {fmt.format(h['tuned'][k]):>26s}")

    def count(d, k):
        lo, hi = d[f"{k}_ci95"]
        return f"{d[k]} [{lo:.2g}, {hi:.2g}]"

    for label, k in (("kb violations", "violated"), ("barrier breaches", "breached")):
        if k == "breached" and loaded.controller != "spc":
            continue
        say(f"{label + ' (95% CI)':22s} {count(h['start'], k):>26s} {count(h['tuned'], k):>26s}")
    if "outside_constraints" in h["tuned"] and "outside_constraints" in h["start"]:  # margin, effort, stiffness too
        say(f"{'outside constraints (95% CI)':22s} {count(h['start'], 'outside_constraints'):>26s} "
            f"{count(h['tuned'], 'outside_constraints'):>26s}")
    say(f"{'non-finite runs':22s} {h['start']['nonfinite']:>26d} {h['tuned']['nonfinite']:>26d}")
    if h["tuned"].get("outside_constraints"):
        by = ", ".join(f"{k} {v}" for k, v in h["tuned"].get("outside_by", {}).items() if v)
        say(f"note: {h['tuned']['outside_constraints']} of the {n} unseen plants leave the tuner's own constraints"
            f"{f' ({by})' if by else ''}; the verdict below rests on kb and the barrier. "
            "`--set tuning.ascent=8` (a worst-plant search) held every constraint on 10,000 held-out plants "
            "of the default case (docs/scenario_tuning.md)")
    b = res.scenario_bound
    if b:
        runs = f" on the rounds' {b['horizon_s']:g} s runs" if b.get("horizon_s") and b["horizon_s"] != case_T else ""
        say(f"scenario bound: the tuned gains satisfy all {b['n']} i.i.d. training and pool plants{runs} and are "
            f"reproduced from {b['k']} of them, so their violation probability{runs and ' there'} is <= "
            f"{b['epsilon']:.3g} at 95 % (compression bound, no convexity needed; the held-out interval above is "
            "tighter)")
    t, a = h["tuned"], h["start"]
    bad = t["violated"] + (t["breached"] if loaded.controller == "spc" else 0) + t["nonfinite"]
    ratio = t["median_ise_mm2s"] / a["median_ise_mm2s"]
    if bad == 0 and chk["passed"]:
        say(f"verdict: the tuned gains held kb{' and the barrier' if loaded.controller == 'spc' else ''} on all {n} "
              f"unseen plants (violation probability <= {t['violated_ci95'][1]:.2g} at 95 %) with median ISE "
              f"{ratio:.3g}x the start's; the quarter-step check passed on {chk['n']} plants (median and p99 ISE, "
              f"peaks, counts; not each plant's ISE, which the loop's chaos and the step move by several %: "
              f"docs/scenario_tuning.md).")
    else:
        why = []
        if bad:
            why.append(f"{bad} unseen plants breach or diverge")
        if not chk["passed"]:
            why.append("the quarter-step check failed")
        say(f"verdict: NOT ready for a rig: {'; '.join(why)} (median ISE {ratio:.3g}x the start's).")


def _tune_adam(args, loaded, plan, out: Path) -> int:
    """``method = "adam"`` (tuning.optimize): the penalised objective by Adam, for comparison."""
    from . import case as case_mod
    from .io import write_json, write_text

    from tuning.optimize import tune

    param, obj, settings = plan.param, plan.objective, plan.settings
    bar = _bar(args, settings.steps, f"tune {loaded.controller}", "steps")
    res = tune(loaded, param, obj, settings, out, resume=args.resume,
               progress=lambda k, c, con, g: bar.update(k, f"cost {c:.4g} constraint {con:.3g} |grad| {g:.3g}"))
    bar.close()
    train, val = res["train"], res["val"]
    g0 = param.to_gains(res["theta0"], train.kb, train.e1_0)
    g1 = param.to_gains(res["best_theta"], train.kb, train.e1_0)
    write_text(out / "gains.toml", case_mod.gains_toml(loaded.controller, g1))
    write_json(out / "history.json", {"controller": loaded.controller, "best_step": res["best_step"],
                                       "best_val_cost": res["best_val"], "scale": res["scale"],
                                       "stopped": res["stopped"], "history": res["history"]})
    if res["stopped"] == "stuck":
        _say(args, f"stopped at step {res['last_step']}: every candidate step breached a training plant "
              f"at every halving; the result is the best validated iterate, "
              f"step {res['best_step']}")
    elif res["stopped"] == "patience":
        _say(args, f"stopped early at step {res['last_step']}: no better validated iterate for "
              f"{settings.patience} validations")
    rows = _before_after(loaded, val, res["theta0"], res["best_theta"])
    write_json(out / "before_after.json", rows)
    _tune_plots(loaded, res, g0, g1, out)
    ckpt = out / "checkpoint.npz"
    if ckpt.exists():
        ckpt.unlink()
    _say(args, f"{'':24s} {'start':>14s} {'tuned':>14s}")
    for k in ("val_cost", "val_ise_mm2s_mean", "val_peak_mm_max", "val_max_s_over_rho_max", "val_breached",
              "nominal_max_mm", "nominal_ise_mm2s"):
        a, b = rows["start"].get(k), rows["tuned"].get(k)
        if a is not None:
            _say(args, f"{k:24s} {a:14.5g} {b:14.5g}")
    _say(args, "tuned gains:", ", ".join(f"{k}={float(v):.4g}" for k, v in zip(g1._fields, g1)), f"-> {out}")
    return 0


def _run_nominal(loaded, gains, save=True):
    """The case's nominal plant with ``gains``: on the core, or on the virtual rig (the case's seed)."""
    import dataclasses

    import jax

    case = dataclasses.replace(loaded.case, gains=gains)
    if loaded.rig is None:
        from .simulate import simulate

        return simulate(case, loaded.config, save=save)
    from .rig import RigCase, simulate_rig

    return simulate_rig(RigCase(case, loaded.rig.params), loaded.rig.config, jax.random.PRNGKey(loaded.rig.seed),
                        save=save)


def _before_after(loaded, val, theta0, theta1) -> dict:
    import jax.numpy as jnp

    from tuning.objective import breached
    from .metrics import report

    out = {}
    for name, th in (("start", theta0), ("tuned", theta1)):
        vc, (vt, vm) = val.cost(th)
        g = val.param.to_gains(th, val.kb, val.e1_0)
        nom = report(_run_nominal(loaded, g, save=False).metrics)
        row = {"val_cost": float(vc), "val_ise_mm2s_mean": float(jnp.mean(vt["ise"])),
               "val_peak_mm_max": float(jnp.max(vm.peak_abs_e1)) * 1e3, "val_breached": int(jnp.sum(breached(vm))),
               "nominal_max_mm": nom["max_mm"], "nominal_ise_mm2s": nom["ise_mm2s"],
               "gains": {k: float(v) for k, v in zip(g._fields, g)}}
        if vm.has_barrier:
            row["val_max_s_over_rho_max"] = float(jnp.max(vm.max_s_over_rho))
        out[name] = row
    return out


def _tune_plots(loaded, res, g0, g1, out, rounds=None):
    import numpy as np

    from . import plots

    if rounds is not None:
        plots.tuning_rounds(rounds, out / "rounds.png")
    else:
        plots.tuning_cost(res["history"], out / "cost.png")
    curves = []
    for g, lab, col in ((g0, "start", "C0"), (g1, "tuned", "C3")):
        tr = _run_nominal(loaded, g).trajectory
        curves.append((np.asarray(tr.t), np.asarray(tr.signals.e1) * 1e3, lab, col))
    plots.errors_against_kb(curves, float(loaded.case.kb) * 1e3,
                            "Nominal plant: tracking error before and after tuning", out / "errors_before_after.png")


def _cmd_reproduce(args) -> int:
    from .errors import number

    T = None if args.T is None else number("--T", args.T, lo=0.0, lo_open=True)
    out = _out(args)
    if args.experiment == "paper-sim":
        from .reproduce import paper_sim

        T = 20.0 if T is None else T
        if T < 0.01:
            raise CaseError(f"--T = {T!r}: must be >= 0.01 s (the metric window, the last 20 %, needs samples)")
        paper_sim.check(T)
        bar = _bar(args, len(paper_sim.CONTROLLERS), "reproduce paper-sim", "controllers")
        paper_sim.main(out, T=T, on_progress=bar.update, quiet=args.quiet)
        bar.close()
        return EXIT_OK
    if args.experiment == "rig":
        from .reproduce import rig

        positive_whole("--repeats", args.repeats)
        if T is not None:
            rig.check(T)
        bar = _bar(args, len(rig.CASES) * len(rig.CONTROLLERS), "reproduce rig", "runs")
        rig.main(out, repeats=args.repeats, T=T, on_progress=bar.update, quiet=args.quiet)
        bar.close()
        return EXIT_OK
    raise CaseError(f"reproduce {args.experiment!r}: unknown; allowed: paper-sim, rig")


def _cmd_conditions(args) -> int:
    import json

    from .conditions import condition_38, lemma1_bounds, rho_max, theorem1
    from .params import model_coefficients

    loaded = _load(args, check_step=False)  # conditions only: nothing is integrated
    c = loaded.case
    if loaded.controller != "spc":
        raise CaseError(f"controller.kind = {loaded.controller!r}: the paper's conditions concern 'spc'")
    e1_0 = float(c.x0.x1 - c.reference(c.x0.x1 * 0).yd)
    th = theorem1(c.gains, model_coefficients(c.model, c.x0.x1 * 0))
    lb = lemma1_bounds(c.gains, c.kb, e1_0)
    from .io import json_safe

    print(json.dumps(json_safe({
        "condition_38": {"holds": bool(condition_38(c.gains, c.kb, e1_0)), "rho": float(c.gains.rho),
                         "rho_max": float(rho_max(c.gains, c.kb, e1_0))},
        "lemma1_bounds": {"e1_m": float(lb.e1), "e2_m_per_s": float(lb.e2), "s_m_per_s": float(lb.s)},
        "theorem1": {"norm_P": float(th.norm_P), "margin": float(th.margin), "holds": bool(th.holds),
                     "boundary_layer_slowest_rate_per_tau": float(th.eig_max)},
    }), indent=2, allow_nan=False))
    return EXIT_OK


def build_parser() -> argparse.ArgumentParser:
    import jax

    from . import __version__
    from .controllers import REGISTRY as CONTROLLERS

    p = _Parser(prog="phajax", description=(
        "Differentiable simulator of a pump-controlled hydraulic actuator (SI units inside; mm in reports).\n\n"
        "Exit status: 0 done; 2 bad input (one line naming the key, nothing written); 3 the run diverged."),
        epilog="Run 'phajax COMMAND --help' for a command's options.")
    p.add_argument("--version", action="version", version=f"phajax {__version__} (jax {jax.__version__})",
                   help="print phajax's version and exit")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", title="commands", required=True, parser_class=_Parser,
                           help="what to do (phajax COMMAND --help: its options)")

    quiet = _Parser(add_help=False)
    quiet.add_argument("-q", "--quiet", action="store_true", help="print nothing but errors (no progress bar, no summary)")
    case = _Parser(add_help=False)
    case.add_argument("--gains", default=None, metavar="FILE",
                      help="gains file (what 'phajax tune' writes) replacing the case's [controller] table")
    case.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                      help="override one key of the case before it is validated, e.g. --set sim.T=2 --set plant.m=9 "
                           "(VALUE as in TOML; repeatable)")

    def out_opt(parser, name):
        parser.add_argument("--out", default=f"out/{name}", metavar="DIR",
                            help="output folder (created; checked before anything runs)")

    def fmt_opt(parser, what):
        parser.add_argument("--format", choices=["npz", "csv"], default="npz",
                            help=f"{what} as numpy .npz (with units and provenance inside) or as .csv "
                                 "(units in the header; provenance in the JSON beside it)")

    s = sub.add_parser("simulate", parents=[case, quiet], help="run one case: metrics.json and trajectory.npz",
                       description="Run one case (the core simulation, or the virtual rig if it has [rig]) and write "
                                   "metrics.json (MAX, ISE, ITAE and the constraint results, with units and provenance) "
                                   "and trajectory.npz (every signal in SI). With --sample I, replay sample I of a "
                                   "Monte-Carlo run of the case's [uncertainty] alone, bit-identically.")
    s.add_argument("case", metavar="CASE", help="TOML case file")
    out_opt(s, "simulate")
    fmt_opt(s, "trajectory")
    s.add_argument("--sample", type=int, default=None, metavar="I",
                   help="replay Monte-Carlo sample I of the case's [uncertainty]")
    s.add_argument("--samples", type=int, default=None, metavar="N", help="with --sample: the Monte-Carlo run's N")
    s.add_argument("--seed", type=int, default=None, help="with --sample: the run's --seed, if it gave one")
    s.add_argument("--chunk", type=int, default=256, help="with --sample: the run's --chunk")
    s.add_argument("--export-csv", default=None, metavar="FILE",
                   help="also write the run as a run file (CSV: t, y, u, yd, p1, p2; phajax/runs.py)")
    s.set_defaults(func=_cmd_simulate)

    m = sub.add_parser("montecarlo", parents=[case, quiet],
                       help="robustness over the case's [uncertainty]: samples.npz, summary.json, plots",
                       description="Draw N plants from the case's [uncertainty], run each (vectorised, in chunks over "
                                   "the local devices), and write samples.npz (per-sample parameters and metrics), "
                                   "summary.json (violation probability with its Clopper-Pearson interval, the "
                                   "scenario bound, statistics of the finite samples) and plots.")
    m.add_argument("case", metavar="CASE", help="TOML case file with an [uncertainty] table")
    m.add_argument("--samples", type=int, required=True, metavar="N", help="number of sampled plants N (at most 2^32)")
    out_opt(m, "montecarlo")
    fmt_opt(m, "samples")
    m.add_argument("--seed", type=int, default=None, help="overrides [uncertainty] seed (0 <= seed < 2^32)")
    m.add_argument("--method", choices=["random", "lhs"], default=None, help="overrides [uncertainty] method")
    m.add_argument("--chunk", type=int, default=None,
                   help="samples per device per call, rounded up to a multiple of 8 (default: 256 on CPU devices, "
                        "100000 on a GPU; replaying a sample alone needs the same value)")
    m.add_argument("--beta", type=float, default=1e-3, help="confidence parameter of the scenario bound, in (0, 1)")
    m.add_argument("--resume", action="store_true", help="continue from the chunks an interrupted run finished")
    m.add_argument("--envelope", type=int, default=64, metavar="K",
                   help="samples simulated again for the e1 envelope plot (0: no plot)")
    m.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                   help="multi-host: the coordinator's address (jax.distributed)")
    m.add_argument("--num-processes", type=int, default=None, metavar="P",
                   help="multi-host: number of processes sharing the run")
    m.add_argument("--process-id", type=int, default=None, metavar="I",
                   help="multi-host: this process's rank, 0 <= I < P")
    m.add_argument("--distributed-auto", action="store_true",
                   help="multi-host on a cluster jax detects (SLURM, Open MPI, ...): jax.distributed.initialize() "
                        "finds the coordinator and ranks itself (docs/gpu.md)")
    m.add_argument("--local-device-ids", default=None, metavar="I[,J...]",
                   help="run on these local devices only (one process per GPU: --local-device-ids I); all by default")
    m.set_defaults(func=_cmd_montecarlo)

    r = sub.add_parser("reproduce", parents=[quiet],
                       help="reproduce the paper: paper-sim (section 5.1) or rig (Tables 1-3 on the virtual rig)",
                       description="Reproduce the paper's results with its shipped cases: 'paper-sim' runs SPC, RNC and "
                                   "BDC on the simulated actuator (section 5.1, Figures 3-7); 'rig' runs them on the "
                                   "virtual rig's Cases 1-3 (Tables 1-3). Writes tables (Markdown, JSON) and figures.")
    r.add_argument("experiment", choices=["paper-sim", "rig"], metavar="{paper-sim,rig}", help="what to reproduce")
    r.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: out/paper-sim or out/rig; checked before anything runs)")
    r.add_argument("--T", type=float, default=None,
                   help="horizon [s] (default: the cases', 20 s; shorter for a smoke run)")
    r.add_argument("--repeats", type=int, default=1, help="rig: noise seeds per controller and case (mean and spread)")
    r.set_defaults(func=_cmd_reproduce)

    t = sub.add_parser("tune", parents=[case, quiet],
                       help="tune a controller's gains: a constrained problem over plants, by SQP (default: SPC, paper case)",
                       description="Tune a controller's gains ([tuning] table, docs/tuning.md). The default method "
                                   "(scenario) minimises the mean log ISE over sampled plants of the case's "
                                   "[uncertainty] subject to kb, the barrier, the step's stability and the drive's "
                                   "range on every scenario plant, by SQP with cutting planes ([tuning] strategy = "
                                   "\"population\": one CMA-ES run with cutting planes), then checks the result "
                                   "at a quarter step and on 1,000 unseen plants. Writes gains.toml (a gains file for "
                                   "--gains), history.json, heldout.json and plots; --resume continues from the "
                                   "checkpoint. [tuning] method = \"adam\" is the earlier Adam tuner.")
    t.add_argument("case", nargs="?", default=None, metavar="CASE",
                   help="TOML case (default: the built-in paper case with uncertainty, paper_sim_uncertain)")
    t.add_argument("--controller", choices=list(CONTROLLERS), default=None,
                   help="the law to tune (from phajax.controllers.REGISTRY; default: the case's)")
    out_opt(t, "tune")
    t.add_argument("--steps", type=int, default=None, help="the budget: scenario rounds (default: [tuning] rounds, 4) or Adam steps (30)")
    t.add_argument("--samples", type=int, default=None, help="training plants (default: [tuning] samples; 8 scenario, 4 Adam)")
    t.add_argument("--resume", action="store_true", help="continue an interrupted run from its checkpoint")
    t.set_defaults(func=_cmd_tune)

    k = sub.add_parser("calibrate", parents=[case, quiet],
                       help="fit case keys to measured runs (CSV) by least squares: calibrated.toml, fit.json, plots",
                       description="Fit keys of a rig case to measured runs (run files, phajax/runs.py) by least "
                                   "squares, replaying the controller (or, with --open-loop, driving the plant with "
                                   "the recorded u). Writes calibrated.toml, fit.json and plots (docs/calibration.md).")
    k.add_argument("case", metavar="CASE", help="TOML case with a [rig] section: the controller and gains that made the runs")
    k.add_argument("--data", action="append", metavar="RUN.csv", help="a run file (repeat for a joint fit; phajax/runs.py)")
    k.add_argument("--table", metavar="TABLE.toml", default=None,
                   help="fit to a table of summary metrics (MAX, ISE, ITAE per controller; docs/calibration.md) instead of runs")
    k.add_argument("--fit", required=True, metavar="KEY[,KEY...]", help="case keys to fit, e.g. friction.4,rig.motor_tau")
    out_opt(k, "calibrate")
    k.add_argument("--open-loop", action="store_true", help="drive the plant with the recorded u instead of replaying the controller")
    k.add_argument("--jacobian", choices=["auto", "exact", "secant"], default=None,
                   help="exact (jacfwd), secant, or exact with the secant fallback (default: auto)")
    k.add_argument("--max-evals", type=int, default=None, help="the solver's budget of residual evaluations (default: 30)")
    k.add_argument("--secant-step", type=float, default=None,
                   help="the secant Jacobian's step in ln(value) (default: 0.01 for runs, 0.05 for --table)")
    k.add_argument("--verbose", action="store_true", help="print the fit's details")
    k.set_defaults(func=_cmd_calibrate)

    c = sub.add_parser("conditions", parents=[case, quiet],
                       help="Lemma 1, condition (38) and Theorem 1 for an SPC case",
                       description="Print (JSON, SI units) Lemma 1's bounds, condition (38) and Theorem 1's condition "
                                   "for an SPC case's gains. Nothing is simulated or written.")
    c.add_argument("case", metavar="CASE", help="TOML case file (controller.kind = 'spc')")
    c.set_defaults(func=_cmd_conditions)
    return p


def main(argv=None) -> int:
    if argv is None:  # the command itself (not a call from Python): one host device per core
        xla_flags.host_devices()  # before anything starts a JAX backend
        xla_flags.compilation_cache()  # later runs load their compiled programs from disk
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv:  # bare `phajax`: the usage and the commands, as a usage error
        parser.print_help(sys.stderr)
        return EXIT_BAD_INPUT
    args = parser.parse_args(argv)
    if getattr(args, "command", None) == "reproduce" and args.out is None:
        args.out = f"out/{args.experiment}"
    try:
        return args.func(args)
    except CaseError as err:
        print(f"phajax: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == "__main__":
    sys.exit(main())
