"""The fleet controller: one batched decision for a phase group is each member's own decision."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fleet.mavlink.geo import FieldFrame
from fleet.mission.controller import FleetController
from fleet.mission.shield import ShieldConfig, predict_peers
from policies.checkpoint import load_policy
from sim.scenario import Scenario


def crowded(benchmark: Scenario, count: int, rng: np.random.Generator) -> Scenario:
    return dataclasses.replace(benchmark, uav_start_xy_m=rng.uniform(60.0, 140.0, (count, 2)),
                               uav_start_heading_rad=rng.uniform(-np.pi, np.pi, count))


@pytest.mark.parametrize("spec", ["planner", "default"])
def test_group_decision_equals_one_vehicle_at_a_time(benchmark: Scenario, spec: str) -> None:
    """Bit for bit with the planner; the network's batched matmul may differ from the
    single-row one in the last bits of float32."""
    rng = np.random.default_rng(11)
    count = 8 if spec == "planner" else benchmark.num_uavs  # a checkpoint flies its own K
    scenario = crowded(benchmark, count, rng)
    shield = ShieldConfig(field_size_m=scenario.field_size_m, safe_distance_m=scenario.flight.safe_distance_m,
                          brake_accel_mps2=scenario.flight.max_accel_mps2)
    controller = FleetController(scenario, load_policy(spec, scenario), FieldFrame(scenario.origin), shield)
    remaining = np.asarray(scenario.sensor_volume_bits, dtype=np.float64).copy()
    collected = np.zeros((count, scenario.num_sensors))
    xy = scenario.uav_start_xy_m.copy()
    interventions = 0
    for tick in range(30):
        velocity = rng.normal(0.0, 4.0, (count, 2))
        peers = predict_peers(xy, velocity, rng.uniform(0.0, 0.2, count), scenario.uav_start_xy_m, 1.0,
                              np.zeros(count, dtype=bool), scenario.flight.max_accel_mps2)
        members = np.sort(rng.permutation(count)[: rng.integers(1, count + 1)])
        altitude = list(rng.uniform(9.0, 11.0, len(members)))
        age = rng.uniform(0.0, 0.1, len(members))
        batch = controller.decide(members, xy[members], altitude, remaining, collected[members], peers, members, age)
        for i, k in enumerate(members):
            one = controller.decide(np.array([k]), xy[[k]], [altitude[i]], remaining, collected[[k]], peers,
                                    np.array([k]), age[[i]])
            assert np.array_equal(batch.observation[i], one.observation[0])
            if spec == "planner":
                assert np.array_equal(batch.action[i], one.action[0])
                assert batch.setpoint_ned_mps[i] == one.setpoint_ned_mps[0]
                assert (batch.heading_rad[i], batch.speed_mps[i]) == (one.heading_rad[0], one.speed_mps[0])
                assert (batch.shield[i], bool(batch.safety_flag[i])) == (one.shield[0], bool(one.safety_flag[0]))
            else:
                assert np.allclose(batch.action[i], one.action[0], atol=1e-6)
                assert np.allclose(batch.setpoint_ned_mps[i], one.setpoint_ned_mps[0], atol=1e-4)
            interventions += one.shield[0] is not None
        controller.commit(batch)
        xy = np.clip(xy + velocity * scenario.step_s, 0.0, scenario.field_size_m)
        collected += rng.uniform(0.0, 1e4, collected.shape) * (tick % 3 == 0)
        remaining = np.maximum(remaining - 2e5 * rng.uniform(size=remaining.shape), 0.0)
    assert interventions > 0  # the crowd made the shield act


def test_commit_moves_only_the_decided_vehicles(benchmark: Scenario) -> None:
    policy = load_policy("planner", benchmark)
    shield = ShieldConfig(field_size_m=benchmark.field_size_m, safe_distance_m=benchmark.flight.safe_distance_m,
                          brake_accel_mps2=benchmark.flight.max_accel_mps2)
    controller = FleetController(benchmark, policy, FieldFrame(benchmark.origin), shield)
    nobody = predict_peers(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), 1.0, False, 3.0)
    before = controller.heading_rad.copy()
    decisions = controller.decide(np.array([1]), benchmark.uav_start_xy_m[[1]], [10.0],
                                  benchmark.sensor_volume_bits, np.zeros((1, benchmark.num_sensors)), nobody)
    controller.commit(decisions)
    assert controller.speed_mps[1] == decisions.speed_mps[0] > 0.0
    assert controller.speed_mps[[0, 2]].tolist() == [0.0, 0.0]
    assert controller.heading_rad[[0, 2]].tolist() == before[[0, 2]].tolist()
