"""The classical reference policy the fleet can fly (`--policy planner`), and its measurement.

- `PlannerPolicy(scenario)`: the `policies.base.Policy` that flies the plan of
  `policies.planner.plan.make_plan` closed loop (see that module for how the plan is built
  and followed).
- `run_planner(scenario)`: one episode through `sim.make_env(scenario, 1)`, measured.
- `lower_bound_steps(scenario)`: completion steps no policy can beat
  (`policies.planner.bound`, with the argument).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from policies.base import Policy
from policies.planner.bound import lower_bound_steps
from policies.planner.plan import Plan, PlanFollower, make_plan
from sim.env import make_env
from sim.scenario import Scenario


class PlannerPolicy(Policy):
    """The classical planner as a flyable `Policy`.

    Reads from o_k only the UAV's own x, y, v, θ (de-normalised with the scenario: positions
    × D, speed × v_max, heading × π) and, from the ledger, every sensor's remaining bits.
    """

    name = "planner"

    def __init__(self, scenario: Scenario, plan: Plan | None = None) -> None:
        self.scenario = scenario
        self.plan = plan if plan is not None else make_plan(scenario)
        self.name = "planner-tuned" if self.plan.tuned else "planner"
        self.follower = PlanFollower(scenario, self.plan)

    def reset(self) -> None:
        """Nothing to forget: every action is a function of the current observation and
        ledger alone, which is what keeps the policy right when a vehicle lags its plan."""

    def _actions(self, agents: Sequence[int], obs: np.ndarray, remaining_bits: np.ndarray) -> np.ndarray:
        """[M, 2] from obs [M, 5 + 3N] (float64) of UAVs `agents`: the own x, y, v, θ de-normalised."""
        size = self.scenario.field_size_m
        xy = obs[:, :2] * size
        speed = obs[:, 2] * self.scenario.flight.max_speed_mps
        heading = obs[:, 3] * math.pi
        return self.follower.actions(agents, xy, speed, heading, remaining_bits)

    def act_agents(self, agents: Sequence[int], obs: torch.Tensor, remaining_bits: torch.Tensor) -> torch.Tensor:
        ks = [int(k) for k in agents]
        if ks and not 0 <= min(ks) <= max(ks) < self.scenario.num_uavs:
            raise ValueError(f"agents must be in [0, {self.scenario.num_uavs}), got {ks}")
        obs_np = torch.as_tensor(obs).detach().cpu().numpy().astype(np.float64)
        rem_np = torch.as_tensor(remaining_bits).detach().cpu().numpy().astype(np.float64)
        if obs_np.shape != (len(ks), self.scenario.obs_dim) or rem_np.shape != (self.scenario.num_sensors,):
            raise ValueError(
                f"act_agents expects obs [{len(ks)}, {self.scenario.obs_dim}] and remaining [{self.scenario.num_sensors}], "
                f"got {list(obs_np.shape)} and {list(rem_np.shape)}"
            )
        return torch.from_numpy(self._actions(ks, obs_np, rem_np).astype(np.float32))

    def act_agent(self, agent: int, obs: torch.Tensor, remaining_bits: torch.Tensor) -> torch.Tensor:
        if not 0 <= agent < self.scenario.num_uavs:
            raise ValueError(f"agent must be in [0, {self.scenario.num_uavs}), got {agent}")
        obs_t = torch.as_tensor(obs)
        if tuple(obs_t.shape) != (self.scenario.obs_dim,) or tuple(torch.as_tensor(remaining_bits).shape) != (self.scenario.num_sensors,):
            raise ValueError(
                f"act_agent expects obs [{self.scenario.obs_dim}] and remaining [{self.scenario.num_sensors}], "
                f"got {list(obs_t.shape)} and {list(torch.as_tensor(remaining_bits).shape)}"
            )
        return self.act_agents([agent], obs_t[None, :], remaining_bits)[0]

    def act(self, obs: torch.Tensor, remaining_bits: torch.Tensor) -> torch.Tensor:
        obs_t = torch.as_tensor(obs)
        obs_np = obs_t.detach().cpu().double().numpy()
        rem_np = torch.as_tensor(remaining_bits).detach().cpu().double().numpy()
        k, n = self.scenario.num_uavs, self.scenario.num_sensors
        if obs_np.ndim != 3 or obs_np.shape[1:] != (k, self.scenario.obs_dim) or rem_np.shape != (obs_np.shape[0], n):
            raise ValueError(
                f"act expects obs [E, {k}, {self.scenario.obs_dim}] and remaining [E, {n}], "
                f"got {list(obs_np.shape)} and {list(rem_np.shape)}"
            )
        actions = np.array([self._actions(range(k), obs_np[e], rem_np[e]) for e in range(obs_np.shape[0])])
        return torch.as_tensor(actions, dtype=torch.float32, device=obs_t.device).reshape(obs_np.shape[0], k, 2)


@dataclass(frozen=True)
class PlanResult:
    """One measured planner episode (env copy 0 of `sim.make_env(scenario, 1)`)."""

    scenario_name: str
    plan: Plan
    completed: bool
    planner_steps: int | None
    """Steps until the last bit was collected; None when the episode ended without it."""
    episode_steps: int
    lower_bound_steps: int
    collection_rate: float
    """Fraction of all data collected, 0 … 1."""
    energy_j: tuple[float, ...]
    """Per UAV, E_k (Eq. 4) over the episode."""
    safety_events: tuple[int, ...]
    """Per UAV, steps with C_k = 1."""
    tracks_xy_m: tuple[np.ndarray, ...]
    """Per UAV, [T + 1, 2] positions from the start to the last step."""

    @property
    def bound_ratio(self) -> float | None:
        return None if self.planner_steps is None else self.planner_steps / self.lower_bound_steps


def run_planner(
    scenario: Scenario, seed: int = 0, policy: PlannerPolicy | None = None, start_jitter_m: float = 0.0
) -> PlanResult:
    """Execute the planner in the env for one episode (up to T_max) and measure it."""
    policy = policy or PlannerPolicy(scenario)
    policy.reset()
    env = make_env(scenario, 1, start_jitter_m=start_jitter_m)
    obs = env.reset(seed)
    size = scenario.field_size_m
    tracks = [obs[0, :, :2].double().numpy() * size]
    while True:
        remaining = env.state.remaining_bits
        obs, _, _, _, info = env.step(policy.act(obs, remaining))
        tracks.append(info["final_obs"][0, :, :2].double().numpy() * size)
        if bool(info["done"][0]):
            break
    completed = bool(info["completed"][0])
    steps = int(info["episode_steps"][0])
    per_uav = np.stack(tracks, 1)  # [K, T + 1, 2]
    return PlanResult(
        scenario_name=scenario.name,
        plan=policy.plan,
        completed=completed,
        planner_steps=steps if completed else None,
        episode_steps=steps,
        lower_bound_steps=lower_bound_steps(scenario),
        collection_rate=float(info["collected_fraction"][0]),
        energy_j=tuple(float(e) for e in info["energy_j"][0]),
        safety_events=tuple(int(c) for c in info["safety_events"][0]),
        tracks_xy_m=tuple(per_uav[k] for k in range(scenario.num_uavs)),
    )


__all__ = ["Plan", "PlanResult", "PlannerPolicy", "lower_bound_steps", "make_plan", "run_planner"]
