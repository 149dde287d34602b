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

    def process(self, port, t, pan, sigma, unmapped):
        x = port.x
        pose_idx = list(POSE)
        rows, new = [], []
        for lid, z in unmapped:
            if lid in self.features:
                f = port.mean(("idp", lid))
                off = port.offset(("idp", lid))
                z_hat, Z_pose, Z_f = idp.predict(x[pose_idx], f, pan)
                idx = np.array([*POSE, off, off + 1, off + 2, off + 3])
                rows.append(
                    Row(lid, "inverse-depth", idx, np.concatenate([Z_pose, Z_f]), wrap(z - z_hat), sigma**2)
                )
                first_t, n = self.features[lid]
                self.features[lid] = (first_t, n + 1)
            else:
                new.append((lid, z))
        statuses = port.fuse(rows)
        x = port.x  # moved by the update
        for lid, z in new:
            if port.map_full(extra=len(self.features)):
                self.counters["map_full"] += 1
                continue
            f, F_pose, F_z = idp.from_sighting(x[pose_idx], pan, z, self.params.rho0)
            noise = sigma**2 * np.outer(F_z, F_z)
            noise[3, 3] += self.params.sigma_rho**2
            port.add_block(("idp", lid), f, pose_idx, F_pose, noise)
            self.features[lid] = (t, 1)
            self.counters["started"] += 1
        self._convert_linear(port, [r.source_id for r in rows])
        return statuses

    def _convert_linear(self, port, ids) -> None:
        cam = port.x[[POSE[1], POSE[2]]]
        for lid in ids:
            key = ("idp", lid)
            f = port.mean(key)
            sigma_rho = math.sqrt(port.cov(key)[3, 3])
            if idp.linearity_index(f, sigma_rho, cam) >= self.params.linearity_threshold:
                continue
            p, P_f = idp.to_point(f)
            new_key = ("lm", lid)
            port.add_block(new_key, p, port.indices(key), P_f)
            port.remove([key])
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
        out = []
        for lid, (first_t, n) in self.features.items():
            f = port.mean(("idp", lid))
            point = cov = None
            if f[3] > 0:
                point, P_f = idp.to_point(f)
                cov = P_f @ port.cov(("idp", lid)) @ P_f.T
            out.append(Pending(lid, n, first_t, point, cov))
        return out
