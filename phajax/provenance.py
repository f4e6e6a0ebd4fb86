"""Where an output came from: the versions that wrote it (the package's own ``__version__``, jax's, Python's),
and for a tuned result the numerical libraries and the CPU's vector instructions as well.

Its own module, imported by the command and the reproductions only, so that ``phajax/__init__``'s
imports never come back here (``tests/test_layers.py``: no import circle)."""

from __future__ import annotations

import platform


def versions() -> dict:
    """The phajax, jax and Python versions, for an output's provenance."""
    import jax

    from . import __version__

    return {"phajax_version": __version__, "jax_version": jax.__version__,
            "python_version": platform.python_version()}


def _cpuinfo(field: str) -> str:
    """The first ``field`` line of /proc/cpuinfo ("" where there is none, as off Linux)."""
    try:
        with open("/proc/cpuinfo") as f:
            return next((line.split(":", 1)[1].strip() for line in f if line.split(":", 1)[0].strip() == field), "")
    except OSError:
        return ""


def cpu_vector_isa() -> str:
    """The widest x86 vector extension the CPU reports ("avx512f", "avx2", "avx", "sse2"), or the
    machine's name elsewhere. XLA:CPU compiles its vector loops for it, so the last bits of a batched
    run, and with them a chaotic loop's trajectory, can differ between two CPUs."""
    flags = _cpuinfo("flags").split()
    for isa in ("avx512f", "avx2", "avx", "sse2"):
        if isa in flags:
            return isa
    return platform.machine()


def numerics() -> dict:
    """:func:`versions` and what else a tuned result's last bits depend on: jaxlib, numpy, scipy (the
    SQP solver), cma (phase I's sampling) and the CPU's vector instructions. The scenario tuner's path
    is sensitive to the last bit of a Jacobian (docs/scenario_tuning.md), so a result is reproduced
    bit for bit only where all of these agree."""
    from importlib import metadata

    out = dict(versions())
    for pkg in ("jaxlib", "numpy", "scipy", "cma"):
        try:
            out[f"{pkg}_version"] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[f"{pkg}_version"] = None
    out["cpu"] = _cpuinfo("model name") or platform.machine()
    out["cpu_vector_isa"] = cpu_vector_isa()
    return out
