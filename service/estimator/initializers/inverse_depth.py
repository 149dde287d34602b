"""Undelayed baseline: inverse-depth features, converted to Cartesian by the linearity index."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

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


class InverseDepthInitializer(Initializer):
    name = "inverse-depth"

    def __init__(self, params: InverseDepthParams | None = None):
        super().__init__()
        self.params = params or InverseDepthParams()
        self.features: dict[int, tuple[float, int]] = {}  # id -> (first_t, sightings)

    def owns(self, source_id: int) -> bool:
        return source_id in self.features

    def process(self, filt, t, pan, sigma, unmapped):
        state = filt.state
        pose_idx = list(POSE)
        rows, new = [], []
        for lid, z in unmapped:
            if lid in self.features:
                f = state.mean(("idp", lid))
                off = state.block(("idp", lid)).offset
                z_hat, Z_pose, Z_f = idp.predict(state.x[pose_idx], f, pan)
                idx = np.array([*POSE, off, off + 1, off + 2, off + 3])
                rows.append(
                    Row(lid, "inverse-depth", idx, np.concatenate([Z_pose, Z_f]), wrap(z - z_hat), sigma**2)
                )
                first_t, n = self.features[lid]
                self.features[lid] = (first_t, n + 1)
            else:
                new.append((lid, z))
        statuses = filt.fuse(rows)
        for lid, z in new:
            if len(filt.landmarks) + len(self.features) >= filt.config.max_landmarks:
                self.counters["map_full"] += 1
                continue
            f, F_pose, F_z = idp.from_sighting(state.x[pose_idx], pan, z, self.params.rho0)
            noise = sigma**2 * np.outer(F_z, F_z)
            noise[3, 3] += self.params.sigma_rho**2
            state.augment(("idp", lid), f, pose_idx, F_pose, noise)
            self.features[lid] = (t, 1)
            self.counters["started"] += 1
        self._convert_linear(filt, [r.source_id for r in rows])
        return statuses

    def _convert_linear(self, filt, ids) -> None:
        state = filt.state
        cam = state.x[[POSE[1], POSE[2]]]
        for lid in ids:
            key = ("idp", lid)
            f = state.mean(key)
            sigma_rho = math.sqrt(state.cov(key)[3, 3])
            if idp.linearity_index(f, sigma_rho, cam) >= self.params.linearity_threshold:
                continue
            p, P_f = idp.to_point(f)
            new_key = ("lm", lid)
            state.augment(new_key, p, state.block(key).indices, P_f)
            state.remove(key)
            first_t, n = self.features.pop(lid)
            filt.add_landmark(
                lid,
                InitRecord(
                    source_id=lid,
                    t=filt.t,
                    first_t=first_t,
                    sightings=n,
                    parallax=float("nan"),
                    point_from_pair=p.copy(),
                    point=state.mean(new_key).copy(),
                    cov=state.cov(new_key).copy(),
                    method=self.name,
                    trigger="linearity",
                ),
                new_key,
            )
            self.counters["initialized"] += 1

    def candidate_count(self) -> int:
        return len(self.features)

    def shift_time(self, dt: float) -> None:
        self.features = {lid: (t + dt, n) for lid, (t, n) in self.features.items()}

    def pending(self, filt) -> list[Pending]:
        out = []
        for lid, (first_t, n) in self.features.items():
            f = filt.state.mean(("idp", lid))
            point = cov = None
            if f[3] > 0:
                point, P_f = idp.to_point(f)
                cov = P_f @ filt.state.cov(("idp", lid)) @ P_f.T
            out.append(Pending(lid, n, first_t, point, cov))
        return out
