"""Kernel benchmarks: this project's filter, filterpy's EKF fed the same models, and the floors
(one copy of P, a dense rank-k numpy update of the same size), all measured in the same run.

Every figure is the median and the minimum over repeated calls, each call on the same filter
state (restored between calls, untimed), so the ratios compare like with like.
"""
from __future__ import annotations

import math
import time

import numpy as np

from service.estimator import bearing, vehicle
from service.estimator.angles import wrap
from service.estimator.vehicle import N_VEHICLE, POSE

import perf_scene as ps

#: A candidate landmark near the circle's centre: the camera's rotation gives it parallax fast.
CANDIDATE_ID = 10**6
CANDIDATE_AT = np.array([0.8, -0.5])


def stats(samples) -> dict:
    a = np.asarray(samples, dtype=float) * 1e3
    return {"median_ms": float(np.median(a)), "min_ms": float(np.min(a)), "max_ms": float(np.max(a)), "n": int(a.size)}


def timed(fn, reps: int, before=None) -> list[float]:
    out = []
    for _ in range(reps):
        if before is not None:
            before()
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


# --- the initializing frame ------------------------------------------------------------------
def prepare_initializing_frame(scene: ps.Scene, max_frames: int = 400):
    """Drive on with one new candidate in every frame until a frame initializes it; returns the
    filter snapshot just before that frame, the frame, and the same frame without the candidate
    (an ordinary frame of 10 mapped bearings on the same state)."""
    filt = scene.filt
    scene.landmarks[CANDIDATE_ID] = CANDIDATE_AT
    ratio = int(ps.IMU_HZ / ps.FRAME_HZ)
    for _ in range(max_frames):
        for _ in range(ratio):
            scene.imu_step()
        ids = scene.next_ids()
        ordinary = scene.frame(scene.t, ids)
        frame = type(ordinary)(ordinary.t, ordinary.pan, ordinary.obs + ((CANDIDATE_ID, scene.bearing(CANDIDATE_ID, scene.t)),))
        snap = filt.snapshot()
        filt.update(frame)
        if CANDIDATE_ID in filt.landmarks:
            filt.restore(snap)
            return snap, frame, ordinary
    raise RuntimeError("the candidate was never initialized")


def filter_kernels(n: int, reps: int, seed: int = 0, progress=None) -> dict:
    """This filter's kernels and the floors at the same state size, timed round-robin (one call
    of each per round) so that a load on the machine falls on all of them alike; each ratio is
    the median of the per-round ratios."""
    scene = ps.build(n, seed)
    filt = scene.filt
    snap, init_frame, frame = prepare_initializing_frame(scene)
    clones = len(filt.initializer.candidates[CANDIDATE_ID].stored)
    restore = lambda: filt.restore(snap)  # noqa: E731
    t = filt.t
    imu = [scene.circle.imu(t + (k + 1) / ps.IMU_HZ) for k in range(reps * 10)]
    it = iter(imu)
    predict = timed(lambda: filt.predict(next(it)), len(imu))
    restore()
    # predict + frame, as filterpy is timed: one IMU step then the frame at its time.
    step_imu = scene.circle.imu(t + 1.0 / ps.IMU_HZ)
    step_frame = type(frame)(step_imu.t, frame.pan, frame.obs)
    fl = Floors(filt.state.n)
    kernels = {
        "frame": (lambda: filt.update(frame), restore),
        "frame_initializing": (lambda: filt.update(init_frame), restore),
        "step": (lambda: (filt.predict(step_imu), filt.update(step_frame)), restore),
        "copy": (fl.copy, None),
        "rank10": (fl.rank_k, None),
    }
    times = {k: [] for k in kernels}
    for _ in range(reps):
        for name, (fn, before) in kernels.items():
            times[name] += timed(fn, 1, before)
    restore()
    filt.update(init_frame)
    assert CANDIDATE_ID in filt.landmarks  # the timed frame did initialize the candidate
    restore()
    per_round = {k: np.array(v) for k, v in times.items()}
    ratios = {
        "frame_over_rank10": float(np.median(per_round["frame"] / per_round["rank10"])),
        "frame_over_copy": float(np.median(per_round["frame"] / per_round["copy"])),
        "initializing_over_frame": float(np.median(per_round["frame_initializing"] / per_round["frame"])),
        # Ratios of the minima: the least disturbed call of each (the machine is shared).
        "frame_over_rank10_min": float(per_round["frame"].min() / per_round["rank10"].min()),
        "initializing_over_frame_min": float(per_round["frame_initializing"].min() / per_round["frame"].min()),
    }
    out = {"landmarks": n, "state_dim": filt.state.n, "clones_of_candidate": clones, "predict": stats(predict),
           "ratios": ratios, "scene": scene, "snap": snap, "frame_obj": frame, "init_frame_obj": init_frame}
    out.update({k: stats(v) for k, v in times.items()})
    return out


class Floors:
    """The physical floors at state size ``n``, on tight arrays: one copy of P, and a dense
    rank-k numpy update ``P -= U V^T`` (k = 10, a frame of 10 bearings)."""

    def __init__(self, n: int, k: int = 10, seed: int = 1):
        rng = np.random.default_rng(seed)
        self.A = rng.standard_normal((n, n))
        self.B = np.empty_like(self.A)
        self.U, self.V = rng.standard_normal((n, k)) * 1e-3, rng.standard_normal((n, k)) * 1e-3

    def copy(self):
        np.copyto(self.B, self.A)

    def rank_k(self):
        self.A -= self.U @ self.V.T


# --- filterpy, fed the same models as a user would write them ----------------------------------
def make_filterpy(filt):
    """filterpy's ExtendedKalmanFilter holding a copy of ``filt``'s state, with the vehicle model
    and the bearing model written as a filterpy user writes them (dense F, Q and H)."""
    from filterpy.kalman import ExtendedKalmanFilter

    n = filt.state.n

    class VehicleEKF(ExtendedKalmanFilter):
        def predict_imu(self, imu, dt):
            xv = self.x[:N_VEHICLE, 0]
            xv_next, F_x, F_u = vehicle.propagate(xv, (imu.wz, imu.fx, imu.fy), dt)
            self.F = np.eye(n)
            self.F[:N_VEHICLE, :N_VEHICLE] = F_x
            self.Q = np.zeros((n, n))
            self.Q[:N_VEHICLE, :N_VEHICLE] = F_u @ vehicle.input_noise(density, dt) @ F_u.T
            self._next = xv_next
            self.predict()

        def predict_x(self, u=0):
            self.x[:N_VEHICLE, 0] = self._next

    density = filt.motion.imu_density
    ekf = VehicleEKF(dim_x=n, dim_z=1)
    ekf.x = filt.state.x.copy().reshape(n, 1)
    ekf.P = filt.state.P.copy()
    offsets = {lid: filt.state.block(key).offset for lid, key in filt.landmarks.items()}

    def update(frame, R):
        ids = [lid for lid, _ in frame.obs]
        pan = frame.pan

        def H_of(x):
            H = np.zeros((len(ids), n))
            for i, lid in enumerate(ids):
                o = offsets[lid]
                _, Z_pose, Z_l = bearing.predict(x[list(POSE), 0], x[o:o + 2, 0], pan)
                H[i, list(POSE)] = Z_pose
                H[i, o:o + 2] = Z_l
            return H

        def hx(x):
            return np.array([[bearing.predict(x[list(POSE), 0], x[offsets[lid]:offsets[lid] + 2, 0], pan, False)]
                             for lid in ids])

        z = np.array([[zz] for _, zz in frame.obs])
        ekf.dim_z = len(ids)
        ekf.update(z, H_of, hx, R=np.eye(len(ids)) * R, residual=lambda a, b: np.vectorize(wrap)(a - b))

    ekf.update_frame = update
    return ekf


def filterpy_kernels(result: dict, reps: int) -> dict:
    """filterpy's predict + update of the same frame on the same state."""
    scene, snap, frame = result["scene"], result["snap"], result["frame_obj"]
    filt = scene.filt
    filt.restore(snap)
    R = filt.config.sigma_bearing**2
    imu = scene.circle.imu(filt.t + 1.0 / ps.IMU_HZ)
    ekfs = []

    def before():
        ekfs.append(make_filterpy(filt))

    def step():
        ekf = ekfs[-1]
        ekf.predict_imu(imu, 1.0 / ps.IMU_HZ)
        ekf.update_frame(frame, R)

    return {"step": stats(timed(step, reps, before))}


def equivalence(n_landmarks: int = 20, steps: int = 40, seed: int = 3) -> dict:
    """This filter (textbook Jacobians, first-order bearing variances, every bearing fused) and
    filterpy's EKF, fed the same IMU samples and frames from the same state: the largest
    difference of their posteriors."""
    cfg = ps.filter_config(max_landmarks=64, jacobians="standard", gate=1e9, second_order_bearings=False)
    scene = ps.build(n_landmarks, seed, build_s=2.0, config=cfg)
    filt = scene.filt
    filt.t = scene.t
    ekf = make_filterpy(filt)
    P_prior = filt.state.P.copy()
    R = filt.config.sigma_bearing**2
    dt = 1.0 / ps.IMU_HZ
    for k in range(steps):
        scene.k += 1
        imu = scene.circle.imu(scene.t)
        filt.predict(imu)
        ekf.predict_imu(imu, dt)
        if k % 2 == 1:
            frame = scene.frame(scene.t, scene.next_ids())
            res = filt.update(frame)
            assert all(s.fused for s in res.statuses)
            ekf.update_frame(frame, R)
    x, P = filt.state.x, filt.state.P
    return {"landmarks": n_landmarks, "steps": steps, "max_abs_dx": float(np.max(np.abs(x - ekf.x[:, 0]))),
            "max_abs_dP": float(np.max(np.abs(P - ekf.P))), "max_abs_P": float(np.max(np.abs(P))),
            # How far the posterior moved from the prior: the agreement is not between idle filters.
            "max_abs_P_change": float(np.max(np.abs(P - P_prior)))}
