"""The control laws. Each module holds one law with the same (Gains, init, law) shape."""

from __future__ import annotations

from . import bdc, rnc, spc
from ._base import Controller

REGISTRY: dict[str, Controller] = {c.name: c for c in (spc.CONTROLLER, rnc.CONTROLLER, bdc.CONTROLLER)}
_BY_GAINS: dict[type, Controller] = {c.gains_type: c for c in REGISTRY.values()}


def get(name: str) -> Controller:
    try:
        return REGISTRY[name]
    except KeyError:
        raise ValueError(f"controller.kind = {name!r} is not known; allowed: {', '.join(REGISTRY)}") from None


def for_gains(gains) -> Controller:
    """The controller whose Gains type ``gains`` is (exact type; no duck typing)."""
    try:
        return _BY_GAINS[type(gains)]
    except KeyError:
        raise TypeError(f"{type(gains).__name__} is not the Gains of any registered controller") from None


__all__ = ["Controller", "REGISTRY", "get", "for_gains", "spc", "rnc", "bdc"]
