"""The `fleet.mavlink.vehicle.Vehicle` interface over MAVSDK 4.x (the native `mavsdk` binding).

`--backend mavsdk` flies the same mission through MAVSDK's Action, Offboard and Telemetry
plugins instead of our own link layer: MAVSDK owns the connections, discovers the systems,
answers its own heartbeats and acknowledgements, and handles PX4's offboard hand-shake.

Telemetry: one task per subscription keeps only the newest value in `VehicleState` (the
subscriptions' queues are drained as fast as they fill, so the tick never reads a stale one).
Setpoints: one sender task per vehicle sends the newest setpoint (a newer one supersedes any
still waiting, so they never overtake each other) and counts the sends that fail. MAVSDK does
not expose per-system link counters, so `link_stats` reports the backend and those counts.
Discovery waits for the autopilot type, which MAVSDK 4.1 knows only about 0.5 s after it
reports the autopilot itself. Mode changes MAVSDK's Action plugin has no call for (ArduCopter's
GUIDED before arming) go as DO_SET_MODE through its MavlinkDirect plugin. MAVSDK owns the
sockets and this binding hands over no raw frames, so a MAVSDK flight logs no MAVLink.
Mode names are translated into the vehicle's dialect names (`fleet.mavlink.dialects`), so the
mission's failsafe checks read the same for both backends.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from typing import Any

from fleet.mavlink.dialects import PX4, ArduPilot, Autopilot
from fleet.mavlink.geo import FieldFrame
from fleet.mavlink.link import parse_link_url
from fleet.mavlink.vehicle import (
    MIN_REAL_TIMEOUT_S,
    CommandError,
    DiscoveryError,
    Fleet,
    ParamValue,
    Vehicle,
    VehicleState,
    stream_zero_velocity,
)
from sim.clock import ScaledClock

_log = logging.getLogger(__name__)

# MAVSDK's FlightMode names → PX4 dialect names (MAVSDK reports ArduPilot's GUIDED as OFFBOARD).
_PX4_MODES = {"OFFBOARD": "OFFBOARD", "HOLD": "AUTO.LOITER", "RETURN_TO_LAUNCH": "AUTO.RTL", "LAND": "AUTO.LAND",
              "TAKEOFF": "AUTO.TAKEOFF", "MISSION": "AUTO.MISSION", "READY": "AUTO.READY"}
_ARDUPILOT_MODES = {"OFFBOARD": "GUIDED", "HOLD": "LOITER", "RETURN_TO_LAUNCH": "RTL", "LAND": "LAND"}


def mavsdk_url(url: str) -> str:
    """Our connection URL in MAVSDK's spelling (tcp:// is `tcpout://` there)."""
    a = parse_link_url(url)
    if a.scheme == "tcp":
        return f"tcpout://{a.host}:{a.port}"
    if a.scheme == "serial":
        return f"serial://{a.device}:{a.baud}"
    return f"{a.scheme}://{a.host}:{a.port}"


class MavsdkFleet(Fleet):
    """The MAVSDK backend's `Fleet`: one `mavsdk.asyncio.Mavsdk` with every URL added."""

    def __init__(self, urls: list[str], frame: FieldFrame, clock: ScaledClock, autopilot_choice: str = "auto") -> None:
        self.urls = [mavsdk_url(u) for u in urls]
        self.frame = frame
        self.clock = clock
        self.autopilot_choice = autopilot_choice
        self._stack = contextlib.AsyncExitStack()
        self._mavsdk: Any = None
        self._vehicles: list[MavsdkVehicle] = []

    async def __aenter__(self) -> MavsdkFleet:
        import mavsdk.asyncio as mavsdk_async

        config = mavsdk_async.Configuration.create_with_component_type(mavsdk_async.ComponentType.GROUND_STATION)
        await self._stack.__aenter__()
        self._mavsdk = await self._stack.enter_async_context(mavsdk_async.Mavsdk(config))
        for url in self.urls:
            await self._mavsdk.add_any_connection(url)
        return self

    async def __aexit__(self, *exc: object) -> None:
        for vehicle in self._vehicles:
            await vehicle.close()
        await self._stack.aclose()

    async def discover(self, names: dict[int, str], timeout_s: float) -> dict[int, Vehicle]:
        """Wait (up to the timeout) for every system to report an autopilot and its type; raises
        DiscoveryError naming those not found, of another type, or whose type never came."""
        loop = asyncio.get_running_loop()
        real_deadline = loop.time() + max(self.clock.real_seconds(timeout_s), MIN_REAL_TIMEOUT_S)
        found: dict[int, Any] = {}
        kinds: dict[int, Any] = {}
        while True:
            for system in await self._mavsdk.get_systems():
                if await system.has_autopilot():
                    system_id = await system.get_system_id()
                    found[system_id] = system
                    kinds[system_id] = await system.autopilot_type()
            missing = set(names) - set(found)
            untyped = {s for s in set(names) & set(found) if _dialect(kinds[s]) is None}
            if not missing and not untyped or loop.time() > real_deadline:
                break
            await asyncio.sleep(0.05)
        if missing:
            listed = ", ".join(f"{names[s]} (system id {s})" for s in sorted(missing))
            raise DiscoveryError(f"MAVSDK found no autopilot {listed} within {timeout_s:g} s on {', '.join(self.urls)}"
                                 f" (found: {sorted(found) or 'none'})")
        if untyped:
            listed = ", ".join(f"{names[s]} (system id {s}): {kinds[s].name}" for s in sorted(untyped))
            raise DiscoveryError(f"MAVSDK reports no PX4 or ArduPilot autopilot type within {timeout_s:g} s "
                                 f"for {listed}; only PX4 and ArduPilot are flown")
        vehicles: dict[int, Vehicle] = {}
        for system_id, name in names.items():
            autopilot = _dialect(kinds[system_id])
            assert autopilot is not None
            if self.autopilot_choice not in ("auto", autopilot.name):
                raise DiscoveryError(f"{name}: --autopilot {self.autopilot_choice} but MAVSDK reports {autopilot.name}")
            vehicle = MavsdkVehicle(name, system_id, MavsdkPlugins.of(found[system_id]), autopilot, self.frame,
                                    self.clock)
            await vehicle.start()
            self._vehicles.append(vehicle)
            vehicles[system_id] = vehicle
        return vehicles

    def link_stats(self, system_id: int) -> dict[str, Any]:
        vehicle = next((v for v in self._vehicles if v.system_id == system_id), None)
        return {"backend": "mavsdk", **(vehicle.sender_stats() if vehicle is not None else {})}


def _dialect(kind: Any) -> Autopilot | None:
    """Our dialect for MAVSDK's autopilot type; None while it is GENERIC / UNKNOWN (not yet known)."""
    from mavsdk.autopilot import Autopilot as MavsdkAutopilot

    if kind == MavsdkAutopilot.PX4:
        return PX4()
    if kind == MavsdkAutopilot.ARDUPILOT:
        return ArduPilot()
    return None


@dataclass(frozen=True)
class MavsdkPlugins:
    """The MAVSDK plugins one vehicle uses."""

    telemetry: Any
    action: Any
    offboard: Any
    param: Any
    direct: Any

    @classmethod
    def of(cls, system: Any) -> MavsdkPlugins:
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync
        from mavsdk.asyncio.plugins.offboard import OffboardAsync
        from mavsdk.asyncio.plugins.param import ParamAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        return cls(TelemetryAsync(system), ActionAsync(system), OffboardAsync(system), ParamAsync(system),
                   MavlinkDirectAsync(system))


class MavsdkVehicle(Vehicle):
    """`Vehicle` over MAVSDK's Action, Offboard, Telemetry, Param and MavlinkDirect plugins."""

    def __init__(self, name: str, system_id: int, plugins: MavsdkPlugins, autopilot: Autopilot, frame: FieldFrame,
                 clock: ScaledClock) -> None:
        self.name = name
        self.system_id = system_id
        self.autopilot = autopilot
        self.frame = frame
        self.clock = clock
        self.state = VehicleState(system_id)
        self._telemetry = plugins.telemetry
        self._action = plugins.action
        self._offboard = plugins.offboard
        self._param = plugins.param
        self._direct = plugins.direct
        self._tasks: list[asyncio.Task[None]] = []
        self._health: Any = None
        self._yaw_rad = 0.0
        self._setpoint: Any = None
        self._setpoint_waiting = asyncio.Event()
        self._setpoint_held = asyncio.Event()
        """Set once MAVSDK holds a setpoint (Offboard.start() refuses without one)."""
        self._setpoints_sent = 0
        self._setpoint_errors = 0
        self._last_setpoint_error: str | None = None
        self._modes = _PX4_MODES if autopilot.name == "px4" else _ARDUPILOT_MODES

    async def start(self) -> None:
        t = self._telemetry
        subscriptions: list[tuple[Callable[[], AsyncIterator[Any]], Callable[[Any], None]]] = [
            (t.subscribe_position, self._on_position),
            (t.subscribe_velocity_ned, self._on_velocity),
            (t.subscribe_battery, self._on_battery),
            (t.subscribe_flight_mode, self._on_mode),
            (t.subscribe_armed, self._on_armed),
            (t.subscribe_landed_state, self._on_landed),
            (t.subscribe_gps_info, self._on_gps),
            (t.subscribe_home, self._on_home),
            (t.subscribe_health, self._on_health),
            (t.subscribe_status_text, self._on_text),
        ]
        for subscribe, handler in subscriptions:
            self._tasks.append(asyncio.create_task(self._follow(subscribe, handler)))
        await self.start_sender()

    async def start_sender(self) -> None:
        """Start the task that sends setpoints (`start` does; alone for tests without telemetry)."""
        self._tasks.append(asyncio.create_task(self._send_setpoints(), name=f"setpoints {self.name}"))

    async def close(self) -> None:
        for task in self._tasks:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task

    async def _follow(self, subscribe: Callable[[], AsyncIterator[Any]], handler: Callable[[Any], None]) -> None:
        async for value in subscribe():
            self.state.last_heard_s = self.clock.now()
            handler(value)

    # --- telemetry handlers: newest value wins ---------------------------------------------

    def _on_position(self, p: Any) -> None:
        s = self.state
        s.latitude_deg, s.longitude_deg = p.latitude_deg, p.longitude_deg
        s.altitude_amsl_m, s.relative_altitude_m = p.absolute_altitude_m, p.relative_altitude_m
        s.xy_m = self.frame.geodetic_to_field(p.latitude_deg, p.longitude_deg)
        s.position_time_s = self.clock.now()

    def _on_velocity(self, v: Any) -> None:
        self.state.set_velocity(v.north_m_s, v.east_m_s, v.down_m_s, self.frame)

    def _on_battery(self, b: Any) -> None:
        if math.isfinite(b.remaining_percent):
            self.state.battery_pct = float(b.remaining_percent)

    def _on_mode(self, mode: Any) -> None:
        self.state.mode = self._modes.get(mode.name, mode.name)

    def _on_armed(self, armed: bool) -> None:
        self.state.armed = bool(armed)

    def _on_landed(self, landed: Any) -> None:
        self.state.landed_state = {"ON_GROUND": "on_ground", "IN_AIR": "in_air", "TAKING_OFF": "taking_off",
                                   "LANDING": "landing"}.get(landed.name, "undefined")

    def _on_gps(self, gps: Any) -> None:
        self.state.gps_fix_type = int(gps.fix_type)
        self.state.satellites = int(gps.num_satellites)

    def _on_home(self, home: Any) -> None:
        self.state.home = (home.latitude_deg, home.longitude_deg, home.absolute_altitude_m)

    def _on_health(self, health: Any) -> None:
        self._health = health

    def _on_text(self, text: Any) -> None:
        self.state.statustexts.append((self.clock.now(), int(text.type), str(text.text)))

    def not_armable_reason(self) -> str | None:
        h = self._health
        if h is None:
            return "no health report from MAVSDK yet"
        if not h.is_global_position_ok:
            return "global position not OK (MAVSDK health)"
        if not h.is_home_position_ok:
            return "home position not OK (MAVSDK health)"
        if not h.is_armable:
            text = self.state.last_text("PreArm:")
            return "not armable (MAVSDK health)" + (f": {text}" if text else "")
        return None

    # --- commands ---------------------------------------------------------------------------

    async def _call(self, label: str, make: Callable[[], Any], retries: int = 2) -> None:
        """Await one MAVSDK request; its errors (which carry the result) become CommandError."""
        from mavsdk.exceptions import MavsdkError

        for attempt in range(retries + 1):
            sent_at = self.clock.now()
            try:
                await make()
                return
            except MavsdkError as exc:  # ActionError, OffboardError, … carry the result
                if attempt == retries:
                    text = self.state.last_text(since_s=sent_at)
                    raise CommandError(self.name, label, f"{exc}" + (f" ({text})" if text else "")) from None
                await self.clock.sleep(1.0)

    async def request_streams(self, trim: bool = False) -> list[str]:
        """The dialect's telemetry rates (`Autopilot.streams_hz`, as the pymavlink backend sets
        them) as SET_MESSAGE_INTERVAL through MavlinkDirect, after MAVSDK's own position and
        velocity rates: ArduCopter streams nothing on a link until asked (GCS_Common.cpp's
        streams start at rate 0 on SITL's TCP ports), and MAVSDK asks it for none of GPS_RAW_INT,
        SYS_STATUS, BATTERY_STATUS or EKF_STATUS_REPORT, which preflight reads. Returns the
        refusals, one line each. `trim` is refused: MAVSDK's own plugins read streams the
        mission does not (ATTITUDE_QUATERNION, ...), so none is stopped."""
        refused = [f"{self.name}: streams not trimmed: the mavsdk backend keeps what MAVSDK reads"] if trim else []
        t = self._telemetry
        for label, call in (("position rate", lambda: t.set_rate_position(20.0)),
                            ("velocity rate", lambda: t.set_rate_velocity_ned(20.0))):
            try:
                await self._call(label, call, retries=0)
            except CommandError as exc:
                refused.append(str(exc))
        for message_id, rate_hz in self.autopilot.streams_hz().items():
            try:
                await self._command_long(f"set interval of message {message_id}", 511,
                                         (float(message_id), 1e6 / rate_hz), retries=0)
            except CommandError as exc:
                refused.append(str(exc))
        return refused

    async def _command_long(self, label: str, command: int, params: tuple[float, ...], retries: int = 2) -> None:
        """COMMAND_LONG `command` with `params` (param1, param2, …; the rest 0) through
        MavlinkDirect, for what MAVSDK's plugins have no call for; CommandError unless ACCEPTED."""
        from mavsdk.plugins.mavlink_direct import MavlinkMessage

        padded = (*params, *(0.0,) * (7 - len(params)))
        fields = {"target_system": self.system_id, "target_component": 1, "command": command, "confirmation": 0,
                  **{f"param{i + 1}": value for i, value in enumerate(padded)}}
        message = MavlinkMessage("COMMAND_LONG", 0, 0, self.system_id, 1, json.dumps(fields))
        result: list[int] = []

        async def send() -> None:
            ack = await self._direct.send_command(message)
            result.append(int(json.loads(ack.fields_json).get("result", -1)))

        await self._call(label, send, retries=retries)
        if result[-1] != 0:
            raise CommandError(self.name, label, f"MAV_RESULT {result[-1]}")

    async def set_mode(self, mode: str) -> None:
        """DO_SET_MODE in the dialect's encoding, through MavlinkDirect (MAVSDK's Action plugin
        has no call for GUIDED); CommandError unless ACCEPTED."""
        r = self.autopilot.mode_request(mode)
        await self._command_long(f"set mode {mode}", 176, (float(r.base_mode), float(r.custom_mode),
                                                           float(r.custom_sub_mode)))
        self.state.mode = mode

    async def arm(self) -> None:
        # MAVSDK arms an ArduCopter outside GUIDED by switching to BRAKE first, which ArduCopter
        # refuses ("Arm: BRAKE mode not armable"); set the dialect's mode as the pymavlink backend does.
        mode = self.autopilot.mode_before_arming()
        if mode is not None and self.state.mode != mode:
            await self.set_mode(mode)
        elif self.autopilot.hold_before_arming(self.state.mode):
            await self.set_mode(self.autopilot.hold_mode())
        await self._call("arm", self._action.arm)

    async def read_param(self, name: str, retries: int | None = None) -> ParamValue:
        """Through MAVSDK's Param plugin (which decodes the firmware's encoding itself): float
        first, int when the firmware declares the parameter an integer. MAVSDK retries itself."""
        from mavsdk.plugins.param import ParamError, ParamResult

        try:
            try:
                return float(await self._param.get_param_float(name))
            except ParamError as exc:
                if exc.result != ParamResult.WRONG_TYPE:
                    raise
                return int(await self._param.get_param_int(name))
        except ParamError as exc:
            raise CommandError(self.name, f"read parameter {name}", exc.result.name) from None

    async def set_param(self, name: str, value: ParamValue) -> None:
        from mavsdk.plugins.param import ParamError

        try:
            if isinstance(value, int):
                await self._param.set_param_int(name, value)
            else:
                await self._param.set_param_float(name, value)
        except ParamError as exc:
            raise CommandError(self.name, f"set parameter {name}", exc.result.name) from None

    async def takeoff(self, altitude_above_home_m: float, timeout_s: float = 30.0) -> None:
        await self._call("set takeoff altitude", lambda: self._action.set_takeoff_altitude(altitude_above_home_m))
        await self._call("takeoff", self._action.takeoff)
        start = self.clock.now()
        while not self.state.relative_altitude_m >= 0.9 * altitude_above_home_m:
            if self.clock.now() - start > timeout_s:
                raise CommandError(self.name, "takeoff", f"still at {self.state.relative_altitude_m:.1f} m "
                                                         f"after {timeout_s:g} s")
            await self.clock.sleep(0.1)

    async def start_offboard(self) -> None:
        # MAVSDK wants one setpoint before start(); stream for the dialect's pre-roll too.
        prestream = self.autopilot.offboard_prestream_s()
        await stream_zero_velocity(self, self.clock, self._yaw_rad, 10.0, max(int(prestream * 10.0), 1))
        await self._setpoint_held.wait()
        await self._call("start offboard", self._offboard.start)
        self.state.mode = self.autopilot.offboard_mode()

    def send_velocity_ned(self, v_north_mps: float, v_east_mps: float, v_down_mps: float, yaw_rad: float) -> None:
        from mavsdk.asyncio.plugins.offboard import VelocityNedYaw

        self._yaw_rad = yaw_rad
        self._setpoint = VelocityNedYaw(v_north_mps, v_east_mps, v_down_mps, math.degrees(yaw_rad))
        self._setpoint_waiting.set()

    async def _send_setpoints(self) -> None:
        """Send the newest setpoint whenever there is one; a failure is counted (the first logged)."""
        from mavsdk.exceptions import MavsdkError

        while True:
            await self._setpoint_waiting.wait()
            self._setpoint_waiting.clear()
            try:
                await self._offboard.set_velocity_ned(self._setpoint)
            except MavsdkError as exc:
                self._setpoint_errors += 1
                if self._last_setpoint_error is None:
                    _log.warning("%s: MAVSDK setpoint failed: %s", self.name, exc)
                self._last_setpoint_error = str(exc)
                continue
            self._setpoints_sent += 1
            self._setpoint_held.set()

    def sender_stats(self) -> dict[str, Any]:
        """Setpoints MAVSDK took, those it refused, and the last refusal."""
        return {"setpoints_sent": self._setpoints_sent, "setpoint_errors": self._setpoint_errors,
                "last_setpoint_error": self._last_setpoint_error}

    async def hold(self) -> None:
        await self._call("hold", self._action.hold)

    async def land(self) -> None:
        await self._call("land", self._action.land)

    async def rtl(self) -> None:
        await self._call("return to launch", self._action.return_to_launch)

    async def wait_landed(self, timeout_s: float) -> bool:
        start = self.clock.now()
        while self.state.armed:
            if self.clock.now() - start > timeout_s:
                return False
            await self.clock.sleep(0.2)
        return True
