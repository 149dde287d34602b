"""Camera bearings as an update: mapped landmarks are fused, the rest go to the initializer."""
from __future__ import annotations

from typing import TYPE_CHECKING

from ..samples import BearingFrame

if TYPE_CHECKING:  # pragma: no cover
    from .filter import EkfSlam
    from .updater import MeasurementStatus, Row


class BearingUpdate:
    sample_type = BearingFrame

    def update(self, filt: "EkfSlam", frame: BearingFrame) -> list["MeasurementStatus"]:
        sigma = filt.config.sigma_bearing if frame.sigma is None else frame.sigma
        R = sigma * sigma
        rows: list[Row] = []
        unmapped: list[tuple[int, float]] = []
        for lid, z in frame.obs:
            key = filt.landmarks.get(lid)
            if key is None:
                unmapped.append((lid, z))
                continue
            rows.append(filt.bearing_row(lid, "landmark", z, frame.pan, R, None, key))
        statuses = filt.fuse(rows)
        if unmapped:
            statuses += filt.initializer.process(filt, frame.t, frame.pan, sigma, unmapped)
        return statuses
