"""benchmarks/fleet_loop.py's own logic: shards past MAVLink's 8-bit system ids, the joined
fleet over them, the attribution of profiled CPU to stages, `--pin`'s placement and `--realtime`."""

from __future__ import annotations

import asyncio
import gc
from pathlib import Path

import numpy as np
import pytest

from benchmarks.fleet_loop import GcPauses, JoinedFleet, judge, plan_shards, scenario_with, shard_sink, stage_times
from fleet.cli.fly import free_base_port
from fleet.mavlink.geo import FieldFrame
from fleet.mavlink.link import udpin_urls
from fleet.mavlink.vehicle import MavlinkFleet
from sim.autopilot import MockFleet, ScaledClock
from sim.scenario import Scenario


def test_three_hundred_vehicles_are_three_id_spaces_on_consecutive_ports() -> None:
    shards = plan_shards(300, 100, 20000)
    assert [(s.first, s.count, s.base_port) for s in shards] == [(0, 100, 20000), (100, 100, 20100),
                                                                 (200, 100, 20200)]
    assert [s.global_id(1) for s in shards] == [1, 101, 201]
    assert [(s.first, s.count) for s in plan_shards(7, 3, 1000)] == [(0, 3), (3, 3), (6, 1)]
    with pytest.raises(ValueError, match="250"):
        plan_shards(300, 300, 20000)


async def test_joined_fleet_finds_every_shards_vehicles_under_fleet_wide_ids(benchmark: Scenario) -> None:
    """Two shards of two mocks each (ids 1..2 in both) flown as one fleet of ids 1..4: the
    fourth is shard two's system 2, standing at the fleet's fourth start point."""
    clock = ScaledClock(4.0)
    shards = plan_shards(4, 2, free_base_port(4))
    frame = FieldFrame(benchmark.origin)
    logged: list[int] = []
    mocks = [MockFleet(benchmark, num_vehicles=s.count, first_vehicle=s.first, base_port=s.base_port, clock=clock)
             for s in shards]
    fleets = [(s, MavlinkFleet(udpin_urls("127.0.0.1", s.base_port, s.count), frame, clock,
                               frame_sink=shard_sink(lambda sid, d, raw, t: logged.append(sid), s))) for s in shards]
    async with mocks[0], mocks[1], JoinedFleet(fleets) as fleet:  # type: ignore[arg-type]
        vehicles = await fleet.discover({k: f"uav{k - 1}" for k in range(1, 5)}, 10.0)
        assert sorted(vehicles) == [1, 2, 3, 4] and vehicles[4].system_id == 4
        fourth = vehicles[4]
        for _ in range(100):
            if fourth.state.has_position:
                break
            await asyncio.sleep(0.05)
        start = scenario_with(benchmark, 4, 1).uav_start_xy_m[3]  # the mission's own start point for uav3
        assert fourth.state.xy_m == pytest.approx(tuple(start), abs=0.5)
        assert fleet.link_stats(4)["rx_messages"] > 0
    assert {1, 2, 3, 4} <= set(logged)


def test_library_time_goes_to_the_stage_that_called_it() -> None:
    """pymavlink's decode under our frame parser is frame parsing; a builtin under the socket
    reader is socket reads; a function nobody staged, with no caller, is asyncio/other."""
    link = ("/x/fleet/mavlink/link.py", 1, "decode_frame")
    reader = ("/x/fleet/mavlink/link.py", 2, "_read_datagram")
    decode = ("/venv/pymavlink/dialects/v20/ardupilotmega.py", 3, "decode")
    recv = ("~", 0, "<method 'recvfrom_into' of '_socket.socket' objects>")
    orphan = ("/venv/something.py", 4, "f")
    stats = {
        link: (10, 10, 0.2, 1.0, {}),
        decode: (10, 10, 0.8, 0.8, {link: (10, 10, 0.8, 0.8)}),
        reader: (5, 5, 0.1, 0.4, {}),
        recv: (5, 5, 0.3, 0.3, {reader: (5, 5, 0.3, 0.3)}),
        orphan: (1, 1, 0.05, 0.05, {}),
    }
    times = stage_times(stats)
    assert times["frame parsing"] == pytest.approx(1.0)
    assert times["socket reads"] == pytest.approx(0.4)
    assert times["asyncio/other"] == pytest.approx(0.05)
    assert sum(times.values()) == pytest.approx(1.45)


def test_pin_puts_the_mission_alone_on_one_core_and_what_it_starts_on_the_others() -> None:
    import os
    import subprocess
    import sys

    from benchmarks.fleet_loop import Pinning

    assert Pinning.plan(False) is None
    allowed = os.sched_getaffinity(0)
    pin = Pinning.plan(True)
    if len(allowed) < 2:
        assert pin is None
        return
    assert pin is not None and len(pin.mission) == 1
    assert pin.mission | pin.others == allowed and not pin.mission & pin.others
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(5)"])
    try:
        pin.place(child.pid)
        assert os.sched_getaffinity(child.pid) == pin.others
    finally:
        child.kill()
        child.wait()


def test_realtime_is_the_mission_process_alone_not_what_it_starts() -> None:
    """`--realtime` puts the loop under SCHED_FIFO (where the user may) and gives what it starts
    the normal policy back; in a child process, so that this one stays as it is."""
    import subprocess
    import sys

    code = (
        "import os, subprocess, sys\n"
        "from benchmarks.fleet_loop import take_realtime_priority\n"
        "refused = take_realtime_priority()\n"
        "child = subprocess.run([sys.executable, '-c', 'import os; print(os.sched_getscheduler(0))'],\n"
        "                       capture_output=True, text=True, check=True).stdout.strip()\n"
        "print(repr(refused), os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO,\n"
        "      child == str(os.SCHED_OTHER), sep='|')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True,
                         cwd=Path(__file__).resolve().parents[2]).stdout.strip()
    refused, fifo, child_normal = out.split("|")
    if refused == "None":
        assert fifo == "True" and child_normal == "True"
    else:
        assert "SCHED_FIFO" in refused and fifo == "False"


def test_the_cpu_target_is_judged_in_ms_and_in_decodes_of_the_baseline() -> None:
    """0.3 ms on the issue's machine is 45 decodes of 6.7 µs: a loop twice as slow on a machine
    twice as slow meets the second and misses the first."""
    row = judge({"vehicles": 100, "cpu_ms_per_tick": 0.6, "lateness_ms": {"p99": 10.0}}, decode_us=15.0)
    assert row["cpu_per_tick_in_decodes"] == 40.0 and row["library_decode_us"] == 15.0
    assert row["cpu_met"] is False and row["cpu_met_in_decodes"] is True and row["p99_met"] is True


def test_a_large_fleet_gets_the_benchmarks_data_per_uav(benchmark: Scenario) -> None:
    """300 UAVs emptied the 3-UAV field in 5 steps; the sensors hold K/3 times the data."""
    big = scenario_with(benchmark, 300, 150)
    assert big.num_uavs == 300 and big.max_steps == 150
    assert np.allclose(big.sensor_volume_bits, benchmark.sensor_volume_bits * 100.0)
    assert np.allclose(scenario_with(benchmark, 3, 150).sensor_volume_bits, benchmark.sensor_volume_bits)


def test_gc_pauses_counts_the_collections_while_started_and_only_then() -> None:
    pauses = GcPauses()
    gc.collect()  # not started: not counted
    pauses.start()
    gc.collect()
    pauses.stop()
    gc.collect()
    summary = pauses.summary()
    assert summary["gen2"]["count"] == 1 and summary["gen2"]["longest_ms"] > 0.0
    assert pauses._callback not in gc.callbacks
