"""Fleet-loop timing: tick lateness p50/p99/max and CPU per vehicle tick for 3 to 300 vehicles.

The mocks run in other processes (`agrifleet mock`, real time) so that what is measured is
the fleet manager alone: K policy loops at δt = 0.1 s on one asyncio loop, one core (torch
limited to one thread), with the MCAP flight log `agrifleet fly` writes (in a temporary
directory; `--no-log` to leave it out). CPU is this process's CPU time during the policy loop
divided by the loop's wall time. Targets (issues 5 and 14): p99 ≤ 5 ms at 3 and 30 vehicles,
≤ 20 ms at 100 and 300; CPU ≤ 0.3 ms per vehicle tick at 100. The named baseline, measured
first in the same run, is pymavlink's decode of one frame: the CPU target is also judged in
units of it (0.3 ms = 45 decodes of 6.7 µs, the issue's machine), since the same loop costs
twice as much on a machine half as fast.

MAVLink system ids are 8 bits and the mock gives vehicle i id i+1 (1..250), so one id space
cannot hold 300 vehicles: the fleet runs as shards of at most `--shard` vehicles, each its
own mock process (`agrifleet mock --first-vehicle`, ids 1..n on its own ports) and its own
`MavlinkFleet` in this process, joined into one fleet for the one mission (`JoinedFleet`).

    .venv/bin/python benchmarks/fleet_loop.py                 # 3, 30, 100 vehicles, 30 s loops
    .venv/bin/python benchmarks/fleet_loop.py --quick         # 3 and 30 vehicles, 8 s loops
    .venv/bin/python benchmarks/fleet_loop.py --vehicles 3 30 100 300 --json
    .venv/bin/python benchmarks/fleet_loop.py --vehicles 30 --profile    # CPU per stage
    .venv/bin/python benchmarks/fleet_loop.py --backend mavsdk --loop uvloop
    .venv/bin/python benchmarks/fleet_loop.py --vehicles 300 --pin          # fleet alone on one core
    .venv/bin/python benchmarks/fleet_loop.py --vehicles 300 --pin --realtime   # … that nothing else preempts
    .venv/bin/python benchmarks/fleet_loop.py --vehicles 30 --mock-streams sitl [--trim-streams]

`--mock-streams sitl` makes each mock PX4 send what PX4 SITL sends on its API port (~220
frames/s, 5× the mocks' own set); `--trim-streams` flies as `fly --trim-streams`, which stops
every stream the mission does not read; `rx/veh/s` is what the fleet then received.
"""

from __future__ import annotations

import sys
from pathlib import Path

# `python benchmarks/fleet_loop.py` puts benchmarks/ first on sys.path, where
# benchmarks/logging.py would shadow the standard library's logging (torch imports it).
if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)

import argparse
import asyncio
import contextlib
import cProfile
import dataclasses
import gc
import json
import math
import os
import pstats
import subprocess
import tempfile
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch

from fleet.cli.fly import mavlink_sink, open_fleet, event_loop_factory, free_base_port
from fleet.log.flight_log import FlightLog
from fleet.mavlink.geo import FieldFrame
from fleet.mavlink.link import udpin_urls
from fleet.mavlink.vehicle import DiscoveryError, Fleet, Vehicle
from fleet.mission.config import MissionConfig
from fleet.mission.manager import Mission
from policies.checkpoint import load_policy, policy_identity
from sim.clock import ScaledClock
from sim.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "scenarios" / "benchmark-10mb.toml"
TARGET_P99_MS = {3: 5.0, 30: 5.0, 100: 20.0, 300: 20.0}
TARGET_CPU_MS_PER_VEHICLE_TICK = {100: 0.3}
ISSUE_DECODE_US = 6.7
"""pymavlink's decode of one frame on the machine the CPU target was set on (issue 14: "parsing
a MAVLink frame with pymavlink 6.7 µs"). The target is also judged in units of that decode,
measured in the same run (`library_decode_us`): 0.3 ms = 45 decodes, on a machine of any speed."""
SHARD_VEHICLES = 100
"""Vehicles per mock process and per MAVLink id space by default (at most 250)."""
MOCK_START_S = 120.0
"""Wall seconds the mission waits for every shard's HEARTBEATs (300 mocks take a while)."""


def scenario_with(base: Scenario, count: int, steps: int) -> Scenario:
    """`count` UAVs on a grid 2·d_safe apart (the mocks place extra vehicles the same way),
    with the benchmark's data per UAV: the sensors hold count/K times theirs, so that a large
    fleet flies its whole loop instead of emptying a field made for 3 UAVs within a few steps
    (300 UAVs did it in 5: a p99 over 0.6 s of loop)."""
    spacing = max(2.0 * base.flight.safe_distance_m, 5.0)
    per_row = max(1, int(base.field_size_m // spacing))
    starts = [tuple(xy) for xy in base.uav_start_xy_m[:count]]
    starts += [((k % per_row) * spacing + spacing / 2, (k // per_row) * spacing + spacing / 2)
               for k in range(count - len(starts))]
    headings = np.concatenate([base.uav_start_heading_rad[:count], np.zeros(max(0, count - base.num_uavs))])
    volume = base.sensor_volume_bits * max(1.0, count / base.num_uavs)
    return dataclasses.replace(base, uav_start_xy_m=np.asarray(starts, dtype=np.float64),
                               uav_start_heading_rad=headings, max_steps=steps, sensor_volume_bits=volume)


@dataclasses.dataclass(frozen=True)
class Shard:
    """Vehicles first..first+count-1 of the fleet: system ids 1..count on ports base..base+count-1."""

    first: int
    count: int
    base_port: int

    def global_id(self, local_id: int) -> int:
        """Fleet-wide id of a shard's system id: the mission's default map k + 1 → k holds."""
        return self.first + local_id


def plan_shards(count: int, per_shard: int, base_port: int) -> list[Shard]:
    """`count` vehicles as shards of at most `per_shard` (each one id space, one mock process),
    on consecutive port ranges from `base_port` (vehicle k on base_port + k, as with one shard)."""
    if not 1 <= per_shard <= 250:
        raise ValueError(f"--shard must be 1..250 (MAVLink system ids per shard), got {per_shard}")
    shards = []
    for first in range(0, count, per_shard):
        n = min(per_shard, count - first)
        shards.append(Shard(first, n, base_port + first))
    return shards


def mock_command(shard: Shard, streams: str = "default") -> list[str]:
    return [sys.executable, "-m", "fleet.cli.main", "mock", str(SCENARIO), "--vehicles", str(shard.count),
            "--first-vehicle", str(shard.first), "--base-port", str(shard.base_port), "--streams", streams]


class _ShardVehicle:
    """A shard's vehicle under its fleet-wide system id; everything else is the vehicle's."""

    def __init__(self, vehicle: Vehicle, system_id: int) -> None:
        self._vehicle = vehicle
        self.system_id = system_id

    def __getattr__(self, name: str) -> Any:
        return getattr(self._vehicle, name)


class JoinedFleet:
    """Several fleets, one MAVLink id space each, as one `Fleet` with fleet-wide ids."""

    def __init__(self, parts: list[tuple[Shard, Fleet]]) -> None:
        self.parts = parts
        self._stack = contextlib.AsyncExitStack()

    async def __aenter__(self) -> JoinedFleet:
        await self._stack.__aenter__()
        try:
            for _, fleet in self.parts:
                await self._stack.enter_async_context(fleet)  # type: ignore[arg-type]
        except BaseException:
            await self._stack.aclose()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self._stack.aclose()

    def _part(self, system_id: int) -> tuple[Shard, Fleet]:
        for shard, fleet in self.parts:
            if shard.first < system_id <= shard.first + shard.count:
                return shard, fleet
        raise KeyError(system_id)

    async def discover(self, names: dict[int, str], timeout_s: float) -> dict[int, Vehicle]:
        async def one(shard: Shard, fleet: Fleet) -> dict[int, Vehicle]:
            local = {g - shard.first: name for g, name in names.items() if self._part(g)[0] is shard}
            found = await fleet.discover(local, timeout_s) if local else {}
            return {shard.global_id(s): _ShardVehicle(v, shard.global_id(s)) for s, v in found.items()}  # type: ignore[misc]

        vehicles: dict[int, Vehicle] = {}
        for part in await asyncio.gather(*(one(s, f) for s, f in self.parts)):
            vehicles.update(part)
        return vehicles

    def link_stats(self, system_id: int) -> dict[str, Any]:
        shard, fleet = self._part(system_id)
        return fleet.link_stats(system_id - shard.first)


def shard_sink(sink: Any, shard: Shard) -> Any:
    """The log's frame sink under a shard's fleet-wide ids (the sink itself for the first
    shard, whose ids are the fleet's: no extra call per frame that `fly` does not make)."""
    if sink is None or shard.first == 0:
        return sink
    return lambda system_id, direction, raw, time_s: sink(shard.global_id(system_id), direction, raw, time_s)


def own_threads() -> list[int]:
    """The thread ids of this process now (Linux /proc), for the calls that set one thread at a time."""
    return [int(task) for task in os.listdir("/proc/self/task")]


@dataclasses.dataclass(frozen=True)
class Pinning:
    """`--pin`: the mission's process alone on one core, everything it starts (mocks, the log's
    writer) on the others, so that "one process on one core" is what is measured."""

    mission: frozenset[int]
    others: frozenset[int]

    @staticmethod
    def plan(enabled: bool) -> Pinning | None:
        """The first allowed core for the mission, the rest for the others; None when not asked
        for or fewer than two cores are allowed."""
        cores = sorted(os.sched_getaffinity(0))
        if not enabled or len(cores) < 2:
            return None
        return Pinning(frozenset(cores[:1]), frozenset(cores[1:]))

    def pin_self(self) -> None:
        """This process on the mission's core: every thread it has (torch's too); later ones inherit."""
        for task in own_threads():
            with contextlib.suppress(ProcessLookupError):
                os.sched_setaffinity(task, self.mission)

    def place(self, pid: int) -> None:
        """Put one of the started processes on the other cores."""
        with contextlib.suppress(ProcessLookupError):
            os.sched_setaffinity(pid, self.others)

    def describe(self) -> str:
        return f"mission on core {','.join(map(str, sorted(self.mission)))}, mocks and log writer on " \
               f"{','.join(map(str, sorted(self.others)))}"


REALTIME_PRIORITY = 10
"""SCHED_FIFO priority of the mission's process under `--realtime`: above every normal task,
below the kernel's threaded interrupts (50). The kernel's RT throttling still leaves others 5 %."""


def take_realtime_priority() -> str | None:
    """`--realtime`: every thread of this process (and those it starts later) under SCHED_FIFO,
    so that the machine's other work (a training, a browser) cannot preempt the loop in the
    middle of a tick; what it starts (mocks, the log's writer) gets the normal policy back
    (SCHED_RESET_ON_FORK). None when done, else why not (it needs root or CAP_SYS_NICE)."""
    param = os.sched_param(REALTIME_PRIORITY)
    try:
        for task in own_threads():
            with contextlib.suppress(ProcessLookupError):
                os.sched_setscheduler(task, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, param)
    except PermissionError:
        return "SCHED_FIFO needs root or CAP_SYS_NICE"
    except (AttributeError, OSError) as exc:
        return f"SCHED_FIFO refused ({exc})"
    return None


def process_cpu_s(pid: int) -> float:
    """utime + stime of a process (Linux /proc), 0 when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


# --- per-stage CPU profile ---------------------------------------------------------------

STAGES = ("socket reads", "frame parsing", "telemetry state", "observation", "policy", "shield",
          "setpoint send", "scoring", "records", "log", "MQTT", "mission loop", "asyncio/other")
_BY_FUNCTION = {
    "_read_datagram": "socket reads", "_drain": "socket reads", "_window_ended": "socket reads",
    "_watch": "socket reads", "_read_serial": "socket reads",
    "_keep_tcp": "socket reads",
    "_receive": "frame parsing", "_scan": "frame parsing", "_accept": "frame parsing",
    "decode_frame": "frame parsing", "frame_crc_ok": "frame parsing", "_next_magic": "frame parsing",
    "_frame_size": "frame parsing", "count_rx": "frame parsing", "_route": "frame parsing",
    "send": "setpoint send", "_send_datagram": "setpoint send", "send_velocity_ned": "setpoint send",
    "send_heartbeat": "setpoint send", "_send_heartbeats": "setpoint send",
    "_peers": "shield", "_fleet_snapshot": "shield", "_record": "records", "observation": "observation",
}
_BY_FILE = (
    ("fleet/mavlink/vehicle.py", "telemetry state"), ("fleet/mavlink/geo.py", "telemetry state"),
    ("fleet/mission/shield.py", "shield"), ("fleet/mission/scoring.py", "scoring"),
    ("fleet/records/", "records"), ("fleet/log/", "log"), ("fleet/mqtt/", "MQTT"), ("aiomqtt", "MQTT"),
    ("paho", "MQTT"), ("/policies/", "policy"), ("fleet/mission/", "mission loop"),
    ("asyncio", "asyncio/other"), ("selectors", "asyncio/other"), ("uvloop", "asyncio/other"),
)
_OUR_FILES = ("fleet/mavlink/link.py", "fleet/mavlink/vehicle.py", "fleet/mission/")


def stage_of(func: tuple[str, int, str]) -> str | None:
    """The stage a function's own time belongs to; None: its callers' (libraries, builtins)."""
    filename, _, name = func
    if any(part in filename for part in _OUR_FILES) and name in _BY_FUNCTION:
        return _BY_FUNCTION[name]
    for part, stage in _BY_FILE:
        if part in filename:
            return stage
    return None


def stage_times(stats: dict[Any, Any]) -> dict[str, float]:
    """Seconds of own time per stage. A function without a stage (numpy, torch, pymavlink, a
    builtin) splits its own time over its callers as cProfile measured it per caller, and a
    caller without a stage passes its share up the same way (in proportion to cumulative time)."""
    memo: dict[Any, dict[str, float]] = {}

    def shares(func: Any, seen: frozenset[Any]) -> dict[str, float]:
        if func in memo:
            return memo[func]
        stage = stage_of(func)
        if stage is not None:
            return {stage: 1.0}
        callers = stats[func][4] if func in stats else {}
        weights = {c: edge[3] for c, edge in callers.items() if c not in seen}
        total = sum(weights.values())
        out: dict[str, float] = {}
        if total <= 0.0:
            out = {"asyncio/other": 1.0}
        else:
            for caller, w in weights.items():
                for s, f in shares(caller, seen | {func}).items():
                    out[s] = out.get(s, 0.0) + f * w / total
        memo[func] = out
        return out

    times = dict.fromkeys(STAGES, 0.0)
    for func, (_, _, tottime, _, callers) in stats.items():
        stage = stage_of(func)
        if stage is not None:
            times[stage] += tottime
            continue
        edges = {c: e[2] for c, e in callers.items()}
        if not edges or sum(edges.values()) <= 0.0:
            times["asyncio/other"] += tottime
            continue
        scale = tottime / sum(edges.values())
        for caller, t in edges.items():
            for s, f in shares(caller, frozenset({func})).items():
                times[s] += t * scale * f
    return times


def profile_table(times: dict[str, float], cpu_s: float, vehicle_ticks: int) -> list[dict[str, Any]]:
    """Rows (stage, ms CPU per vehicle tick, % of the process CPU) with what the profiler did not
    see (other threads: the log writer's) as its own row."""
    rows = [{"stage": s, "ms_per_vehicle_tick": 1000.0 * t / vehicle_ticks, "pct": 100.0 * t / cpu_s}
            for s, t in times.items()]
    unseen = cpu_s - sum(times.values())
    rows.append({"stage": "other threads", "ms_per_vehicle_tick": 1000.0 * max(unseen, 0.0) / vehicle_ticks,
                 "pct": 100.0 * max(unseen, 0.0) / cpu_s})
    return rows


def top_functions(stats: dict[Any, Any], cpu_s: float, count: int = 25) -> list[dict[str, Any]]:
    """The functions with the most own time: where inside a stage the CPU goes."""
    rows = sorted(stats.items(), key=lambda item: -item[1][2])[:count]
    return [{"function": f"{Path(filename).name}:{line} {name}", "calls": calls, "own_us_per_call": 1e6 * own / max(calls, 1),
             "pct": 100.0 * own / cpu_s} for (filename, line, name), (_, calls, own, _, _) in rows]


# --- one measurement ---------------------------------------------------------------------

async def measure(count: int, steps: int, policy_spec: str, backend: str = "mavlink", log: bool = True,
                  profile: bool = False, per_shard: int = SHARD_VEHICLES, verbose: bool = False,
                  pin: Pinning | None = None, mock_streams: str = "default", trim: bool = False) -> dict[str, Any]:
    scenario = scenario_with(load_scenario(SCENARIO), count, steps)
    policy = load_policy(policy_spec, scenario)
    shards = plan_shards(count, per_shard, free_base_port(count))
    with tempfile.TemporaryDirectory(prefix="fleet-loop-") as tmp, running_mocks(shards, Path(tmp), pin, mock_streams) as mocks:
        row = await fly(scenario, policy, shards, backend, Path(tmp) / "flight.mcap" if log else None, profile, verbose,
                        pin, trim)
        row["mock_processes"] = len(shards)
        row["mock_cpu_pct_of_core"] = 100.0 * sum(process_cpu_s(p.pid) for p in mocks) / max(row.pop("_wall_since_start"), 1e-9)
        dead = [p for p in mocks if p.poll() is not None]
        if dead:
            row["mock_errors"] = [Path(tmp, f"mock-{s.first}.err").read_text()[-400:] for s, p in zip(shards, mocks)
                                  if p.poll() is not None]
    row.update(vehicles=count, policy=getattr(policy, "name", policy_spec), backend=backend,
               pinned=None if pin is None else pin.describe(), mock_streams=mock_streams, trim_streams=trim)
    return row


class GcPauses:
    """The garbage collector's passes while started (`gc.callbacks`): per generation, how many
    and the longest, in ms. A full collection holds the event loop, every group's tick with it."""

    def __init__(self) -> None:
        self.count = [0, 0, 0]
        self.longest_s = [0.0, 0.0, 0.0]
        self._began = 0.0

    def _callback(self, phase: str, info: dict[str, int]) -> None:
        if phase == "start":
            self._began = time.perf_counter()
            return
        generation = info["generation"]
        self.count[generation] += 1
        self.longest_s[generation] = max(self.longest_s[generation], time.perf_counter() - self._began)

    def start(self) -> None:
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)

    def stop(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def summary(self) -> dict[str, dict[str, float]]:
        return {f"gen{g}": {"count": self.count[g], "longest_ms": round(1000.0 * self.longest_s[g], 2)} for g in range(3)}


@contextlib.contextmanager
def running_mocks(shards: list[Shard], tmp: Path, pin: Pinning | None = None,
                  streams: str = "default") -> Iterator[list[subprocess.Popen[bytes]]]:
    procs = []
    try:
        for shard in shards:
            with open(tmp / f"mock-{shard.first}.err", "wb") as err:
                procs.append(subprocess.Popen(mock_command(shard, streams), stdout=subprocess.DEVNULL, stderr=err, cwd=ROOT))
            if pin is not None:
                pin.place(procs[-1].pid)
        yield procs
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.wait(timeout=20)


async def fly(scenario: Scenario, policy: Any, shards: list[Shard], backend: str, log_path: Path | None,
              profile: bool, verbose: bool = False, pin: Pinning | None = None, trim: bool = False) -> dict[str, Any]:
    marks: dict[str, tuple[float, float]] = {}
    received: dict[str, int] = {}
    fleet: Any = None

    def frames_received() -> int:
        return sum(int(fleet.link_stats(k + 1)["rx_messages"]) for k in range(scenario.num_uavs))
    profiler = cProfile.Profile(time.process_time) if profile else None
    pauses = GcPauses()
    started = time.perf_counter()

    def echo(event: Any) -> None:
        if verbose:
            who = f"uav{event.vehicle} " if event.vehicle is not None else ""
            print(f"[{time.perf_counter() - started:7.1f} s] {who}{event.kind}: {event.message}", file=sys.stderr, flush=True)
        if event.kind == "mission":
            received["start"] = frames_received()
            marks["start"] = (time.perf_counter(), time.process_time())
            pauses.start()
            if profiler is not None:
                profiler.enable()
        elif event.kind in ("complete", "timeout", "energy", "stopped") and "end" not in marks:
            marks["end"] = (time.perf_counter(), time.process_time())
            pauses.stop()
            received["end"] = frames_received()
            if profiler is not None:
                profiler.disable()

    clock = ScaledClock(1.0)
    frame = FieldFrame(scenario.origin)
    config = MissionConfig(landing="land", discovery_timeout_s=MOCK_START_S, preflight_timeout_s=60.0, trim_streams=trim)
    try:
        async with contextlib.AsyncExitStack() as stack:
            log = None
            if log_path is not None:
                log = await stack.enter_async_context(
                    FlightLog(log_path, scenario, policy_identity(policy), ["benchmarks/fleet_loop.py"]))
                if pin is not None and log.writer_pid is not None:
                    pin.place(log.writer_pid)
            sink = None if log is None else mavlink_sink(log, {k + 1: k for k in range(scenario.num_uavs)})
            parts = [(s, open_fleet(backend, udpin_urls("127.0.0.1", s.base_port, s.count), frame, clock, "auto",
                                     shard_sink(sink, s))) for s in shards]
            fleet = parts[0][1] if len(parts) == 1 else JoinedFleet(parts)
            await stack.enter_async_context(fleet)
            result = await Mission(scenario, policy, fleet, clock, config, log=log, echo=echo).run()
    except DiscoveryError as exc:
        # MAVSDK at a few hundred systems, or mocks that never came up: say so in the row.
        return {"error": str(exc)[:600], "_wall_since_start": time.perf_counter() - started}
    finally:
        pauses.stop()
    if not result.ticks:
        # A loop that never ticked (e.g. the profiler's overhead at 100 vehicles stalled it
        # before the first slot) has no figures: dividing by zero ticks would print nonsense.
        return {"error": f"no vehicle tick in the policy loop (result: {result.summary.result}); "
                         "run with --verbose to see why", "_wall_since_start": time.perf_counter() - started}
    wall = marks["end"][0] - marks["start"][0]
    cpu = marks["end"][1] - marks["start"][1]
    ticks = max(len(result.ticks), 1)
    row: dict[str, Any] = {
        "loop_s": wall, "ticks": len(result.ticks), "lateness_ms": result.summary.tick_lateness_ms,
        "cpu_pct_of_core": 100.0 * cpu / wall, "cpu_pct_per_vehicle": 100.0 * cpu / wall / scenario.num_uavs,
        "cpu_ms_per_tick": 1000.0 * cpu / ticks,
        # Frames the fleet received per vehicle and second of policy loop (what it had to read or skip).
        "rx_frames_per_vehicle_s": (received["end"] - received["start"]) / wall / scenario.num_uavs,
        "completion_steps": result.summary.completion_steps,
        # Ticks where the loop, not the policy, chose the setpoint (late: 'stale', 'stalled';
        # no fresh position: 'frozen'): cheap ticks, so a loaded run shows low CPU per tick.
        "fallback_ticks": {kind: sum(1 for t in result.ticks if t.shield == kind) for kind in ("stale", "stalled", "frozen")},
        "log_bytes": log_path.stat().st_size if log_path is not None else None,
        # Python's garbage collections during the policy loop, per generation: count, longest ms.
        "gc_collections": pauses.summary(),
        "_wall_since_start": time.perf_counter() - started,
    }
    if profiler is not None:
        stats = pstats.Stats(profiler).stats  # type: ignore[attr-defined]
        row["profile"] = profile_table(stage_times(stats), cpu, ticks)
        row["profile_functions"] = top_functions(stats, cpu)
    return row


def library_decode_us(batches: int = 5, frames: int = 20_000) -> float:
    """The named baseline, measured in this run: pymavlink's own decode of one GLOBAL_POSITION_INT
    frame (the message the loop reads most), µs, the fastest of `batches` (the least disturbed)."""
    from pymavlink.dialects.v20 import ardupilotmega

    frame = ardupilotmega.MAVLink_global_position_int_message(1, 473977418, 85455938, 488000, 5000, 120, -35, 2,
                                                              9000).pack(ardupilotmega.MAVLink(None, 1, 1))
    decoder = ardupilotmega.MAVLink(None)
    best = math.inf
    for _ in range(batches):
        start = time.perf_counter()
        for _ in range(frames):
            decoder.decode(bytearray(frame))
        best = min(best, (time.perf_counter() - start) / frames * 1e6)
    return best


def judge(row: dict[str, Any], decode_us: float) -> dict[str, Any]:
    """The issue's targets for this row, and whether they were met: the CPU one in milliseconds
    and in units of the library's decode measured in this run (the machine's speed taken out)."""
    n = row["vehicles"]
    p99, cpu = TARGET_P99_MS.get(n), TARGET_CPU_MS_PER_VEHICLE_TICK.get(n)
    row["target_p99_ms"], row["target_cpu_ms_per_tick"] = p99, cpu
    row["library_decode_us"] = round(decode_us, 2)
    if "error" not in row:
        row["cpu_per_tick_in_decodes"] = round(row["cpu_ms_per_tick"] * 1000.0 / decode_us, 1)
        row["p99_met"] = None if p99 is None else row["lateness_ms"]["p99"] <= p99
        row["cpu_met"] = None if cpu is None else row["cpu_ms_per_tick"] <= cpu
        row["cpu_met_in_decodes"] = None if cpu is None else row["cpu_per_tick_in_decodes"] <= cpu * 1000.0 / ISSUE_DECODE_US
    return row


def print_table(rows: list[dict[str, Any]], steps: int) -> None:
    first = rows[0]
    print(f"fleet loop, δt = 0.1 s, mocks in other processes, policy {first['policy']}, backend {first['backend']}, "
          f"{steps} steps, log {'on' if first.get('log_bytes') is not None else 'off'}, "
          f"{'pinned: ' + first['pinned'] if first.get('pinned') else 'not pinned'}"
          f"{', SCHED_FIFO' if first.get('realtime') else ''}, mock streams {first['mock_streams']}"
          f"{', trimmed' if first['trim_streams'] else ''}")
    print(f"baseline: pymavlink decodes one GLOBAL_POSITION_INT frame in {first['library_decode_us']:.2f} µs here "
          f"({ISSUE_DECODE_US:g} µs where the targets were set)")
    print(f"{'vehicles':>8} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'CPU %core':>10} {'ms/veh-tick':>11} "
          f"{'rx/veh/s':>8} {'mocks %core':>11} {'log MB':>7}  targets")
    for r in rows:
        if "error" in r:
            print(f"{r['vehicles']:>8}  not run: {r['error']}")
            continue
        lt = r["lateness_ms"]
        fallbacks = sum(r["fallback_ticks"].values())
        verdicts = [f"{100.0 * fallbacks / max(r['ticks'], 1):.0f} % fallback ticks"] if fallbacks else []
        full = r["gc_collections"]["gen2"]
        if full["count"]:
            verdicts.append(f"{full['count']} full GC, longest {full['longest_ms']:.0f} ms")
        if r["target_p99_ms"] is not None:
            verdicts.append(f"p99 ≤ {r['target_p99_ms']:g} ms {'met' if r['p99_met'] else 'missed'}")
        if r["target_cpu_ms_per_tick"] is not None:
            in_decodes = r["target_cpu_ms_per_tick"] * 1000.0 / ISSUE_DECODE_US
            verdicts.append(f"CPU ≤ {r['target_cpu_ms_per_tick']:g} ms {'met' if r['cpu_met'] else 'missed'}, "
                            f"≤ {in_decodes:.0f} decodes {'met' if r['cpu_met_in_decodes'] else 'missed'} "
                            f"({r['cpu_per_tick_in_decodes']:.0f})")
        log_mb = f"{r['log_bytes'] / 1e6:7.1f}" if r.get("log_bytes") is not None else f"{'—':>7}"
        print(f"{r['vehicles']:>8} {lt['p50']:>8.2f} {lt['p99']:>8.2f} {lt['max']:>8.2f} {r['cpu_pct_of_core']:>10.1f} "
              f"{r['cpu_ms_per_tick']:>11.3f} {r['rx_frames_per_vehicle_s']:>8.1f} {r['mock_cpu_pct_of_core']:>11.0f} {log_mb}  {'; '.join(verdicts) or '—'}")
    for r in rows:
        if "profile" in r:
            print(f"\nCPU per stage at {r['vehicles']} vehicles (cProfile on process time, its overhead included)")
            for p in r["profile"]:
                print(f"  {p['stage']:<16} {p['ms_per_vehicle_tick']:8.3f} ms/vehicle-tick {p['pct']:6.1f} %")
            print("functions with the most own time")
            for f in r["profile_functions"]:
                print(f"  {f['pct']:5.1f} %  {f['calls']:>9} calls  {f['own_us_per_call']:7.2f} µs  {f['function']}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="3 and 30 vehicles, 8 s policy loops")
    parser.add_argument("--vehicles", type=int, nargs="+", default=None)
    parser.add_argument("--seconds", type=float, default=None, help="policy-loop length (default 30, quick 8)")
    parser.add_argument("--policy", default="planner")
    parser.add_argument("--backend", choices=["mavlink", "mavsdk"], default="mavlink")
    parser.add_argument("--loop", choices=["asyncio", "uvloop"], default="asyncio")
    parser.add_argument("--no-log", action="store_true", help="without the MCAP flight log")
    parser.add_argument("--profile", action="store_true", help="CPU per stage (cProfile, policy loop only)")
    parser.add_argument("--shard", type=int, default=SHARD_VEHICLES, help="vehicles per mock process / id space")
    parser.add_argument("--verbose", action="store_true", help="the mission's events on stderr as they happen")
    parser.add_argument("--pin", action="store_true",
                        help="this process alone on one core, the mocks and the log writer on the others (≥ 2 cores)")
    parser.add_argument("--realtime", action="store_true",
                        help="this process under SCHED_FIFO (root or CAP_SYS_NICE), so nothing else on its core preempts it")
    parser.add_argument("--mock-streams", choices=["default", "sitl"], default="default",
                        help="the mocks' PX4 stream set: theirs, or all PX4 SITL sends on its API port (~220 frames/s)")
    parser.add_argument("--trim-streams", action="store_true", help="fly as `fly --trim-streams`: stop the streams not read")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    counts = args.vehicles or ([3, 30] if args.quick else [3, 30, 100])
    steps = int(round((args.seconds or (8.0 if args.quick else 30.0)) / 0.1))
    pin = Pinning.plan(args.pin)
    if args.pin and pin is None:
        print("--pin: fewer than two cores allowed; not pinned", file=sys.stderr)
    if pin is not None:
        pin.pin_self()  # before any child: the mocks and the writer are then placed on the others
    if args.realtime and (refused := take_realtime_priority()) is not None:
        parser.error(f"--realtime: {refused}")
    decode_us = library_decode_us()  # before any mock runs: the machine as the loop finds it
    rows = []
    for n in counts:
        with asyncio.Runner(loop_factory=event_loop_factory(args.loop)) as runner:
            row = runner.run(measure(n, steps, args.policy, args.backend, not args.no_log, args.profile, args.shard,
                                     args.verbose, pin, args.mock_streams, args.trim_streams))
        row["loop"] = args.loop
        row["realtime"] = args.realtime
        rows.append(judge(row, decode_us))
        # One line per row as it ends (a 300-vehicle row takes minutes); stdout stays the result.
        print(f"{n} vehicles: " + (row["error"] if "error" in row else
              f"p99 {row['lateness_ms']['p99']:.1f} ms, {row['cpu_ms_per_tick']:.3f} ms CPU per vehicle tick"),
              file=sys.stderr, flush=True)
    if args.json:
        print(json.dumps(rows))
        return
    print_table(rows, steps)


if __name__ == "__main__":
    main()
