"""What flying real PX4 and ArduPilot in SITL showed (issue 10), pinned against the mocks.

Each test names its issue item. The mocks are bent where the firmware is stricter than they
are (a mode PX4 cannot arm in, a home reset at arming, a lost ACK, ArduCopter's 2.5 m/s²),
so that every test holds against the stricter mock too.
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from test_mission_e2e import HeadOn
from test_mission_safety import Stumbling

from fleet.cli.fly import free_base_port
from fleet.mavlink.geo import FieldFrame
from fleet.mavlink.link import udpin_urls
from fleet.mavlink.vehicle import MavlinkFleet
from fleet.mission.config import MissionConfig
from fleet.mission.manager import Mission, MissionError, MissionResult
from policies.checkpoint import load_policy
from sim.autopilot import Faults, MockFleet, ScaledClock
from sim.autopilot import commands as mock_commands
from sim.scenario import Scenario

SPEEDUP = 8.0
CONFIG = MissionConfig(landing="land")


async def fly(
    scenario: Scenario, policy: Any, autopilot: str = "px4", prepare: Callable[[MockFleet], None] | None = None,
    config: MissionConfig = CONFIG, faults: dict[int, Faults] | None = None,
    during: Callable[[Mission, MockFleet, ScaledClock], Any] | None = None, speedup: float = SPEEDUP,
) -> tuple[MissionResult, MockFleet]:
    clock = ScaledClock(speedup)
    base = free_base_port(scenario.num_uavs)
    async with MockFleet(scenario, autopilot=autopilot, base_port=base, clock=clock, faults=faults) as mocks:
        if prepare is not None:
            prepare(mocks)
        urls = udpin_urls("127.0.0.1", base, scenario.num_uavs)
        async with MavlinkFleet(urls, FieldFrame(scenario.origin), clock) as fleet:
            mission = Mission(scenario, policy, fleet, clock, config)
            side = asyncio.create_task(during(mission, mocks, clock)) if during is not None else None
            try:
                result = await mission.run()
            finally:
                if side is not None:
                    side.cancel()
        return result, mocks


def short(benchmark: Scenario, steps: int = 30) -> Scenario:
    return dataclasses.replace(benchmark, max_steps=steps)


def landed_everywhere(result: MissionResult, mocks: MockFleet) -> bool:
    return ({e.vehicle for e in result.events if e.kind == "landed"} == {0, 1, 2}
            and all(not v.snapshot()["armed"] for v in mocks.vehicles))


async def test_px4_left_in_offboard_is_put_in_hold_before_arming(benchmark: Scenario) -> None:
    """item 1: after a disarm PX4 returns to OFFBOARD, where it cannot arm without setpoints."""
    def offboard_after_disarm(mocks: MockFleet) -> None:
        for v in mocks.vehicles:
            v.personality = dataclasses.replace(v.personality, armable_modes=v.personality.armable_modes - {"OFFBOARD"})
            v.mode = "OFFBOARD"

    result, mocks = await fly(short(benchmark), load_policy("planner", benchmark), prepare=offboard_after_disarm)
    assert {e.vehicle for e in result.events if e.kind == "armed"} == {0, 1, 2}
    assert landed_everywhere(result, mocks)


async def test_refused_arm_names_the_autopilots_reason(benchmark: Scenario, monkeypatch: Any) -> None:
    """item 1: a refused arm shows PX4's own words (its STATUSTEXT), not just the ACK's result."""
    def refuse(v: Any, p: list[float]) -> Any:
        if v.system_id == 2 and p[0] == 1.0:
            v.say(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied: Resolve system health failures first")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, None
        return arm_disarm(v, p)

    arm_disarm = mock_commands._COMMANDS[mavlink.MAV_CMD_COMPONENT_ARM_DISARM]
    monkeypatch.setitem(mock_commands._COMMANDS, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, refuse)
    with pytest.raises(MissionError, match="uav1: arm failed: .*Arming denied: Resolve system health failures first"):
        await fly(short(benchmark), load_policy("planner", benchmark))


async def test_px4_takeoff_target_uses_the_home_set_at_arming(benchmark: Scenario, monkeypatch: Any) -> None:
    """item 2: PX4 sets a new home at arming; param7 (AMSL) must be computed from that one."""
    arm = mock_commands._arm

    def arm_and_rehome(v: Any, now: float) -> None:
        v.home_alt_m += 1.2  # a reused instance: home is where it stands now, not where it booted
        arm(v, now)

    monkeypatch.setattr(mock_commands, "_arm", arm_and_rehome)
    result, mocks = await fly(short(benchmark), load_policy("planner", benchmark))
    assert {e.vehicle for e in result.events if e.kind == "takeoff"} == {0, 1, 2}
    assert all(t.altitude_m > 4.4 for t in result.ticks if t.step > 5)


async def test_lost_takeoff_ack_is_taken_as_success_when_the_vehicle_climbs(benchmark: Scenario,
                                                                            monkeypatch: Any) -> None:
    """item 15: ArduPilot climbs on the first NAV_TAKEOFF; the repeat is refused ('need GUIDED
    and landed'), which must not abort the mission."""
    from sim.autopilot.vehicle import MockVehicle

    ack = MockVehicle.ack
    swallowed: set[int] = set()

    def lose_first_takeoff_ack(self: MockVehicle, command: int, result: int) -> None:
        if command == mavlink.MAV_CMD_NAV_TAKEOFF and self.system_id not in swallowed:
            swallowed.add(self.system_id)
            return
        ack(self, command, result)

    monkeypatch.setattr(MockVehicle, "ack", lose_first_takeoff_ack)
    result, mocks = await fly(short(benchmark), load_policy("planner", benchmark), autopilot="ardupilot")
    assert swallowed == {1, 2, 3}
    assert {e.vehicle for e in result.events if e.kind == "takeoff"} == {0, 1, 2}
    assert landed_everywhere(result, mocks)


async def test_vehicle_disarmed_before_takeoff_is_armed_again(benchmark: Scenario, monkeypatch: Any) -> None:
    """item 15: a vehicle that auto-disarmed on the ground before its take-off is re-armed,
    and an arm is confirmed by HEARTBEAT, not by its ACK alone."""
    takeoff = mock_commands._takeoff
    disarmed: set[int] = set()

    def disarm_first(v: Any, p: list[float]) -> Any:
        if v.system_id not in disarmed:
            disarmed.add(v.system_id)
            v.disarm("Disarmed by auto preflight disarming")
        return takeoff(v, p)

    monkeypatch.setitem(mock_commands._COMMANDS, mavlink.MAV_CMD_NAV_TAKEOFF, disarm_first)
    result, mocks = await fly(short(benchmark), load_policy("planner", benchmark))
    assert disarmed == {1, 2, 3}
    assert {e.vehicle for e in result.events if e.kind == "takeoff"} == {0, 1, 2}
    assert landed_everywhere(result, mocks)


@pytest.mark.slow
async def test_px4_rtl_on_setpoint_loss_is_resumed(benchmark: Scenario) -> None:
    """item 4: PX4 (defaults, no RC) flies RTL when setpoints stop; the mission resumes OFFBOARD."""
    def rtl_on_loss(mocks: MockFleet) -> None:
        for v in mocks.vehicles:
            v.params.set("COM_OBL_RC_ACT", 3)

    faults = {0: Faults(link_cut_s=(14.0, 15.6))}
    result, _ = await fly(dataclasses.replace(benchmark, max_steps=200), load_policy("planner", benchmark),
                          prepare=rtl_on_loss, faults=faults)
    failsafes = [e.message for e in result.events if e.kind == "failsafe" and e.vehicle == 0]
    assert any("AUTO.RTL" in m and "resuming OFFBOARD" in m for m in failsafes), failsafes
    assert not any("left out" in m for m in failsafes)
    last = max(t.step for t in result.ticks if t.vehicle == 0)
    assert last >= 150


def mock_tracks(mocks: MockFleet, frame: FieldFrame) -> list[list[tuple[float, float]]]:
    """Record every mock's own field position after each of its physics ticks."""
    tracks: list[list[tuple[float, float]]] = [[] for _ in mocks.vehicles]
    for k, v in enumerate(mocks.vehicles):
        tick = v.tick

        def recording(now: float, k: int = k, v: Any = v, tick: Any = tick) -> None:
            tick(now)
            if v.height_m > 1.0:
                lat, lon, _ = v.geodetic()
                tracks[k].append(frame.geodetic_to_field(lat, lon))

        v.tick = recording  # type: ignore[method-assign]
    return tracks


def head_on_and_at_the_fence(benchmark: Scenario) -> Scenario:
    # uav0 and uav1 straight at each other; uav2 straight at the north fence
    return dataclasses.replace(
        benchmark,
        uav_start_xy_m=np.array([[70.0, 100.0], [130.0, 100.0], [20.0, 170.0]]),
        uav_start_heading_rad=np.array([0.0, math.pi, math.pi / 2]),
        max_steps=150,
    )


def ardupilot_default_accel(mocks: MockFleet) -> None:
    for v in mocks.vehicles:
        v.params.set("WPNAV_ACCEL", 250.0)  # ArduCopter's default, cm/s²


@pytest.mark.slow
@pytest.mark.parametrize("latency_s", [0.0, 0.2])
async def test_shield_holds_on_ardupilot_limits_measured_from_the_mock(benchmark: Scenario, latency_s: float) -> None:
    """item 9: head-on and at-the-fence runs against ArduCopter's 2.5 m/s² (and 200 ms of
    latency): no separation violation and no geofence breach in the mock's own positions."""
    scenario = head_on_and_at_the_fence(benchmark)
    frame = FieldFrame(scenario.origin)
    tracks: list[list[tuple[float, float]]] = []

    def prepare(mocks: MockFleet) -> None:
        ardupilot_default_accel(mocks)
        tracks.extend(mock_tracks(mocks, frame))

    faults = {k: Faults(latency_s=latency_s) for k in range(3)} if latency_s else None
    config = dataclasses.replace(CONFIG, link_latency_s=max(latency_s, CONFIG.link_latency_s))
    # Half the other tests' speedup: a real millisecond the loop waits for a core is four
    # simulated ones here, not eight (the shield counts the loop's lateness, but a test of its
    # margins should not be a test of the machine's load).
    result, _ = await fly(scenario, HeadOn(), autopilot="ardupilot", prepare=prepare, faults=faults, config=config,
                          speedup=SPEEDUP / 2)
    size, d_safe = scenario.field_size_m, scenario.flight.safe_distance_m
    every = np.concatenate([np.asarray(t).reshape(-1, 2) for t in tracks])
    assert every.min() >= 0.0 and every.max() <= size, (every.min(), every.max())
    assert max(max(t[1] for t in tracks[2]), 0.0) > size - 20.0  # uav2 really went for the fence
    n = min(len(t) for t in tracks[:2])
    closest = min(math.dist(a, b) for a, b in zip(tracks[0][-n:], tracks[1][-n:], strict=True))
    assert closest >= d_safe, closest
    reasons = result.summary.shield_interventions["by_reason"]
    assert reasons.get("separation", 0) > 0 and reasons.get("geofence", 0) > 0


@pytest.mark.slow
async def test_frozen_position_holds_the_vehicle_and_resumes(benchmark: Scenario) -> None:
    """item 16: GLOBAL_POSITION_INT stops while HEARTBEAT goes on: hold, say so, resume."""
    async def freeze_uav0_position(mission: Mission, mocks: MockFleet, clock: ScaledClock) -> None:
        while not any(e.kind == "mission" for e in mission.recorder.events):
            await asyncio.sleep(0.01)
        await clock.sleep(3.0)
        v = mocks.vehicles[0]
        send = v.send

        def without_position(message: Any) -> None:
            if message.get_msgId() != mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
                send(message)

        v.send = without_position  # type: ignore[method-assign]
        await clock.sleep(4.0)
        v.send = send  # type: ignore[method-assign]

    result, _ = await fly(dataclasses.replace(benchmark, max_steps=160), load_policy("planner", benchmark),
                          during=freeze_uav0_position)
    frozen = [t for t in result.ticks if t.vehicle == 0 and t.shield == "frozen"]
    assert frozen and all(t.setpoint_ned_mps[:2] == (0.0, 0.0) for t in frozen)
    assert not any(t.shield == "frozen" for t in result.ticks if t.vehicle != 0)
    messages = [e.message for e in result.events if e.kind == "position" and e.vehicle == 0]
    assert any("holding" in m for m in messages) and any("resuming" in m for m in messages)
    after = [t for t in result.ticks if t.vehicle == 0 and t.step > max(f.step for f in frozen)]
    assert after and all(t.shield != "frozen" for t in after)


async def test_interrupt_during_discovery_is_an_interruption(benchmark: Scenario) -> None:
    """item 17: Ctrl-C while waiting for vehicles ends as an interruption (exit 130), not an error."""
    clock = ScaledClock(SPEEDUP)
    base = free_base_port(3)
    async with MavlinkFleet(udpin_urls("127.0.0.1", base, 3), FieldFrame(benchmark.origin), clock) as fleet:
        mission = Mission(benchmark, load_policy("planner", benchmark), fleet, clock, CONFIG)
        asyncio.get_running_loop().call_later(0.2, mission.interrupt)
        result = await mission.run()
    assert result.interrupted and result.ticks == []


async def test_interrupt_during_preflight_is_an_interruption(benchmark: Scenario) -> None:
    """item 17: Ctrl-C while preflight waits (here for a GPS fix) is an interruption too."""
    def interrupt_when_connected(mission: Mission, mocks: MockFleet, clock: ScaledClock) -> Any:
        async def wait() -> None:
            while not any(e.kind == "connected" for e in mission.recorder.events):
                await asyncio.sleep(0.01)
            await clock.sleep(1.0)
            mission.interrupt()
        return wait()

    result, mocks = await fly(benchmark, load_policy("planner", benchmark), faults={0: Faults(gps_loss_s=0.0)},
                              during=interrupt_when_connected)
    assert result.interrupted and not any(e.kind == "armed" for e in result.events)


@pytest.mark.slow
async def test_slots_skipped_by_a_blocked_loop_are_still_scored(benchmark: Scenario) -> None:
    """item 17: a loop that wakes several slots late scores the slots it skipped (as the
    last setpoint held), so energy is not under-counted on a busy machine."""
    policy = Stumbling(load_policy("planner", benchmark), {40: 0.3})
    result, _ = await fly(dataclasses.replace(benchmark, max_steps=100), policy)
    for k in range(3):
        steps = sorted(t.step for t in result.ticks if t.vehicle == k)
        assert steps == list(range(steps[0], steps[-1] + 1)), k


async def test_operator_command_reaches_every_vehicle_at_once(benchmark: Scenario) -> None:
    """item 17: `hold all` commands the vehicles concurrently, not one after another."""
    from fleet.mission.manager import _Slot

    started: list[int] = []
    release = asyncio.Event()

    class Slow:
        def __init__(self, k: int) -> None:
            self.k, self.name = k, f"uav{k}"

        async def hold(self) -> None:
            started.append(self.k)
            await release.wait()

        land = rtl = hold

    clock = ScaledClock(SPEEDUP)
    mission = Mission(benchmark, load_policy("planner", benchmark), None, clock, CONFIG)  # type: ignore[arg-type]
    mission.slots = [_Slot(k, Slow(k)) for k in range(3)]  # type: ignore[arg-type]
    command = asyncio.create_task(mission._operator_command("hold", "all"))
    for _ in itertools.repeat(None, 100):
        await asyncio.sleep(0.005)
        if len(started) == 3:
            break
    assert sorted(started) == [0, 1, 2]
    release.set()
    ok, message = await command
    assert ok and message == "hold: uav0, uav1, uav2"


async def test_hover_keeps_the_vehicles_yaw(benchmark: Scenario) -> None:
    """item 17: hovering before the loop keeps each vehicle's heading instead of turning north."""
    scenario = dataclasses.replace(benchmark, max_steps=20,
                                   uav_start_heading_rad=np.array([0.0, math.pi, math.pi / 2]))
    yaws_deg: list[float] = []

    async def yaw_when_the_loop_starts(mission: Mission, mocks: MockFleet, clock: ScaledClock) -> None:
        while not any(e.kind == "mission" for e in mission.recorder.events):
            await asyncio.sleep(0.002)
        yaws_deg.extend(v.snapshot()["yaw_deg"] for v in mocks.vehicles)

    await fly(scenario, load_policy("planner", scenario), during=yaw_when_the_loop_starts)
    # field heading 0 (east) is yaw 90°, π (west) is 270°, π/2 (north) is 0°
    expected = [90.0, 270.0, 0.0]
    assert all(abs((y - e + 180.0) % 360.0 - 180.0) < 5.0 for y, e in zip(yaws_deg, expected, strict=True)), yaws_deg
