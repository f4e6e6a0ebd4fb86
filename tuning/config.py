"""The case file's ``[tuning]`` section.

``method`` picks the tuner: ``"scenario"`` (default on core cases: a constrained problem over plants
solved by SQP, :mod:`tuning.scenario`, keys in :class:`tuning.scenario.Settings`) or ``"adam"`` (the
penalised objective by Adam, :mod:`tuning.optimize`, for comparison; the default on ``[rig]`` cases,
which the scenario tuner does not run yet). The keys of ``method = "adam"``:

    [tuning]
    method = "adam"
    ise = 1.0            # objective weights (relative: each term is divided by its starting value)
    itae = 0.0
    smooth_max = 0.5
    effort = 0.0
    constraint = 10.0    # absolute weight on the margin penalty
    margin = 0.8         # keep ||e1/kb||_p and ||s/rho||_p below this
    aggregate = "mean"   # "mean" | "cvar" | "smooth_worst" over the plants
    alpha = 0.9          # CVaR level
    steps = 30           # optimiser steps (the budget)
    samples = 4          # training plants (from [uncertainty]; the nominal plant without it)
    val_samples = 8      # validation plants (seed + 1)
    lr = 0.05            # Adam learning rate (cosine decay to 10 %)
    grad = "auto"        # "auto" (fwd or rev by the measured cost table), "fwd" (forward mode), "rev" (the fused adjoint) or
                         # "secant" (central differences, step secant_h in log gain: the virtual rig)
    secant_h = 0.03
    max_halvings = 5     # candidate step halvings before a step is rejected (a rejected step ends the run)
    bounds = { k1 = [1e3, 1e7] }   # optional box bounds per gain
"""

from __future__ import annotations

from phajax.errors import CaseError, items, known_keys
from phajax.params import model_coefficients

import math
from typing import NamedTuple

from . import scenario
from .objective import TERMS, Objective
from .optimize import Settings
from .parameterisation import Parameterisation

METHODS = ("scenario", "adam")

KEYS = set(TERMS) | {"margin", "aggregate", "alpha", "steps", "samples", "val_samples", "lr", "grad", "bounds",
                     "val_every", "patience", "secant_h", "max_halvings"}


RIG_GRAD = "secant"  # on a [rig] case unless [tuning] grad says otherwise; fwd tunes to the same gains there but costs 1.55x per step (docs/tuning.md)


class Plan(NamedTuple):
    """A parsed ``[tuning]``: the method, the parameterisation and that method's settings
    (``objective`` is the Adam tuner's weighted cost; None for the scenario tuner)."""

    method: str
    param: Parameterisation
    settings: object
    objective: Objective | None


def plan(raw: dict | None, controller: str, *, steps=None, samples=None, rig: bool = False, case=None) -> Plan:
    """``[tuning]`` → :class:`Plan`. ``steps``/``samples`` override the budget (Adam steps or scenario
    rounds) and the training plants. ``case`` (:class:`phajax.case.Case`): needed where ``k2_offset``
    reads b3 from the controller's model."""
    if raw is not None and not isinstance(raw, dict):
        raise CaseError(f"tuning = {raw!r}: must be a table")
    raw = dict(raw or {})
    method = raw.pop("method", "adam" if rig else "scenario")
    if method not in METHODS:
        raise CaseError(f"tuning.method = {method!r}: must be one of {', '.join(METHODS)}")
    if method == "adam":
        param, obj, settings = parse(raw, controller, steps=steps, samples=samples, rig=rig)
        return Plan(method, param, settings, obj)
    param = _bounds(raw.pop("bounds", {}), controller)
    if rig:  # the rig's tangents explode (docs/rig.md) and its controller is sampled: cost-only, no stiffness
        raw.setdefault("solver", "cma")
        if raw["solver"] == "gn":
            raise CaseError(scenario.GN_ON_RIG)
        raw.setdefault("stiffness", 0.0)
        raw.setdefault("horizon", 0.0)  # the case's: the short horizon was measured on the simulation only
        if raw["stiffness"] != 0:
            raise CaseError(f"tuning.stiffness = {raw['stiffness']!r}: on a [rig] case it must be 0 (the rig's "
                            "controller is sampled at rig.Ts; the continuous loop's fastest mode does not bound it)")
    known_keys("tuning", raw, scenario.Settings.keys() | {"bounds", "method"})
    if steps is not None:
        raw["rounds"] = steps
    if samples is not None:
        raw["samples"] = samples
    settings = scenario.Settings(**raw)
    return Plan(method, scenario_param(controller, settings, case, param.bounds), settings, None)


def scenario_param(controller: str, settings, case=None, bounds=None) -> Parameterisation:
    """The scenario tuner's θ coordinates for ``settings`` (with ``k2_offset``, k2 as ln(k2 + b3)): what
    a run's history.json θ are in."""
    bounds = bounds or {}
    if not settings.k2_offset:
        return Parameterisation(controller, bounds)
    if "k2" in bounds:
        raise CaseError("tuning.k2_offset = true and tuning.bounds.k2 both map k2: give one of them")
    return Parameterisation(controller, bounds, offsets={"k2": k2_offset(controller, case)})


def k2_offset(controller: str, case) -> float:
    """b3 of the controller's model at the start position [1/(s·Pa)]: SPC's fast loop decays at k2 + b3."""
    if controller != "spc":
        raise CaseError(f"tuning.k2_offset = true: only for controller.kind = \"spc\" (k2 + b3 is its fast "
                        f"loop's rate), not {controller!r}")
    if case is None:
        raise CaseError("tuning.k2_offset = true: the case's model is needed to read b3")
    return float(model_coefficients(case.model, case.x0.x1).b3)


def _bounds(bounds, controller) -> Parameterisation:
    if not isinstance(bounds, dict):
        raise CaseError(f"tuning.bounds = {bounds!r}: must be a table of gain = [low, high]")
    for k, b in bounds.items():
        items(f"tuning.bounds.{k}", b, 2, "[low, high]", numbers=True)
        if not all(math.isfinite(float(x)) for x in b):
            raise CaseError(f"tuning.bounds.{k} = {b!r}: must be finite numbers [low, high] with 0 < low < high")
    return Parameterisation(controller, {k: (float(b[0]), float(b[1])) for k, b in bounds.items()})


def parse(raw: dict | None, controller: str, *, steps=None, samples=None, rig: bool = False):
    """``[tuning]`` of ``method = "adam"`` → (Parameterisation, Objective, Settings). ``rig``: the case
    runs on the virtual rig, whose default gradient is :data:`RIG_GRAD`."""
    raw = dict(raw or {})
    raw.pop("method", None)
    known_keys("tuning", raw, KEYS)
    weights = {k: raw[k] for k in TERMS if k in raw}
    if not weights:
        weights = None
    kw = {k: raw[k] for k in ("margin", "aggregate", "alpha") if k in raw}
    obj = Objective(**({"weights": {**{"ise": 1.0, "smooth_max": 0.5, "constraint": 10.0}, **weights}}
                       if weights else {}), **kw)
    sk = {k: raw[k] for k in ("steps", "samples", "val_samples", "lr", "grad", "val_every", "patience", "secant_h",
                              "max_halvings") if k in raw}
    if steps is not None:
        sk["steps"] = steps
    if samples is not None:
        sk["samples"] = samples
    if rig and "grad" not in sk:
        sk["grad"] = RIG_GRAD
    settings = Settings(**sk)
    return _bounds(raw.get("bounds", {}), controller), obj, settings
