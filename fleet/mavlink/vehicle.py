"""One vehicle as the mission sees it: telemetry state and commands, whatever the backend.

`Vehicle` is the interface; `MavlinkVehicle` implements it over our own `fleet.mavlink.link`
(pymavlink's codec, the default backend) and `fleet.mavlink.mavsdk_backend.MavsdkVehicle` over
MAVSDK. Dialect questions (mode numbers, takeoff altitude meaning, arming preconditions) go
to the vehicle's `fleet.mavlink.dialects` strategy.

Telemetry keeps only the newest value of each message (a tick never reads a stale queued
message); positions are mapped into the field frame through the scenario origin; STATUSTEXTs
that PX4 splits into chunks are reassembled. Commands follow MAVSDK's command queue
(`src/mavsdk/core/mavlink_command_sender.cpp`): one in flight per (target system, target
component, command id), later ones wait their turn; a COMMAND_ACK goes to exactly that work
item; IN_PROGRESS extends the wait; a retry resends the same item. A failure raises
`CommandError` naming the vehicle, the command and the autopilot's own reason. Parameters are
read and set one at a time (PARAM_REQUEST_READ / PARAM_SET → PARAM_VALUE), typed as the
firmware declares them and encoded as its dialect does.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import struct
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fleet.mavlink.dialects import Autopilot, CommandRequest, Telemetry, UnknownAutopilotError, autopilot_for
from fleet.mavlink.geo import FieldFrame
from fleet.mavlink.link import MavlinkNetwork
from sim.clock import ScaledClock

VELOCITY_YAW_TYPE_MASK = 0x09C7
"""SET_POSITION_TARGET_LOCAL_NED: use velocity and yaw, ignore position, acceleration, yaw rate."""
_SETPOINT = mavlink.MAVLink_set_position_target_local_ned_message.unpacker
"""Its payload in wire order: time_boot_ms, x, y, z, vx, vy, vz, afx, afy, afz, yaw, yaw_rate,
type_mask, target_system, target_component, coordinate_frame."""
MIN_REAL_TIMEOUT_S = 0.25
"""Floor under any timeout in wall seconds: under --speedup a mission second can be a few
milliseconds, shorter than one scheduling hiccup of a loaded machine."""

COMMAND_NAMES = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: "arm/disarm",
    mavlink.MAV_CMD_NAV_TAKEOFF: "takeoff",
    mavlink.MAV_CMD_NAV_LAND: "land",
    mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH: "return to launch",
    mavlink.MAV_CMD_DO_SET_MODE: "set mode",
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: "set message interval",
}
RESULT_NAMES = {value: entry.name.removeprefix("MAV_RESULT_") for value, entry in mavlink.enums["MAV_RESULT"].items()}
LANDED_STATES = {0: "undefined", 1: "on_ground", 2: "in_air", 3: "taking_off", 4: "landing"}
STATUSTEXT_CHUNK_CHARS = 50
"""STATUSTEXT.text's size: a chunk this long is followed by another of the same id."""
STATUSTEXT_OPEN_CHUNKS = 8
"""Chunked texts kept while incomplete (a lost last chunk must not grow the table forever)."""
STREAM_GRACE_S = 1.0
"""A requested stream is requested again once silent for three periods and at least this long."""
STREAM_REQUESTS = 4
"""Times a stream is requested at most (the first and three more), so a firmware that accepts
a rate and never sends the message costs a few commands, not a stream of them."""
ParamValue = float | int


class CommandError(RuntimeError):
    """A command was refused or never acknowledged; the message names vehicle and command."""

    def __init__(self, vehicle: str, command: str, reason: str) -> None:
        super().__init__(f"{vehicle}: {command} failed: {reason}")
        self.vehicle = vehicle
        self.command = command
        self.reason = reason


@dataclass
class VehicleState:
    """The newest telemetry of one vehicle (NaN / None until first heard)."""

    system_id: int
    latitude_deg: float = math.nan
    longitude_deg: float = math.nan
    altitude_amsl_m: float = math.nan
    relative_altitude_m: float = math.nan
    """Height above home."""
    xy_m: tuple[float, float] = (math.nan, math.nan)
    """Field-frame position from GLOBAL_POSITION_INT through the scenario origin."""
    velocity_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity_xy_mps: tuple[float, float] = (0.0, 0.0)
    """Measured horizontal velocity in the field frame."""
    speed_mps: float = 0.0
    """Measured horizontal ground speed."""
    course_rad: float = 0.0
    """Measured course in the field frame (from +x counter-clockwise)."""
    battery_pct: float = math.nan
    mode: str = "UNKNOWN"
    mode_id: int = 0
    armed: bool = False
    landed_state: str = "undefined"
    gps_fix_type: int = 0
    satellites: int = 0
    home: tuple[float, float, float] | None = None
    """(latitude, longitude, AMSL altitude) of home."""
    sensors_present: int | None = None
    sensors_health: int | None = None
    ekf_flags: int | None = None
    last_heard_s: float = -math.inf
    position_time_s: float = -math.inf
    """When the newest GLOBAL_POSITION_INT arrived (mission seconds): how old `xy_m` is."""
    yaw_rad: float = math.nan
    """Heading (NED yaw) from GLOBAL_POSITION_INT.hdg; NaN while unknown."""
    statustexts: deque[tuple[float, int, str]] = field(default_factory=lambda: deque(maxlen=20))
    """(time, severity, text) of recent STATUSTEXT messages."""

    @property
    def has_position(self) -> bool:
        return math.isfinite(self.latitude_deg)

    def set_velocity(self, v_north_mps: float, v_east_mps: float, v_down_mps: float, frame: FieldFrame) -> None:
        """A measured NED velocity, with what follows from it in the field frame."""
        self.velocity_ned_mps = (v_north_mps, v_east_mps, v_down_mps)
        self.velocity_xy_mps = vx, vy = frame.ned_velocity_to_field(v_north_mps, v_east_mps)
        self.speed_mps = math.hypot(v_north_mps, v_east_mps)
        self.course_rad = math.atan2(vy, vx)  # frame.course_rad's, from the velocity just mapped

    def last_text(self, prefix: str = "", since_s: float = -math.inf) -> str | None:
        for time_s, _, text in reversed(self.statustexts):
            if time_s < since_s:
                return None
            if text.startswith(prefix):
                return text
        return None


class Vehicle(Protocol):
    """What the mission needs from one vehicle, whichever backend talks to it."""

    name: str
    system_id: int
    autopilot: Autopilot
    state: VehicleState

    def not_armable_reason(self) -> str | None:
        """None when the autopilot reports itself ready to arm, else why not."""

    async def request_streams(self, trim: bool = False) -> list[str]:
        """Ask for the telemetry the mission needs (with `trim`, and stop every stream it does
        not read); returns the requests that were refused."""

    async def read_param(self, name: str, retries: int | None = None) -> ParamValue:
        """A parameter's value as the firmware types it (int unless REAL32); CommandError when
        unanswered after the retries (None: the backend's default)."""

    async def set_param(self, name: str, value: ParamValue) -> None:
        """Set a parameter in its own type and confirm it; CommandError when refused or unanswered."""

    async def arm(self) -> None:
        """Arm (after the dialect's pre-arm mode); retries a refusal; CommandError with the
        autopilot's reason when it stays refused."""

    async def takeoff(self, altitude_above_home_m: float, timeout_s: float = 30.0) -> None:
        """Climb to the altitude above home and return once there; CommandError otherwise."""

    async def start_offboard(self) -> None:
        """Enter velocity control (PX4 OFFBOARD after streaming setpoints; ArduPilot GUIDED)."""

    def send_velocity_ned(self, v_north_mps: float, v_east_mps: float, v_down_mps: float, yaw_rad: float) -> None:
        """Send one velocity setpoint now (never blocks)."""

    async def hold(self) -> None:
        """Hold position in the dialect's hold mode; CommandError when refused."""

    async def land(self) -> None:
        """Land where the vehicle is; CommandError when refused."""

    async def rtl(self) -> None:
        """Return to launch (and land there); CommandError when refused."""

    async def wait_landed(self, timeout_s: float) -> bool:
        """True once the vehicle reports it is on the ground within the timeout; then waits
        for it to disarm (and disarms it if it does not by itself)."""


async def stream_zero_velocity(vehicle: Vehicle, clock: ScaledClock, yaw_rad: float, rate_hz: float,
                               count: int | None = None) -> None:
    """Zero-velocity setpoints facing `yaw_rad` at `rate_hz`: `count` of them, or until
    cancelled: what lets a vehicle enter velocity control, and keeps it there while nothing
    else is sent (PX4 accepts OFFBOARD only once setpoints stream, and leaves it when they stop)."""
    sent = 0
    while count is None or sent < count:
        vehicle.send_velocity_ned(0.0, 0.0, 0.0, yaw_rad)
        sent += 1
        await clock.sleep(1.0 / rate_hz)


class MavlinkVehicle(Vehicle):
    """`Vehicle` over a `MavlinkNetwork` (pymavlink codec)."""

    def __init__(
        self,
        name: str,
        system_id: int,
        component_id: int,
        autopilot: Autopilot,
        network: MavlinkNetwork,
        frame: FieldFrame,
        clock: ScaledClock,
        command_timeout_s: float = 1.0,
        command_retries: int = 10,
    ) -> None:
        self.name = name
        self.system_id = system_id
        self.component_id = component_id
        self.autopilot = autopilot
        self.network = network
        self.frame = frame
        self.clock = clock
        self.command_timeout_s = command_timeout_s
        # Every command we send is idempotent (arm, takeoff, mode, stream rates), so retrying
        # is safe; with 30 % loss each way a try succeeds only about half the time, and four
        # tries would still fail one command in fifteen.
        self.command_retries = command_retries
        self.param_retries = 3
        self.state = VehicleState(system_id)
        self._acks: dict[tuple[int, int, int], asyncio.Queue[Any]] = {}
        """The work item in flight per (target system, target component, command id)."""
        self._command_locks: dict[tuple[int, int, int], asyncio.Lock] = {}
        self._param_lock = asyncio.Lock()
        self._param_reply: tuple[str, asyncio.Queue[Any]] | None = None
        self._param_types: dict[str, int] = {}
        self._chunks: dict[int, dict[int, str]] = {}
        self._heard_s: dict[int, float] = {}
        """Message id → mission time it last arrived."""
        self._streams: dict[int, tuple[float, int]] = {}
        """Requested and accepted streams: message id → (rate in Hz, requests sent)."""
        self._stream_watch: asyncio.Task[None] | None = None
        self._trim = False
        self._stopped: set[int] = set()
        """Streams asked to stop (`request_streams(trim=True)`), each once."""
        self._yaw_rad = 0.0
        # Every message the vehicle (and through it the mission, preflight and the parameter
        # protocol) reads; the link decodes these ids only and skips the rest by header.
        self._handlers: dict[int, Callable[[Any, float], None]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._on_global_position,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._on_sys_status,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._on_battery,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._on_gps,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._on_extended_state,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._on_home,
            mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: self._on_ekf,
            mavlink.MAVLINK_MSG_ID_STATUSTEXT: self._on_statustext,
            mavlink.MAVLINK_MSG_ID_COMMAND_ACK: self._on_command_ack,
            mavlink.MAVLINK_MSG_ID_PARAM_VALUE: self._on_param_value,
        }
        # The frequent flat ones (GLOBAL_POSITION_INT alone is 30 Hz) as field tuples, in
        # declaration order: the link builds no pymavlink message for them.
        self._field_handlers: dict[int, Callable[[tuple[Any, ...], float], None]] = {
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._on_global_position_fields,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._on_sys_status_fields,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._on_gps_fields,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._on_extended_state_fields,
        }
        network.subscribe(system_id, self._on_message, self.message_ids, self._heard, self._field_handlers)

    @property
    def message_ids(self) -> frozenset[int]:
        """The MAVLink message ids this vehicle reads (decoded); others only count as heard."""
        return frozenset(self._handlers)

    # --- telemetry -----------------------------------------------------------------------

    def _on_message(self, msg: Any, now: float) -> None:
        msgid = msg._header.msgId  # get_msgId() without the call: this runs for every message
        self.state.last_heard_s = now
        self._heard_s[msgid] = now
        handler = self._handlers.get(msgid)
        if handler is not None:
            handler(msg, now)

    def _heard(self, msgid: int, now: float) -> None:
        """What every frame of the vehicle's says, decoded or not: it and its stream are alive
        (`_watch_streams` requests a requested stream again only when it stops coming). The
        network calls it for each frame of an id we do not read."""
        self.state.last_heard_s = now
        self._heard_s[msgid] = now

    def _on_command_ack(self, msg: Any, now: float) -> None:
        if getattr(msg, "target_system", 0) not in (0, 255):
            return  # another ground station's
        queue = self._acks.get((self.system_id, msg.get_srcComponent(), int(msg.command)))
        if queue is not None:  # none in flight: a late duplicate of an item already done
            queue.put_nowait(msg)

    def _on_param_value(self, msg: Any, now: float) -> None:
        name = _text(msg.param_id)
        self._param_types[name] = int(msg.param_type)
        if self._param_reply is not None and self._param_reply[0] == name:
            self._param_reply[1].put_nowait(msg)

    def _on_heartbeat(self, msg: Any, now: float) -> None:
        if msg.get_srcComponent() != self.component_id:
            return
        self.state.mode = self.autopilot.decode_mode(msg.base_mode, msg.custom_mode)
        self.state.mode_id = int(msg.custom_mode)
        self.state.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    def _on_global_position(self, msg: Any, now: float) -> None:
        self._set_position(msg.lat, msg.lon, msg.alt, msg.relative_alt, msg.vx, msg.vy, msg.vz, msg.hdg, now)

    def _on_global_position_fields(self, fields: tuple[Any, ...], now: float) -> None:
        self._heard(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, now)
        _, lat, lon, alt, relative_alt, vx, vy, vz, hdg = fields
        self._set_position(lat, lon, alt, relative_alt, vx, vy, vz, hdg, now)

    def _set_position(self, lat: int, lon: int, alt: int, relative_alt: int, vx: int, vy: int, vz: int, hdg: int,
                      now: float) -> None:
        """GLOBAL_POSITION_INT's fields (degE7, mm, cm/s, cdeg) into the state."""
        s = self.state
        s.latitude_deg = lat * 1e-7
        s.longitude_deg = lon * 1e-7
        s.altitude_amsl_m = alt * 1e-3
        s.relative_altitude_m = relative_alt * 1e-3
        s.xy_m = self.frame.geodetic_to_field(s.latitude_deg, s.longitude_deg)
        s.set_velocity(vx * 0.01, vy * 0.01, vz * 0.01, self.frame)
        s.position_time_s = now
        if hdg != 0xFFFF:  # UINT16_MAX: heading unknown
            s.yaw_rad = math.radians(hdg * 0.01)

    def _on_sys_status(self, msg: Any, now: float) -> None:
        self._set_sys_status(msg.onboard_control_sensors_present, msg.onboard_control_sensors_health,
                             msg.battery_remaining)

    def _on_sys_status_fields(self, fields: tuple[Any, ...], now: float) -> None:
        self._heard(mavlink.MAVLINK_MSG_ID_SYS_STATUS, now)
        self._set_sys_status(fields[0], fields[2], fields[6])

    def _set_sys_status(self, sensors_present: int, sensors_health: int, battery_remaining: int) -> None:
        self.state.sensors_present = int(sensors_present)
        self.state.sensors_health = int(sensors_health)
        if battery_remaining >= 0:
            self.state.battery_pct = float(battery_remaining)

    def _on_battery(self, msg: Any, now: float) -> None:
        if msg.battery_remaining >= 0:
            self.state.battery_pct = float(msg.battery_remaining)

    def _on_gps(self, msg: Any, now: float) -> None:
        self._set_gps(msg.fix_type, msg.satellites_visible)

    def _on_gps_fields(self, fields: tuple[Any, ...], now: float) -> None:
        self._heard(mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, now)
        self._set_gps(fields[1], fields[9])

    def _set_gps(self, fix_type: int, satellites_visible: int) -> None:
        self.state.gps_fix_type = int(fix_type)
        self.state.satellites = int(satellites_visible)

    def _on_extended_state(self, msg: Any, now: float) -> None:
        self._set_landed_state(msg.landed_state)

    def _on_extended_state_fields(self, fields: tuple[Any, ...], now: float) -> None:
        self._heard(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, now)
        self._set_landed_state(fields[1])

    def _set_landed_state(self, landed_state: int) -> None:
        self.state.landed_state = LANDED_STATES.get(int(landed_state), "undefined")

    def _on_home(self, msg: Any, now: float) -> None:
        self.state.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)

    def _on_ekf(self, msg: Any, now: float) -> None:
        self.state.ekf_flags = int(msg.flags)

    def _on_statustext(self, msg: Any, now: float) -> None:
        """PX4 sends a text longer than 50 characters as chunks with one non-zero `id` and rising
        `chunk_seq`; the last is shorter than 50 (or holds a NUL). Kept whole, in chunk order."""
        text = _text(msg.text)
        chunk_id = int(getattr(msg, "id", 0))
        if chunk_id == 0:
            self.state.statustexts.append((now, int(msg.severity), text))
            return
        parts = self._chunks.setdefault(chunk_id, {})
        parts[int(msg.chunk_seq)] = text
        if len(text) >= STATUSTEXT_CHUNK_CHARS:
            while len(self._chunks) > STATUSTEXT_OPEN_CHUNKS:
                del self._chunks[next(iter(self._chunks))]
            return
        del self._chunks[chunk_id]
        whole = "".join(parts.get(i, "…") for i in range(max(parts) + 1))
        self.state.statustexts.append((now, int(msg.severity), whole))

    def not_armable_reason(self) -> str | None:
        s = self.state
        return self.autopilot.not_armable_reason(Telemetry(
            sensors_present=s.sensors_present,
            sensors_health=s.sensors_health,
            has_global_position=s.has_position,
            has_home=s.home is not None,
            gps_fix_type=s.gps_fix_type,
            ekf_flags=s.ekf_flags,
            prearm_text=s.last_text("PreArm:"),
        ))

    # --- waiting -------------------------------------------------------------------------

    def _real_timeout(self, timeout_s: float) -> float:
        return max(self.clock.real_seconds(timeout_s), MIN_REAL_TIMEOUT_S)

    async def wait_until(
        self, condition: Callable[[VehicleState], bool], timeout_s: float, poll_s: float = 0.1
    ) -> bool:
        """Poll the state (mission seconds) until `condition` holds; False at the timeout."""
        start = self.clock.now()
        real_start = asyncio.get_running_loop().time()
        while not condition(self.state):
            if (self.clock.now() - start >= timeout_s
                    and asyncio.get_running_loop().time() - real_start >= MIN_REAL_TIMEOUT_S):
                return False
            await self.clock.sleep(poll_s)
        return True

    # --- commands ------------------------------------------------------------------------

    async def command(self, command: int, *params: float, name: str | None = None) -> None:
        """COMMAND_LONG awaiting its COMMAND_ACK; retries (confirmation + 1) on silence.

        Waits first for any earlier command with the same id to this component to finish, so
        the ACK that arrives is this one's. IN_PROGRESS keeps waiting; any result other than
        ACCEPTED raises CommandError.
        """
        label = name or COMMAND_NAMES.get(command, f"command {command}")
        p = list(params) + [0.0] * (7 - len(params))
        key = (self.system_id, self.component_id, command)
        async with self._command_locks.setdefault(key, asyncio.Lock()):
            sent_at = self.clock.now()
            # A queue, not one future per wait: IN_PROGRESS and the final ACK can arrive together.
            acks: asyncio.Queue[Any] = asyncio.Queue()
            self._acks[key] = acks
            try:
                for confirmation in range(self.command_retries + 1):
                    msg = mavlink.MAVLink_command_long_message(
                        self.system_id, self.component_id, command, confirmation, *p
                    )
                    self.network.send(self.system_id, msg)
                    ack = None
                    while True:
                        try:
                            ack = await asyncio.wait_for(acks.get(), self._real_timeout(self.command_timeout_s))
                        except asyncio.TimeoutError:
                            ack = None
                        if ack is None or ack.result != mavlink.MAV_RESULT_IN_PROGRESS:
                            break
                    if ack is None:
                        continue
                    if ack.result == mavlink.MAV_RESULT_ACCEPTED:
                        return
                    reason = RESULT_NAMES.get(ack.result, str(ack.result))
                    text = self.state.last_text(since_s=sent_at)
                    raise CommandError(self.name, label, f"{reason}" + (f" ({text})" if text else ""))
            finally:
                del self._acks[key]
        raise CommandError(
            self.name, label, f"no COMMAND_ACK after {self.command_retries + 1} tries of {self.command_timeout_s:g} s"
        )

    # --- parameters ----------------------------------------------------------------------

    async def _param_exchange(self, name: str, label: str, request: Any, retries: int) -> Any:
        """Send `request` until a PARAM_VALUE of `name` answers it; one exchange at a time (the
        parameter protocol matches answers by name only). CommandError after the retries."""
        async with self._param_lock:
            replies: asyncio.Queue[Any] = asyncio.Queue()
            self._param_reply = (name, replies)
            try:
                for _ in range(retries + 1):
                    self.network.send(self.system_id, request)
                    with contextlib.suppress(asyncio.TimeoutError):
                        return await asyncio.wait_for(replies.get(), self._real_timeout(self.command_timeout_s))
            finally:
                self._param_reply = None
        raise CommandError(self.name, label,
                           f"no PARAM_VALUE after {retries + 1} tries of {self.command_timeout_s:g} s")

    async def read_param(self, name: str, retries: int | None = None) -> ParamValue:
        """The parameter's value, typed as the firmware declares it (int unless REAL32)."""
        request = mavlink.MAVLink_param_request_read_message(self.system_id, self.component_id, name.encode(), -1)
        reply = await self._param_exchange(name, f"read parameter {name}", request,
                                           self.param_retries if retries is None else retries)
        return decode_param(float(reply.param_value), int(reply.param_type), self.autopilot.PARAM_ENCODING)

    async def set_param(self, name: str, value: ParamValue) -> None:
        """PARAM_SET in the parameter's own type (read first when not yet known), confirmed by
        the echoed PARAM_VALUE; CommandError when unanswered or the firmware keeps another value."""
        if name not in self._param_types:
            await self.read_param(name)
        ptype = self._param_types[name]
        wire = encode_param(value, ptype, self.autopilot.PARAM_ENCODING)
        request = mavlink.MAVLink_param_set_message(self.system_id, self.component_id, name.encode(), wire, ptype)
        reply = await self._param_exchange(name, f"set parameter {name}", request, self.param_retries)
        kept = decode_param(float(reply.param_value), int(reply.param_type), self.autopilot.PARAM_ENCODING)
        if kept != decode_param(wire, ptype, self.autopilot.PARAM_ENCODING):
            raise CommandError(self.name, f"set parameter {name}", f"the firmware kept {kept:g}, not {value:g}")

    async def set_mode(self, mode: str) -> None:
        """DO_SET_MODE with the dialect's encoding of `mode`."""
        r = self.autopilot.mode_request(mode)
        await self.command(mavlink.MAV_CMD_DO_SET_MODE, r.base_mode, r.custom_mode, r.custom_sub_mode,
                           name=f"set mode {mode}")
        # Accepted: take it as the mode until the next HEARTBEAT (1 Hz) confirms or corrects it.
        self.state.mode = self.autopilot.decode_mode(r.base_mode, self.autopilot.custom_mode(mode))

    async def _request_stream(self, message_id: int, rate_hz: float) -> None:
        await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, 1e6 / rate_hz,
                           name=f"set interval of message {message_id}")

    async def _stop_stream(self, message_id: int) -> None:
        """Ask once for `message_id` to stop; a refusal (an id that is no stream) is left at that."""
        self._stopped.add(message_id)
        with contextlib.suppress(CommandError):
            await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, -1.0,
                               name=f"stop message {message_id}")

    async def request_streams(self, trim: bool = False) -> list[str]:
        """Set every stream rate of the dialect (one SET_MESSAGE_INTERVAL in flight at a time);
        then, while the vehicle lives, request again a stream that was accepted and does not come.

        `trim`: stop (interval −1, which PX4's `mavlink_receiver.cpp` set_message_interval and
        ArduPilot's `GCS_Common.cpp` both take as "do not send") the dialect's streams this
        vehicle does not read, and, as `_watch_streams` hears them, every other id the vehicle
        streams unread, known to the dialect or not: PX4 SITL's API port sends ~220 frames/s
        of which the mission reads ~30 (HIGHRES_IMU and ATTITUDE_QUATERNION at 50 Hz,
        ODOMETRY at 30, ...). A stop that is refused (an id that is no stream) is not retried."""
        refused: list[str] = []
        requested_at = self.clock.now()
        self._trim = trim
        for message_id, rate_hz in self.autopilot.streams_hz().items():
            if trim and message_id not in self.message_ids:
                await self._stop_stream(message_id)
                continue
            try:
                await self._request_stream(message_id, rate_hz)
            except CommandError as exc:
                refused.append(str(exc))
                continue
            self._streams[message_id] = (rate_hz, 1)
            self._heard_s.setdefault(message_id, requested_at)
        if self._stream_watch is None:
            self._stream_watch = asyncio.create_task(self._watch_streams(), name=f"streams {self.name}")
        return refused

    async def _watch_streams(self) -> None:
        while True:
            await self.clock.sleep(STREAM_GRACE_S / 2)
            if self._trim:
                for message_id in sorted(self._unread_streams()):
                    await self._stop_stream(message_id)
            now = self.clock.now()
            for message_id, (rate_hz, sent) in list(self._streams.items()):
                if now - self._heard_s[message_id] <= max(3.0 / rate_hz, STREAM_GRACE_S):
                    continue
                if sent >= STREAM_REQUESTS:
                    del self._streams[message_id]
                    continue
                self._streams[message_id] = (rate_hz, sent + 1)
                self._heard_s[message_id] = now  # give the new request its own grace
                with contextlib.suppress(CommandError):
                    await self._request_stream(message_id, rate_hz)

    def _unread_streams(self) -> set[int]:
        """Ids heard from the vehicle that it does not read and that were not stopped yet."""
        heard = set(self._heard_s) | self.network.foreign_ids(self.system_id)
        return heard - self.message_ids - self._stopped

    async def close(self) -> None:
        """Stop watching the streams."""
        if self._stream_watch is not None:
            self._stream_watch.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._stream_watch

    async def arm(self, attempts: int = 3, retry_delay_s: float = 1.0) -> None:
        mode = self.autopilot.mode_before_arming()
        if mode is not None and self.state.mode != mode:
            await self.set_mode(mode)
        for attempt in range(attempts):
            try:
                await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, name="arm")
                return
            except CommandError as exc:
                if attempt == attempts - 1:
                    prearm = self.state.last_text("PreArm:")
                    if prearm and prearm not in exc.reason:
                        raise CommandError(self.name, "arm", f"{exc.reason} ({prearm})") from None
                    raise
                await self.clock.sleep(retry_delay_s)

    async def takeoff(self, altitude_above_home_m: float, timeout_s: float = 30.0) -> None:
        home_amsl = self.state.home[2] if self.state.home is not None else self.state.altitude_amsl_m
        param7 = self.autopilot.takeoff_param7(home_amsl, altitude_above_home_m)
        await self.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, param7)
        reached = await self.wait_until(lambda s: s.relative_altitude_m >= 0.9 * altitude_above_home_m, timeout_s)
        if not reached:
            raise CommandError(self.name, "takeoff",
                               f"still at {self.state.relative_altitude_m:.1f} m after {timeout_s:g} s "
                               f"(target {altitude_above_home_m:g} m)")

    async def start_offboard(self, setpoint_rate_hz: float = 10.0) -> None:
        prestream = self.autopilot.offboard_prestream_s()
        if prestream > 0.0:
            await stream_zero_velocity(self, self.clock, self._yaw_rad, setpoint_rate_hz,
                                       max(int(prestream * setpoint_rate_hz), 1))
        # Keep the setpoint stream alive while the mode change is being acknowledged.
        keepalive = asyncio.create_task(stream_zero_velocity(self, self.clock, self._yaw_rad, setpoint_rate_hz))
        try:
            await self.set_mode(self.autopilot.offboard_mode())
        finally:
            keepalive.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await keepalive

    def send_velocity_ned(self, v_north_mps: float, v_east_mps: float, v_down_mps: float, yaw_rad: float) -> None:
        self._yaw_rad = yaw_rad
        # Packed straight into the payload (wire order): the frame pymavlink's message would
        # make, without building one per vehicle per tick.
        payload = _SETPOINT.pack(int(self.clock.now() * 1000.0) & 0xFFFFFFFF, 0.0, 0.0, 0.0,
                                 v_north_mps, v_east_mps, v_down_mps, 0.0, 0.0, 0.0, yaw_rad, 0.0,
                                 VELOCITY_YAW_TYPE_MASK, self.system_id, self.component_id, mavlink.MAV_FRAME_LOCAL_NED)
        self.network.send_payload(self.system_id, mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED, payload)

    async def hold(self) -> None:
        await self.set_mode(self.autopilot.hold_mode())

    async def _mode_or_command(self, request: CommandRequest, name: str) -> None:
        await self.command(request.command, *request.params, name=name)

    async def land(self) -> None:
        await self._mode_or_command(self.autopilot.land_request(), "land")

    async def rtl(self) -> None:
        await self._mode_or_command(self.autopilot.rtl_request(), "return to launch")

    async def wait_landed(self, timeout_s: float, disarm_wait_s: float = 15.0) -> bool:
        if not await self.wait_until(lambda s: s.landed_state == "on_ground" or not s.armed, timeout_s):
            return False
        # Autopilots disarm by themselves a few seconds after touchdown; ask if this one does not.
        if not await self.wait_until(lambda s: not s.armed, disarm_wait_s):
            await self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, name="disarm")
        return True


class DiscoveryError(RuntimeError):
    """Expected vehicles were not heard; the message names them."""


class Fleet(Protocol):
    """The connection side of a backend: opens links, finds vehicles, counts traffic."""

    async def __aenter__(self) -> Fleet: ...
    async def __aexit__(self, *exc: object) -> None: ...

    async def discover(self, names: dict[int, str], timeout_s: float) -> dict[int, Vehicle]:
        """Wait for every system id in `names`; returns them as vehicles, keyed by system id.
        Raises DiscoveryError naming the ones not heard."""

    def link_stats(self, system_id: int) -> dict[str, Any]:
        """The link counters of one vehicle as the summary reports them (name → figure)."""


class MavlinkFleet(Fleet):
    """The pymavlink backend's `Fleet`: a `MavlinkNetwork` over the given URLs."""

    def __init__(
        self,
        urls: list[str],
        frame: FieldFrame,
        clock: ScaledClock,
        autopilot_choice: str = "auto",
        frame_sink: Callable[[int, str, bytes, float], None] | None = None,
    ) -> None:
        self.network = MavlinkNetwork(urls, clock, frame_sink=frame_sink)
        self.frame = frame
        self.clock = clock
        self.autopilot_choice = autopilot_choice
        self._vehicles: list[MavlinkVehicle] = []

    async def __aenter__(self) -> MavlinkFleet:
        await self.network.__aenter__()
        return self

    async def __aexit__(self, *exc: object) -> None:
        for vehicle in self._vehicles:
            await vehicle.close()
        await self.network.__aexit__(*exc)

    async def discover(self, names: dict[int, str], timeout_s: float) -> dict[int, Vehicle]:
        missing = await self.network.wait_for_systems(set(names), timeout_s)
        if missing:
            heard = sorted(self.network.systems)
            listed = ", ".join(f"{names[s]} (system id {s})" for s in sorted(missing))
            links = ", ".join(link.url if link.status in ("open", "connected") else f"{link.url} ({link.status})"
                              for link in self.network.links)
            raise DiscoveryError(
                f"no HEARTBEAT from {listed} within {timeout_s:g} s on {links}"
                f" (heard system ids: {heard or 'none'}; map others with --map SYSID=uavK)"
            )
        vehicles: dict[int, Vehicle] = {}
        for system_id, name in names.items():
            heartbeat = self.network.systems[system_id]
            try:
                autopilot = autopilot_matching(heartbeat.autopilot, self.autopilot_choice, name)
            except UnknownAutopilotError as exc:
                raise DiscoveryError(str(exc)) from None
            vehicle = MavlinkVehicle(
                name, system_id, heartbeat.get_srcComponent(), autopilot, self.network, self.frame, self.clock
            )
            self._vehicles.append(vehicle)
            vehicles[system_id] = vehicle
        return vehicles

    def link_stats(self, system_id: int) -> dict[str, float]:
        return self.network.stats(system_id)


def autopilot_matching(heartbeat_autopilot: int, choice: str, name: str) -> Autopilot:
    """The dialect for a vehicle; with a forced `choice` the HEARTBEAT must agree.
    Raises UnknownAutopilotError naming the vehicle."""
    try:
        detected = autopilot_for(heartbeat_autopilot, "auto")
    except UnknownAutopilotError as exc:
        raise UnknownAutopilotError(f"{name}: {exc}") from None
    if choice not in ("auto", detected.name):
        raise UnknownAutopilotError(
            f"{name}: --autopilot {choice} but its HEARTBEAT says {detected.name} (autopilot {heartbeat_autopilot})"
        )
    return detected


def _text(value: Any) -> str:
    """A MAVLink char[] field as text (pymavlink gives str or bytes), without NUL padding."""
    text = value if isinstance(value, str) else bytes(value).decode("utf-8", "replace")
    return text.split("\x00", 1)[0]


_INT_FORMATS = {mavlink.MAV_PARAM_TYPE_UINT8: "<B", mavlink.MAV_PARAM_TYPE_INT8: "<b",
                mavlink.MAV_PARAM_TYPE_UINT16: "<H", mavlink.MAV_PARAM_TYPE_INT16: "<h",
                mavlink.MAV_PARAM_TYPE_UINT32: "<I", mavlink.MAV_PARAM_TYPE_INT32: "<i"}


def decode_param(wire: float, param_type: int, encoding: str) -> ParamValue:
    """PARAM_VALUE.param_value as the typed value: REAL32 as is; an integer from the float's
    bytes ('bytewise', PX4) or from its value ('c_cast', ArduPilot)."""
    fmt = _INT_FORMATS.get(param_type)
    if fmt is None:
        return float(struct.unpack("<f", struct.pack("<f", wire))[0])
    if encoding == "c_cast":
        return int(wire)
    raw = struct.pack("<f", wire)
    return int(struct.unpack(fmt, raw[:struct.calcsize(fmt)])[0])


def encode_param(value: ParamValue, param_type: int, encoding: str) -> float:
    """The float PARAM_SET carries for a typed value (the inverse of `decode_param`)."""
    fmt = _INT_FORMATS.get(param_type)
    if fmt is None or encoding == "c_cast":
        return float(value)
    raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")
    return float(struct.unpack("<f", raw)[0])


async def read_firmware_limits(vehicle: Vehicle) -> tuple[dict[str, float], list[str]]:
    """The dialect's `LIMIT_PARAMS` read from the vehicle, in SI units, and the names it does
    not have (or did not answer): what the firmware itself will allow our setpoints."""
    limits: dict[str, float] = {}
    missing: list[str] = []
    for name, (to_si, _) in vehicle.autopilot.LIMIT_PARAMS.items():
        try:
            limits[name] = float(await vehicle.read_param(name, retries=1)) * to_si
        except CommandError:
            missing.append(name)
    return limits, missing
