"""Camera bearings as an update: mapped landmarks are fused, the rest go to the initializer.

A frame may carry ranges beside some bearings (``range_update``): fused for mapped landmarks,
and a new landmark with a range is placed at once instead of going to the initializer."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ..samples import BearingFrame
from . import bearing, range_update
from .vehicle import POSE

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
        mapped = []
        for lid, z in frame.obs:
            key = filt.landmarks.get(lid)
            if key is None:
                unmapped.append((lid, z))
            else:
                mapped.append((lid, z, key))
        extra = second_order_terms(filt, [key for _, _, key in mapped]) if filt.config.second_order_bearings else None
        for i, (lid, z, key) in enumerate(mapped):
            rows.append(filt.bearing_row(lid, "landmark", z, frame.pan, R if extra is None else R + extra[i], None, key))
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


def second_order_terms(filt: "EkfSlam", keys) -> list[float]:
    """The second-order variance of a bearing from the vehicle to each mapped landmark ``keys``
    (``FilterConfig.second_order_bearings``), at the latest estimate, with the covariance of
    the landmark relative to the camera; one gather of the covariance for the frame."""
    if not keys:
        return []
    st = filt.state
    offsets = np.array([st.block(k).offset for k in keys], dtype=np.intp)
    idx = np.empty((len(keys), 4), dtype=np.intp)
    idx[:, 0], idx[:, 1] = offsets, offsets + 1
    idx[:, 2:] = (POSE[1], POSE[2])
    S = st.sub_covs(idx)
    # d = landmark - camera: Sigma_d = D S D^T with D = [I, -I].
    cov_d = S[:, :2, :2] - S[:, :2, 2:] - S[:, 2:, :2] + S[:, 2:, 2:]
    d = st.x[idx[:, :2]] - st.x[[POSE[1], POSE[2]]]
    return bearing.second_order_variances(d, cov_d).tolist()
