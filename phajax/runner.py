"""Monte-Carlo robustness: thousands of uncertain plants through one vectorised, sharded computation.

The single-trajectory :func:`phajax.simulate.simulate` is vmapped over the batched plant
parameters and the batch is sharded over a 1-D mesh of the local devices. Samples run in chunks
of ``chunk`` samples *per device*, so memory stays flat as N grows and every device always runs
the same compiled program on the same shape: the numbers do not depend on the device count (or
on how many processes share the work). Only per-sample metrics are kept.

A chunk's results are written as soon as it finishes (``DIR/chunks/``, atomically), so an
interrupted run can be resumed from the last finished chunk.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import AxisType, NamedSharding, PartitionSpec

from . import uncertainty as unc
from .batches import Target, metrics_fn, noise_keys
from .errors import CaseError
from .simulate import SimConfig

LANE = 8  # chunks are a multiple of this, so no sample falls in a vector loop's remainder


def metric_arrays(m) -> dict:
    """Per-sample metrics as numpy arrays, named and scaled as in metrics.json (None fields dropped).

    ``first_violation_s`` and ``first_breach_s`` are +inf for a sample where it never happened.
    """
    out = {
        "max_mm": np.asarray(m.max_abs_e1) * 1e3,
        "ise_mm2s": np.asarray(m.ise) * 1e6,
        "itae": np.asarray(m.itae) * 1e3,
        "peak_mm": np.asarray(m.peak_abs_e1) * 1e3,
        "max_abs_u": np.asarray(m.max_abs_u),
        "violated": np.asarray(m.violated),
        "first_violation_s": np.asarray(m.first_violation_s),
        "finite": np.asarray(m.finite),
    }
    if m.has_barrier:
        out["barrier_breached"] = np.asarray(m.barrier_breached)
        out["first_breach_s"] = np.asarray(m.first_breach_s)
        out["max_s_over_rho"] = np.asarray(m.max_s_over_rho)
    return out


CPU_CHUNK = 256  # per device: fills the vector lanes of a core and keeps a chunk's results small
GPU_CHUNK = 100_000  # per device: a GPU needs tens of thousands of lanes in flight (not yet measured on one)


def default_chunk(device) -> int:
    """The chunk per device when ``--chunk`` is not given: :data:`CPU_CHUNK` on a CPU device,
    :data:`GPU_CHUNK` on an accelerator (the memory guard still checks it against the device)."""
    return CPU_CHUNK if device.platform == "cpu" else GPU_CHUNK


def normalise_chunk(chunk: int) -> int:
    """A chunk rounded up to a multiple of LANE (documented automatic fix)."""
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk <= 0:
        raise CaseError(f"--chunk = {chunk!r}: must be a whole number > 0")
    return LANE * math.ceil(chunk / LANE)


@dataclass
class Runner:
    """The compiled chunk function for one case, spec and device set.

    ``target`` says what runs: anything with ``case``, ``config`` and ``rig`` — a
    :class:`~phajax.case.LoadedCase` or a :class:`phajax.batches.Target` built in Python. A rig
    case's sample i gets the noise key :func:`phajax.batches.noise_keys` (seed, i), so any sample
    can be replayed alone.
    """

    target: object
    spec: unc.Spec
    n: int
    chunk: int  # per device
    devices: tuple

    def __post_init__(self):
        ndev = len(self.devices)
        self.per_call = self.chunk * ndev
        self.n_chunks = math.ceil(self.n / self.per_call)
        self.mesh = jax.make_mesh((ndev,), ("sample",), axis_types=(AxisType.Auto,), devices=self.devices)
        probe = unc.apply(self.target.case, unc.draw(self.spec, np.arange(LANE), self.n))
        self.in_axes = probe.in_axes
        # the single-device program, vmapped over one device's (chunk,) slice
        self.fn = jax.jit(jax.vmap(metrics_fn(self.target.config, self.target.rig), in_axes=(self.in_axes, 0)))
        specs = jax.tree.map(lambda ax: PartitionSpec("sample") if ax == 0 else PartitionSpec(), self.in_axes,
                             is_leaf=lambda x: x is None)
        self.shardings = jax.tree.map(lambda sp: NamedSharding(self.mesh, sp), specs,
                                      is_leaf=lambda x: isinstance(x, PartitionSpec))
        self.key_sharding = NamedSharding(self.mesh, PartitionSpec("sample"))
        self._probe = jax.tree.map(
            lambda leaf, ax: jax.ShapeDtypeStruct((self.chunk,) if ax == 0 else (), leaf.dtype),
            probe.case, self.in_axes, is_leaf=lambda x: x is None)
        self._probe_keys = jax.ShapeDtypeStruct((self.chunk, 2), jnp.uint32)

    def keys(self, indices) -> jnp.ndarray:
        """The rig's noise key of each sample index (zeros for a simulation case, which has no noise)."""
        if self.target.rig is None:
            return jnp.zeros((len(indices), 2), jnp.uint32)
        return noise_keys(self.target.rig.seed, indices)

    def compiled(self):
        """The per-device program, compiled for one chunk (used for the memory check)."""
        return self.fn.lower(self._probe, self._probe_keys).compile()

    def memory_bytes(self) -> int:
        """Bytes one call needs (XLA's own accounting of the compiled chunk program)."""
        ma = self.compiled().memory_analysis()
        if ma is None:
            return 0
        one = ma.temp_size_in_bytes + ma.argument_size_in_bytes + ma.output_size_in_bytes
        return int(one * len(self.devices))

    def evaluate(self, case, keys=None):
        """Metrics of a batched case of ``per_call`` samples, laid over the devices' 1-D mesh.

        ``keys``: the rig's noise key per sample (:meth:`keys`); a simulation case needs none.

        The batch is one global array sharded over the mesh (jax.sharding); each device then runs
        the same single-device program on its own shard. Dispatch is asynchronous, so the devices
        work at once. (Letting XLA partition one program over the mesh was measured to change
        results in the 12th digit with the device count; this way they cannot change.)
        """
        if keys is None:
            if self.target.rig is not None:
                raise ValueError("Runner.evaluate: a rig case needs its samples' noise keys (Runner.keys)")
            keys = jnp.zeros((self.per_call, 2), jnp.uint32)
        global_case = jax.device_put(case, self.shardings)
        global_keys = jax.device_put(keys, self.key_sharding)
        outs = []
        for d in range(len(self.devices)):
            shard = jax.tree.map(lambda a: a.addressable_shards[d].data, global_case)
            outs.append(self.fn(shard, global_keys.addressable_shards[d].data))
        return jax.tree.map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]), *outs)

    def indices(self, c: int) -> np.ndarray:
        return np.arange(c * self.per_call, min((c + 1) * self.per_call, self.n))

    def run_chunk(self, c: int):
        """Sample indices, parameter values and metrics of chunk ``c``."""
        idx = self.indices(c)
        padded = np.concatenate([idx, np.full(self.per_call - idx.size, idx[-1])])
        values = unc.draw(self.spec, padded, self.n)
        batch = unc.apply(self.target.case, values)
        m = self.evaluate(batch.case, self.keys(padded))
        arrays = {k: v[: idx.size] for k, v in metric_arrays(m).items()}
        return idx, {k: v[: idx.size] for k, v in values.items()}, arrays


def replay(loaded, spec: unc.Spec, n: int, index: int, chunk: int) -> dict:
    """Sample ``index`` re-run alone, bit-identical to the Monte-Carlo run with the same chunk size.

    It runs in a chunk of the Monte-Carlo run's per-device shape on one device, padded with
    copies of itself, so the compiled program and the sample's arithmetic are the same.
    """
    if not 0 <= index < n:
        raise CaseError(f"--sample = {index!r}: must be in 0 … {n - 1} for --samples {n}")
    r = Runner(loaded, spec, n, chunk, (jax.local_devices()[0],))
    same = np.full(r.per_call, index)
    values = unc.draw(spec, same, n)
    batch = unc.apply(loaded.case, values)
    m = r.evaluate(batch.case, r.keys(same))
    metrics = {k: v[0].item() for k, v in metric_arrays(m).items()}
    metrics = {k: (None if isinstance(v, float) and math.isinf(v) else v) for k, v in metrics.items()}  # never
    return {"params": {k: float(v[0]) for k, v in values.items()}, "metrics": metrics}


def fingerprint(loaded_raw: dict, n: int, chunk: int, spec: unc.Spec) -> str:
    """A hash of what determines the samples: case, N, chunk and uncertainty."""
    blob = json.dumps({"case": loaded_raw, "n": n, "chunk": chunk, "seed": spec.seed, "method": spec.method,
                       "dists": [(k, list(d)) for k, d in spec.dists]}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def run(runner: Runner, chunk_dir: Path | None = None, tag: str = "", chunk_ids=None,
        on_progress: Callable[[int], None] | None = None) -> dict:
    """Run (or resume) the chunks ``chunk_ids``; returns {index, params…, metrics…} as numpy arrays.

    With ``chunk_dir``, each finished chunk is saved there as ``chunk_{c:06d}_{tag}.npz`` and a
    chunk already saved is loaded instead of recomputed.
    """
    from .io import write_npz

    ids = list(range(runner.n_chunks) if chunk_ids is None else chunk_ids)
    parts = []
    done = 0
    for c in ids:
        path = None if chunk_dir is None else Path(chunk_dir) / f"chunk_{c:06d}_{tag}.npz"
        part = _load_chunk(path, runner.indices(c)) if path is not None and path.exists() else None
        if part is None:  # not saved yet, or saved truncated or damaged: (re)computed
            idx, values, metrics = runner.run_chunk(c)
            part = {"index": idx, **{f"param:{k}": v for k, v in values.items()}, **metrics}
            if path is not None:
                write_npz(path, part)
        parts.append(part)
        done += len(part["index"])
        if on_progress is not None:
            on_progress(done)
    if not parts:
        return {}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _load_chunk(path: Path, idx: np.ndarray) -> dict | None:
    """A saved chunk, or ``None`` when the file is truncated, damaged or not this chunk's (a run
    killed while the disk filled, a copy cut short): then it is computed again."""
    import zipfile

    try:
        with np.load(path) as z:
            part = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError):
        return None
    if "index" not in part or not np.array_equal(part["index"], idx) or \
            any(np.shape(v) != idx.shape for v in part.values()):
        return None
    return part


PARAM_UNITS = {"m": "kg", "A": "m^2", "D": "m^3/rev", "Km": "rev/(s*V)", "V01": "m^3", "V02": "m^3",
               "beta_e": "Pa", "Ct": "m^3/(s*Pa)", "friction.1": "N", "friction.2": "s/m", "friction.3": "s/m",
               "friction.4": "N", "friction.5": "s/m", "friction.6": "N*s/m", "model_mismatch.b1": "1",
               "model_mismatch.b2": "1", "model_mismatch.b3": "1", "disturbance.amplitude": "N",
               "initial.y": "m", "initial.v": "m/s", "initial.dp": "Pa"}
"""The unit of each uncertain parameter (``param:KEY`` in samples.npz), as in the case file (SI)."""


def sample_units(res: dict) -> dict:
    """The unit of each samples.npz array: ``index`` a sample number, ``param:KEY`` the parameter's,
    the metrics as in metrics.json."""
    from .metrics import UNITS

    return {k: ("1" if k == "index" else PARAM_UNITS.get(k[6:], "?") if k.startswith("param:")
                else UNITS.get(k, "?")) for k in res}


def summary_units(res: dict) -> dict:
    """The units of summary.json's statistics (each a {mean, median, p95, p99, max} of finite samples)."""
    from .metrics import UNITS

    return {**{k: UNITS[k] for k in NUMERIC if k in res}, "kb_mm": "mm", "violation_probability": "1",
            "parameters": {k[6:]: PARAM_UNITS.get(k[6:], "?") for k in res if k.startswith("param:")}}


def describe_dist(d: unc.Dist) -> dict:
    if d.kind == "uniform":
        return {"dist": "uniform", "low": d.a, "high": d.b}
    if d.kind == "normal":
        return {"dist": "normal", "mean": d.a, "sd": d.b, "truncated_at_sd": unc.TRUNCATE_SD}
    if d.kind == "lognormal":
        return {"dist": "lognormal", "median": math.exp(d.a), "sd_of_ln": d.b, "truncated_at_sd": unc.TRUNCATE_SD}
    return {"dist": "fixed", "value": d.a}


NUMERIC = ("max_mm", "ise_mm2s", "itae", "peak_mm", "max_abs_u", "max_s_over_rho", "first_violation_s",
           "first_breach_s")  # times: over the samples where it happened (null if none); finite samples only


def summarize(res: dict, spec: unc.Spec, kb_mm: float, *, beta: float = 1e-3, confidence: float = 0.95,
              n_worst: int = 5) -> dict:
    """summary.json: violation probability with its exact interval, the scenario bound, metric summaries."""
    from .stats import clopper_pearson, describe, scenario_bound

    n = int(res["index"].size)
    failed = res["violated"].astype(bool) | ~res["finite"].astype(bool)
    k = int(failed.sum())
    lo, hi = clopper_pearson(k, n, confidence)
    out = {
        "samples": n, "violations": k, "violation_probability": k / n, "ci_low": lo, "ci_high": hi,
        "confidence": confidence, "scenario_bound": scenario_bound(n, beta) if k == 0 else None, "beta": beta,
        "nonfinite": int((~res["finite"].astype(bool)).sum()),
        "kb_mm": kb_mm, "seed": spec.seed, "method": spec.method,
        "uncertainty": {key: describe_dist(d) for key, d in spec.dists},
    }
    if "barrier_breached" in res:
        out["barrier_breaches"] = int(res["barrier_breached"].astype(bool).sum())
    finite = res["finite"].astype(bool)  # a diverged sample's metrics are of its held state: counted apart
    for name in NUMERIC:
        if name in res:
            out[name] = describe(res[name][finite])
    order = np.argsort(-res["peak_mm"], kind="stable")[:n_worst]
    params = [k_[6:] for k_ in res if k_.startswith("param:")]
    out["worst"] = [{"index": int(res["index"][i]), "peak_mm": float(res["peak_mm"][i]),
                     "max_mm": float(res["max_mm"][i]), "violated": bool(failed[i]),
                     "params": {p: float(res["param:" + p][i]) for p in params}} for i in order]
    return out


def influence(res: dict) -> list:
    """Uncertain parameters ranked by |Spearman rank correlation| with peak |e1|."""
    def rank(x):  # tied values share their average rank, as Spearman's rho requires
        order = np.argsort(x, kind="stable")
        _, first, counts = np.unique(x[order], return_index=True, return_counts=True)
        r = np.empty(x.size)
        r[order] = np.repeat(first + 0.5 * (counts - 1), counts)
        return r

    y = rank(res["peak_mm"])
    out = []
    for k in res:
        if k.startswith("param:"):
            x = res[k]
            rho = 0.0 if np.ptp(x) == 0 else float(np.corrcoef(rank(x), y)[0, 1])
            out.append((k[6:], rho))
    return sorted(out, key=lambda kv: -abs(kv[1]))


def montecarlo(case, uncertainty: dict, n: int, *, config=None, rig=None,
               chunk: int = 256, beta: float = 1e-3, devices=None) -> dict:
    """Monte-Carlo robustness of ``case`` over ``uncertainty`` (an ``[uncertainty]`` table as a dict):
    ``n`` plants through the chunked, sharded runner; returns the summary of ``summary.json``
    (violation probability with its Clopper–Pearson interval, the scenario bound when none
    violates, metric statistics, the worst samples) with the per-sample arrays under ``"samples"``.
    """
    if isinstance(n, bool) or not isinstance(n, int) or n <= 0:
        raise CaseError(f"montecarlo(): n = {n!r}: must be a whole number > 0")
    spec = unc.parse(uncertainty, case, require=True)
    target = Target(case, SimConfig() if config is None else config, rig)
    runner = Runner(target, spec, n, normalise_chunk(chunk), tuple(devices or jax.local_devices()))
    res = run(runner)
    summary = summarize(res, spec, float(case.kb) * 1e3, beta=beta)
    summary["controller"] = target.controller
    summary["influence_spearman_peak"] = dict(influence(res))
    summary["samples_arrays"] = res
    return summary
