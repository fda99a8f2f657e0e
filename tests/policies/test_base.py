"""The shipped policies are `Policy`s: the planner and a loaded checkpoint, as `load_policy` gives them."""

from __future__ import annotations

import pytest
import torch

import sim
from policies.base import Policy
from policies.checkpoint import load_policy
from sim.scenario import Scenario


@pytest.mark.parametrize("spec", ["planner", "default"])
def test_load_policy_gives_a_policy_whose_act_agent_is_its_act_row(spec: str, benchmark: Scenario) -> None:
    policy = load_policy(spec, benchmark)
    assert isinstance(policy, Policy) and policy.name
    policy.reset()
    env = sim.make_env(benchmark, num_envs=2)
    obs = env.reset(0)
    remaining = env.state.remaining_bits
    actions = policy.act(obs, remaining)
    assert actions.shape == (2, benchmark.num_uavs, 2) and bool((actions.abs() <= 1.0).all())
    for k in range(benchmark.num_uavs):
        assert torch.allclose(policy.act_agent(k, obs[1, k], remaining[1]), actions[1, k], atol=1e-6)



@pytest.mark.parametrize("spec", ["planner", "default"])
def test_act_agents_rows_are_each_agents_act_agent(spec: str, benchmark: Scenario) -> None:
    """The mission's batched call for a phase group: consecutive agents (its groups), any
    other subset and order, and a single agent all give each agent's own action."""
    policy = load_policy(spec, benchmark)
    env = sim.make_env(benchmark, num_envs=3)
    obs = env.reset(4)
    for _ in range(5):  # off the start grid: moving UAVs, some data collected
        obs, *_ = env.step(policy.act(obs, env.state.remaining_bits))
    remaining = env.state.remaining_bits
    for agents in ([0, 1, 2], [1, 2], [2, 0], [1]):
        for e in range(3):
            rows = policy.act_agents(agents, obs[e, agents], remaining[e])
            assert rows.shape == (len(agents), 2)
            for i, k in enumerate(agents):
                one = policy.act_agent(k, obs[e, k], remaining[e])
                if spec == "planner" or len(agents) == 1:
                    assert torch.equal(rows[i], one)
                else:
                    assert torch.allclose(rows[i], one, atol=1e-6)


def test_planner_act_agents_refuses_an_agent_it_does_not_have(benchmark: Scenario) -> None:
    policy = load_policy("planner", benchmark)
    obs = torch.zeros(2, benchmark.obs_dim)
    with pytest.raises(ValueError, match="agents must be in"):
        policy.act_agents([0, benchmark.num_uavs], obs, torch.zeros(benchmark.num_sensors))
    with pytest.raises(ValueError, match="expects obs"):
        policy.act_agents([0], obs, torch.zeros(benchmark.num_sensors))
