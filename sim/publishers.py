"""The simulated vehicle on zenoh: its IMU and its pan-tilt camera as two publishers, plus truth.

Clock: a sample at simulated time ``s`` carries ``t = epoch + s``; the run starts when the
publisher starts and is paced at ``speed`` simulated seconds per wall second.
"""
from __future__ import annotations

import asyncio
import dataclasses
import logging
import time

from service import protocol
from service.protocol import Keys

from .simulate import SimRun, simulate

log = logging.getLogger("bslam.sim")

#: How often the publishers wake up (Hz) and how often truth is published (Hz, simulated time).
PUBLISH_TICK_HZ = 200.0
TRUTH_RATE_HZ = 10.0


class SimPublisher:
    def __init__(self, session, keys: Keys, run: SimRun, speed: float = 1.0, epoch: float = 0.0,
                 imu: bool = True, camera: bool = True, truth: bool = True, pan: bool = True,
                 odometry: bool = True):
        self.session, self.keys, self.run = session, keys, run
        self.speed, self.epoch = float(speed), float(epoch)
        self.with_pan = pan  # False: a camera publisher that leaves the pan to the gimbal
        self.imu_pub = session.declare_publisher(keys.imu) if imu else None
        self.cam_pub = session.declare_publisher(keys.bearings) if camera else None
        self.truth_pub = session.declare_publisher(keys.truth) if truth else None
        # Wheel odometry, when the scenario has it.
        self.odo_pub = session.declare_publisher(keys.input("odometry")) if odometry and run.odometry else None
        self._truth_map = protocol.pack(protocol.truth_map_message(run.landmarks, run.scenario.camera))
        self._queryable = session.declare_queryable(keys.truth_map, self._on_query, complete=True) if truth else None
        self._queries: list = []
        self._i_imu = self._i_cam = self._i_odo = 0
        self._next_truth = 0.0
        self.sent = {"imu": 0, "frames": 0, "truth": 0, "odometry": 0}

    def _on_query(self, query) -> None:
        self._queries.append(query)

    def step(self, sim_now: float) -> None:
        """Publish everything whose simulated time has come."""
        run, e = self.run, self.epoch
        # In time order, as a real IMU and camera would emit them: the IMU samples up to each
        # frame, then the frame. A burst (a slow tick) then never puts a frame behind newer IMU.
        while True:
            t_imu = run.imu[self._i_imu].t if self._i_imu < len(run.imu) else float("inf")
            t_cam = run.frames[self._i_cam].t if self._i_cam < len(run.frames) else float("inf")
            t_odo = run.odometry[self._i_odo].t if self._i_odo < len(run.odometry) else float("inf")
            if min(t_imu, t_cam, t_odo) > sim_now or self.finished:
                break
            if t_odo <= min(t_imu, t_cam):
                o = run.odometry[self._i_odo]
                self._i_odo += 1
                if self.odo_pub is not None:
                    self.odo_pub.put(protocol.encode_odometry([dataclasses.replace(o, t=o.t + e)]))
                    self.sent["odometry"] += 1
                continue
            if t_cam < t_imu:
                f = run.frames[self._i_cam]
                self._i_cam += 1
                if self.cam_pub is not None:
                    self.cam_pub.put(protocol.encode_bearings(dataclasses.replace(f, t=f.t + e), self.with_pan))
                    self.sent["frames"] += 1
                continue
            batch = []
            while (
                self._i_imu < len(run.imu)
                and run.imu[self._i_imu].t <= min(sim_now, t_cam, t_odo)
                and len(batch) < protocol.MAX_IMU_BATCH
            ):
                s = run.imu[self._i_imu]
                batch.append(type(s)(s.t + e, s.wz, s.fx, s.fy))
                self._i_imu += 1
            if self.imu_pub is not None:
                self.imu_pub.put(protocol.encode_imu(batch))
                self.sent["imu"] += len(batch)
        if self.truth_pub is not None:
            while self._next_truth <= min(sim_now, run.duration):
                xv = run.truth_at(self._next_truth)
                self.truth_pub.put(protocol.pack(protocol.truth_message(self._next_truth + e, xv)))
                self._next_truth += 1.0 / TRUTH_RATE_HZ
                self.sent["truth"] += 1
        while self._queries:
            q = self._queries.pop(0)
            try:
                q.reply(self.keys.truth_map, self._truth_map)
            finally:
                q.drop()

    @property
    def finished(self) -> bool:
        return (self._i_imu >= len(self.run.imu) and self._i_cam >= len(self.run.frames)
                and self._i_odo >= len(self.run.odometry))

    async def run_realtime(self, stop: asyncio.Event | None = None, linger: float = 0.0) -> None:
        start = time.monotonic()
        period = 1.0 / PUBLISH_TICK_HZ
        while not (stop and stop.is_set()):
            sim_now = (time.monotonic() - start) * self.speed
            self.step(sim_now)
            if self.finished and sim_now >= self.run.duration:
                break
            await asyncio.sleep(period)
        # Answer truth-map queries a little longer, for subscribers that score at the end.
        end = time.monotonic() + linger
        while time.monotonic() < end and not (stop and stop.is_set()):
            self.step(float("inf"))
            await asyncio.sleep(0.05)

    def close(self) -> None:
        for p in (self.imu_pub, self.cam_pub, self.odo_pub, self.truth_pub, self._queryable):
            if p is not None:
                try:
                    p.undeclare()
                except Exception:
                    pass


def make_run(scenario: str, seed: int) -> SimRun:
    return simulate(scenario, seed)
