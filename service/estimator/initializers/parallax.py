"""Baseline: initialize from the first pair that passes the constraint.

It applies exactly the constrained method's pair constraint (same ``alpha_min``, ``kappa`` and
range limits) and fuses the other stored bearings the same way, so the comparison with
``constrained`` isolates what the choice of the best pair, and waiting for it, adds.
"""
from __future__ import annotations

from .delayed import DelayedInitializer


class ParallaxThresholdInitializer(DelayedInitializer):
    name = "parallax-threshold"

    def choose(self, pairs, forced):
        # Pairs come oldest stored sighting first: the widest baseline that passes.
        return pairs[0] if pairs else None
