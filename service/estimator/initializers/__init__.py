"""Landmark initializers behind one interface; ``make_initializer`` builds one by name."""
from __future__ import annotations

import dataclasses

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
    """An initializer by name, with parameter overrides (unknown names and keys raise). A delayed
    initializer with inverse-depth features (``early`` or ``unpaired``) also takes their keys."""
    try:
        if name in _DELAYED:
            feature_keys = {f.name for f in dataclasses.fields(InverseDepthParams)}
            feature = {k: params.pop(k) for k in list(params) if k in feature_keys}
            delayed = DelayedParams(**params)
            if feature and not delayed.uses_features:
                raise ValueError(f"initializer {name!r}: {', '.join(feature)} apply only with inverse-depth features "
                                 "(early or unpaired = inverse-depth)")
            return _DELAYED[name](delayed, feature_params=InverseDepthParams(**feature))
        if name == "inverse-depth":
            return InverseDepthInitializer(InverseDepthParams(**params))
    except TypeError as e:
        raise ValueError(f"initializer {name!r}: {e}") from None
    raise ValueError(f"unknown initializer {name!r}: choose one of {', '.join(NAMES)}")


__all__ = ["InitRecord", "Initializer", "Pending", "make_initializer", "NAMES"]
