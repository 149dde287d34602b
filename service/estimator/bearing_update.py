"""Camera bearings as an update: mapped landmarks are fused, the rest go to the initializer.

A frame may carry ranges beside some bearings (``range_update``): fused for mapped landmarks,
and a new landmark with a range is placed at once instead of going to the initializer."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

from ..samples import BearingFrame
from . import range_update

if TYPE_CHECKING:  # pragma: no cover
    from .filter import EkfSlam
    from .updater import MeasurementStatus, Row


class BearingUpdate:
    sample_type = BearingFrame

    def __init__(self, sigma_range: float = range_update.SIGMA_RANGE):
        if not (math.isfinite(sigma_range) and sigma_range > 0.0):
            raise ValueError(f"sigma_range: must be finite and > 0, got {sigma_range}")
        self.sigma_range = float(sigma_range)

    def update(self, filt: "EkfSlam", frame: BearingFrame) -> list["MeasurementStatus"]:
        sigma = filt.config.sigma_bearing if frame.sigma is None else frame.sigma
        R = sigma * sigma
        rows: list[Row] = []
        unmapped: list[tuple[int, float]] = []
        ranges = dict(frame.ranges)
        for lid, z in frame.obs:
            key = filt.landmarks.get(lid)
            if key is None:
                unmapped.append((lid, z))
                continue
            rows.append(filt.bearing_row(lid, "landmark", z, frame.pan, R, None, key))
            if lid in ranges:
                rows.append(range_update.range_row(filt, lid, ranges[lid], key, self.sigma_range**2))
        statuses = filt.fuse(rows, iterate=True)
        if ranges:
            left = []
            for lid, z in unmapped:
                if lid in ranges and not filt.initializer.owns(lid):
                    range_update.place(filt, lid, z, ranges[lid], frame.pan, sigma, self.sigma_range)
                else:
                    left.append((lid, z))
            unmapped = left
        if unmapped:
            statuses += filt.initializer.process(filt.port, frame.t, frame.pan, sigma, unmapped)
        return statuses
