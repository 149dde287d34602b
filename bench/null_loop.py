"""The platform's own deadline misses: an asyncio loop that does nothing but tick.

It waits for its ticks the way the service's loop does (``asyncio.wait`` with a timeout, at
100 Hz) and counts a miss by the same rule (woken more than a period after the tick fell due),
attributed by the same MissLog (service/misses.py: the scheduler, or the host when the loop
thread did not even wait for a core), but runs no work at all. Run beside the service (bench/perf_service.py starts it for the same
window), its misses are what this computer's scheduler costs any process: the floor under the
service's own figure.

    python bench/null_loop.py --seconds 60 [--warmup 4] [--rate 100] [--realtime-priority 10]

prints one JSON line: ticks, misses by cause, the largest lateness, how long a virtual CPU
was away over the misses, and the latest misses.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import time  # noqa: E402

from service.misses import KernelClocks, MissLog, set_realtime  # noqa: E402


async def tick(seconds: float, warmup: float, rate: float) -> dict:
    loop = asyncio.get_running_loop()
    period = 1.0 / rate
    never = asyncio.Event()
    await asyncio.sleep(warmup)
    t_end = loop.time() + seconds
    next_tick = loop.time()
    ticks = misses = 0
    worst = 0.0
    log = MissLog(clocks=KernelClocks())
    waiter = asyncio.ensure_future(never.wait())
    while loop.time() < t_end:
        delay = next_tick - loop.time()
        if delay > 0:
            await asyncio.wait({waiter}, timeout=delay)
        now = loop.time()
        lateness = now - next_tick
        worst = max(worst, lateness)
        if lateness > period:
            misses += 1
            log.miss(lateness, period, worker_busy=False)
            next_tick = now
        log.step_done(time.perf_counter(), time.thread_time(), "nothing")
        ticks += 1
        next_tick += period
    waiter.cancel()
    stats = log.stats()
    return {"ticks": ticks, "deadline_misses": misses, "max_late_ms": round(1000 * worst, 3),
            "by_cause": stats["by_cause"], "vcpu_away_in_misses_ms": stats["vcpu_away_in_misses_ms"],
            "latest_late_ms": [m["late_ms"] for m in stats["latest"]], "latest": stats["latest"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--warmup", type=float, default=0.0)
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--realtime-priority", type=int, default=0)
    a = ap.parse_args(argv)
    realtime = set_realtime(a.realtime_priority)
    out = asyncio.run(tick(a.seconds, a.warmup, a.rate))
    out["realtime"] = realtime
    out["pid"] = os.getpid()
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
