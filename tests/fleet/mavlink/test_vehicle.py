"""The pymavlink vehicle against a raw pymavlink peer: telemetry mapping, acks, refusals."""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
from collections import Counter
from collections.abc import AsyncIterator, Callable
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_link import RawPeer

from fleet.mavlink.dialects import PX4, ArduPilot
from fleet.mavlink.geo import FieldFrame
from fleet.mavlink.link import MavlinkNetwork
from fleet.mavlink.vehicle import CommandError, MavlinkVehicle, read_firmware_limits
from sim.clock import ScaledClock
from sim.scenario import Origin, Scenario

FRAME = FieldFrame(Origin(latitude_deg=37.86, longitude_deg=112.59, altitude_m=780.0, bearing_deg=0.0))


@contextlib.asynccontextmanager
async def vehicle_and_peer(
    answer: Callable[[RawPeer, Any], None],
) -> AsyncIterator[tuple[MavlinkVehicle, RawPeer, list[Any]]]:
    clock = ScaledClock(1.0)
    received: list[Any] = []
    async with MavlinkNetwork(["udpin://127.0.0.1:0"], clock) as net:
        peer = RawPeer(1, net.links[0].local_port)
        peer.heartbeat()
        assert await net.wait_for_systems({1}, 2.0) == set()
        vehicle = MavlinkVehicle("uav0", 1, 1, PX4(), net, FRAME, clock, command_timeout_s=0.1, command_retries=2)

        async def serve() -> None:
            while True:
                for msg in peer.received():
                    received.append(msg)
                    answer(peer, msg)
                await asyncio.sleep(0.005)

        task = asyncio.create_task(serve())
        try:
            yield vehicle, peer, received
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task


def refuse_arm(peer: RawPeer, msg: Any) -> None:
    if msg.get_type() == "COMMAND_LONG" and msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
        peer.send(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_CRITICAL, b"PreArm: Bad GPS Health"))
        peer.send(mavlink.MAVLink_command_ack_message(msg.command, mavlink.MAV_RESULT_DENIED, 0, 0, 255, 190))


async def test_refused_arm_is_retried_and_shows_the_autopilots_reason() -> None:
    async with vehicle_and_peer(refuse_arm) as (vehicle, _, received):
        with pytest.raises(CommandError) as err:
            await vehicle.arm(attempts=2, retry_delay_s=0.05)
    text = str(err.value)
    assert text.startswith("uav0: arm failed") and "DENIED" in text and "PreArm: Bad GPS Health" in text
    assert sum(m.get_type() == "COMMAND_LONG" for m in received) == 2


async def test_silence_is_retried_with_rising_confirmation_then_named() -> None:
    async with vehicle_and_peer(lambda peer, msg: None) as (vehicle, _, received):
        with pytest.raises(CommandError, match=r"uav0: land failed: no COMMAND_ACK after 3 tries"):
            await vehicle.land()
    confirmations = [m.confirmation for m in received if m.get_type() == "COMMAND_LONG"]
    assert confirmations == [0, 1, 2]


def accept_after_progress(peer: RawPeer, msg: Any) -> None:
    if msg.get_type() == "COMMAND_LONG":
        peer.send(mavlink.MAVLink_command_ack_message(msg.command, mavlink.MAV_RESULT_IN_PROGRESS, 50, 0, 255, 190))
        peer.send(mavlink.MAVLink_command_ack_message(msg.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 255, 190))


async def test_in_progress_waits_for_the_final_ack_and_mode_request_is_px4s() -> None:
    async with vehicle_and_peer(accept_after_progress) as (vehicle, _, received):
        await vehicle.set_mode("AUTO.LOITER")
    cmd = next(m for m in received if m.get_type() == "COMMAND_LONG")
    assert (cmd.command, cmd.param1, cmd.param2, cmd.param3) == (mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 3)


async def test_telemetry_maps_through_the_origin_and_keeps_the_newest() -> None:
    async with vehicle_and_peer(lambda peer, msg: None) as (vehicle, peer, received):
        for x, y in [(10.0, 20.0), (50.0, 75.0)]:
            lat, lon = FRAME.field_to_geodetic(x, y)
            peer.send(mavlink.MAVLink_global_position_int_message(
                0, round(lat * 1e7), round(lon * 1e7), 785_000, 5_000, 300, -400, 0, 0))
        await asyncio.sleep(0.1)
        s = vehicle.state
        assert s.xy_m == pytest.approx((50.0, 75.0), abs=0.02)
        assert s.velocity_ned_mps == pytest.approx((3.0, -4.0, 0.0))
        assert s.speed_mps == pytest.approx(5.0) and s.relative_altitude_m == pytest.approx(5.0)
        vehicle.send_velocity_ned(1.0, 2.0, 0.0, 0.5)
        await asyncio.sleep(0.1)
    sp = next(m for m in received if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED")
    assert (sp.coordinate_frame, sp.type_mask) == (mavlink.MAV_FRAME_LOCAL_NED, 0x09C7)
    assert (sp.vx, sp.vy, sp.yaw) == pytest.approx((1.0, 2.0, 0.5))


def refuse_arm_with_a_chunked_reason(peer: RawPeer, msg: Any) -> None:
    if msg.get_type() == "COMMAND_LONG" and msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
        text = "Arming denied: Resolve system health failures first (no offboard setpoints)"
        for seq, start in enumerate(range(0, len(text), 50)):
            peer.send(mavlink.MAVLink_statustext_message(mavlink.MAV_SEVERITY_CRITICAL,
                                                         text[start:start + 50].encode(), 17, seq))
        peer.send(mavlink.MAVLink_command_ack_message(msg.command, mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
                                                      0, 0, 255, 190))


async def test_a_chunked_statustext_is_shown_whole_in_the_refusal() -> None:
    """item 6: PX4 splits texts longer than 50 characters into chunks (id, chunk_seq); the
    refusal shows the whole reassembled text, not its last chunk."""
    async with vehicle_and_peer(refuse_arm_with_a_chunked_reason) as (vehicle, _, _received):
        with pytest.raises(CommandError) as err:
            await vehicle.arm(attempts=1)
    assert "TEMPORARILY_REJECTED (Arming denied: Resolve system health failures first (no offboard setpoints))" \
        in str(err.value)
    assert [text for _, _, text in vehicle.state.statustexts] == [
        "Arming denied: Resolve system health failures first (no offboard setpoints)"]


class StreamServer:
    """Answers SET_MESSAGE_INTERVAL like ArduPilot over a lossy link: the first request for
    GLOBAL_POSITION_INT is lost, ALTITUDE is DENIED, the rest ACCEPTED; notes any request that
    arrives while an earlier different one is still unanswered."""

    def __init__(self) -> None:
        self.unanswered: tuple[float, float] | None = None
        self.overlaps: list[tuple[float, float]] = []
        self.requests: list[float] = []

    def __call__(self, peer: RawPeer, msg: Any) -> None:
        if msg.get_type() != "COMMAND_LONG" or msg.command != mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return
        item = (msg.param1, msg.param2)
        if self.unanswered is not None and item != self.unanswered:
            self.overlaps.append(item)
        self.requests.append(msg.param1)
        if msg.param1 == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT and self.requests.count(msg.param1) == 1:
            self.unanswered = item
            return
        self.unanswered = None
        result = mavlink.MAV_RESULT_DENIED if msg.param1 == mavlink.MAVLINK_MSG_ID_ALTITUDE else mavlink.MAV_RESULT_ACCEPTED
        peer.send(mavlink.MAVLink_command_ack_message(msg.command, result, 0, 0, 255, 190))


async def test_one_command_in_flight_per_id_so_a_lost_ack_is_retried_and_a_denial_is_its_own() -> None:
    """item 14: SET_MESSAGE_INTERVALs go one at a time (MAVSDK's command queue), so a lost ACK
    is never covered by a sibling's, and the DENIED answer names its own message."""
    server = StreamServer()
    async with vehicle_and_peer(server) as (vehicle, _, _received):
        refused = await vehicle.request_streams()
        await vehicle.close()
    assert server.overlaps == []
    assert server.requests.count(mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT) == 2
    assert len(refused) == 1 and f"message {mavlink.MAVLINK_MSG_ID_ALTITUDE}" in refused[0] and "DENIED" in refused[0]


class OnlySysStatus(PX4):
    def streams_hz(self) -> dict[int, float]:
        return {mavlink.MAVLINK_MSG_ID_SYS_STATUS: 10.0}


async def test_a_requested_stream_that_does_not_arrive_is_requested_again() -> None:
    """item 14: an accepted request whose stream never comes is sent again."""
    requests: list[float] = []

    def accept(peer: RawPeer, msg: Any) -> None:
        if msg.get_type() == "COMMAND_LONG":
            requests.append(msg.param1)
            peer.send(mavlink.MAVLink_command_ack_message(msg.command, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 255, 190))

    async with vehicle_and_peer(accept) as (vehicle, _, _received):
        vehicle.autopilot = OnlySysStatus()
        assert await vehicle.request_streams() == []
        for _ in range(100):
            if len(requests) >= 2:
                break
            await asyncio.sleep(0.05)
        await vehicle.close()
    assert requests[:2] == [mavlink.MAVLINK_MSG_ID_SYS_STATUS] * 2


class ParamServer:
    """PARAM_REQUEST_READ / PARAM_SET over a store of (type, value), encoded as `encoding`
    (PX4 bytewise, ArduPilot C cast); the first request for each name is lost."""

    def __init__(self, params: dict[str, tuple[int, float]], encoding: str) -> None:
        self.params = dict(params)
        self.encoding = encoding
        self.seen: set[str] = set()
        self.sets: list[Any] = []

    def wire(self, name: str) -> float:
        ptype, value = self.params[name]
        if ptype == mavlink.MAV_PARAM_TYPE_REAL32 or self.encoding == "c_cast":
            return value
        return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])

    def __call__(self, peer: RawPeer, msg: Any) -> None:
        kind = msg.get_type()
        if kind not in ("PARAM_REQUEST_READ", "PARAM_SET"):
            return
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        if name not in self.seen:
            self.seen.add(name)
            return
        if name not in self.params:
            return
        if kind == "PARAM_SET":
            self.sets.append(msg)
            ptype = self.params[name][0]
            value = msg.param_value if ptype == mavlink.MAV_PARAM_TYPE_REAL32 or self.encoding == "c_cast" else \
                struct.unpack("<i", struct.pack("<f", msg.param_value))[0]
            self.params[name] = (ptype, value)
        ptype, _ = self.params[name]
        peer.send(mavlink.MAVLink_param_value_message(name.encode(), self.wire(name), ptype, len(self.params), 0))


@pytest.mark.parametrize("autopilot, encoding", [(PX4(), "bytewise"), (ArduPilot(), "c_cast")])
async def test_parameters_are_read_and_set_typed_in_the_firmwares_encoding(autopilot: Any, encoding: str) -> None:
    """item 13: PARAM_REQUEST_READ → PARAM_VALUE with retries, one request in flight; PARAM_SET
    confirmed by the echoed PARAM_VALUE; INT32 decoded as the firmware encodes it."""
    server = ParamServer({"RTL_ALT": (mavlink.MAV_PARAM_TYPE_INT32, 1500), "WPNAV_ACCEL": (
        mavlink.MAV_PARAM_TYPE_REAL32, 250.0)}, encoding)
    async with vehicle_and_peer(server) as (vehicle, _, received):
        vehicle.autopilot = autopilot
        values = await asyncio.gather(vehicle.read_param("RTL_ALT"), vehicle.read_param("WPNAV_ACCEL"))
        assert values == [1500, 250.0] and isinstance(values[0], int)
        await vehicle.set_param("RTL_ALT", 3000)
        assert await vehicle.read_param("RTL_ALT") == 3000
        with pytest.raises(CommandError, match=r"uav0: read parameter NO_SUCH_PARAM failed: no PARAM_VALUE"):
            await vehicle.read_param("NO_SUCH_PARAM")
    assert server.params["RTL_ALT"] == (mavlink.MAV_PARAM_TYPE_INT32, 3000)
    assert server.sets[-1].param_type == mavlink.MAV_PARAM_TYPE_INT32
    reads = [m for m in received if m.get_type() == "PARAM_REQUEST_READ"]
    assert all(r.param_index == -1 for r in reads)


async def test_firmware_limits_are_read_by_the_dialects_names_in_si_units() -> None:
    """item 13: the parameters that govern GUIDED velocity control on ArduCopter, converted
    from centimetres; a parameter the firmware does not have is named, not fatal."""
    server = ParamServer({"WPNAV_SPEED": (mavlink.MAV_PARAM_TYPE_REAL32, 1000.0),
                          "WPNAV_ACCEL": (mavlink.MAV_PARAM_TYPE_REAL32, 250.0),
                          "RTL_ALT": (mavlink.MAV_PARAM_TYPE_INT32, 1500)}, "c_cast")
    async with vehicle_and_peer(server) as (vehicle, _, _received):
        vehicle.autopilot = ArduPilot()
        limits, missing = await read_firmware_limits(vehicle)
    assert limits == pytest.approx({"WPNAV_SPEED": 10.0, "WPNAV_ACCEL": 2.5, "RTL_ALT": 15.0})
    assert set(missing) == set(ArduPilot.LIMIT_PARAMS) - set(limits)


async def test_vehicle_decodes_what_it_reads_and_hears_the_rest() -> None:
    """issue 14: the vehicle names its ids to the link; a requested stream it does not read
    (ATTITUDE) is not decoded but still counts as heard, for the silence watchdog and for
    `_watch_streams`."""
    async with vehicle_and_peer(lambda peer, msg: None) as (vehicle, peer, _):
        assert mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT in vehicle.message_ids
        assert mavlink.MAVLINK_MSG_ID_ATTITUDE not in vehicle.message_ids
        before = vehicle.network.decoded
        peer.send(mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))
        await asyncio.sleep(0.2)
        assert vehicle.network.decoded == before
        heard = vehicle._heard_s[mavlink.MAVLINK_MSG_ID_ATTITUDE]
        assert vehicle.state.last_heard_s == heard > 0.0
        peer.send(mavlink.MAVLink_global_position_int_message(0, 378600000, 1125900000, 790000, 10000, 100, 0, 0, 0))
        await asyncio.sleep(0.2)
        assert vehicle.network.decoded == before + 1 and vehicle.state.relative_altitude_m == pytest.approx(10.0)


async def test_trim_stops_every_stream_the_vehicle_does_not_read(benchmark: Scenario) -> None:
    """Issue 14: against a mock PX4 sending PX4 SITL's API-port set (~380 frames/s here; ~220
    on the wire from real SITL after the mission's own rates), `request_streams(trim=True)`
    stops every stream the vehicle does not read, ids the dialect knows and CURRENT_MODE
    (436), which it does not, alike; the ones it reads keep coming at the rates it set."""
    from sim.autopilot import MockFleet

    clock = ScaledClock(1.0)
    frames: list[tuple[float, int]] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    async with MavlinkNetwork([f"udpin://127.0.0.1:{port}"], clock,
                              frame_sink=lambda s, d, f, t: frames.append((t, f[7] | f[8] << 8 | f[9] << 16))
                              if d == "rx" else None) as net, \
            MockFleet(benchmark, num_vehicles=1, base_port=port, clock=clock, stream_profile="sitl"):
        assert await net.wait_for_systems({1}, 5.0) == set()
        vehicle = MavlinkVehicle("uav0", 1, 1, PX4(), net, FRAME, clock)
        await asyncio.sleep(0.5)
        before = {mid for _, mid in frames}
        assert await vehicle.request_streams(trim=True) == []
        # The watch stops the rest in half-second rounds; wait for a clean 1.5 s window.
        deadline = clock.now() + 20.0
        while clock.now() < deadline:
            mark = clock.now()
            await asyncio.sleep(1.5)
            window = [mid for t, mid in frames if t >= mark]
            if set(window) <= vehicle.message_ids:
                break
        await vehicle.close()
    after = Counter(window)
    assert {mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, mavlink.MAVLINK_MSG_ID_ODOMETRY, 436} <= before
    assert set(after) <= vehicle.message_ids, sorted(set(after) - vehicle.message_ids)
    assert after[mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT] >= 15  # 20 Hz, as requested
    assert len(before - vehicle.message_ids) >= 15
