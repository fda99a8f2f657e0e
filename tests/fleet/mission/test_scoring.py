"""The ledger: scoring a phase group in one call gives exactly the numbers of one tick after another."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fleet.mission.scoring import MissionLedger
from sim.collection import collect, link_rates_bps
from sim.energy import step_energy_j
from sim.scenario import Scenario


def reference_scores(scenario: Scenario, ticks: list[tuple[int, np.ndarray, float]]) -> list[tuple[tuple[float, ...], float, float]]:
    """One tick at a time straight through `sim.collection` and `sim.energy` (what the ledger did
    before it scored groups): ΔD_kn, Σ_n D_kn and E_k per tick, and the remaining after all."""
    remaining = np.asarray(scenario.sensor_volume_bits, dtype=np.float64).copy()
    total = np.zeros(scenario.num_uavs)
    energy = np.zeros(scenario.num_uavs)
    out = []
    for k, xy, speed in ticks:
        rates = link_rates_bps(xy.reshape(1, 2), scenario.sensor_xy_m, remaining, scenario.radio)
        delta, remaining = collect(rates, remaining, scenario.step_s)
        total[k] += float(delta[0].sum())
        energy[k] += float(step_energy_j(float(speed), scenario.step_s, scenario.rotor))
        out.append((tuple(float(b) for b in delta[0]), float(total[k]), float(energy[k])))
    return out


def random_ticks(scenario: Scenario, rng: np.random.Generator, slots: int, k: int) -> list[list[tuple[int, np.ndarray, float]]]:
    """`slots` slots of `k` vehicles each, near the sensors so that they collect and empty them."""
    sensors = scenario.sensor_xy_m
    groups = []
    for _ in range(slots):
        near = sensors[rng.integers(0, len(sensors), k)] + rng.normal(0.0, 25.0, (k, 2))
        speeds = rng.uniform(0.0, 15.0, k)
        groups.append([(i, near[i], float(speeds[i])) for i in range(k)])
    return groups


@pytest.mark.parametrize("access", ["parallel", "shared"])
def test_score_many_equals_one_tick_after_another(benchmark: Scenario, access: str) -> None:
    # Small volumes so that sensors empty part-way through a group, many times over.
    scenario = dataclasses.replace(benchmark, uav_start_xy_m=np.zeros((12, 2)), uav_start_heading_rad=np.zeros(12),
                                   sensor_volume_bits=benchmark.sensor_volume_bits / 40.0,
                                   radio=dataclasses.replace(benchmark.radio, multiple_access=access))
    rng = np.random.default_rng(3)
    groups = random_ticks(scenario, rng, slots=60, k=12)
    ledger = MissionLedger(scenario)
    got = []
    for group in groups:
        order = rng.permutation(len(group))[: rng.integers(1, len(group) + 1)]
        members = [group[i] for i in sorted(order)]
        scores = ledger.score_many([k for k, _, _ in members], np.array([xy for _, xy, _ in members]),
                                   [v for _, _, v in members])
        got.extend(zip(members, scores, strict=True))
    sequential = MissionLedger(scenario)
    flat = [member for member, _ in got]
    for (k, xy, speed), score in got:
        one = sequential.score(k, xy, speed)
        assert (score.step_bits, score.total_bits, score.energy_j) == (one.step_bits, one.total_bits, one.energy_j)
    assert np.array_equal(ledger.remaining_bits, sequential.remaining_bits)
    assert np.array_equal(ledger.collected_kn, sequential.collected_kn)
    reference = reference_scores(scenario, flat)
    assert [(s.step_bits, s.total_bits, s.energy_j) for _, s in got] == reference
    assert ledger.complete  # the volumes ran out on the way, so runs were cut where sensors emptied


def test_score_many_refuses_a_vehicle_twice_or_out_of_range(benchmark: Scenario) -> None:
    ledger = MissionLedger(benchmark)
    with pytest.raises(ValueError, match="once"):
        ledger.score_many([0, 0], np.zeros((2, 2)), [0.0, 0.0])
    with pytest.raises(ValueError, match="not a UAV"):
        ledger.score_many([0, 7], np.zeros((2, 2)), [0.0, 0.0])
