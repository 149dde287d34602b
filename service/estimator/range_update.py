"""Ranges beside bearings (``BearingFrame.ranges``): a mapped landmark's range is one more row;
a new landmark seen with a range is placed at once (``ranging.from_range_bearing``).

Placing it directly rather than through the initializer: a range and a bearing fix the point
from one sighting, with a covariance that is first-order accurate (the error is along and
across one ray, both small against the range), so there is nothing for a delayed initializer to
wait for and nothing an inverse-depth feature would add. A landmark the initializer is already
working on from bearings alone stays with it.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from . import ranging
from .initializers.base import InitRecord
from .updater import Row
from .vehicle import POSE

if TYPE_CHECKING:  # pragma: no cover
    from .filter import EkfSlam

#: m, the default range noise.
SIGMA_RANGE = 0.15


def range_row(filt: "EkfSlam", source_id: int, r: float, lm_key, R: float) -> Row:
    """The linearized range of landmark ``lm_key`` from the vehicle: innovation at the latest
    estimate, Jacobian at the first estimates with FEJ (as ``EkfSlam.bearing_row``)."""
    st = filt.state
    pose = st.x[list(POSE)]
    pose_lin = filt.vehicle_linearization_point()[list(POSE)]
    lm_off = st.block(lm_key).offset
    r_hat = ranging.predict(pose, st.mean(lm_key), jacobians=False)
    lm_lin = st.first_estimate(lm_key) if filt.fej else st.mean(lm_key)
    _, Z_pose, Z_l = ranging.predict(pose_lin, lm_lin)
    idx = np.array([*POSE, lm_off, lm_off + 1])
    return Row(source_id, "range", idx, np.concatenate([Z_pose, Z_l]), r - r_hat, R)


def place(filt: "EkfSlam", lid: int, z: float, r: float, pan: float, sigma: float,
          sigma_range: float) -> None:
    """Append landmark ``lid`` from one range and bearing, with its exact cross-covariances."""
    if len(filt.landmarks) >= filt.config.max_landmarks:
        filt.counters["map_full"] += 1
        return
    pose = filt.state.x[list(POSE)]
    point, L_pose, L_z = ranging.from_range_bearing(pose, pan, z, r)
    noise = L_z @ np.diag([sigma**2, sigma_range**2]) @ L_z.T
    key = ("lm", lid)
    filt.state.augment(key, point, list(POSE), L_pose, noise)
    t = filt.t if filt.t is not None else float("nan")
    filt.add_landmark(lid, InitRecord(
        source_id=lid, t=t, first_t=t, sightings=1, parallax=float("nan"),
        point_from_pair=point.copy(), point=point.copy(), cov=filt.state.cov(key).copy(),
        method="range-bearing", trigger="range"), key)
    filt.counters["initialized_from_range"] += 1
