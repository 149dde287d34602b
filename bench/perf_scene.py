"""The benchmark scene: a filter state with N landmarks and realistic dense correlations.

Construction (documented in docs/benchmarks.md): the vehicle drives a circle of radius 6 m at
1 m/s (IMU at 200 Hz, exact inputs). For the first three quarters of ``build_s`` seconds, each
20 Hz frame appends a batch of landmarks (placed 10-40 m from the circle's centre) through the
filter's own exact ``State.augment`` from the current pose, as a range-bearing inverse
observation (range sigma 10%, bearing sigma 1 deg): each landmark is correlated with the vehicle
at its time and, through it, with every landmark before; the vehicle's covariance is grown
before each frame (``DRIFT``, an odometry drift the bearings then correct), so the
correlations are those of a map built while lost and found again. Every frame also fuses 10 bearings of
mapped landmarks (a window that walks round the map). The covariance is therefore the filter's
own, dense and consistent; the landmark means are the truth (the benchmark times arithmetic, not
accuracy). The same code feeds the service benchmark, so its bearings agree with the map.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from service.estimator.angles import wrap
from service.estimator.filter import EkfSlam, FilterConfig
from service.estimator.initializers import make_initializer
from service.estimator.vehicle import POSE
from service.samples import BearingFrame, ImuSample

IMU_HZ = 200.0
FRAME_HZ = 20.0
BEARINGS = 10
#: Storage reserved for this many landmarks in every kernel benchmark, as a user sizing the map
#: for the largest size would (the service default is 1000; one more for the initializing frame).
MAX_LANDMARKS = 1024


#: Vehicle sigmas [psi, vx, vy, x, y] added before each frame while the map is built.
DRIFT = (math.radians(0.5), 0.02, 0.02, 0.1, 0.1)


@dataclass
class Circle:
    radius: float = 6.0
    speed: float = 1.0

    @property
    def rate(self) -> float:
        return self.speed / self.radius

    def truth(self, t: float) -> np.ndarray:
        """``[psi, vx, vy, x, y]``: counter-clockwise round the origin, starting at (r, 0)."""
        phi = self.rate * t
        return np.array([phi + math.pi / 2, -self.speed * math.sin(phi), self.speed * math.cos(phi),
                         self.radius * math.cos(phi), self.radius * math.sin(phi)])

    def imu(self, t: float) -> ImuSample:
        # Body frame: no forward acceleration, the centripetal one to the left.
        return ImuSample(t, self.rate, 0.0, self.speed * self.rate)


@dataclass
class Scene:
    filt: EkfSlam
    landmarks: dict[int, np.ndarray]  # id -> true position (the map's means)
    circle: Circle = field(default_factory=Circle)
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    k: int = 0  # IMU samples so far (t = k / IMU_HZ)
    window: int = 0

    @property
    def t(self) -> float:
        return self.k / IMU_HZ

    def bearing(self, lid: int, t: float, noise: bool = True) -> float:
        xv = self.circle.truth(t)
        lm = self.landmarks[lid]
        z = math.atan2(lm[1] - xv[4], lm[0] - xv[3]) - xv[0]
        if noise:
            z += self.rng.normal(0.0, self.filt.config.sigma_bearing)
        return wrap(z)

    def next_ids(self, count: int = BEARINGS) -> list[int]:
        ids = sorted(self.filt.landmarks)
        if not ids:
            return []
        out = [ids[(self.window + j) % len(ids)] for j in range(min(count, len(ids)))]
        self.window += count
        return out

    def frame(self, t: float, ids, extra=()) -> BearingFrame:
        """A frame at ``t`` of the bearings of ``ids`` (plus ``extra`` (id, z) pairs)."""
        return BearingFrame(t, 0.0, tuple((lid, self.bearing(lid, t)) for lid in ids) + tuple(extra))

    def imu_step(self) -> ImuSample:
        self.k += 1
        s = self.circle.imu(self.t)
        self.filt.predict(s)
        return s

    def add_landmark(self, lid: int, position) -> None:
        """Append a landmark from the current pose as a range-bearing inverse observation."""
        st = self.filt.state
        psi, x, y = st.x[list(POSE)]
        p = np.asarray(position, dtype=float)
        r = math.hypot(p[0] - x, p[1] - y)
        th = math.atan2(p[1] - y, p[0] - x)
        ray = np.array([math.cos(th), math.sin(th)])
        J_z = r * np.array([-ray[1], ray[0]])  # dL/d(heading) = dL/d(bearing)
        G_x = np.column_stack([J_z, np.eye(2)])  # dL/d[psi, x, y]
        noise = (0.1 * r) ** 2 * np.outer(ray, ray) + self.filt.config.sigma_bearing**2 * np.outer(J_z, J_z)
        key = ("lm", lid)
        st.augment(key, p, list(POSE), G_x, noise)
        self.filt.landmarks[lid] = key
        self.landmarks[lid] = p

    def drive(self, seconds: float, new_landmarks=(), progress=None, drift=None) -> None:
        """Drive ``seconds``, a frame of 10 mapped bearings every 1/20 s; ``new_landmarks``
        ((id, position) pairs) are appended in equal batches over the first 3/4 of the time.
        ``drift``: vehicle sigmas added before each frame (odometry drift that the map must
        correct; it is what correlates a large map densely)."""
        pending = list(new_landmarks)
        frames = int(round(seconds * FRAME_HZ))
        per_frame = math.ceil(len(pending) / max(1, int(frames * 0.75))) if pending else 0
        ratio = int(IMU_HZ / FRAME_HZ)
        for f in range(frames):
            for _ in range(ratio):
                self.imu_step()
            if drift is not None:
                self.filt.state.inflate_vehicle(drift)
            for lid, pos in pending[:per_frame]:
                self.add_landmark(lid, pos)
            del pending[:per_frame]
            ids = self.next_ids()
            if ids:
                self.filt.update(self.frame(self.t, ids))
            if progress is not None:
                progress()
        for lid, pos in pending:
            self.add_landmark(lid, pos)


def landmark_positions(n: int, rng: np.random.Generator) -> list[tuple[int, np.ndarray]]:
    ang = rng.uniform(-math.pi, math.pi, n)
    rad = rng.uniform(10.0, 40.0, n)
    return [(i + 1, np.array([rad[i] * math.cos(ang[i]), rad[i] * math.sin(ang[i])])) for i in range(n)]


def filter_config(max_landmarks: int = MAX_LANDMARKS, **over) -> FilterConfig:
    return FilterConfig(max_landmarks=max_landmarks, **over)


def build(n: int, seed: int = 0, build_s: float = 10.0, config: FilterConfig | None = None,
          initializer: str = "constrained", progress=None, initializer_params: dict | None = None) -> Scene:
    """A scene with ``n`` landmarks, built as the module docstring says (``initializer_params``:
    overrides of the initializer's parameters)."""
    circle = Circle()
    cfg = config or filter_config()
    filt = EkfSlam(cfg, make_initializer(initializer, **(initializer_params or {})), t0=0.0)
    filt.state.x[:] = circle.truth(0.0)
    rng = np.random.default_rng(seed)
    scene = Scene(filt, {}, circle, rng)
    scene.drive(build_s, landmark_positions(n, rng), progress, drift=DRIFT)
    return scene
