"""The mock autopilot, observed over MAVLink only (what a ground station sees).

A raw pymavlink ground station (written here, sharing nothing with fleet/) listens on a
free UDP port, as a PX4 SITL client does; the mocks run on a `ScaledClock` so whole
flights take seconds. Standard clients nobody here wrote (MAVSDK 4.x, MAVProxy) fly too.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import math
import os
import random
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fleet.cli.fly import free_base_port
from sim.autopilot import Faults, MockFleet, ScaledClock
from sim.autopilot.personality import SITL_API_PORT_RATES_HZ, StreamProfile, px4_custom_mode
from sim.scenario import Scenario
from tests.support.paths import REPO_ROOT

ROOT = REPO_ROOT
VENV_BIN = Path(sys.executable).parent
NAN = float("nan")
VELOCITY_MASK = 0x09C7
"""type_mask for velocity + yaw (positions, accelerations, yaw rate ignored): SPEC §5."""
POSITION_MASK = 0x09F8
"""type_mask for position + yaw."""


def bind_consecutive(count: int) -> list[socket.socket]:
    """`count` UDP sockets on consecutive free loopback ports (vehicle i's client port)."""
    rng = random.Random(os.getpid() ^ time.monotonic_ns())
    for _ in range(200):
        base = rng.randrange(20000, 60000 - count)
        socks: list[socket.socket] = []
        try:
            for i in range(count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
                s.bind(("127.0.0.1", base + i))
            return socks
        except OSError:
            for s in socks:
                s.close()
    raise RuntimeError("no free block of UDP ports")


def free_port() -> int:
    return bind_consecutive(1)[0].getsockname()[1]


class GroundStation:
    """A raw MAVLink client on one UDP port: records everything, waits for what it expects."""

    def __init__(self, sock: socket.socket, clock: ScaledClock, target_system: int = 1) -> None:
        self.sock = sock
        self.sock.settimeout(0.01)
        self.clock = clock
        self.target = target_system
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.mav.robust_parsing = True
        self.peer: tuple[str, int] | None = None
        self.log: list[tuple[float, Any]] = []
        """(receive time in clock seconds, message)."""
        self.last: dict[str, Any] = {}
        self.seqs: list[int] = []
        """The header sequence number of every MAVLink 2 frame received, known id or not."""

    @property
    def port(self) -> int:
        return int(self.sock.getsockname()[1])

    def _receive_once(self) -> None:
        try:
            data, self.peer = self.sock.recvfrom(65536)
        except (TimeoutError, socket.timeout):
            return
        i = 0
        while i + 5 <= len(data) and data[i] == mavlink.PROTOCOL_MARKER_V2:
            self.seqs.append(data[i + 4])
            i += mavlink.HEADER_LEN_V2 + 2 + data[i + 1]
        for m in self.mav.parse_buffer(data) or []:
            if m.get_type() == "BAD_DATA":
                continue
            self.log.append((self.clock.now(), m))
            self.last[m.get_type()] = m

    def poll(self, sim_s: float) -> None:
        end = time.monotonic() + self.clock.real_seconds(sim_s)
        while time.monotonic() < end:
            self._receive_once()

    def wait(self, kind: str, where: Callable[[Any], bool] = lambda m: True, within_s: float = 5.0) -> Any:
        """The first new `kind` message that satisfies `where`, within `within_s` clock seconds."""
        start = len(self.log)
        end = time.monotonic() + self.clock.real_seconds(within_s) + 2.0
        while time.monotonic() < end:
            self._receive_once()
            for _, m in self.log[start:]:
                if m.get_type() == kind and where(m):
                    return m
            start = len(self.log)
        raise AssertionError(f"no {kind} matching the condition within {within_s} s (clock); last: {self.last.get(kind)}")

    def connect(self) -> Any:
        return self.wait("HEARTBEAT", within_s=3.0)

    def send(self, message: Any) -> None:
        assert self.peer is not None, "no packet from the vehicle yet"
        self.sock.sendto(message.pack(self.mav), self.peer)
        self.mav.seq = (self.mav.seq + 1) % 256

    def command(self, command: int, *params: float, within_s: float = 3.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.send(self.mav.command_long_encode(self.target, 1, command, 0, *p))
        ack = self.wait("COMMAND_ACK", lambda m: m.command == command, within_s)
        assert ack.get_srcSystem() == self.target and ack.get_srcComponent() == 1
        return int(ack.result)

    def velocity(self, vn: float, ve: float, vd: float, yaw: float = 0.0, frame: int = mavlink.MAV_FRAME_LOCAL_NED,
                 mask: int = VELOCITY_MASK, target: int | None = None) -> None:
        self.send(self.mav.set_position_target_local_ned_encode(
            0, self.target if target is None else target, 1, frame, mask, 0, 0, 0, vn, ve, vd, 0, 0, 0, yaw, 0))

    def stream_velocity(self, vn: float, ve: float, vd: float, sim_s: float, rate_hz: float = 20.0, **kw: Any) -> None:
        """Send setpoints at `rate_hz` (clock) for `sim_s` clock seconds, receiving meanwhile."""
        end = self.clock.now() + sim_s
        while self.clock.now() < end:
            self.velocity(vn, ve, vd, **kw)
            self.poll(1.0 / rate_hz)

    def texts(self) -> list[str]:
        return [m.text for _, m in self.log if m.get_type() == "STATUSTEXT"]

    def mode(self) -> int:
        return int(self.wait("HEARTBEAT").custom_mode)

    def local(self) -> Any:
        return self.wait("LOCAL_POSITION_NED")


@contextlib.contextmanager
def flying(scenario: Scenario, autopilot: str = "px4", speedup: float = 20.0, k: int = 1,
           faults: dict[int, Faults] | None = None,
           stream_profile: StreamProfile = "default") -> Iterator[tuple[MockFleet, list[GroundStation]]]:
    socks = bind_consecutive(k)
    clock = ScaledClock(speedup)
    mocks = MockFleet(scenario, autopilot=autopilot, num_vehicles=k, base_port=socks[0].getsockname()[1],
                      clock=clock, faults=faults, stream_profile=stream_profile)
    try:
        with mocks.running_in_thread():
            stations = [GroundStation(s, clock, i + 1) for i, s in enumerate(socks)]
            for gs in stations:
                gs.connect()
            yield mocks, stations
    finally:
        for s in socks:
            s.close()


def home_alt_m(gs: GroundStation) -> float:
    assert gs.command(mavlink.MAV_CMD_GET_HOME_POSITION) == mavlink.MAV_RESULT_ACCEPTED
    return gs.wait("HOME_POSITION").altitude / 1000.0


def px4_airborne(gs: GroundStation, height_m: float = 5.0) -> None:
    amsl = home_alt_m(gs) + height_m
    assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
    assert gs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, amsl) == mavlink.MAV_RESULT_ACCEPTED
    gs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, within_s=3 * height_m + 5)
    gs.wait("HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(4, 3), within_s=5)


def px4_offboard(gs: GroundStation, vn: float = 0.0, ve: float = 0.0, vd: float = 0.0,
                 loss_timeout_s: float | None = 5.0) -> None:
    """Enter OFFBOARD. COM_OF_LOSS_T is raised to `loss_timeout_s` first (None: PX4's 1 s) so a
    test streaming at 20× on a busy machine is not failed over by one late setpoint."""
    if loss_timeout_s is not None:
        gs.send(gs.mav.param_set_encode(1, 1, b"COM_OF_LOSS_T", loss_timeout_s, mavlink.MAV_PARAM_TYPE_REAL32))
        gs.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OF_LOSS_T")
    gs.velocity(vn, ve, vd)
    gs.poll(0.05)
    assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mavlink.MAV_RESULT_ACCEPTED


# ---------------------------------------------------------------------------------- PX4


def test_px4_identity_capabilities_and_unknown_commands(benchmark: Scenario) -> None:
    with flying(benchmark) as (_, [gs]):
        hb = gs.last["HEARTBEAT"]
        assert (hb.autopilot, hb.type, hb.get_srcSystem(), hb.get_srcComponent()) == (12, 2, 1, 1)
        assert hb.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert hb.custom_mode == px4_custom_mode(4, 3) and not hb.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        assert gs.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
        version = gs.wait("AUTOPILOT_VERSION")
        assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        assert version.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        assert gs.command(mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == 0
        gs.wait("AUTOPILOT_VERSION")
        assert gs.command(mavlink.MAV_CMD_DO_FENCE_ENABLE, 1) == mavlink.MAV_RESULT_UNSUPPORTED
        status = gs.wait("SYS_STATUS")
        for bits in (status.onboard_control_sensors_present, status.onboard_control_sensors_health):
            assert bits & mavlink.MAV_SYS_STATUS_SENSOR_GPS
        assert gs.wait("GPS_RAW_INT").fix_type == mavlink.GPS_FIX_TYPE_3D_FIX
        gs.send(gs.mav.timesync_encode(0, 123456789))
        assert gs.wait("TIMESYNC", lambda m: m.ts1 == 123456789).tc1 > 0


def test_px4_home_and_position_from_scenario_origin(benchmark: Scenario) -> None:
    with flying(benchmark, k=2) as (_, stations):
        origin = benchmark.origin
        for i, gs in enumerate(stations):
            home = gs.wait("HOME_POSITION", within_s=4)
            x, y = benchmark.uav_start_xy_m[i]
            # Bearing 0: field +y is north, +x east; flat earth at the origin.
            assert home.latitude / 1e7 == pytest.approx(origin.latitude_deg + math.degrees(y / 6378137.0), abs=2e-7)
            lon = origin.longitude_deg + math.degrees(x / (6378137.0 * math.cos(math.radians(origin.latitude_deg))))
            assert home.longitude / 1e7 == pytest.approx(lon, abs=2e-7)
            assert home.altitude / 1000 == pytest.approx(origin.altitude_m)
            local = gs.local()
            assert (local.x, local.y, local.z) == (0.0, 0.0, 0.0)  # each vehicle's own origin at its home


def test_px4_takeoff_amsl_climbs_at_a_realistic_rate(benchmark: Scenario) -> None:
    with flying(benchmark) as (_, [gs]):
        home = home_alt_m(gs)
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED
        # param7 as metres above home (the ArduPilot meaning) is far below home AMSL: refused.
        assert gs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, 6.0) == mavlink.MAV_RESULT_DENIED
        assert gs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, home + 6.0) == mavlink.MAV_RESULT_ACCEPTED
        gs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_TAKEOFF)
        gs.wait("HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(4, 2))
        gs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, within_s=15)
        climbs = [m.vz for _, m in gs.log if m.get_type() == "LOCAL_POSITION_NED"]
        assert min(climbs) >= -2.0 and min(climbs) < -1.0  # ~1.5 m/s (MPC_TKO_SPEED), not a jump
        glob = gs.wait("GLOBAL_POSITION_INT")
        assert glob.relative_alt / 1000 == pytest.approx(6.0, abs=0.4)
        assert glob.alt / 1000 == pytest.approx(home + 6.0, abs=0.4)


def test_px4_takeoff_nan_uses_mis_takeoff_alt_set_by_param_set(benchmark: Scenario) -> None:
    with flying(benchmark) as (_, [gs]):
        gs.send(gs.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 4.0, mavlink.MAV_PARAM_TYPE_REAL32))
        echo = gs.wait("PARAM_VALUE", lambda m: m.param_id == "MIS_TAKEOFF_ALT")
        assert (echo.param_value, echo.param_type) == (4.0, mavlink.MAV_PARAM_TYPE_REAL32)
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert gs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, NAN) == 0
        gs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, within_s=15)
        assert -gs.local().z == pytest.approx(4.0, abs=0.3)


def test_px4_parameter_protocol(benchmark: Scenario) -> None:
    with flying(benchmark) as (_, [gs]):
        gs.send(gs.mav.param_request_list_encode(1, 1))
        first = gs.wait("PARAM_VALUE")
        gs.poll(0.5)
        values = {m.param_id: m for _, m in gs.log if m.get_type() == "PARAM_VALUE"}
        assert len(values) == first.param_count
        for name in ("MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_XY_VEL_MAX", "RTL_RETURN_ALT"):
            assert name in values
        assert values["COM_OF_LOSS_T"].param_value == pytest.approx(1.0)
        assert values["MPC_XY_VEL_MAX"].param_value > benchmark.flight.max_speed_mps
        # An INT32 travels bytewise (PX4): the echo carries the very same float bits.
        wire = struct.unpack("<f", struct.pack("<i", 4))[0]
        gs.send(gs.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", wire, mavlink.MAV_PARAM_TYPE_INT32))
        echo = gs.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT")
        assert echo.param_type == mavlink.MAV_PARAM_TYPE_INT32
        assert struct.pack("<f", echo.param_value) == struct.pack("<i", 4)
        index = values["RTL_RETURN_ALT"].param_index
        gs.send(gs.mav.param_request_read_encode(1, 1, b"", index))
        assert gs.wait("PARAM_VALUE", lambda m: m.param_index == index).param_id == "RTL_RETURN_ALT"


def test_px4_offboard_rejected_without_setpoints_then_flies_the_right_way(benchmark: Scenario) -> None:
    with flying(benchmark) as (mocks, [gs]):
        px4_airborne(gs)
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        start = gs.wait("GLOBAL_POSITION_INT")
        px4_offboard(gs, 3.0, -2.0, 0.0)
        gs.wait("HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(6))
        gs.stream_velocity(3.0, -2.0, 0.0, sim_s=4.0)
        local = gs.local()
        assert local.vx == pytest.approx(3.0, abs=0.3) and local.vy == pytest.approx(-2.0, abs=0.3)
        assert local.x > 8.0 and local.y / local.x == pytest.approx(-2.0 / 3.0, rel=0.1)
        end = gs.wait("GLOBAL_POSITION_INT")
        assert end.lat > start.lat and end.lon < start.lon
        assert -local.z == pytest.approx(5.0, abs=0.3)
        assert mocks.vehicles[0].snapshot()["counters"]["setpoints"] > 20


def test_px4_offboard_loss_returns_home_by_default(benchmark: Scenario) -> None:
    # COM_OBL_RC_ACT 0 (Position) needs RC; with none PX4 falls through to NAV_RCL_ACT: Return.
    with flying(benchmark, speedup=5.0) as (_, [gs]):
        px4_airborne(gs)
        px4_offboard(gs, 2.0, 0.0, 0.0, loss_timeout_s=None)
        gs.stream_velocity(2.0, 0.0, 0.0, sim_s=0.5)
        stopped = gs.clock.now()
        hb = gs.wait("HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(4, 5), within_s=4)
        assert hb is not None and gs.clock.now() - stopped >= 1.0  # COM_OF_LOSS_T
        assert any("Offboard control lost" in t for t in gs.texts())
        gs.wait("LOCAL_POSITION_NED", lambda m: m.vz < -0.5, within_s=3)  # RTL climbs first


def test_px4_offboard_loss_holds_with_com_obl_rc_act_hold(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=5.0) as (_, [gs]):
        wire = struct.unpack("<f", struct.pack("<i", 5))[0]  # 5 = Hold
        gs.send(gs.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", wire, mavlink.MAV_PARAM_TYPE_INT32))
        gs.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT")
        px4_airborne(gs)
        px4_offboard(gs, 2.0, 0.0, 0.0, loss_timeout_s=None)
        gs.stream_velocity(2.0, 0.0, 0.0, sim_s=0.5)
        gs.wait("HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(4, 3), within_s=4)
        gs.poll(2.0)
        assert abs(gs.local().vx) < 0.2  # holding


def test_px4_offboard_loss_action_follows_com_obl_rc_act(benchmark: Scenario) -> None:
    with flying(benchmark) as (_, [gs]):
        wire = struct.unpack("<f", struct.pack("<i", 4))[0]  # 4 = Land
        gs.send(gs.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", wire, mavlink.MAV_PARAM_TYPE_INT32))
        gs.wait("PARAM_VALUE", lambda m: m.param_id == "COM_OBL_RC_ACT")
        px4_airborne(gs)
        px4_offboard(gs, loss_timeout_s=None)
        gs.wait("HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(4, 6), within_s=4)
        gs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_LANDING)


def test_px4_body_frame_velocity_and_position_setpoints(benchmark: Scenario) -> None:
    with flying(benchmark) as (_, [gs]):
        px4_airborne(gs)
        east = math.pi / 2
        gs.velocity(0, 0, 0, yaw=east)
        px4_offboard(gs)
        gs.stream_velocity(0.0, 0.0, 0.0, sim_s=3.0, yaw=east)
        assert gs.wait("ATTITUDE").yaw == pytest.approx(east, abs=0.05)
        # Body forward = east now.
        gs.stream_velocity(2.0, 0.0, 0.0, sim_s=3.0, yaw=east, frame=mavlink.MAV_FRAME_BODY_NED)
        local = gs.local()
        assert local.vy == pytest.approx(2.0, abs=0.3) and abs(local.vx) < 0.3
        # Velocity bits set, position bits clear: fly to a position, fields under set bits ignored.
        end = gs.clock.now() + 12.0
        while gs.clock.now() < end:
            gs.send(gs.mav.set_position_target_local_ned_encode(
                0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, POSITION_MASK, -4.0, 3.0, -7.0, 99.0, 99.0, 99.0, 0, 0, 0, east, 0))
            gs.poll(0.05)
        local = gs.local()
        assert (local.x, local.y, local.z) == pytest.approx((-4.0, 3.0, -7.0), abs=0.5)


def test_px4_rtl_climbs_returns_lands_and_disarms(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=30.0) as (_, [gs]):
        gs.send(gs.mav.param_set_encode(1, 1, b"RTL_RETURN_ALT", 10.0, mavlink.MAV_PARAM_TYPE_REAL32))
        gs.wait("PARAM_VALUE", lambda m: m.param_id == "RTL_RETURN_ALT")
        px4_airborne(gs, 4.0)
        px4_offboard(gs, 4.0, 0.0, 0.0)
        gs.stream_velocity(4.0, 0.0, 0.0, sim_s=4.0)
        assert gs.local().x > 10.0
        assert gs.command(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH) == 0
        gs.wait("HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(4, 5))
        gs.wait("LOCAL_POSITION_NED", lambda m: m.z < -9.7, within_s=10)
        gs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_LANDING, within_s=20)
        at_landing = gs.local()
        assert math.hypot(at_landing.x, at_landing.y) < 1.0
        gs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND, within_s=30)
        gs.wait("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, within_s=5)
        assert "Disarmed by landing\t" in gs.texts()


def test_px4_land_and_hold_via_do_set_mode(benchmark: Scenario) -> None:
    with flying(benchmark) as (_, [gs]):
        px4_airborne(gs, 3.0)
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 6) == 0  # AUTO.LAND
        gs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_LANDING)
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 3) == 0  # AUTO.LOITER stops the descent
        gs.poll(1.0)
        z = gs.local().z
        gs.poll(2.0)
        assert gs.local().z == pytest.approx(z, abs=0.1) and z < -1.0
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 1, 0) == mavlink.MAV_RESULT_DENIED  # MANUAL, no RC
        assert gs.command(mavlink.MAV_CMD_NAV_LAND) == 0
        gs.wait("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, within_s=15)


def test_set_message_interval_changes_the_rate(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=5.0) as (_, [gs]):
        gid = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
        assert gs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, gid, 500_000) == 0  # 2 Hz
        gs.poll(0.5)
        t0, n0 = gs.clock.now(), len(gs.log)
        gs.poll(5.0)
        count = sum(1 for _, m in gs.log[n0:] if m.get_type() == "GLOBAL_POSITION_INT")
        assert 7 <= count <= 13  # 2 Hz over 5 s
        assert gs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, gid, -1) == 0
        gs.poll(0.5)
        n1 = len(gs.log)
        gs.poll(2.0)
        assert not any(m.get_type() == "GLOBAL_POSITION_INT" for _, m in gs.log[n1:])
        assert gs.clock.now() > t0


def test_px4_sitl_profile_streams_what_px4_sitl_sends_on_its_api_port_and_each_can_stop(benchmark: Scenario) -> None:
    """Issue 14: with stream_profile 'sitl' a mock PX4 sends PX4 SITL's API-port set (HIGHRES_IMU and
    ATTITUDE_QUATERNION at 50 Hz, ODOMETRY at 30, ...: `SITL_API_PORT_RATES_HZ`), several times
    the default set; SET_MESSAGE_INTERVAL −1 stops any of them, CURRENT_MODE (unknown to the
    dialect) included, as PX4 does."""
    with flying(benchmark, speedup=1.0, stream_profile="sitl") as (_, [gs]):
        start, t0 = len(gs.log), gs.clock.now()
        gs.poll(3.0)
        window = gs.clock.now() - t0
        counts = Counter(m.get_msgId() for _, m in gs.log[start:])
        # At most one per 20 ms tick, and a late tick (a busy machine) skips rather than bursts.
        for mid, hz in SITL_API_PORT_RATES_HZ.items():
            assert counts[mid] >= max(1, int(0.25 * min(hz, 50.0) * window)), (mid, counts[mid])
        assert sum(counts.values()) / window > 120.0
        highres, odometry = mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, mavlink.MAVLINK_MSG_ID_ODOMETRY
        for mid in (highres, odometry, 436):
            assert gs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, -1) == mavlink.MAV_RESULT_ACCEPTED
        gs.poll(0.5)
        start = len(gs.log)
        gs.poll(2.0)
        after = Counter(m.get_msgId() for _, m in gs.log[start:])
        assert after[highres] == after[odometry] == after[436] == 0
        assert after[mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION] > 0
    with pytest.raises(ValueError, match="streams only what a client asks for"):
        MockFleet(benchmark, autopilot="ardupilot", stream_profile="sitl")


def test_frames_for_another_system_are_ignored_and_counted(benchmark: Scenario) -> None:
    with flying(benchmark) as (mocks, [gs]):
        gs.send(gs.mav.command_long_encode(7, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        gs.poll(0.5)
        assert not any(m.get_type() == "COMMAND_ACK" for _, m in gs.log)
        assert mocks.vehicles[0].snapshot()["drops"]["wrong_target"] == 1
        assert not gs.wait("HEARTBEAT").base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_set_mode_message_and_command_int_are_answered(benchmark: Scenario) -> None:
    with flying(benchmark) as (_, [gs]):
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        gs.send(gs.mav.command_int_encode(1, 1, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, 0, 1, 4, 2, 0, 0, 0, 0.0))
        assert gs.wait("COMMAND_ACK", lambda m: m.command == mavlink.MAV_CMD_DO_SET_MODE).result == 0
        gs.wait("HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(4, 2))  # AUTO.TAKEOFF
        gs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, within_s=10)
        gs.send(gs.mav.set_mode_encode(1, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, px4_custom_mode(4, 5)))
        assert gs.wait("COMMAND_ACK", lambda m: m.command == mavlink.MAVLINK_MSG_ID_SET_MODE).result == 0
        gs.wait("HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(4, 5))  # AUTO.RTL


def test_gcs_link_streams_to_a_second_ground_station(benchmark: Scenario) -> None:
    client, gcs = bind_consecutive(1)[0], bind_consecutive(1)[0]
    clock = ScaledClock(10.0)
    mocks = MockFleet(benchmark, num_vehicles=1, base_port=client.getsockname()[1], clock=clock,
                      gcs=("127.0.0.1", gcs.getsockname()[1]))
    try:
        with mocks.running_in_thread():
            api, station = GroundStation(client, clock), GroundStation(gcs, clock)
            api.connect()
            assert station.connect().get_srcSystem() == 1
            assert station.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0  # the GCS commands too
            api.wait("HEARTBEAT", lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
    finally:
        client.close()
        gcs.close()


def test_px4_disarms_when_left_armed_on_the_ground(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=20.0) as (_, [gs]):
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        armed_at = gs.clock.now()
        gs.wait("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, within_s=14)
        assert gs.clock.now() - armed_at >= 9.5  # COM_DISARM_PRFLT = 10 s


# ---------------------------------------------------------------------------------- ArduPilot


def test_ardupilot_guided_sequence_with_estimator_delay_and_guid_timeout(benchmark: Scenario) -> None:
    with flying(benchmark, autopilot="ardupilot", speedup=10.0) as (_, [gs]):
        hb = gs.last["HEARTBEAT"]
        assert (hb.autopilot, hb.type) == (mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 2)
        gs.poll(0.5)
        assert {m.get_type() for _, m in gs.log} <= {"HEARTBEAT", "STATUSTEXT"}  # nothing streams unasked
        for mid in (mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT):
            assert gs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 100_000) == 0
        # The estimator needs a few seconds after boot: no GUIDED, no arming, and it says why.
        assert gs.clock.now() < 4.0
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == mavlink.MAV_RESULT_FAILED
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_FAILED
        assert any(t.startswith("Arm: ") for t in gs.texts())
        assert any(t.startswith("PreArm: ") for t in gs.texts())
        ready = mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_VELOCITY_HORIZ
        gs.wait("EKF_STATUS_REPORT", lambda m: m.flags & ready == ready, within_s=8)
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == 0  # GUIDED
        assert gs.mode() == 4
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert gs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0) == 0  # metres above home
        gs.wait("LOCAL_POSITION_NED", lambda m: m.z < -4.9, within_s=8)
        gs.stream_velocity(0.0, 2.0, 0.0, sim_s=3.0, rate_hz=5.0)
        moving = gs.local()
        assert moving.vy == pytest.approx(2.0, abs=0.3)
        last_sent = gs.clock.now()
        stopped = gs.wait("LOCAL_POSITION_NED", lambda m: abs(m.vy) < 0.1, within_s=6)
        assert gs.clock.now() - last_sent >= 3.0  # GUID_TIMEOUT, then stop
        assert stopped.y > moving.y
        assert gs.command(mavlink.MAV_CMD_NAV_LAND) == 0
        gs.wait("HEARTBEAT", lambda m: m.custom_mode == 9)
        gs.wait("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, within_s=20)


def test_ardupilot_streams_on_request_data_stream_and_params_c_cast(benchmark: Scenario) -> None:
    with flying(benchmark, autopilot="ardupilot", speedup=5.0) as (_, [gs]):
        gs.send(gs.mav.request_data_stream_encode(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 4, 1))
        gs.wait("GLOBAL_POSITION_INT")
        gs.send(gs.mav.param_request_read_encode(1, 1, b"GUID_TIMEOUT", -1))
        assert gs.wait("PARAM_VALUE", lambda m: m.param_id == "GUID_TIMEOUT").param_value == pytest.approx(3.0)
        gs.send(gs.mav.param_set_encode(1, 1, b"RTL_ALT", 2000.0, mavlink.MAV_PARAM_TYPE_INT32))
        echo = gs.wait("PARAM_VALUE", lambda m: m.param_id == "RTL_ALT")
        assert (echo.param_value, echo.param_type) == (2000.0, mavlink.MAV_PARAM_TYPE_INT32)
        for name in ("WPNAV_SPEED", "DISARM_DELAY"):
            gs.send(gs.mav.param_request_read_encode(1, 1, name.encode(), -1))
            gs.wait("PARAM_VALUE", lambda m, name=name: m.param_id == name)


def test_ardupilot_disarms_after_ten_seconds_armed_on_the_ground(benchmark: Scenario) -> None:
    with flying(benchmark, autopilot="ardupilot", speedup=20.0) as (_, [gs]):
        gs.wait("HEARTBEAT", lambda m: m.system_status == mavlink.MAV_STATE_STANDBY, within_s=8)
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == 0
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        armed_at = gs.clock.now()
        gs.wait("HEARTBEAT", lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        gs.wait("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, within_s=14)
        assert gs.clock.now() - armed_at >= 9.5  # DISARM_DELAY


# ---------------------------------------------------------------------------------- firmware behaviours (issue 10)


def full_texts(gs: GroundStation) -> list[str]:
    """STATUSTEXTs put back together from PX4's chunks (same id, chunk_seq 0, 1, ...)."""
    chunks: dict[int, list[str]] = {}
    for _, m in gs.log:
        if m.get_type() == "STATUSTEXT":
            chunks.setdefault(m.id, []).append(m.text)
    return ["".join(parts) for parts in chunks.values()]


def set_param(gs: GroundStation, name: str, value: float, param_type: int = mavlink.MAV_PARAM_TYPE_REAL32) -> Any:
    gs.send(gs.mav.param_set_encode(gs.target, 1, name.encode(), value, param_type))
    return gs.wait("PARAM_VALUE", lambda m: m.param_id == name)


def test_px4_offboard_needs_a_setpoint_within_com_of_loss_t(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=5.0) as (_, [gs]):
        px4_airborne(gs)
        gs.velocity(0.0, 0.0, 0.0)
        gs.poll(1.5)  # older than COM_OF_LOSS_T = 1 s: offboardCheck.cpp's data_is_recent is false
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        gs.velocity(0.0, 0.0, 0.0)  # one fresh setpoint is enough: no "stream for a second first"
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mavlink.MAV_RESULT_ACCEPTED


def test_px4_returns_to_offboard_on_disarm_and_refuses_to_arm_without_setpoints(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=20.0) as (_, [gs]):
        px4_airborne(gs, 2.0)
        px4_offboard(gs)
        gs.stream_velocity(0.0, 0.0, 0.0, sim_s=1.0)
        assert gs.command(mavlink.MAV_CMD_NAV_LAND) == 0  # LAND prevents arming: not the mode after disarm
        disarmed = gs.wait("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, within_s=20)
        assert disarmed.custom_mode == px4_custom_mode(6)  # sits disarmed in OFFBOARD
        gs.poll(2.0)
        assert gs.mode() == px4_custom_mode(6)  # and no failsafe moves it while disarmed
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        assert "Arming denied: Resolve system health failures first\t" in full_texts(gs)
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4, 3) == 0  # AUTO.LOITER
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_ACCEPTED


def test_px4_long_statustext_comes_in_50_character_chunks_of_one_id(benchmark: Scenario) -> None:
    with flying(benchmark) as (_, [gs]):
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0  # any mode while disarmed
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        gs.poll(0.2)
        chunks = [m for _, m in gs.log if m.get_type() == "STATUSTEXT" and m.text.startswith(("Arming", "t\t"))]
        assert [(m.chunk_seq, m.text) for m in chunks] == [
            (0, "Arming denied: Resolve system health failures firs"), (1, "t\t")]
        assert chunks[0].id == chunks[1].id
        short = [m for _, m in gs.log if m.get_type() == "STATUSTEXT" and m.id != chunks[0].id]
        assert all(m.chunk_seq == 0 for m in short)


def test_px4_resets_home_at_arming(benchmark: Scenario) -> None:
    # The altitude estimate drifts as a reused SITL's did, so the home read before arming is stale.
    with flying(benchmark, speedup=20.0, faults={0: Faults(altitude_drift_mps=0.2)}) as (_, [gs]):
        read_at, before = gs.clock.now(), home_alt_m(gs)
        gs.poll(6.0)
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        armed_at = gs.clock.now()
        after = gs.wait("HOME_POSITION", lambda m: abs(m.altitude / 1000.0 - before) > 0.5, within_s=4)
        assert after.altitude / 1000.0 - before == pytest.approx(0.2 * (armed_at - read_at), abs=0.3)
        # param7 from the stale home asks for ~1.2 m less than from the fresh one.
        assert gs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, 0, 0, before + 5.0) == 0
        gs.wait("EXTENDED_SYS_STATE", lambda m: m.landed_state == mavlink.MAV_LANDED_STATE_IN_AIR, within_s=15)
        reached = gs.wait("GLOBAL_POSITION_INT").relative_alt / 1000.0
        assert reached == pytest.approx(5.0 - (after.altitude / 1000.0 - before), abs=0.3)


def test_px4_sends_ids_the_dialect_lacks_with_valid_headers(benchmark: Scenario) -> None:
    from pymavlink.dialects.v20 import development
    from pymavlink.generator.mavcrc import x25crc

    with flying(benchmark, speedup=5.0) as (_, [gs]):
        gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)  # its texts bring EVENTs
        start = len(gs.log)
        gs.poll(4.0)
        got = [m for _, m in gs.log[start:]]
        foreign = [bytes(m.get_msgbuf()) for m in got if m.get_type().startswith("UNKNOWN_")]
        assert 0.06 < len(foreign) / len(got) < 0.15  # ~10 %, like PX4 SITL's API link
        every = [bytes(m.get_msgbuf()) for _, m in gs.log if m.get_type().startswith("UNKNOWN_")]
        by_id = {int.from_bytes(f[7:10], "little"): f for f in every}
        assert {410, 411, 436} <= set(by_id)
        frame = by_id[410]
        crc = x25crc(frame[1:-2])
        crc.accumulate([160])  # EVENT's CRC extra (common.xml)
        assert frame[-2:] == struct.pack("<H", crc.crc) and frame[5:7] == bytes([1, 1])
        # A dialect that knows CURRENT_MODE decodes it, CRC and all.
        decoder = development.MAVLink(None)
        assert decoder.decode(bytearray(by_id[436])).custom_mode == px4_custom_mode(4, 3)


def test_px4_prearm_bit_in_health_only_and_ardupilot_in_present(benchmark: Scenario) -> None:
    prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
    with flying(benchmark) as (_, [gs]):
        status = gs.wait("SYS_STATUS")
        assert not status.onboard_control_sensors_present & prearm and not status.onboard_control_sensors_enabled & prearm
        assert status.onboard_control_sensors_health & prearm  # armable
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0  # OFFBOARD, no setpoints: not armable
        gs.wait("SYS_STATUS", lambda m: not m.onboard_control_sensors_health & prearm)
    with flying(benchmark, autopilot="ardupilot", speedup=10.0) as (_, [gs]):
        assert gs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_SYS_STATUS, 200_000) == 0
        early = gs.wait("SYS_STATUS")
        assert early.onboard_control_sensors_present & prearm and not early.onboard_control_sensors_health & prearm
        gs.wait("SYS_STATUS", lambda m: m.onboard_control_sensors_health & prearm, within_s=8)


def ardupilot_ready(gs: GroundStation, *mids: int) -> None:
    for mid in (mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, *mids):
        assert gs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 100_000) == 0
    gs.wait("EKF_STATUS_REPORT", lambda m: m.flags & mavlink.EKF_POS_HORIZ_ABS, within_s=8)


def test_ardupilot_boots_in_stabilize_and_stays_in_land_after_landing(benchmark: Scenario) -> None:
    with flying(benchmark, autopilot="ardupilot", speedup=20.0) as (_, [gs]):
        assert gs.last["HEARTBEAT"].custom_mode == 0  # STABILIZE
        ardupilot_ready(gs)
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == 0
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert gs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.0) == 0
        gs.wait("LOCAL_POSITION_NED", lambda m: m.z < -1.9, within_s=8)
        assert gs.command(mavlink.MAV_CMD_NAV_LAND) == 0
        landed = gs.wait("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED, within_s=20)
        assert landed.custom_mode == 9  # LAND, not back to where it was
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_FAILED
        assert "Arm: LAND mode not armable" in gs.texts()
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 17) == 0  # BRAKE, as MAVSDK's hold
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_FAILED
        assert "Arm: BRAKE mode not armable" in gs.texts()


def test_ardupilot_rejects_a_takeoff_once_one_has_started(benchmark: Scenario) -> None:
    with flying(benchmark, autopilot="ardupilot", speedup=10.0) as (_, [gs]):
        ardupilot_ready(gs)
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == 0
        assert gs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0) == mavlink.MAV_RESULT_FAILED  # not armed
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert gs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0) == 0
        # The repeat of a takeoff whose ACK was lost: land_complete is already false.
        assert gs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0) == mavlink.MAV_RESULT_FAILED
        gs.wait("LOCAL_POSITION_NED", lambda m: m.z < -2.0, within_s=8)
        assert gs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 8.0) == mavlink.MAV_RESULT_FAILED
        gs.wait("LOCAL_POSITION_NED", lambda m: m.z < -4.9, within_s=8)  # the first one goes on


def test_ardupilot_ekf_start_up_time_is_an_option(benchmark: Scenario) -> None:
    sock = bind_consecutive(1)[0]
    clock = ScaledClock(20.0)
    try:
        with MockFleet(benchmark, autopilot="ardupilot", num_vehicles=1, base_port=sock.getsockname()[1],
                       clock=clock, ekf_startup_s=30.0).running_in_thread():
            gs = GroundStation(sock, clock)
            gs.connect()
            assert gs.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 500_000) == 0
            assert gs.wait("EKF_STATUS_REPORT").flags == 0xA7  # constant position mode, as SITL before GPS
            gs.poll(10.0)
            assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_FAILED
            ready = gs.wait("EKF_STATUS_REPORT", lambda m: m.flags & mavlink.EKF_POS_HORIZ_ABS, within_s=30)
            assert ready is not None and gs.clock.now() >= 29.5
            assert "EKF3 IMU0 is using GPS" in gs.texts()
    finally:
        sock.close()


def connect_when_open(port: int, within_s: float) -> socket.socket:
    """A TCP connection to 127.0.0.1:port, retried while it is refused (real seconds)."""
    deadline = time.monotonic() + within_s
    while True:
        try:
            return socket.create_connection(("127.0.0.1", port), timeout=2.0)
        except ConnectionRefusedError:
            assert time.monotonic() < deadline, f"TCP port {port} never opened"
            time.sleep(0.05)


def test_ardupilot_serves_sitl_tcp_ports_opening_late(benchmark: Scenario) -> None:
    base = free_base_port(2, stride=10, tcp=True)
    clock = ScaledClock(5.0)
    with MockFleet(benchmark, autopilot="ardupilot", num_vehicles=2, base_port=base, clock=clock,
                   tcp=True, open_after_s=3.0).running_in_thread():
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(("127.0.0.1", base + 10), timeout=2.0).close()
        conn = connect_when_open(base + 10, within_s=10.0)
        assert clock.now() >= 3.0
        with conn:
            conn.settimeout(5.0)
            mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
            messages: list[Any] = []
            while not any(m.get_type() == "HEARTBEAT" for m in messages):
                messages += mav.parse_buffer(conn.recv(4096)) or []
            heartbeat = next(m for m in messages if m.get_type() == "HEARTBEAT")
            assert heartbeat.get_srcSystem() == 2 and heartbeat.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
            # Two frames in one write, as a TCP stream may carry them: both are answered.
            conn.sendall(mav.command_long_encode(2, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0).pack(mav)
                         + mav.command_long_encode(2, 1, mavlink.MAV_CMD_DO_FENCE_ENABLE, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav))
            acks: dict[int, int] = {}
            while len(acks) < 2:
                for m in mav.parse_buffer(conn.recv(4096)) or []:
                    if m.get_type() == "COMMAND_ACK":
                        acks[m.command] = m.result
            assert acks == {mavlink.MAV_CMD_REQUEST_MESSAGE: 0, mavlink.MAV_CMD_DO_FENCE_ENABLE: mavlink.MAV_RESULT_UNSUPPORTED}


def _max_horizontal_accel(log: list[tuple[float, Any]], since: int) -> float:
    """The largest mean acceleration over 0.3 s windows (shorter ones see the tick's jitter)."""
    samples = [m for _, m in log[since:] if m.get_type() == "LOCAL_POSITION_NED"]
    best = 0.0
    for i, a in enumerate(samples):
        b = next((b for b in samples[i:] if b.time_boot_ms - a.time_boot_ms >= 300), None)
        if b is not None:
            best = max(best, math.hypot(b.vx - a.vx, b.vy - a.vy) / ((b.time_boot_ms - a.time_boot_ms) / 1000.0))
    return best


def test_ardupilot_guided_accelerates_within_wpnav_accel_and_obeys_it_when_set(benchmark: Scenario) -> None:
    with flying(benchmark, autopilot="ardupilot", speedup=10.0) as (_, [gs]):
        ardupilot_ready(gs)
        gs.send(gs.mav.param_request_read_encode(1, 1, b"WPNAV_ACCEL", -1))
        assert gs.wait("PARAM_VALUE", lambda m: m.param_id == "WPNAV_ACCEL").param_value == 250.0  # cm/s², ArduCopter's default
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == 0
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert gs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == 0
        gs.wait("LOCAL_POSITION_NED", lambda m: m.z < -2.9, within_s=8)
        start = len(gs.log)
        gs.stream_velocity(8.0, 0.0, 0.0, sim_s=4.0, rate_hz=10.0)
        assert _max_horizontal_accel(gs.log, start) == pytest.approx(2.5, abs=0.25)
        set_param(gs, "WPNAV_ACCEL", 100.0)
        start = len(gs.log)
        gs.stream_velocity(-8.0, 0.0, 0.0, sim_s=4.0, rate_hz=10.0)
        assert _max_horizontal_accel(gs.log, start) == pytest.approx(1.0, abs=0.15)


def test_px4_exposes_its_offboard_and_flight_task_limits(benchmark: Scenario) -> None:
    with flying(benchmark) as (_, [gs]):
        defaults = {"MPC_TILTMAX_AIR": 45.0, "MPC_ACC_HOR": 3.0, "MPC_ACC_HOR_MAX": 5.0, "MPC_JERK_MAX": 8.0,
                    "RTL_RETURN_ALT": 30.0}
        for name, value in defaults.items():
            gs.send(gs.mav.param_request_read_encode(1, 1, name.encode(), -1))
            assert gs.wait("PARAM_VALUE", lambda m, name=name: m.param_id == name).param_value == pytest.approx(value)


def test_mock_flies_the_scenario_response_model_with_a_set_limit_replacing_its_own(benchmark: Scenario) -> None:
    from sim.dynamics import PRESETS, respond, rest_state

    scenario = dataclasses.replace(benchmark, dynamics=PRESETS["ardupilot"])
    with flying(scenario, autopilot="ardupilot", speedup=10.0) as (_, [gs]):
        ardupilot_ready(gs)
        assert gs.command(mavlink.MAV_CMD_DO_SET_MODE, 1, 4) == 0
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert gs.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3.0) == 0
        gs.wait("LOCAL_POSITION_NED", lambda m: m.z < -2.9, within_s=8)
        gs.stream_velocity(0.0, 6.0, 0.0, sim_s=3.0, rate_hz=10.0)
        flown = gs.local()
        # The same model stepped offline: a 6 m/s step for 3 s from hover.
        state = rest_state(np.zeros(2), (), PRESETS["ardupilot"], 0.02)
        for _ in range(150):
            state = respond(state, np.array([0.0, 6.0]), PRESETS["ardupilot"], 0.02)
        assert flown.vy == pytest.approx(float(state.velocity_mps[1]), abs=0.5)
        start = len(gs.log)
        gs.stream_velocity(0.0, 6.0, 0.0, sim_s=1.0, rate_hz=10.0)
        assert _max_horizontal_accel(gs.log, start) < 0.5  # at speed: nothing to accelerate
        set_param(gs, "WPNAV_ACCEL", 120.0)
        start = len(gs.log)
        gs.stream_velocity(0.0, 0.0, 0.0, sim_s=4.0, rate_hz=10.0)
        assert _max_horizontal_accel(gs.log, start) == pytest.approx(1.2, abs=0.15)  # not the preset's 2.38


# ---------------------------------------------------------------------------------- faults


def _seq_loss(seqs: list[int], since: int) -> float:
    """Fraction of frames missing, from the gaps in the frames' header sequence numbers
    (every frame's: PX4 sends ids pymavlink decodes without a header)."""
    seqs = seqs[since:]
    expected = sum((b - a) % 256 for a, b in zip(seqs, seqs[1:]))
    return 1.0 - (len(seqs) - 1) / expected


def test_packet_loss_measured_matches_the_configured_rate(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=2.0) as (mocks, [gs]):
        gs.poll(0.5)
        assert _seq_loss(gs.seqs, 0) == pytest.approx(0.0, abs=0.01)
        mocks.set_faults(0, Faults(packet_loss=0.3))
        gs.poll(0.2)
        start = len(gs.seqs)
        gs.poll(5.0)
        assert len(gs.seqs) - start > 300
        assert _seq_loss(gs.seqs, start) == pytest.approx(0.3, abs=0.06)
        # Uplink too: of 200 commands about 30 % are lost before the vehicle sees them.
        for _ in range(200):
            gs.send(gs.mav.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1))
        gs.poll(1.0)
        link = mocks.vehicles[0].snapshot()["links"][0]
        assert link["rx_lost"] / (link["rx_lost"] + link["rx"]) == pytest.approx(0.3, abs=0.1)


def test_latency_delays_both_directions(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=1.0, faults={0: Faults(latency_s=0.15)}) as (_, [gs]):
        round_trips = []
        for k in range(5):
            sent = gs.clock.now()
            gs.send(gs.mav.timesync_encode(0, 1000 + k))
            gs.wait("TIMESYNC", lambda m, k=k: m.ts1 == 1000 + k)
            round_trips.append(gs.clock.now() - sent)
        assert min(round_trips) >= 0.29  # 2 × 150 ms one way (a lower bound: never asserts speed)


def test_link_cut_and_restore(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=10.0) as (mocks, [gs]):
        now = gs.clock.now()
        mocks.set_faults(0, Faults(link_cut_s=(now + 1.0, now + 4.0)))
        gs.poll(1.5)
        silent_from = len(gs.log)
        gs.send(gs.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0))
        gs.poll(2.0)
        assert len(gs.log) == silent_from  # nothing in either direction
        gs.wait("HEARTBEAT", within_s=3.0)
        assert gs.clock.now() >= now + 4.0
        assert not gs.last["HEARTBEAT"].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED  # the cut ate the command
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        link = mocks.vehicles[0].snapshot()["links"][0]
        assert link["rx_cut"] == 1 and link["tx_cut"] > 10


def test_gps_loss_drops_the_fix_and_refuses_arming(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=10.0) as (mocks, [gs]):
        mocks.set_faults(0, Faults(gps_loss_s=gs.clock.now()))
        gps = gs.wait("GPS_RAW_INT", lambda m: m.fix_type < mavlink.GPS_FIX_TYPE_2D_FIX)
        assert gps.satellites_visible == 0
        status = gs.wait("SYS_STATUS")
        assert status.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_SENSOR_GPS
        assert not status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_GPS
        assert not status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_PREARM_CHECK
        assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        assert any("Arming denied" in t for t in gs.texts())


def test_gps_loss_in_flight_lands(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=20.0) as (mocks, [gs]):
        px4_airborne(gs, 3.0)
        mocks.set_faults(0, Faults(gps_loss_s=gs.clock.now()))
        gs.wait("HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(4, 6))
        assert any("GPS fix lost" in t for t in gs.texts())


def test_wind_drifts_a_hovering_vehicle(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=20.0, faults={0: Faults(wind_ne_mps=(1.0, -0.5))}) as (_, [gs]):
        px4_airborne(gs, 3.0)
        before = gs.local()
        gs.poll(4.0)
        after = gs.local()
        # Drift over the time the two messages were stamped with, not the time we polled:
        # on a loaded machine the socket may hand us a message a few ticks old.
        elapsed_s = (after.time_boot_ms - before.time_boot_ms) / 1000.0
        assert elapsed_s > 2.0
        assert after.x - before.x == pytest.approx(1.0 * elapsed_s, abs=0.3)
        assert after.y - before.y == pytest.approx(-0.5 * elapsed_s, abs=0.2)
        assert (after.vx, after.vy) == pytest.approx((1.0, -0.5), abs=0.05)


def test_drain_factor_speeds_battery_use(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=20.0, k=2, faults={1: Faults(battery_drain_factor=4.0)}) as (_, stations):
        for gs in stations:
            assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0

        def poll_for(seconds: float) -> None:
            end = stations[0].clock.now() + seconds
            while stations[0].clock.now() < end:
                for gs in stations:
                    gs.poll(0.05)

        # Both over one window that starts once both report armed and ends before PX4's
        # auto-disarm on the ground (~10 s after each arm): on a loaded machine the second arm
        # lands noticeably later in simulated time, which a count from each arm would include.
        def armed(gs: Any) -> bool:
            heartbeat = gs.last.get("HEARTBEAT")
            return heartbeat is not None and bool(heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

        while not all(armed(gs) for gs in stations):
            poll_for(0.1)
        poll_for(1.0)  # a BATTERY_STATUS from each after both arms
        start = [gs.last["BATTERY_STATUS"].energy_consumed for gs in stations]
        poll_for(7.0)
        used = [(gs.last["BATTERY_STATUS"].energy_consumed - e) * 100.0 for gs, e in zip(stations, start)]  # hJ → J
        hover_w = 79.86 + 88.63  # P(0) of Eq. 3: blade profile + induced power
        assert used[0] == pytest.approx(hover_w * 7.0, rel=0.25)
        assert used[1] / used[0] == pytest.approx(4.0, rel=0.15)


def test_low_battery_failsafe_returns_home(benchmark: Scenario) -> None:
    # 100 kJ at ~170 W and drain 40: critical (7 % left) after ~14 s of hover.
    with flying(benchmark, speedup=30.0, faults={0: Faults(battery_drain_factor=40.0)}) as (_, [gs]):
        px4_airborne(gs, 3.0)
        gs.wait("HEARTBEAT", lambda m: m.custom_mode == px4_custom_mode(4, 5), within_s=20)
        texts = gs.texts()
        assert any("Low battery" in t for t in texts) and any("Critical battery" in t for t in texts)
        battery = gs.wait("BATTERY_STATUS")
        assert battery.battery_remaining <= 7 and battery.charge_state == mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL
        status = gs.wait("SYS_STATUS")
        assert status.battery_remaining <= 7 and status.voltage_battery < 14500


# ---------------------------------------------------------------------------------- scale


@pytest.mark.slow
def test_one_process_serves_twenty_vehicles(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=2.0, k=20) as (_, stations):
        for i, gs in enumerate(stations):
            hb = gs.last["HEARTBEAT"]
            assert hb.get_srcSystem() == i + 1 and hb.autopilot == 12
        for gs in stations:
            assert gs.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        for gs in stations:
            gs.wait("HEARTBEAT", lambda m: m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        assert stations[19].command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0
        stations[19].wait("HEARTBEAT", lambda m: not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        assert stations[18].wait("HEARTBEAT").base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_a_shard_of_mocks_is_the_fleets_vehicles_from_first_vehicle_on_with_ids_from_one(benchmark: Scenario) -> None:
    """issue 14: a fleet past MAVLink's 8-bit ids runs as shards; shard vehicles 2..4 of a
    five-vehicle fleet stand where the whole fleet's 2..4 stand, with system ids 1..3."""
    whole = MockFleet(benchmark, num_vehicles=5)
    shard = MockFleet(benchmark, num_vehicles=3, first_vehicle=2)
    assert [v.system_id for v in shard.vehicles] == [1, 2, 3]
    for mine, theirs in zip(shard.vehicles, whole.vehicles[2:]):
        assert mine.snapshot()["position_ned_m"] == theirs.snapshot()["position_ned_m"]
        assert (mine.home_lat_deg, mine.home_lon_deg) == (theirs.home_lat_deg, theirs.home_lon_deg)
    assert (shard.vehicles[0].home_lat_deg, shard.vehicles[0].home_lon_deg) != (
        whole.vehicles[0].home_lat_deg, whole.vehicles[0].home_lon_deg)
    with pytest.raises(ValueError, match="first_vehicle"):
        MockFleet(benchmark, num_vehicles=3, first_vehicle=-1)


# ---------------------------------------------------------------------------------- fuzz


def _fuzz_frames(gs: GroundStation, rng: random.Random, count: int) -> tuple[list[bytes], dict[str, int]]:
    """`count` malformed or forbidden frames, one per datagram, by category."""
    mav = gs.mav
    south = (-5.0, 0.0, 0.0)  # what any wrongly accepted setpoint would do: fly south fast

    def valid() -> bytes:
        kind = rng.randrange(3)
        if kind == 0:
            msg = mav.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, 148, 0, 0, 0, 0, 0, 0)
        elif kind == 1:
            msg = mav.param_request_read_encode(1, 1, b"MPC_XY_VEL_MAX", -1)
        else:
            msg = mav.set_position_target_local_ned_encode(0, 1, 1, 1, VELOCITY_MASK, 0, 0, 0, *south, 0, 0, 0, 0, 0)
        return bytes(msg.pack(mav))

    frames: list[bytes] = []
    counts = dict.fromkeys(("random", "bad_crc", "truncated", "wrong_length", "unknown_id", "wrong_target", "nan_setpoint"), 0)
    kinds = list(counts)
    for _ in range(count):
        kind = rng.choice(kinds)
        counts[kind] += 1
        if kind == "random":
            frame = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
        elif kind == "bad_crc":
            frame = bytearray(valid())
            frame[-1] ^= 1 + rng.randrange(255)
        elif kind == "truncated":
            whole = valid()
            frame = whole[: rng.randrange(1, len(whole))]
        elif kind == "wrong_length":
            frame = bytearray(valid())
            frame[1] = (frame[1] + rng.randrange(1, 255)) % 256
        elif kind == "unknown_id":
            payload = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40)))
            frame = bytes([0xFD, len(payload), 0, 0, 0, 255, 190, 0xCD, 0xAB, 0x0E]) + payload + b"\x00\x00"
        elif kind == "wrong_target":
            frame = mav.set_position_target_local_ned_encode(0, 42, 1, 1, VELOCITY_MASK, 0, 0, 0, *south, 0, 0, 0, 0, 0).pack(mav)
        else:
            bad = [math.nan, math.inf, -math.inf][rng.randrange(3)]
            v = list(south)
            v[rng.randrange(3)] = bad
            frame = mav.set_position_target_local_ned_encode(0, 1, 1, 1, VELOCITY_MASK, 0, 0, 0, *v, 0, 0, 0, 0, 0).pack(mav)
        frames.append(bytes(frame))
    return frames, counts


@pytest.mark.slow
def test_fuzz_ten_thousand_bad_frames_never_crash_and_are_counted(benchmark: Scenario) -> None:
    with flying(benchmark, speedup=5.0) as (mocks, [gs]):
        frames, counts = _fuzz_frames(gs, random.Random(4), 10_000)
        px4_airborne(gs, 4.0)
        px4_offboard(gs, 2.0, 0.0, 0.0)
        before = mocks.vehicles[0].snapshot()
        start = gs.local()
        for k, frame in enumerate(frames):
            gs.sock.sendto(frame, gs.peer)
            if k % 25 == 0:
                # Valid setpoints between the garbage keep offboard alive; pacing keeps the kernel buffer empty.
                gs.velocity(2.0, 0.0, 0.0)
                gs.poll(0.01)
        gs.stream_velocity(2.0, 0.0, 0.0, sim_s=1.0)
        after = mocks.vehicles[0].snapshot()
        assert after["counters"]["rx_datagrams"] - before["counters"]["rx_datagrams"] >= len(frames)
        drops = {k: after["drops"].get(k, 0) - before["drops"].get(k, 0) for k in set(after["drops"]) | set(before["drops"])}
        # Exact where only our frames can land; random bytes add to the parser's reasons.
        assert drops["wrong_target"] == counts["wrong_target"]
        assert drops["nan_setpoint"] == counts["nan_setpoint"]
        assert drops["unknown_id"] >= counts["unknown_id"]
        assert drops["bad_crc"] >= counts["bad_crc"]
        assert drops["truncated"] >= counts["truncated"]
        exact = sum(counts[k] for k in ("unknown_id", "wrong_target", "nan_setpoint", "bad_crc", "truncated"))
        assert sum(drops.values()) >= exact + 0.99 * (counts["random"] + counts["wrong_length"])
        assert drops.get("handler_error", 0) == 0
        # Still flying the valid setpoints: north at 2 m/s, never south, still in offboard.
        end = gs.local()
        assert end.vx == pytest.approx(2.0, abs=0.3) and end.x > start.x + 2.0
        assert gs.wait("HEARTBEAT").custom_mode == px4_custom_mode(6)
        assert after["armed"] and after["landed_state"] == "in_air"


# ---------------------------------------------------------------------------------- standard clients


async def test_mavsdk_flies_a_px4_mock_offboard(benchmark: Scenario) -> None:
    mavsdk = pytest.importorskip("mavsdk.asyncio")
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import LandedState, TelemetryAsync

    port = free_port()
    async with MockFleet(benchmark, num_vehicles=1, base_port=port, clock=ScaledClock(5.0)):
        config = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
        async with mavsdk.Mavsdk(config) as drone:
            await drone.add_any_connection(f"udpin://127.0.0.1:{port}")
            system = await drone.first_autopilot(timeout_s=10.0)
            assert system is not None
            telemetry, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
            async for health in telemetry.subscribe_health():
                if health.is_global_position_ok and health.is_home_position_ok and health.is_armable:
                    break
            await action.set_takeoff_altitude(4.0)
            await action.arm()
            await action.takeoff()
            async for state in telemetry.subscribe_landed_state():
                if state == LandedState.IN_AIR:
                    break
            start = await anext(telemetry.subscribe_position())
            assert start.relative_altitude_m == pytest.approx(4.0, abs=0.5)
            await offboard.set_velocity_ned(VelocityNedYaw(3.0, 2.0, 0.0, 0.0))
            await offboard.start()
            async for mode in telemetry.subscribe_flight_mode():
                if mode.name == "OFFBOARD":
                    break
            await asyncio.sleep(6.0 / 5.0)  # 6 clock seconds at 5×
            moved = await anext(telemetry.subscribe_position())
            north = math.radians(moved.latitude_deg - start.latitude_deg) * 6378137.0
            east = math.radians(moved.longitude_deg - start.longitude_deg) * 6378137.0 * math.cos(math.radians(start.latitude_deg))
            assert north > 8.0 and east > 5.0 and north / east == pytest.approx(1.5, rel=0.25)
            await offboard.stop()  # → AUTO.LOITER
            async for mode in telemetry.subscribe_flight_mode():
                if mode.name == "HOLD":
                    break
            await action.land()
            async for state in telemetry.subscribe_landed_state():
                if state == LandedState.ON_GROUND:
                    break
            async for armed in telemetry.subscribe_armed():
                if not armed:
                    break


def test_mavproxy_sees_the_vehicle_its_mode_and_arming(benchmark: Scenario, tmp_path: Path) -> None:
    mavproxy = VENV_BIN / "mavproxy.py"
    if not mavproxy.exists():
        pytest.skip("mavproxy.py is not installed")
    timeout_bin = shutil.which("timeout")
    assert timeout_bin is not None
    port = free_port()
    with MockFleet(benchmark, num_vehicles=1, base_port=port).running_in_thread():
        cmd = [
            timeout_bin, "40", sys.executable, str(mavproxy), f"--master=udpin:0.0.0.0:{port}", "--daemon", "--no-state",
            "--default-modules=mode,arm,misc,cmdlong",
            "--cmd=set requireexit True;repeat add 2 arm throttle;repeat add 5 status HEARTBEAT;repeat add 6 exit",
        ]
        done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=60)
    out = done.stdout + done.stderr
    assert done.returncode != 124, f"MAVProxy hung:\n{out}"
    assert "Detected vehicle 1:1" in out, out
    assert "LOITER" in out, out
    assert "ARMED" in out, out
    assert "autopilot : 12" in out, out


# ---------------------------------------------------------------------------------- CLI


def test_cli_bad_scenario_is_a_clear_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\n")
    done = subprocess.run([str(VENV_BIN / "agrifleet"), "mock", str(bad)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2  # bad input, as for every verb that runs something
    assert "bad.toml" in done.stderr and "Traceback" not in done.stderr


def test_cli_runs_prints_status_and_stops_cleanly_on_ctrl_c(benchmark_path: Path) -> None:
    socks = bind_consecutive(2)
    base = socks[0].getsockname()[1]
    proc = subprocess.Popen(
        [str(VENV_BIN / "agrifleet"), "mock", str(benchmark_path), "--vehicles", "2", "--base-port", str(base),
         "--speedup", "4", "--vehicle-fault", "1:loss=50:wind=1,0"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        gs = GroundStation(socks[1], ScaledClock(4.0), 2)
        gs.wait("HEARTBEAT", within_s=60)
        lines: list[str] = []
        assert proc.stdout is not None
        while len([ln for ln in lines if ln.strip().startswith("#")]) < 4:
            lines.append(proc.stdout.readline())
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
        for s in socks:
            s.close()
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    status = [ln for ln in lines if ln.strip().startswith("#")]
    assert status[0].split()[:3] == ["#1", "AUTO.LOITER", "disarmed"]
    assert "batt" in status[0] and "rx" in status[0]


def test_cli_serves_tcp_as_sitl_opening_late_with_its_ekf_start_up(benchmark_path: Path) -> None:
    base = free_base_port(2, stride=10, tcp=True)
    proc = subprocess.Popen(
        [str(VENV_BIN / "agrifleet"), "mock", str(benchmark_path), "--autopilot", "ardupilot", "--vehicles", "2",
         "--tcp", "--base-port", str(base), "--open-after", "2", "--ekf-startup-s", "40", "--speedup", "4"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        assert proc.stdout is not None
        banner = proc.stdout.readline()
        assert f"serving TCP on 127.0.0.1:{base}..{base + 10}" in banner and "from t = 2 s" in banner
        conn = connect_when_open(base + 10, within_s=30.0)
        with conn:
            conn.settimeout(10.0)
            mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
            conn.sendall(mav.command_long_encode(2, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                 mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 250_000, 0, 0, 0, 0, 0).pack(mav))
            reports: list[Any] = []
            while not reports:
                reports = [m for m in mav.parse_buffer(conn.recv(4096)) or [] if m.get_type() == "EKF_STATUS_REPORT"]
            assert reports[0].flags == 0xA7  # 40 s of EKF start-up: far from ready
    finally:
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0 and "Traceback" not in err, err
