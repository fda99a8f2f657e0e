"""Safety behaviour of the mission loop: overrun ticks, stalled loops, operator commands."""

from __future__ import annotations

import asyncio
import dataclasses
import time
from collections.abc import Sequence
from typing import Any

import pytest
import torch
from test_mission_e2e import fly_mocks

from fleet.mission.config import MissionConfig
from policies.checkpoint import load_policy
from sim.scenario import Scenario


class Stumbling:
    """The planner, except that uav0's call n blocks the whole loop for a while (real seconds)."""

    def __init__(self, inner: Any, pauses_s: dict[int, float]) -> None:
        self.inner, self.pauses_s, self.calls = inner, pauses_s, 0
        self.name = f"stumbling-{inner.name}"

    def reset(self) -> None:
        self.inner.reset()

    def act_agent(self, agent: int, obs: torch.Tensor, remaining: torch.Tensor) -> torch.Tensor:
        return self.act_agents([agent], obs[None, :], remaining)[0]

    def act_agents(self, agents: Sequence[int], obs: torch.Tensor, remaining: torch.Tensor) -> torch.Tensor:
        if 0 in agents:
            self.calls += 1
            time.sleep(self.pauses_s.get(self.calls, 0.0))
        return self.inner.act_agents(agents, obs, remaining)


@pytest.mark.slow
async def test_overrun_holds_the_last_setpoint_and_a_stall_sends_zero_velocity(benchmark: Scenario) -> None:
    scenario = dataclasses.replace(benchmark, max_steps=200)
    # At 8x one slot is 12.5 ms of wall time: 40 ms overruns it, 100 ms (0.8 s) stalls every loop.
    policy = Stumbling(load_policy("planner", scenario), {60: 0.04, 120: 0.1})
    result, _ = await fly_mocks(scenario, policy)
    ticks = result.ticks
    stale = [t for t in ticks if t.shield == "stale"]
    stalled = [t for t in ticks if t.shield == "stalled"]
    # uav0's own blocked tick overran (stale); the loops it blocked woke 0.8 s late (stalled)
    assert any(t.vehicle == 0 for t in stale)
    assert {1, 2} <= {t.vehicle for t in stalled}
    previous = {}
    for t in ticks:
        if t.shield == "stale" and t.vehicle in previous:
            assert t.setpoint_ned_mps == previous[t.vehicle]
        if t.shield == "stalled":
            assert t.setpoint_ned_mps[:2] == (0.0, 0.0) and t.lateness_ms > 500.0 and t.safety_flag
        previous[t.vehicle] = t.setpoint_ned_mps
    # The summary reports them as the loop's fallbacks, not as shield interventions.
    fallbacks = result.summary.loop_fallbacks
    assert fallbacks["by_kind"] == {"stale": len(stale), "stalled": len(stalled)}
    assert set(result.summary.shield_interventions["by_reason"]) <= {"geofence", "separation"}
    assert {e.vehicle for e in result.events if e.kind == "landed"} == {0, 1, 2}


@pytest.mark.slow
async def test_mqtt_land_command_takes_one_vehicle_out_and_is_answered(benchmark: Scenario, mqtt_broker: Any) -> None:
    import json

    import aiomqtt

    from fleet.mqtt.client import MqttTelemetry

    prefix = f"test-land-{time.monotonic_ns() % 1000000}"
    scenario = dataclasses.replace(benchmark, max_steps=250)
    replies: list[dict[str, Any]] = []

    async def operator() -> None:
        async with aiomqtt.Client(mqtt_broker.host, mqtt_broker.port) as client:
            await client.subscribe(f"{prefix}/cmd/reply", qos=1)
            await client.subscribe(f"{prefix}/mission/progress", qos=1)
            sent = False
            async for message in client.messages:
                if message.topic.matches(f"{prefix}/mission/progress"):
                    # Once: on a loaded machine more progress arrives before the reply does.
                    if json.loads(bytes(message.payload))["step"] >= 50 and not sent:
                        sent = True
                        await client.publish(f"{prefix}/cmd", json.dumps(
                            {"id": "op-1", "action": "land", "vehicle": "uav2"}), qos=1)
                else:
                    replies.append(json.loads(bytes(message.payload)))
                    return

    async with MqttTelemetry(mqtt_broker.url, prefix=prefix, vehicles=["uav0", "uav1", "uav2"]) as mqtt:
        await mqtt.wait_connected(5.0)
        listener = asyncio.create_task(operator())
        result, mocks = await fly_mocks(scenario, load_policy("planner", scenario), mqtt=mqtt,
                                        config=MissionConfig(landing="land"))
        await asyncio.wait_for(listener, 10.0)
    assert replies[0]["id"] == "op-1" and replies[0]["ok"] is True
    operator_events = [e for e in result.events if e.kind == "operator"]
    assert [(e.vehicle, e.message) for e in operator_events] == [(2, "land (operator command)")]
    last = {k: max(t.step for t in result.ticks if t.vehicle == k) for k in range(3)}
    assert last[2] < last[0] and not mocks[2]["armed"]


async def test_interrupt_during_takeoff_lands_everything_without_flying_the_policy(benchmark: Scenario) -> None:
    from fleet.cli.fly import free_base_port
    from fleet.mavlink.geo import FieldFrame
    from fleet.mavlink.link import udpin_urls
    from fleet.mission.manager import Mission
    from fleet.mavlink.vehicle import MavlinkFleet
    from sim.autopilot import MockFleet, ScaledClock

    clock = ScaledClock(8.0)
    base = free_base_port(3)
    async with MockFleet(benchmark, base_port=base, clock=clock) as mocks:
        async with MavlinkFleet(udpin_urls("127.0.0.1", base, 3), FieldFrame(benchmark.origin), clock) as fleet:
            holder: dict[str, Mission] = {}

            def echo(event: Any) -> None:
                if event.kind == "armed" and event.vehicle == 2:
                    holder["mission"].interrupt()

            mission = holder["mission"] = Mission(benchmark, load_policy("planner", benchmark), fleet, clock,
                                                  MissionConfig(landing="land"), echo=echo)
            result = await mission.run()
        assert result.interrupted
        kinds = [e.kind for e in result.events]
        assert "mission" not in kinds and "interrupted" in kinds
        assert kinds.count("landed") == 3
        assert all(not v.snapshot()["armed"] for v in mocks.vehicles)
