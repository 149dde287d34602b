"""IMU from the in-process simulator, paced in real time (or ``speed`` times faster).

Clock: a simulated sample at simulated time ``s`` carries ``t = epoch + s``. A camera publisher
on zenoh (``bslam sim --no-imu``) started with the same scenario, seed and epoch shares it.
"""
from __future__ import annotations

import time

from service.protocol import encode_imu


class SimImuDriver:
    name = "imu:sim"
    capabilities: frozenset[str] = frozenset()

    def __init__(self, inbox, scenario: str, seed: int, speed: float = 1.0, epoch: float = 0.0, clock=time.monotonic):
        from sim.simulate import simulate

        self.inbox = inbox
        self.run = simulate(scenario, seed)
        self.speed = float(speed)
        self.epoch = float(epoch)
        self._clock = clock
        self._start = clock()
        self._next = 0
        self.sent = 0

    def pump(self) -> None:
        sim_now = (self._clock() - self._start) * self.speed
        imu = self.run.imu
        i = self._next
        out = []
        batch = []
        while i < len(imu) and imu[i].t <= sim_now:
            s = imu[i]
            batch.append(type(s)(s.t + self.epoch, s.wz, s.fx, s.fy))
            i += 1
            if len(batch) == 500:
                out.append(("imu", encode_imu(batch)))
                batch = []
        if batch:
            out.append(("imu", encode_imu(batch)))
        self.sent += i - self._next
        self._next = i
        for record in out:
            self.inbox.put(record)

    @property
    def finished(self) -> bool:
        return self._next >= len(self.run.imu)

    def stats(self) -> dict:
        return {"sent": self.sent, "remaining": len(self.run.imu) - self._next}

    def close(self) -> None:
        pass
