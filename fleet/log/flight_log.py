"""The MCAP flight log: one file per run, everything a tick saw and did, raw MAVLink included.

Layout (JSON messages with `jsonschema` schemas from `fleet.log.schemas`, zstd chunks):

=====================================  =======================  =================================
topic                                  schema                   one message per
=====================================  =======================  =================================
/map/origin                            foxglove.LocationFix     run (field point (0, 0))
/map/field                             foxglove.GeoJSON         run (field boundary, sensors and
                                                                their communication range)
/tf                                    foxglove.FrameTransform  run (world → field) and tick
                                                                (world → uavN)
/uavN/location                         foxglove.LocationFix     tick
/uavN/telemetry                        agrifleet.Telemetry      tick (measured state, mode)
/uavN/observation                      agrifleet.Observation    tick
/uavN/action                           agrifleet.Action         tick
/uavN/setpoint                         agrifleet.Setpoint       tick (as sent, shield, C_k)
/uavN/collection                       agrifleet.Collection     tick (ΔD_kn, total, energy E_k)
/uavN/timing                           agrifleet.TickTiming     tick (lateness)
/uavN/mavlink/rx, /uavN/mavlink/tx     (none; encoding mavlink) MAVLink frame received / sent
/sensors/remaining                     agrifleet.SensorSnapshot sensor snapshot
/mission/events                        agrifleet.MissionEvent   mission event
/log                                   foxglove.Log             mission event
/mission/summary                       agrifleet.MissionSummary run (at the end, link stats in it)
=====================================  =======================  =================================

Frames: Foxglove's `world` is East-North-Up at the scenario's origin; `field` is the field
frame (rotated by the origin's bearing); `uavN` is the vehicle's body frame, Forward-Left-Up.

Times: `publish_time` is the record's mission-clock time (`time_s`, the clock PlotJuggler
should plot by); `log_time` is the wall clock (Unix ns) when the record was handed to the
log, which for MAVLink is the receive or send time; Foxglove message `timestamp`s equal
log_time, so transforms line up with Foxglove's playback. Metadata: `scenario` (name, TOML
text), `policy` (the identity the caller gives: file hash, algorithm, preset …), `run`
(software version, command line, start time).

Cost to the mission loop: the record methods only put the record into a batch (a few
microseconds); every BATCH_INTERVAL_S the batch is pickled and a thread hands it to the
writer process (`fleet.log.writer`), which does the JSON encoding and MCAP chunking on
another core and has everything on disk FLUSH_INTERVAL_S later (no fsync). A SIGKILLed
mission therefore loses at most the last batch (0.1 s): its writer sees the pipe close and
finishes the file; if the writer dies too, the file is torn at most a second back, and
`agrifleet replay --salvage` repairs it. A write error (disk full) stops the log and is said
once on stderr; the mission goes on and `failed` tells the caller after `close()`.

Live view: with `foxglove=(host, port)` the writer process also serves every message it
writes on a Foxglove WebSocket server (`fleet.log.live`); the mission's process does no more
than without it. `open()` waits for the server and raises FlightLogError if it cannot start.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as dt
import json
import math
import numbers
import os
import pickle
import queue
import select
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from fleet.mavlink.geo import FieldFrame
from fleet.records.records import MissionEvent, SensorSnapshot, VehicleTick, vehicle_name
from sim.channel import max_link_horizontal_m
from sim.scenario import BITS_PER_MB, Scenario

__all__ = ["FLUSH_INTERVAL_S", "FlightLog", "FlightLogError", "field_geojson",
           "ned_to_enu_quaternion"]

FLUSH_INTERVAL_S = 0.5
"""Longest a record waits in the writer process before it is in the file."""
BATCH_INTERVAL_S = 0.1
"""Longest a record waits in the mission's process before it goes to the writer."""
BATCH_ITEMS = 1024
CHUNK_SIZE_BYTES = 256 * 1024
MAX_BACKLOG_BYTES = 64 * 1024 * 1024
"""Pickled batches the writer has not taken yet; beyond this the log gives up rather than
grow the mission's memory without bound."""
PROFILE = "agrifleet"
FOXGLOVE_START_TIMEOUT_S = 10.0
CLOSE_TIMEOUT_S = 60.0
Direction = Literal["rx", "tx"]
_DIRECTIONS = {"rx": 0, "tx": 1}
_LENGTH = struct.Struct("<I")


class FlightLogError(OSError):
    """The flight log cannot be created; the message names the file and why."""


def software_version() -> str:
    try:
        return version("agrifleet")
    except PackageNotFoundError:
        return "unknown"


def _quaternion_product(a: tuple[float, float, float, float], b: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


_NED_TO_ENU = (math.sqrt(0.5), math.sqrt(0.5), 0.0, 0.0)
"""Half a turn about (1, 1, 0)/√2: swaps x and y and negates z (NED → ENU)."""
_FLU_TO_FRD = (1.0, 0.0, 0.0, 0.0)
"""Half a turn about x: negates y and z (Forward-Left-Up → Forward-Right-Down)."""


def ned_to_enu_quaternion(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple[float, float, float, float]:
    """Attitude of a Forward-Right-Down body in a North-East-Down frame (MAVLink ATTITUDE:
    roll, pitch, yaw clockwise from north) → quaternion (x, y, z, w) of the Forward-Left-Up
    body in East-North-Up, as Foxglove and ROS expect (REP 103).

    q_ENU←FLU = q_ENU←NED ⊗ q_NED←FRD(roll, pitch, yaw; Z-Y-X) ⊗ q_FRD←FLU; for a level
    vehicle this is a rotation about Up by π/2 − yaw. Returned with w ≥ 0.
    """
    cr, sr = math.cos(roll_rad / 2.0), math.sin(roll_rad / 2.0)
    cp, sp = math.cos(pitch_rad / 2.0), math.sin(pitch_rad / 2.0)
    cy, sy = math.cos(yaw_rad / 2.0), math.sin(yaw_rad / 2.0)
    body = (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)
    q = _quaternion_product(_quaternion_product(_NED_TO_ENU, body), _FLU_TO_FRD)
    return q if q[3] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])


def _circle_lonlat(frame: FieldFrame, x_m: float, y_m: float, radius_m: float, vertices: int = 48) -> list[list[float]]:
    ring = []
    for i in range(vertices + 1):
        a = 2.0 * math.pi * i / vertices
        lat, lon = frame.field_to_geodetic(x_m + radius_m * math.cos(a), y_m + radius_m * math.sin(a))
        ring.append([lon, lat])
    return ring


def field_geojson(scenario: Scenario, frame: FieldFrame) -> dict[str, Any]:
    """The field boundary, the sensors and their communication range as GeoJSON (lon, lat)."""
    size = scenario.field_size_m
    corners = [(0.0, 0.0), (size, 0.0), (size, size), (0.0, size), (0.0, 0.0)]
    boundary = [[lon, lat] for lat, lon in (frame.field_to_geodetic(x, y) for x, y in corners)]
    features: list[dict[str, Any]] = [{
        "type": "Feature",
        "geometry": {"type": "Polygon", "coordinates": [boundary]},
        "properties": {"name": f"field {scenario.name}", "size_m": size},
    }]
    radius = max_link_horizontal_m(scenario.radio)
    for n, (x, y) in enumerate(scenario.sensor_xy_m):
        lat, lon = frame.field_to_geodetic(float(x), float(y))
        volume_mb = float(scenario.sensor_volume_bits[n]) / BITS_PER_MB
        features.append({
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": [lon, lat]},
            "properties": {"name": f"sensor {n}", "volume_mb": volume_mb, "x_m": float(x), "y_m": float(y)},
        })
        features.append({
            "type": "Feature",
            "geometry": {"type": "Polygon", "coordinates": [_circle_lonlat(frame, float(x), float(y), radius)]},
            "properties": {"name": f"sensor {n} range", "range_m": radius},
        })
    return {"type": "FeatureCollection", "features": features}




class FlightLog:
    """One run's MCAP log. Use as `async with` (a background task also hands over the batch
    while the loop idles) or as a plain `with`.

    The record methods are plain functions that append to a batch and return; call them from
    the event loop's thread. `failed` and `messages_written` are final after `close()`."""

    def __init__(
        self,
        path: str | Path,
        scenario: Scenario,
        policy_identity: dict[str, Any],
        command_line: Sequence[str],
        *,
        flush_interval_s: float = FLUSH_INTERVAL_S,
        batch_interval_s: float = BATCH_INTERVAL_S,
        chunk_size_bytes: int = CHUNK_SIZE_BYTES,
        wall_clock_ns: Callable[[], int] = time.time_ns,
        foxglove: tuple[str, int] | None = None,
    ) -> None:
        if not flush_interval_s > 0.0 or not batch_interval_s > 0.0:
            raise ValueError(f"flush and batch intervals must be > 0, got {flush_interval_s}, {batch_interval_s}")
        self.path = Path(path)
        self.scenario = scenario
        self.policy_identity = dict(policy_identity)
        self.command_line = [str(arg) for arg in command_line]
        self._flush_interval_s = float(flush_interval_s)
        self._batch_interval_s = float(batch_interval_s)
        self._chunk_size = int(chunk_size_bytes)
        self._clock = wall_clock_ns
        self._frame = FieldFrame(scenario.origin)
        self._num_uavs = scenario.num_uavs
        self._process: subprocess.Popen[bytes] | None = None
        self._pump: threading.Thread | None = None
        self._queue: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self._backlog_lock = threading.Lock()
        self._backlog_bytes = 0
        self._batch: list[tuple[Any, ...]] = []
        self._batch_since = 0.0
        self._batch_mission_s = math.inf
        self._last_mission_s = 0.0
        self._closed = False
        self._failed: OSError | None = None
        self._taking = False
        """Open, not closed, not failed: `mavlink` may skip `_ready`."""
        self._ticker: asyncio.Task[None] | None = None
        self._foxglove = foxglove
        self.foxglove_url: str | None = None
        """Where the live Foxglove server listens once open (`foxglove` given), else None."""
        self.messages_written = 0

    # --- lifecycle -------------------------------------------------------------------

    @property
    def writer_pid(self) -> int | None:
        """The writer process's id once open (a benchmark pins it off the mission's core)."""
        return None if self._process is None else self._process.pid

    @property
    def failed(self) -> OSError | None:
        """The error that stopped the log (write error, writer gone), or None."""
        return self._failed

    def open(self) -> FlightLog:
        """Create the file, start the writer process and send it the run's metadata."""
        if self._process is not None:
            return self
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "wb"):
                pass
        except OSError as exc:
            raise FlightLogError(f"cannot create flight log {self.path}: {exc.strerror or exc}") from exc
        package_root = str(Path(__file__).resolve().parent.parent)
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [package_root, os.environ.get("PYTHONPATH")]))}
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-m", "fleet.log.writer"], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                env=env, start_new_session=True)  # its own session: Ctrl-C and group kills spare it
        except OSError as exc:
            raise FlightLogError(f"cannot start the flight log writer for {self.path}: {exc}") from exc
        self._pump = threading.Thread(target=self._pump_batches, name="flight-log-pump", daemon=True)
        self._pump.start()
        self._hand_over([("open", self._writer_config())])
        if self._foxglove is not None:
            self._await_foxglove()
        self._batch_since = time.monotonic()
        self._taking = self._failed is None
        return self

    def _await_foxglove(self) -> None:
        """The writer's first status line: the live server's address, or why it did not start."""
        assert self._process is not None and self._process.stdout is not None
        ready, _, _ = select.select([self._process.stdout], [], [], FOXGLOVE_START_TIMEOUT_S)
        line = self._process.stdout.readline() if ready else b""
        try:
            reply = json.loads(line)
        except ValueError:
            reply = {"foxglove_error": f"the flight log writer did not start the Foxglove server "
                                       f"within {FOXGLOVE_START_TIMEOUT_S:.0f} s"}
        if "foxglove" in reply:
            self.foxglove_url = str(reply["foxglove"])
            return
        self._closed = True
        self._queue.put(None)
        self._process.kill()
        self._process.wait()
        with contextlib.suppress(OSError):
            self.path.unlink()
        raise FlightLogError(str(reply.get("foxglove_error")))

    def _writer_config(self) -> dict[str, Any]:
        scenario, start_ns = self.scenario, self._clock()
        origin = scenario.origin
        half = -self._frame.bearing_rad / 2.0  # field frame: ENU turned so +y is at β clockwise from north
        return {
            "path": str(self.path.resolve()),
            "flush_interval_s": self._flush_interval_s,
            "chunk_size_bytes": self._chunk_size,
            "profile": PROFILE,
            "library": f"agrifleet {software_version()}",
            "metadata": [
                ("scenario", {"name": scenario.name, "path": "" if scenario.path is None else str(scenario.path),
                              "toml": scenario.source_text}),
                ("policy", {str(k): v if isinstance(v, str) else json.dumps(v, default=str)
                            for k, v in self.policy_identity.items()}),
                ("run", {
                    "software": "agrifleet",
                    "software_version": software_version(),
                    "command_line": json.dumps(self.command_line),
                    "start_time_utc": dt.datetime.fromtimestamp(start_ns / 1e9, dt.timezone.utc).isoformat(),
                    "start_time_ns": str(start_ns),
                    "flush_interval_s": str(self._flush_interval_s),
                }),
            ],
            "vehicle_names": [vehicle_name(k) for k in range(scenario.num_uavs)],
            "start_time_ns": start_ns,
            "origin_fix": {"latitude": origin.latitude_deg, "longitude": origin.longitude_deg,
                           "altitude": origin.altitude_m},
            "origin_altitude_m": origin.altitude_m,
            "geojson": json.dumps(field_geojson(scenario, self._frame)),
            "field_rotation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)},
            "total_bits": scenario.total_bits,
            "foxglove": self._foxglove,
        }

    def _pump_batches(self) -> None:
        """Thread: write the pickled batches into the writer's stdin (blocking is fine here)."""
        assert self._process is not None and self._process.stdin is not None
        stdin = self._process.stdin
        try:
            while (data := self._queue.get()) is not None:
                stdin.write(data)
                stdin.flush()
                with self._backlog_lock:
                    self._backlog_bytes -= len(data)
        except OSError as exc:
            self._stop(OSError(f"the flight log writer went away ({exc})"))
        finally:
            with contextlib.suppress(OSError):
                stdin.close()

    def close(self) -> None:
        """Hand over the last batch, let the writer finish the file, collect its status."""
        if self._closed:
            return
        self._closed = True
        self._taking = False
        if self._process is None:
            return
        self._send_batch()
        self._queue.put(None)
        assert self._pump is not None and self._process.stdout is not None
        self._pump.join(CLOSE_TIMEOUT_S)
        try:
            self._process.wait(timeout=CLOSE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self._process.kill()
            self._process.wait()
            self._stop(OSError(f"the flight log writer did not finish {self.path} within {CLOSE_TIMEOUT_S:.0f} s"))
        out = self._process.stdout.read()
        self._process.stdout.close()
        try:
            status = json.loads(out.decode().strip().splitlines()[-1])
        except (ValueError, IndexError):
            if self._failed is None:
                self._failed = OSError(f"the flight log writer for {self.path} exited with code {self._process.returncode}")
            return
        self.messages_written = int(status.get("messages", 0))
        if not status.get("ok") and self._failed is None:
            self._failed = OSError(status.get("error") or "write failed")

    def __enter__(self) -> FlightLog:
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close()

    async def __aenter__(self) -> FlightLog:
        self.open()
        self._ticker = asyncio.get_running_loop().create_task(self._hand_over_periodically())
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if self._ticker is not None:
            self._ticker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._ticker
        await asyncio.to_thread(self.close)  # the writer may need a moment to finish the file

    async def _hand_over_periodically(self) -> None:
        while True:
            await asyncio.sleep(self._batch_interval_s)
            if self._batch and time.monotonic() - self._batch_since >= self._batch_interval_s:
                self._send_batch()

    def flush(self) -> None:
        """Hand over the batch and have the writer put everything in the file now (no fsync)."""
        if self._ready():
            self._batch.append(("flush",))
            self._send_batch()

    def _stop(self, exc: OSError) -> None:
        self._taking = False
        if self._failed is None:
            self._failed = exc
            print(f"warning: flight log {self.path} stopped: {exc}; the mission goes on without it",
                  file=sys.stderr, flush=True)

    # --- handing records over --------------------------------------------------------

    def _ready(self) -> bool:
        if self._process is None or self._closed:
            raise RuntimeError(f"flight log {self.path} is not open")
        return self._failed is None

    def _hand_over(self, batch: list[tuple[Any, ...]]) -> None:
        data = pickle.dumps(batch, protocol=pickle.HIGHEST_PROTOCOL)
        framed = _LENGTH.pack(len(data)) + data
        with self._backlog_lock:
            self._backlog_bytes += len(framed)
            backlog = self._backlog_bytes
        if backlog > MAX_BACKLOG_BYTES:
            self._stop(OSError(f"the flight log writer fell {backlog // 2**20} MiB behind"))
            return
        self._queue.put(framed)

    def _send_batch(self) -> None:
        if self._batch and self._failed is None:
            batch, self._batch = self._batch, []
            self._hand_over(batch)
        self._batch_since = time.monotonic()
        self._batch_mission_s = math.inf

    def _added(self, time_s: float) -> None:
        if time_s < self._batch_mission_s:
            self._batch_mission_s = time_s
        if (len(self._batch) >= BATCH_ITEMS or time.monotonic() - self._batch_since >= self._batch_interval_s
                or time_s - self._batch_mission_s >= self._batch_interval_s):
            self._send_batch()

    def tick(self, tick: VehicleTick) -> None:
        """One vehicle's policy tick: location, transform and our six per-tick channels."""
        if not self._ready():
            return
        k = tick.vehicle
        if not 0 <= k < self._num_uavs:
            raise ValueError(f"tick for vehicle {k}: scenario {self.scenario.name!r} has UAVs 0..{self._num_uavs - 1}")
        frame = self._frame
        north, east = frame.field_to_ne(tick.xy_m[0], tick.xy_m[1])
        lat, lon = frame.ne_to_geodetic(north, east)
        attitude = ned_to_enu_quaternion(0.0, 0.0, frame.heading_to_yaw_rad(tick.heading_rad))
        self._batch.append(("t", self._clock(), vars(tick), (lat, lon, east, north, attitude)))
        self._added(tick.time_s)

    def sensors(self, snapshot: SensorSnapshot) -> None:
        """Remaining data per sensor after a mission step."""
        if self._ready():
            self._batch.append(("s", self._clock(), vars(snapshot)))
            self._added(snapshot.time_s)

    def event(self, event: MissionEvent) -> None:
        """A mission event, on our channel and as a foxglove.Log line."""
        if self._ready():
            # JSON-ready now, so nothing unpicklable or unencodable reaches the writer.
            payload = {"time_s": event.time_s, "kind": event.kind, "message": event.message, "vehicle": event.vehicle,
                       "level": event.level, "data": json.loads(json.dumps(event.data, default=str))}
            self._batch.append(("e", self._clock(), payload))
            self._added(event.time_s)

    def mavlink(self, vehicle: int, direction: Direction, frame: bytes, time_s: float) -> None:
        """One raw MAVLink frame received from (`rx`) or sent to (`tx`) a vehicle; log_time
        is now, which the caller makes the receive or send time by calling at once."""
        # `_ready` and `_added` inline (one frame is ~ten times as frequent as a tick): the
        # flag is False whenever `_ready` would raise or refuse, and it then decides.
        if not self._taking and not self._ready():
            return
        index = _DIRECTIONS.get(direction)  # type: ignore[call-overload]
        # `type(...) is int` first: the ABC check costs more than the rest of this call.
        if index is None or not (type(vehicle) is int or isinstance(vehicle, numbers.Integral)) \
                or not 0 <= vehicle < self._num_uavs:
            raise ValueError(f"MAVLink frame for vehicle {vehicle!r} direction {direction!r}: expected a UAV index "
                             f"0..{self._num_uavs - 1} and 'rx' or 'tx'")
        batch = self._batch
        batch.append(("m", self._clock(), int(vehicle), index, bytes(frame), time_s))
        if time_s < self._batch_mission_s:
            self._batch_mission_s = time_s
        if (len(batch) >= BATCH_ITEMS or time.monotonic() - self._batch_since >= self._batch_interval_s
                or time_s - self._batch_mission_s >= self._batch_interval_s):
            self._send_batch()

    def summary(self, summary_json: dict[str, Any]) -> None:
        """The mission summary (`MissionSummary.to_json()`, link statistics in its `link`)."""
        if not isinstance(summary_json, dict):
            raise TypeError(f"summary must be a dict (MissionSummary.to_json()), got {type(summary_json).__name__}")
        if self._ready():
            self._batch.append(("summary", self._clock(), json.loads(json.dumps(summary_json, default=str))))
            self.flush()
