"""Baseline: triangulate from the first two sightings, whatever their parallax."""
from __future__ import annotations

from .delayed import DelayedInitializer, PairEstimate


class FirstPairInitializer(DelayedInitializer):
    name = "first-pair"
    stores_sightings = False  # only the first sighting is kept

    def admissible(self, pair: PairEstimate) -> bool:
        # Geometric validity only: the rays meet in front of the camera.
        return pair.in_front

    def choose(self, pairs, forced):
        return pairs[0] if pairs else None
