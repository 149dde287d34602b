"""The paper's constrained initializer (reconstructed in docs/method.md#the-constrained-initializer).

Among the admissible pairs (the parallax and range constraint of ``DelayedInitializer``), the
one of least predicted uncertainty ``trace(Sigma)`` is selected. The landmark is initialized
once that pair's ``sqrt(trace Sigma)`` falls below ``rel_sigma_max`` times its range, or when the
candidate must be decided (lost from view, or waited ``max_wait``).
"""
from __future__ import annotations

import math

from .delayed import DelayedInitializer


class ConstrainedInitializer(DelayedInitializer):
    name = "constrained"
    trigger = "quality"

    def choose(self, pairs, forced):
        if not pairs:
            return None
        best = min(pairs, key=lambda p: p.score)
        bound = self.params.rel_sigma_max_forced if forced else self.params.rel_sigma_max
        return best if math.sqrt(best.score) <= bound * best.range else None
