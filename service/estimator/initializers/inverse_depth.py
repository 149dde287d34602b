"""Undelayed baseline: inverse-depth features, converted to Cartesian by the linearity index."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .. import bearing
from .. import inverse_depth as idp
from ..angles import wrap
from ..updater import Row
from ..vehicle import POSE
from .base import InitRecord, Initializer, Pending, require_positive_fields


@dataclass(frozen=True)
class InverseDepthParams:
    #: 1/m. Initial inverse depth and its sigma: rho0 +- 2 sigma_rho = [-0.1, 0.3] covers every
    #: range from about 3.3 m to infinity (Civera's indoor 0.1 +- 0.5 rescaled to outdoor ranges).
    rho0: float = 0.1
    sigma_rho: float = 0.1
    #: Convert to a Cartesian landmark once the linearity index falls below this (Civera: 0.1).
    linearity_threshold: float = 0.1

    def __post_init__(self) -> None:
        require_positive_fields(self)


def feature_key(lid: int) -> tuple:
    return ("idp", lid)


def feature_row(port, lid: int, z: float, pan: float, sigma: float, clone=None, first: bool = False,
                second_order: bool = False) -> Row:
    """The bearing of feature ``lid`` as an update row: seen from the vehicle, or from the pose
    clone ``clone`` (a stored sighting). ``first``: the Jacobians at the filter's linearization
    points (the feature's and the pose's first estimates under FEJ), as a mapped landmark's
    row has them; otherwise at the latest estimates. ``second_order``: the bearing's variance
    grows by its second-order term (``inverse_depth.second_order_variance``) at the latest
    estimates."""
    key = feature_key(lid)
    f = port.mean(key)
    off = port.offset(key)
    if clone is None:
        pose_idx, pose = POSE, port.x[list(POSE)]
    else:
        o = port.offset(clone)
        pose_idx, pose = (o, o + 1, o + 2), port.mean(clone)
    if first:
        z_hat = idp.predict(pose, f, pan, jacobians=False)
        pose_lin = port.pose_linearization_point() if clone is None else port.linearization_point(clone)
        _, Z_pose, Z_f = idp.predict(pose_lin, port.linearization_point(key), pan)
    else:
        z_hat, Z_pose, Z_f = idp.predict(pose, f, pan)
    idx = np.array([*pose_idx, off, off + 1, off + 2, off + 3])
    H = np.concatenate([Z_pose, Z_f])
    R = sigma**2
    linear = True
    if second_order and f[3] > 0:  # at or beyond infinity the point, and its term, are undefined
        P = port.sub_cov(idx)  # psi, x, y of the camera, then the feature
        term = idp.second_order_variance(f, pose[1:], P[np.ix_(_FEATURE_THEN_CAMERA, _FEATURE_THEN_CAMERA)])
        R += float(bearing.bounded_second_order(term, float(H @ P @ H) + R))
        if port.max_landmark_spread > 0.0:
            linear = bool(bearing.linear_enough(Z_f @ P[3:, 3:] @ Z_f, port.max_landmark_spread))
    return Row(lid, "inverse-depth", idx, H, wrap(z - z_hat), R, linear)


#: Where the feature and the camera's position sit in a feature row's ``idx``, in the order
#: ``inverse_depth.second_order_variance`` takes them.
_FEATURE_THEN_CAMERA = np.array([3, 4, 5, 6, 1, 2])


def start_feature(port, lid: int, z: float, pan: float, sigma: float, params: InverseDepthParams,
                  clone=None) -> None:
    """Append feature ``lid`` from one sighting at the vehicle's current pose, or at the pose
    clone ``clone``."""
    pose_idx = list(POSE) if clone is None else list(port.indices(clone))
    f, F_pose, F_z = idp.from_sighting(port.x[pose_idx], pan, z, params.rho0)
    noise = sigma**2 * np.outer(F_z, F_z)
    noise[3, 3] += params.sigma_rho**2
    port.add_block(feature_key(lid), f, pose_idx, F_pose, noise)


def is_linear(port, lid: int, params: InverseDepthParams) -> bool:
    """Civera's test: the feature's Cartesian Gaussian is adequate from the current camera."""
    key = feature_key(lid)
    f = port.mean(key)
    sigma_rho = math.sqrt(port.cov(key)[3, 3])
    return idp.linearity_index(f, sigma_rho, port.x[[POSE[1], POSE[2]]]) < params.linearity_threshold


def convert_feature(port, lid: int) -> tuple:
    """Replace feature ``lid`` by the Cartesian landmark ``("lm", lid)`` (first order, exact
    cross-covariances); returns its key and the converted point."""
    key = feature_key(lid)
    p, P_f = idp.to_point(port.mean(key))
    new_key = ("lm", lid)
    port.add_block(new_key, p, port.indices(key), P_f)
    port.remove([key])
    return new_key, p


def feature_pending(port, lid: int, first_t: float, sightings: int, final: bool = False) -> Pending:
    f = port.mean(feature_key(lid))
    point = cov = None
    if f[3] > 0:
        point, P_f = idp.to_point(f)
        cov = P_f @ port.cov(feature_key(lid)) @ P_f.T
    return Pending(lid, sightings, first_t, point, cov, feature=True, final=final)


class InverseDepthInitializer(Initializer):
    name = "inverse-depth"

    def __init__(self, params: InverseDepthParams | None = None):
        super().__init__()
        self.params = params or InverseDepthParams()
        self.features: dict[int, tuple[float, int]] = {}  # id -> (first_t, sightings)

    def owns(self, source_id: int) -> bool:
        return source_id in self.features

    def process(self, port, t, pan, sigma, unmapped):
        rows, new = [], []
        for lid, z in unmapped:
            if lid in self.features:
                rows.append(feature_row(port, lid, z, pan, sigma))
                first_t, n = self.features[lid]
                self.features[lid] = (first_t, n + 1)
            else:
                new.append((lid, z))
        statuses = port.fuse(rows)
        for lid, z in new:  # from the pose the update moved
            if port.map_full(extra=len(self.features)):
                self.counters["map_full"] += 1
                continue
            start_feature(port, lid, z, pan, sigma, self.params)
            self.features[lid] = (t, 1)
            self.counters["started"] += 1
        self._convert_linear(port, [r.source_id for r in rows])
        return statuses

    def _convert_linear(self, port, ids) -> None:
        for lid in ids:
            if not is_linear(port, lid, self.params):
                continue
            new_key, p = convert_feature(port, lid)
            first_t, n = self.features.pop(lid)
            port.map_landmark(
                lid,
                new_key,
                InitRecord(
                    source_id=lid,
                    t=port.t,
                    first_t=first_t,
                    sightings=n,
                    parallax=float("nan"),
                    point_from_pair=p.copy(),
                    point=port.mean(new_key),
                    cov=port.cov(new_key),
                    method=self.name,
                    trigger="linearity",
                ),
            )
            self.counters["initialized"] += 1

    def candidate_count(self) -> int:
        return len(self.features)

    def shift_time(self, dt: float) -> None:
        self.features = {lid: (t + dt, n) for lid, (t, n) in self.features.items()}

    def pending(self, port) -> list[Pending]:
        return [feature_pending(port, lid, first_t, n) for lid, (first_t, n) in self.features.items()]
