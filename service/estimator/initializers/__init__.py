"""Landmark initializers behind one interface; ``make_initializer`` builds one by name."""
from __future__ import annotations

from .base import InitRecord, Initializer, Pending
from .constrained import ConstrainedInitializer
from .delayed import DelayedParams
from .first_pair import FirstPairInitializer
from .inverse_depth import InverseDepthInitializer, InverseDepthParams
from .parallax import ParallaxThresholdInitializer

_DELAYED = {
    "constrained": ConstrainedInitializer,
    "first-pair": FirstPairInitializer,
    "parallax-threshold": ParallaxThresholdInitializer,
}
NAMES = (*_DELAYED, "inverse-depth")


def make_initializer(name: str, **params) -> Initializer:
    """An initializer by name, with parameter overrides (unknown names and keys raise)."""
    try:
        if name in _DELAYED:
            return _DELAYED[name](DelayedParams(**params))
        if name == "inverse-depth":
            return InverseDepthInitializer(InverseDepthParams(**params))
    except TypeError as e:
        raise ValueError(f"initializer {name!r}: {e}") from None
    raise ValueError(f"unknown initializer {name!r}: choose one of {', '.join(NAMES)}")


__all__ = ["InitRecord", "Initializer", "Pending", "make_initializer", "NAMES"]
