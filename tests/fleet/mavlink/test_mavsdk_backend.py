"""The MAVSDK backend against stand-ins for MAVSDK's systems and plugins, and one real MAVSDK
against the ArduPilot mock: discovery, the mode before arming, the setpoint sender."""

from __future__ import annotations

import asyncio
import json
import math
from typing import Any

import pytest

mavsdk_autopilot = pytest.importorskip("mavsdk.autopilot")
from mavsdk.exceptions import MavsdkError

from fleet.cli.fly import free_base_port
from fleet.mavlink import mavsdk_backend
from fleet.mavlink.dialects import ArduPilot
from fleet.mavlink.geo import FieldFrame
from fleet.mavlink.link import udpin_urls
from fleet.mavlink.mavsdk_backend import MavsdkFleet, MavsdkPlugins, MavsdkVehicle
from fleet.mavlink.vehicle import DiscoveryError
from sim.autopilot import MockFleet
from sim.clock import ScaledClock
from sim.scenario import Origin, Scenario

FRAME = FieldFrame(Origin(latitude_deg=37.86, longitude_deg=112.59, altitude_m=780.0, bearing_deg=0.0))
Kind = mavsdk_autopilot.Autopilot


class FakeSystem:
    """A MAVSDK system that reports its autopilot, and only after `type_after_s` its type."""

    def __init__(self, system_id: int, kind: Any, type_after_s: float) -> None:
        self.system_id, self.kind = system_id, kind
        self.known_at = asyncio.get_running_loop().time() + type_after_s

    async def has_autopilot(self) -> bool:
        return True

    async def get_system_id(self) -> int:
        return self.system_id

    async def autopilot_type(self) -> Any:
        return self.kind if asyncio.get_running_loop().time() >= self.known_at else Kind.GENERIC


class FakeMavsdk:
    def __init__(self, systems: list[FakeSystem]) -> None:
        self.systems = systems

    async def get_systems(self) -> list[FakeSystem]:
        return self.systems


class StubVehicle:
    def __init__(self, name: str, system_id: int, system: Any, autopilot: Any, frame: Any, clock: Any) -> None:
        self.name, self.autopilot = name, autopilot

    async def start(self) -> None:
        pass

    async def close(self) -> None:
        pass


async def discover(systems: list[FakeSystem], timeout_s: float, monkeypatch: pytest.MonkeyPatch) -> dict[int, Any]:
    monkeypatch.setattr(mavsdk_backend, "MavsdkVehicle", StubVehicle)
    monkeypatch.setattr(MavsdkPlugins, "of", classmethod(lambda cls, system: system))
    fleet = MavsdkFleet(["udpin://127.0.0.1:14540"], FRAME, ScaledClock(1.0))
    fleet._mavsdk = FakeMavsdk(systems)
    return await fleet.discover({1: "uav0"}, timeout_s)


async def test_discovery_waits_for_the_autopilot_type(monkeypatch: pytest.MonkeyPatch) -> None:
    """item 3: MAVSDK 4.1 reports has_autopilot() about 0.5 s before the autopilot type."""
    vehicles = await discover([FakeSystem(1, Kind.ARDUPILOT, 0.3)], 5.0, monkeypatch)
    assert vehicles[1].autopilot.name == "ardupilot"


async def test_an_autopilot_type_that_never_comes_is_a_discovery_error(monkeypatch: pytest.MonkeyPatch) -> None:
    """item 3: a type still GENERIC at the discovery timeout is one clear error, no traceback."""
    with pytest.raises(DiscoveryError, match=r"uav0 \(system id 1\).*GENERIC"):
        await discover([FakeSystem(1, Kind.PX4, 60.0)], 0.3, monkeypatch)


class FakeOffboard:
    def __init__(self) -> None:
        self.sent: list[Any] = []
        self.started = False

    async def set_velocity_ned(self, setpoint: Any) -> None:
        await asyncio.sleep(0.02)  # a call into the C library takes its time
        self.sent.append(setpoint)
        if len(self.sent) == 2:
            raise MavsdkError("connection error")

    async def start(self) -> None:
        assert self.sent, "offboard start() needs a setpoint held already"
        self.started = True


class FakeDirect:
    def __init__(self) -> None:
        self.commands: list[dict[str, Any]] = []

    async def send_command(self, message: Any) -> Any:
        self.commands.append(json.loads(message.fields_json))
        return type("Ack", (), {"fields_json": json.dumps({"result": 0})})()


class FakeAction:
    def __init__(self, direct: FakeDirect) -> None:
        self.direct = direct
        self.armed_after: list[int] = []

    async def arm(self) -> None:
        self.armed_after.append(len(self.direct.commands))


def fake_vehicle() -> tuple[MavsdkVehicle, FakeOffboard, FakeDirect, FakeAction]:
    offboard, direct = FakeOffboard(), FakeDirect()
    action = FakeAction(direct)
    plugins = MavsdkPlugins(telemetry=None, action=action, offboard=offboard, param=None, direct=direct)
    return MavsdkVehicle("uav0", 1, plugins, ArduPilot(), FRAME, ScaledClock(1.0)), offboard, direct, action


async def test_ardupilot_is_put_in_guided_before_mavsdk_arms_it() -> None:
    """item 11: MAVSDK arms an ArduCopter in STABILIZE / RTL / LAND by switching to BRAKE, which
    ArduCopter refuses; the backend sets GUIDED first, as the pymavlink one does."""
    vehicle, _, direct, action = fake_vehicle()
    vehicle.state.mode = "STABILIZED"
    await vehicle.arm()
    assert [(c["command"], c["param2"]) for c in direct.commands] == [(176, 4.0)]
    assert action.armed_after == [1]


async def test_setpoints_go_through_one_sender_newest_first_and_errors_are_counted() -> None:
    """item 17: one sender task per vehicle sends the newest setpoint (older ones still waiting
    are superseded, never reordered), and a failed send is counted and reported."""
    vehicle, offboard, _, _ = fake_vehicle()
    await vehicle.start_sender()
    for v in range(1, 6):
        vehicle.send_velocity_ned(float(v), 0.0, 0.0, 0.0)
        await asyncio.sleep(0.005)
    for _ in range(100):
        if offboard.sent and offboard.sent[-1].north_m_s == 5.0:
            break
        await asyncio.sleep(0.01)
    await vehicle.close()
    norths = [s.north_m_s for s in offboard.sent]
    assert norths == sorted(norths) and norths[-1] == 5.0 and len(norths) < 5
    assert vehicle.sender_stats() == {"setpoints_sent": len(norths) - 1, "setpoint_errors": 1,
                                      "last_setpoint_error": "connection error"}
    assert math.isclose(offboard.sent[0].yaw_deg, 0.0)


async def test_offboard_starts_once_a_setpoint_is_held() -> None:
    vehicle, offboard, _, _ = fake_vehicle()
    await vehicle.start_sender()
    await vehicle.start_offboard()
    await vehicle.close()
    assert offboard.started and vehicle.state.mode == "GUIDED"


@pytest.mark.slow
async def test_real_mavsdk_arms_an_ardupilot_mock_booted_in_stabilize(benchmark: Scenario) -> None:
    """item 11 and 13 through a real MAVSDK: GUIDED goes out as DO_SET_MODE over MavlinkDirect,
    the arm follows, and parameters come back typed (REAL32 float, INT32 int)."""
    clock = ScaledClock(4.0)
    base = free_base_port(benchmark.num_uavs)
    async with MockFleet(benchmark, autopilot="ardupilot", base_port=base, clock=clock) as mocks:
        assert mocks.vehicles[0].snapshot()["mode"] == "STABILIZE"
        async with MavsdkFleet(udpin_urls("127.0.0.1", base, benchmark.num_uavs), FRAME, clock) as fleet:
            vehicle = (await fleet.discover({1: "uav0"}, 20.0))[1]
            await clock.sleep(6.0)  # the mock's EKF start-up
            await vehicle.arm()
            await clock.sleep(1.0)
            snapshot = mocks.vehicles[0].snapshot()
            assert (snapshot["mode"], snapshot["armed"]) == ("GUIDED", True)
            assert await vehicle.read_param("WPNAV_ACCEL") == 250.0
            rtl_alt = await vehicle.read_param("RTL_ALT")
            assert rtl_alt == 1500 and isinstance(rtl_alt, int)


@pytest.mark.slow
async def test_real_mavsdk_gets_an_ardupilot_mock_through_preflight(benchmark: Scenario) -> None:
    """ArduCopter streams nothing on a link until asked, and MAVSDK asks for no GPS, battery or
    EKF report: without the dialect's SET_MESSAGE_INTERVALs every check failed for 60 s against
    real ArduCopter SITL (and this mock). With them preflight passes."""
    from fleet.mission.config import MissionConfig
    from fleet.mission.preflight import preflight_failures

    clock = ScaledClock(4.0)
    base = free_base_port(1)
    async with MockFleet(benchmark, autopilot="ardupilot", base_port=base, clock=clock, num_vehicles=1):
        async with MavsdkFleet(udpin_urls("127.0.0.1", base, 1), FRAME, clock) as fleet:
            vehicle = (await fleet.discover({1: "uav0"}, 20.0))[1]
            refused = await vehicle.request_streams()
            assert refused == []
            failures = preflight_failures(vehicle, benchmark, MissionConfig(), clock.now())
            deadline = clock.now() + 30.0
            while failures and clock.now() < deadline:
                await clock.sleep(0.5)
                failures = preflight_failures(vehicle, benchmark, MissionConfig(), clock.now())
            assert failures == []
