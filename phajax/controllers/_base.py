"""What every control law provides: a gains pytree, ``init`` and ``law``, pure functions.

A law is called inside every Runge–Kutta stage (continuous-time semantics) as::

    law(gains, coeffs, state, meas, ref, est) -> ControlOutput

with ``coeffs`` the controller's (mismatched) model coefficients at the measured position,
``ref`` the reference sample and ``est`` the DOB estimates. Gains are an argument, never closed
over, so they stay differentiable and vmappable. A law with internal states (BDC's
dynamic-surface filters) returns their time derivative in ``ControlOutput.state_dot``; ``init``
gives their initial value; ``decay(gains)`` (optional) gives, for each such state, the rate
λ of its own first-order dynamics ẋ = −λ·(x − target), which the sampled-data rig
(:mod:`phajax.rig`) uses to discretise it exactly for a held target.

To add a controller: write ``mylaw.py`` with a ``Gains`` NamedTuple (which must carry the
observer gains ``h1`` and ``h2``), ``init``, ``law`` and a ``PAPER`` preset, build a
:class:`Controller`, and add it to ``REGISTRY`` in ``phajax/controllers/__init__.py``.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Optional


class Controller(NamedTuple):
    name: str  # case-file kind, e.g. "spc"
    gains_type: type  # the Gains NamedTuple; its field names are the case-file keys
    init: Callable
    law: Callable
    preset: Callable  # () -> Gains, the paper's gains
    description: str
    decay: Optional[Callable] = None  # gains -> state-shaped decay rates [1/s] (laws with states)


def no_state_init(gains, coeffs, meas, ref, est):
    return ()
