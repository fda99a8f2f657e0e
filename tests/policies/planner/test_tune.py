"""Tuning a plan in the world model: what the tuned fields do, the search, and where it is offered."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

import policies.planner.tune as tune
from fleet.cli.main import main as cli_main
from policies.checkpoint import load_policy
from policies.config import make_config
from policies.planner.plan import Plan, PlanFollower, make_plan, simulate_plan
from policies.planner.policy import PlannerPolicy
from sim.scenario import Scenario, with_dynamics
from tests.support.paths import REPO_ROOT


@pytest.fixture(scope="module")
def plan(benchmark: Scenario) -> Plan:
    return make_plan(benchmark)


def test_zero_tuning_flies_the_plan_unchanged(benchmark: Scenario, plan: Plan) -> None:
    zero = tune.with_tuning(plan, np.zeros(3 * len(plan.stations) + 2 * benchmark.num_uavs))
    assert zero.tuned and not plan.tuned
    assert simulate_plan(benchmark, zero) == simulate_plan(benchmark, plan)


def test_hold_offsets_move_the_owner_and_leave_fractions_let_it_go(benchmark: Scenario, plan: Plan) -> None:
    owner = next(k for k, tour in enumerate(plan.tours) if len(tour) >= 2)
    first, second = plan.tours[owner][:2]
    half = benchmark.sensor_volume_bits * 0.5  # every sensor half full
    untuned = PlanFollower(benchmark, plan).target_xy_m(owner, np.array([10.0, 10.0]), half)
    count = len(plan.stations)
    shifted = replace(plan, hold_offsets_m=tuple((3.0, -4.0) if s == first else (0.0, 0.0) for s in range(count)))
    target = PlanFollower(benchmark, shifted).target_xy_m(owner, np.array([10.0, 10.0]), half)
    assert untuned is not None and target is not None
    np.testing.assert_allclose(target - untuned, [3.0, -4.0], atol=1e-9)
    # At a leave fraction of 0.6 a half-full station is done for its owner: it heads for the next.
    leaving = replace(plan, leave_fractions=tuple(0.6 if s == first else 0.0 for s in range(count)))
    target = PlanFollower(benchmark, leaving).target_xy_m(owner, np.array([10.0, 10.0]), half)
    centre = PlanFollower(benchmark, plan)._centre(plan.stations[second].sensors)
    assert target is not None
    np.testing.assert_allclose(target, np.clip(centre, 1.0, benchmark.field_size_m - 1.0), atol=1e-9)


def test_tuning_never_loses_and_is_seeded(benchmark: Scenario, plan: Plan) -> None:
    before = simulate_plan(benchmark, plan)
    tuned = tune.tune_plan(benchmark, plan, iterations=2, seed=3)
    assert tuned.simulated_steps is not None and before.completed
    assert tuned.simulated_steps <= before.steps
    assert simulate_plan(benchmark, tuned).steps == tuned.simulated_steps
    assert all(0.0 <= v <= tune.MAX_LEAVE_FRACTION for v in tuned.leave_fractions)
    assert tune.tune_plan(benchmark, plan, iterations=2, seed=3) == tuned
    assert tune.tune_plan(benchmark, plan, iterations=0) == replace(plan, simulated_steps=before.steps)
    with pytest.raises(ValueError, match="iterations"):
        tune.tune_plan(benchmark, plan, iterations=-1)


def test_plan_cli_tune_and_the_tuned_policy(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
                                            benchmark: Scenario) -> None:
    monkeypatch.setattr(tune, "ITERATIONS", 1)
    path = str(REPO_ROOT / "scenarios" / "benchmark-10mb.toml")
    assert cli_main(["plan", path, "--json"]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert cli_main(["plan", path, "--json", "--tune"]) == 0
    tuned = json.loads(capsys.readouterr().out)
    assert not plain["tuned"] and tuned["tuned"]
    assert tuned["planner_steps"] <= plain["planner_steps"]
    assert len(tuned["helper_shifts_m"]) == 3
    assert all("leave_fraction" in leg and len(leg["hold_xy_m"]) == 2 for tour in tuned["tours"] for leg in tour)
    assert cli_main(["plan", path, "--tune"]) == 0
    assert "tuned in the world model" in capsys.readouterr().out
    policy = load_policy("planner-tuned", benchmark)
    assert isinstance(policy, PlannerPolicy) and policy.plan.tuned and policy.name == "planner-tuned"
    assert "tuning the planner's plan" in capsys.readouterr().err
    assert load_policy("planner", benchmark).name == "planner"


def test_demo_plan_tuning_is_checked() -> None:
    assert make_config("cpu-dart", demo_plan_tuning=5).demo_plan_tuning == 5
    assert make_config("cpu-dart-tuned").demo_plan_tuning == tune.ITERATIONS
    with pytest.raises(ValueError, match="demo_plan_tuning must be >= 0"):
        make_config("cpu-dart", demo_plan_tuning=-1)
    with pytest.raises(ValueError, match="demonstrated by the policy it starts from"):
        make_config("cpu-dart", demo_plan_tuning=5, init_checkpoint="x.pt")


def test_a_lagging_response_is_tuned_from_the_ideal_tuning(benchmark: Scenario) -> None:
    px4 = with_dynamics(benchmark, "px4")
    untuned = simulate_plan(px4, make_plan(px4))
    tuned = tune.make_tuned_plan(px4, iterations=1)
    assert tuned.tuned and tuned.simulated_steps is not None
    assert tuned.simulated_steps <= untuned.steps
    assert simulate_plan(px4, tuned).steps == tuned.simulated_steps
