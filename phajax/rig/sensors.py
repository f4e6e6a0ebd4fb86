"""The rig's sensors and signal conditioning, as section 5.2 describes them.

* position: a rotary encoder, read as y quantised to ``encoder_step`` (round to nearest count);
* velocity: backward difference of the measured position, (y_k − y_{k−1})/Ts;
* pressures: two 0–100 bar sensors, reading p + offset + white noise, clipped to the range;
* second-order Butterworth low-pass filters at ``filter_hz`` on the velocity and on the load
  pressure Δp = p1 − p2 (filtering p1 and p2 with the same filter and subtracting is the same
  thing: the filter is linear).

The filter is the bilinear (Tustin) transform of the analogue Butterworth prototype with the
cut-off prewarped, the design of MATLAB's and scipy's ``butter(2, fc, fs=1/Ts)``; it runs in
transposed direct form II. The quantiser passes gradients straight through (its value is the
quantised one, its derivative that of the identity), so the rig stays useful for tuning: a
staircase has zero derivative almost everywhere, which would cut every gradient path through
the measured position.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp


class Biquad(NamedTuple):
    """Coefficients of H(z) = (b0 + b1 z⁻¹ + b2 z⁻²)/(1 + a1 z⁻¹ + a2 z⁻²)."""

    b0: jnp.ndarray
    b1: jnp.ndarray
    b2: jnp.ndarray
    a1: jnp.ndarray
    a2: jnp.ndarray


class FilterState(NamedTuple):
    s1: jnp.ndarray
    s2: jnp.ndarray


def butterworth2(fc, Ts) -> Biquad:
    """Second-order Butterworth low-pass at ``fc`` [Hz] for sampling period ``Ts`` [s] (Tustin, prewarped)."""
    K = jnp.tan(jnp.pi * fc * Ts)
    q = math.sqrt(2.0) * K
    norm = 1.0 / (1.0 + q + K * K)
    b0 = K * K * norm
    return Biquad(b0, 2.0 * b0, b0, 2.0 * (K * K - 1.0) * norm, (1.0 - q + K * K) * norm)


def filter_init(f: Biquad, x) -> FilterState:
    """The state in which a constant input ``x`` gives the output ``x`` (unit DC gain)."""
    s2 = (f.b2 - f.a2) * x
    return FilterState(s1=(f.b1 - f.a1) * x + s2, s2=s2)


def filter_step(f: Biquad, st: FilterState, x):
    """One sample of the filter: returns (output, new state)."""
    y = f.b0 * x + st.s1
    return y, FilterState(s1=f.b1 * x - f.a1 * y + st.s2, s2=f.b2 * x - f.a2 * y)


def quantise(y, step):
    """``y`` rounded to the nearest multiple of ``step`` (``step`` = 0: unchanged); straight-through gradient."""
    safe = jnp.where(step > 0, step, 1.0)
    q = jnp.where(step > 0, safe * jnp.round(y / safe), y)
    return y + jax.lax.stop_gradient(q - y)


def pressure_readings(s, p1, p2, key, k):
    """The two pressure sensors at sample ``k``: p + offset + noise, clipped to [0, range] [Pa].

    The noise of sample ``k`` is drawn from ``fold_in(key, k)``, so it depends on the seed and the
    sample index only (the same seed gives the same noise whatever the batch).
    """
    n = jax.random.normal(jax.random.fold_in(key, k), (2,), dtype=jnp.result_type(p1))
    r1 = p1 + s.pressure_offset1 + s.pressure_noise * n[0]
    r2 = p2 + s.pressure_offset2 + s.pressure_noise * n[1]
    return jnp.clip(r1, 0.0, s.pressure_range), jnp.clip(r2, 0.0, s.pressure_range)
