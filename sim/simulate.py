"""One simulated run: the truth, the IMU stream and the camera frames, all from one seed.

``python3 -m sim.simulate [scenario ...] [--seed N]`` prints a short summary of each run.
"""
from __future__ import annotations

import argparse
import heapq
import dataclasses
from dataclasses import dataclass

import numpy as np

from service.samples import BearingFrame, ImuSample, OdometrySample

from .camera import bearing_frames, frame_times
from .imu import imu_samples
from .odometry import odometry_samples
from .scenario import Scenario, list_scenarios, load_scenario
from .trajectory import Trajectory, drive
from .world import load_world


@dataclass(frozen=True)
class SimRun:
    scenario: Scenario
    seed: int
    imu: list[ImuSample]
    frames: list[BearingFrame]
    truth_t: np.ndarray  # (K+1,) s: t = 0, then each IMU sample time
    truth_x: np.ndarray  # (K+1, 5) [psi, vx, vy, x, y] at truth_t
    truth_u: np.ndarray  # (K, 3) noiseless [wz, fx, fy] that imu[k] reports (see Trajectory)
    frame_truth: np.ndarray  # (F, 5) exact truth at each frame time
    landmarks: dict[int, np.ndarray]  # id -> (2,) true position, m
    completed: bool  # the route was finished (False: duration_max cut it short)
    odometry: list[OdometrySample] = dataclasses.field(default_factory=list)  # empty: none

    @property
    def duration(self) -> float:
        return float(self.truth_t[-1])

    def truth_at(self, t: float) -> np.ndarray:
        """Exact truth ``[psi, vx, vy, x, y]`` at any ``t`` in ``[0, duration]``."""
        return Trajectory(self.truth_t, self.truth_x, self.truth_u, self.completed).state_at(t)

    def events(self, motion: str | None = None) -> list:
        """The samples in time order: ``motion`` ("imu" or "odometry", default the scenario's)
        drives the filter; the odometry is a measurement beside the IMU, the IMU is left out
        when odometry drives. At equal times the motion sample comes first, because it reports
        the interval that ends there."""
        motion = motion or self.scenario.motion
        streams = [self.imu, self.odometry] if motion == "imu" else [self.odometry, []]
        first = ((s.t, 0, i, s) for i, s in enumerate(streams[0]))
        other = ((s.t, 1, i, s) for i, s in enumerate(streams[1]))
        cam = ((f.t, 2, j, f) for j, f in enumerate(self.frames))
        return [event for *_, event in heapq.merge(first, other, cam)]

    def summary(self) -> dict:
        seen = {i for f in self.frames for i, _ in f.obs}
        n_bearings = sum(len(f.obs) for f in self.frames)
        path_length = np.sum(np.hypot(*np.diff(self.truth_x[:, 3:5], axis=0).T))
        return {
            "scenario": self.scenario.name,
            "seed": self.seed,
            "duration_s": round(self.duration, 2),
            "completed": self.completed,
            "imu_samples": len(self.imu),
            "frames": len(self.frames),
            "landmarks_seen": f"{len(seen)}/{len(self.landmarks)}",
            "bearings_per_frame": round(n_bearings / max(len(self.frames), 1), 2),
            "path_length_m": round(float(path_length), 1),
        }


def simulate(scenario: Scenario | str, seed: int) -> SimRun:
    """Simulate a scenario (or a scenario name) deterministically from ``seed``.

    The IMU and the camera draw from separate child streams of ``SeedSequence(seed)``, so changing
    a camera parameter leaves the IMU noise as it was, and vice versa.
    """
    if isinstance(scenario, str):
        scenario = load_scenario(scenario)
    # Streams of their own (the first two as before: adding a sensor leaves the others' noise).
    imu_rng, camera_rng, odometry_rng, range_rng = (
        np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(4))
    world = load_world(scenario.world)
    route = np.tile(world.waypoints[: scenario.waypoints_limit], (scenario.laps, 1))
    truth = drive(scenario.vehicle, route, scenario.imu.rate_hz, scenario.duration_max)
    times = frame_times(scenario.camera, truth.duration)
    frame_truth = np.array([truth.state_at(t) for t in times.tolist()]).reshape(-1, 5)
    frame_truth.setflags(write=False)
    return SimRun(
        scenario=scenario,
        seed=seed,
        imu=imu_samples(scenario.imu, truth, imu_rng),
        frames=bearing_frames(scenario.camera, times, frame_truth, world.landmarks, camera_rng, range_rng),
        truth_t=truth.t,
        truth_x=truth.x,
        truth_u=truth.u,
        frame_truth=frame_truth,
        landmarks=world.landmark_dict(),
        completed=truth.completed,
        odometry=odometry_samples(scenario.odometry, truth, odometry_rng),
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenarios", nargs="*", help="names or TOML paths (default: all shipped)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    for name in args.scenarios or list_scenarios():
        summary = simulate(name, args.seed).summary()
        print("  ".join(f"{k}={v}" for k, v in summary.items()))


if __name__ == "__main__":
    main()
