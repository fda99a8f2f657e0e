"""Whole missions over real UDP against the mock autopilots, on a scaled clock.

Each test flies the benchmark-10mb scenario (or a variant) end to end: discovery, preflight,
arm, takeoff, offboard/GUIDED, the 10 Hz policy loops and the landing.
"""

from __future__ import annotations

import dataclasses
import gc
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
import torch

from fleet.cli.fly import free_base_port
from fleet.mavlink.geo import FieldFrame
from fleet.mavlink.link import udpin_urls
from fleet.mission.config import MissionConfig
from fleet.mission.manager import Mission, MissionResult
from fleet.mission.preflight import PreflightError
from fleet.mavlink.vehicle import MavlinkFleet
from policies.checkpoint import load_policy
from sim.autopilot import Faults, MockFleet, ScaledClock
from sim.scenario import Scenario
from tests.support.paths import REPO_ROOT

SPEEDUP = 8.0
CONFIG = MissionConfig(landing="land")
MATRS = REPO_ROOT / "policies" / "pretrained" / "matrs-benchmark-10mb.pt"


async def fly_mocks(
    scenario: Scenario, policy: Any, autopilot: str = "px4", faults: dict[int, Faults] | None = None,
    backend: str = "pymavlink", config: MissionConfig = CONFIG, mqtt: Any = None, speedup: float = SPEEDUP,
    echo: Any = None,
) -> tuple[MissionResult, list[dict[str, Any]]]:
    clock = ScaledClock(speedup)
    base = free_base_port(scenario.num_uavs)
    frame = FieldFrame(scenario.origin)
    async with MockFleet(scenario, autopilot=autopilot, base_port=base, clock=clock, faults=faults) as mocks:
        urls = udpin_urls("127.0.0.1", base, scenario.num_uavs)
        if backend == "mavsdk":
            from fleet.mavlink.mavsdk_backend import MavsdkFleet

            fleet: Any = MavsdkFleet(urls, frame, clock, "auto")
        else:
            fleet = MavlinkFleet(urls, frame, clock)
        async with fleet:
            result = await Mission(scenario, policy, fleet, clock, config, mqtt=mqtt, echo=echo).run()
        return result, [v.snapshot() for v in mocks.vehicles]


def assert_complete_and_landed(result: MissionResult, mocks: list[dict[str, Any]]) -> None:
    s = result.summary
    assert s.collection_rate == 1.0, s.format()
    assert s.completion_steps is not None and s.completion_steps < 500
    assert s.lost_vehicles == []
    assert all(not m["armed"] and m["height_m"] < 0.2 for m in mocks), mocks
    landed = {e.vehicle for e in result.events if e.kind == "landed"}
    assert landed == {0, 1, 2}


@pytest.mark.slow
async def test_planner_completes_against_px4_mocks(benchmark: Scenario) -> None:
    frozen_in_loop: list[int] = []

    def echo(event: Any) -> None:
        if event.kind == "mission" or frozen_in_loop:
            frozen_in_loop.append(gc.get_freeze_count())

    result, mocks = await fly_mocks(benchmark, load_policy("planner", benchmark), echo=echo)
    assert_complete_and_landed(result, mocks)
    # The policy loop ran with what existed before it frozen out of the collector's passes,
    # and gave it back afterwards.
    assert frozen_in_loop and frozen_in_loop[0] > 10_000
    # ... and the records it made, once a second, so that they stay out of full collections.
    assert max(frozen_in_loop) > frozen_in_loop[0]
    assert gc.get_freeze_count() == 0
    ticks = result.ticks
    assert {t.mode for t in ticks} >= {"OFFBOARD"}
    # the loop ran on δt deadlines: consecutive ticks of one vehicle are one step apart mostly
    steps = [t.step for t in ticks if t.vehicle == 0]
    assert np.median(np.diff(steps)) == 1


@pytest.mark.slow
async def test_planner_completes_against_ardupilot_mocks(benchmark: Scenario) -> None:
    result, mocks = await fly_mocks(benchmark, load_policy("planner", benchmark), autopilot="ardupilot")
    assert_complete_and_landed(result, mocks)
    assert "GUIDED" in {t.mode for t in result.ticks}


@pytest.mark.slow
@pytest.mark.skipif(not MATRS.is_file(), reason="shipped MATRS checkpoint not present")
async def test_shipped_matrs_completes_against_px4_mocks(benchmark: Scenario) -> None:
    # The actor network costs more per tick than the planner: a gentler speedup keeps a busy
    # machine from turning its ticks stale.
    result, mocks = await fly_mocks(benchmark, load_policy("default", benchmark), speedup=4.0)
    assert_complete_and_landed(result, mocks)


@pytest.mark.slow
async def test_completes_with_30_percent_loss_and_200_ms_latency(benchmark: Scenario) -> None:
    bad = Faults(packet_loss=0.3, latency_s=0.2)
    result, mocks = await fly_mocks(benchmark, load_policy("planner", benchmark), faults={k: bad for k in range(3)})
    assert_complete_and_landed(result, mocks)
    assert all(v["rx_lost"] > 0 for v in result.link_stats.values())


class HeadOn:
    """A policy that drives uav0 and uav1 straight at each other at full speed."""

    name = "head-on"

    def reset(self) -> None:
        pass

    def act_agent(self, agent: int, obs: torch.Tensor, remaining: torch.Tensor) -> torch.Tensor:
        return torch.tensor([1.0, 0.0])

    def act_agents(self, agents: Sequence[int], obs: torch.Tensor, remaining: torch.Tensor) -> torch.Tensor:
        return torch.tensor([[1.0, 0.0]] * len(agents))


@pytest.mark.slow
async def test_shield_resolves_a_forced_separation_conflict(benchmark: Scenario) -> None:
    scenario = dataclasses.replace(
        benchmark,
        uav_start_xy_m=np.array([[70.0, 100.0], [130.0, 100.0], [20.0, 170.0]]),
        uav_start_heading_rad=np.array([0.0, math.pi, math.pi / 2]),
        max_steps=120,
    )
    result, _ = await fly_mocks(scenario, HeadOn())
    by_step: dict[int, dict[int, tuple[float, float]]] = {}
    for t in result.ticks:
        by_step.setdefault(t.step, {})[t.vehicle] = t.xy_m
    closest = min(math.dist(p[0], p[1]) for p in by_step.values() if 0 in p and 1 in p)
    assert closest >= scenario.flight.safe_distance_m
    reasons = result.summary.shield_interventions["by_reason"]
    assert reasons.get("separation", 0) > 0 and reasons.get("geofence", 0) > 0


@pytest.mark.slow
async def test_link_cut_marks_one_vehicle_lost_and_the_others_finish(benchmark: Scenario, mqtt_broker: Any) -> None:
    import aiomqtt

    from fleet.mqtt.client import MqttTelemetry

    prefix = f"test-fleet-{id(benchmark) % 100000}"
    async with MqttTelemetry(mqtt_broker.url, prefix=prefix, vehicles=["uav0", "uav1", "uav2"]) as mqtt:
        await mqtt.wait_connected(5.0)
        result, mocks = await fly_mocks(benchmark, load_policy("planner", benchmark),
                                        faults={1: Faults(link_cut_s=(12.0, None))}, mqtt=mqtt)
        await mqtt.flush(5.0)
    s = result.summary
    assert s.lost_vehicles == [1]
    assert {e.vehicle for e in result.events if e.kind == "landed"} == {0, 2}
    last_tick = {k: max(t.step for t in result.ticks if t.vehicle == k) for k in range(3)}
    assert last_tick[0] > last_tick[1] and last_tick[2] > last_tick[1]
    assert not mocks[0]["armed"] and not mocks[2]["armed"]
    async with aiomqtt.Client(mqtt_broker.host, mqtt_broker.port) as client:
        await client.subscribe(f"{prefix}/uav1/status", qos=1)
        async for message in client.messages:
            assert message.retain and bytes(message.payload) == b"lost"
            break
        await client.publish(f"{prefix}/uav1/status", b"", retain=True)


async def test_preflight_failure_leaves_every_mock_disarmed_on_the_ground(benchmark: Scenario) -> None:
    clock = ScaledClock(SPEEDUP)
    base = free_base_port(3)
    config = dataclasses.replace(CONFIG, preflight_timeout_s=3.0)
    async with MockFleet(benchmark, base_port=base, clock=clock, faults={0: Faults(gps_loss_s=0.0)}) as mocks:
        async with MavlinkFleet(udpin_urls("127.0.0.1", base, 3), FieldFrame(benchmark.origin), clock) as fleet:
            mission = Mission(benchmark, load_policy("planner", benchmark), fleet, clock, config)
            with pytest.raises(PreflightError) as err:
                await mission.run()
        assert ("uav0", "gps") in [(name, check) for name, check, _ in err.value.failures]
        assert "uav0: gps failed" in str(err.value)
        await clock.sleep(1.0)
        assert [v.snapshot()["armed"] for v in mocks.vehicles] == [False, False, False]
    assert not any(e.kind == "armed" for e in mission.recorder.events)


@pytest.mark.slow
async def test_planner_completes_through_the_mavsdk_backend(benchmark: Scenario) -> None:
    pytest.importorskip("mavsdk.asyncio")
    result, mocks = await fly_mocks(benchmark, load_policy("planner", benchmark), backend="mavsdk")
    assert_complete_and_landed(result, mocks)
    assert result.link_stats[0]["backend"] == "mavsdk" and result.link_stats[0]["setpoint_errors"] == 0
