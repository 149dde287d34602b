"""Camera bearings as an update: mapped landmarks are fused, the rest go to the initializer.

A frame may carry ranges beside some bearings (``range_update``): fused for mapped landmarks,
and a new landmark with a range is placed at once instead of going to the initializer."""
from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from ..samples import BearingFrame
from . import bearing, range_update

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
        bearing_rows: list[Row] = []
        for lid, z in frame.obs:
            key = filt.landmarks.get(lid)
            if key is None:
                unmapped.append((lid, z))
                continue
            row = filt.bearing_row(lid, "landmark", z, frame.pan, R, None, key)
            rows.append(row)
            bearing_rows.append(row)
            if lid in ranges:
                rows.append(range_update.range_row(filt, lid, ranges[lid], key, self.sigma_range**2))
        if filt.config.second_order_bearings and bearing_rows:
            for row, (extra, linear) in zip(bearing_rows, second_order_terms(filt, bearing_rows)):
                row.R += extra
                row.linear = linear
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


def second_order_terms(filt: "EkfSlam", rows: list["Row"]) -> list[tuple[float, bool]]:
    """The second-order variance of each bearing row from the vehicle to a mapped landmark
    (``FilterConfig.second_order_bearings``), at the latest estimate, with the covariance of
    the landmark relative to the camera; one gather of the covariance for the frame; bounded
    by ``bearing.bounded_second_order``; with it, whether the landmark's own uncertainty leaves
    the bearing ``bearing.linear_enough`` to fuse."""
    st = filt.state
    idx = np.array([row.idx for row in rows], dtype=np.intp)  # psi, x, y of the camera, then the landmark
    H = np.array([row.H for row in rows])
    P = st.sub_covs(idx)
    first_order = np.einsum("ki,kij,kj->k", H, P, H) + np.array([row.R for row in rows])
    # d = landmark - camera: Sigma_d = D P D^T with D = [0, -I, I] over (psi, camera, landmark).
    cov_d = P[:, 3:, 3:] - P[:, 3:, 1:3] - P[:, 1:3, 3:] + P[:, 1:3, 1:3]
    d = st.x[idx[:, 3:]] - st.x[idx[:, 1:3]]
    term = bearing.second_order_variances(d, cov_d)
    extra = bearing.bounded_second_order(term, first_order).tolist()
    limit = filt.config.max_landmark_spread
    if limit <= 0.0:  # off (the default): nothing more to compute on the frame's path
        return [(e, True) for e in extra]
    H_l = H[:, 3:]
    own = np.einsum("ki,kij,kj->k", H_l, P[:, 3:, 3:], H_l)
    return list(zip(extra, bearing.linear_enough(own, limit).tolist()))
