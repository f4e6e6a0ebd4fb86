"""XLA flags that phajax can set for its own runs, merged into ``XLA_FLAGS`` before JAX starts.

**Opt-in** (``PHAJAX_XLA_DEFAULTS=1``): with the vector-width flag on, the cliff-indicator study's
forward tangent of the FTLE on its smoke case reads −1.6e34 instead of 3.8e5 (which central
differences confirm; ``tests/test_cliff_indicator.py::test_short_mode_writes_results_and_roc``),
while plain runs agree to 4e-13. Until that is understood, phajax does not set it by default
(docs/performance.md).

XLA reads ``XLA_FLAGS`` once, when the first backend initialises, so phajax merges its defaults
at import (``import phajax``, which the ``phajax`` command and the Monte-Carlo runner go through)
while no backend has started yet:

* ``--xla_cpu_prefer_vector_width=512``: XLA:CPU otherwise emits 256-bit vector loops even on a
  CPU with AVX-512; a vmapped batch of plants then uses half the lanes. Measured 3.2× the
  plant-steps per second of an 8,192-plant batch on this project's machine at low load (less
  on a loaded one), ISE changed by at most 4e-13 relative (docs/performance.md). It only
  affects the CPU backend.

Overriding: a flag already in ``XLA_FLAGS`` is kept as the user gave it (e.g.
``XLA_FLAGS=--xla_cpu_prefer_vector_width=256``); without ``PHAJAX_XLA_DEFAULTS=1`` none is added. Importing
phajax after a JAX backend has started changes nothing (XLA has read its flags by then).
"""

from __future__ import annotations

import os

DEFAULTS: tuple[str, ...] = ("--xla_cpu_prefer_vector_width=512",)


def merged(flags: str, defaults=DEFAULTS) -> str:
    """``flags`` with each default appended whose name is not in it already."""
    have = {f.split("=", 1)[0] for f in flags.split()}
    add = [d for d in defaults if d.split("=", 1)[0] not in have]
    return " ".join([flags.strip()] + add).strip() if add else flags


def configure(environ=None) -> bool:
    """Merge :data:`DEFAULTS` into ``environ["XLA_FLAGS"]`` (default ``os.environ``).

    Returns True when the flags will take effect: no JAX backend has started yet and
    ``PHAJAX_XLA_DEFAULTS`` is ``1`` (opt-in, see above).
    """
    env = os.environ if environ is None else environ
    if env.get("PHAJAX_XLA_DEFAULTS", "0") != "1":
        return False
    if environ is None and _backend_started():
        return False
    env["XLA_FLAGS"] = merged(env.get("XLA_FLAGS", ""))
    return True


def _backend_started() -> bool:
    """Whether a JAX backend has started (XLA has then read its flags); False on a JAX without the check."""
    try:
        from jax._src import xla_bridge

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):
        return False


DEVICE_FLAG = "--xla_force_host_platform_device_count"


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS reports it)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not Linux
        return max(1, os.cpu_count() or 1)


def host_devices(environ=None) -> bool:
    """One XLA host (CPU) device per usable core, for the ``phajax`` command's own runs.

    XLA:CPU runs one program on one core; a batch split between host devices is what fills the
    others (docs/performance.md: 2.1× for a 256-plant cost pass on 2 cores). ``phajax montecarlo``
    deals its chunks to every local device, and the scenario tuner splits its passes between them
    (:func:`tuning.scenario.compute_devices`); every other command runs on the first device as
    before, and no value depends on the device count. A count already in ``XLA_FLAGS`` is kept (so
    ``XLA_FLAGS=--xla_force_host_platform_device_count=1`` restores one device). Returns True when
    the flag will take effect (no JAX backend has started yet). Called by :func:`phajax.cli.main`
    when it runs as the command, not at import: a program that imports phajax (or calls
    ``cli.main(argv)``) keeps XLA's own default of one host device.
    """
    env = os.environ if environ is None else environ
    if environ is None and _backend_started():
        return False
    env["XLA_FLAGS"] = merged(env.get("XLA_FLAGS", ""), (f"{DEVICE_FLAG}={usable_cores()}",))
    return True


def compilation_cache(environ=None) -> str | None:
    """Turn on JAX's persistent compilation cache for the ``phajax`` command's own runs.

    A default tune compiles about 120 XLA programs; with the cache a later run of the same case loads
    the slow ones (over JAX's 1 s threshold) from disk, the same executables and so the same numbers:
    the default tune took 226 s instead of 301 s (measured; caching every program as well: 223 s). The folder is ``$JAX_COMPILATION_CACHE_DIR`` if the user set it (an empty value
    turns the cache off), else ``$XDG_CACHE_HOME/phajax/xla`` (``~/.cache/phajax/xla``). Returns the
    folder in use, or None. Called by :func:`phajax.cli.main` when it runs as the command."""
    env = os.environ if environ is None else environ
    if "JAX_COMPILATION_CACHE_DIR" in env:
        path = env["JAX_COMPILATION_CACHE_DIR"]
    else:
        base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        path = os.path.join(base, "phajax", "xla")
    if not path:
        return None
    if environ is None:
        import jax

        jax.config.update("jax_compilation_cache_dir", path)
    return path
