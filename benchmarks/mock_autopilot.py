"""How many PX4 mock autopilots one process sustains at full telemetry rates on one core.

For K = 1, 2, 5, 10, 20, 40, ... vehicles at 1× (real time, every default PX4 rate), run the
fleet for a few seconds with a bound-but-unread client socket per vehicle (receiving costs
this process nothing), and print the achieved message rate against the configured one, the
tick lateness, and CPU time (`time.process_time`) per vehicle-second. It stops at the first
K that falls behind: under 95 % of the configured rate, or more than 5 % of ticks late.

    .venv/bin/python -m benchmarks.mock_autopilot [--quick] [--scenario FILE] [--seconds S]

(`-m`, not the file path: run as a file, benchmarks/logging.py would shadow the standard
library's `logging` for everything this imports.)
"""

from __future__ import annotations

import argparse
import asyncio
import os
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.autopilot import MockFleet, ScaledClock
from sim.autopilot.personality import PX4
from sim.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Run:
    vehicles: int
    configured_msgs_per_s: float
    achieved_msgs_per_s: float
    late_tick_fraction: float
    mean_lateness_ms: float
    cpu_ms_per_vehicle_s: float

    @property
    def keeps_up(self) -> bool:
        return self.achieved_msgs_per_s >= 0.95 * self.configured_msgs_per_s and self.late_tick_fraction <= 0.05


def _sinks(count: int) -> list[socket.socket]:
    for base in range(30000, 60000, 997):
        socks: list[socket.socket] = []
        try:
            for i in range(count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return socks
        except OSError:
            for s in socks:
                s.close()
    raise RuntimeError(f"no block of {count} free UDP ports")


async def _measure(scenario: Scenario, count: int, seconds: float) -> Run:
    sinks = _sinks(count)
    try:
        mocks = MockFleet(scenario, num_vehicles=count, base_port=sinks[0].getsockname()[1], clock=ScaledClock(1.0))
        async with mocks:
            await asyncio.sleep(0.5)  # let the streams settle past their first due times
            tx0 = sum(v.counters["tx_frames"] for v in mocks.vehicles)
            ticks0, late0, lateness0 = mocks.tick_stats.ticks, mocks.tick_stats.late_ticks, mocks.tick_stats.lateness_sum_s
            cpu0, wall0 = time.process_time(), time.monotonic()
            await asyncio.sleep(seconds)
            cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
            tx = sum(v.counters["tx_frames"] for v in mocks.vehicles) - tx0
            ticks = max(mocks.tick_stats.ticks - ticks0, 1)
            late = mocks.tick_stats.late_ticks - late0
            lateness = mocks.tick_stats.lateness_sum_s - lateness0
    finally:
        for s in sinks:
            s.close()
    per_vehicle_hz = 1.0 + sum(PX4.default_rates_hz().values())  # + HEARTBEAT
    return Run(
        vehicles=count,
        configured_msgs_per_s=per_vehicle_hz * count,
        achieved_msgs_per_s=tx / wall,
        late_tick_fraction=late / ticks,
        mean_lateness_ms=1000.0 * lateness / ticks,
        cpu_ms_per_vehicle_s=1000.0 * cpu / (count * wall),
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="1.5 s per K and K up to 40")
    parser.add_argument("--scenario", default=str(ROOT / "scenarios" / "benchmark-10mb.toml"))
    parser.add_argument("--seconds", type=float, default=None, help="measurement time per K (default 4, quick 1.5)")
    args = parser.parse_args(argv)
    seconds = args.seconds if args.seconds is not None else (1.5 if args.quick else 4.0)
    sizes = [1, 2, 5, 10, 20, 40] if args.quick else [1, 2, 5, 10, 20, 40, 60, 80, 120, 160, 250]
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core, as the question asks
    scenario = load_scenario(args.scenario)
    print(f"PX4 mocks at 1x, {1.0 + sum(PX4.default_rates_hz().values()):.1f} msgs/s each "
          f"(position {PX4.default_rates_hz()[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT]:g} Hz), one core, {seconds:g} s per K")
    print(f"{'K':>4} {'configured/s':>13} {'achieved/s':>11} {'ratio':>6} {'late ticks':>10} {'mean late ms':>12} {'CPU ms per vehicle-s':>21}")
    sustained = 0
    for count in sizes:
        run = asyncio.run(_measure(scenario, count, seconds))
        print(
            f"{run.vehicles:>4} {run.configured_msgs_per_s:>13.0f} {run.achieved_msgs_per_s:>11.0f} "
            f"{run.achieved_msgs_per_s / run.configured_msgs_per_s:>6.2f} {100 * run.late_tick_fraction:>9.1f}% "
            f"{run.mean_lateness_ms:>12.2f} {run.cpu_ms_per_vehicle_s:>21.2f}",
            flush=True,
        )
        if not run.keeps_up:
            break
        sustained = count
    print(f"sustained: {sustained} vehicles at full rate in one process on one core"
          f"{'' if sustained != sizes[-1] else ' (the largest K tried)'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
