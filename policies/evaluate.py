"""Deterministic evaluation of a policy in the env: the paper's Table 4 figures and trajectories.

`completion_steps` is Table 4's metric: the step of the episode in which the last bit was
collected (None when the episode ended without collecting everything).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

import sim
from policies.base import Policy
from sim.scenario import Scenario


@dataclass(frozen=True)
class EpisodeResult:
    collection_rate: float
    completion_steps: int | None
    steps: int
    energy_kj: list[float]  # per UAV
    safety_events: list[int]  # per UAV
    reward: float  # team reward Σ_t Σ_k r_k


@dataclass(frozen=True)
class EvalResult:
    scenario: str
    policy: str
    episodes: list[EpisodeResult] = field(default_factory=list)

    @property
    def collection_rate(self) -> float:
        return float(np.mean([e.collection_rate for e in self.episodes]))

    @property
    def completed(self) -> int:
        """How many episodes collected everything."""
        return sum(e.completion_steps is not None for e in self.episodes)

    @property
    def completion_steps(self) -> int | None:
        """The worst episode's completion step when every episode completed, else None."""
        completed = [e.completion_steps for e in self.episodes if e.completion_steps is not None]
        return max(completed) if len(completed) == len(self.episodes) else None

    @property
    def energy_kj(self) -> list[float]:
        return [float(v) for v in np.mean([e.energy_kj for e in self.episodes], axis=0)]

    @property
    def safety_events(self) -> int:
        """Steps with C_k = 1, summed over UAVs and episodes."""
        return int(sum(sum(e.safety_events) for e in self.episodes))

    def to_json(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "policy": self.policy,
            "episodes": len(self.episodes),
            "collection_rate": self.collection_rate,
            "completion_steps": self.completion_steps,
            "energy_kj": self.energy_kj,
            "safety_events": self.safety_events,
            "reward": float(np.mean([e.reward for e in self.episodes])),
            "per_episode": [e.__dict__ for e in self.episodes],
        }

    def summary(self) -> str:
        steps = "not completed" if self.completion_steps is None else f"{self.completion_steps} steps"
        energy = ", ".join(f"{v:.1f}" for v in self.energy_kj)
        return (
            f"{self.policy} on {self.scenario} ({len(self.episodes)} episode(s)): "
            f"collection {100 * self.collection_rate:.1f} %, completion {steps}, "
            f"energy per UAV [{energy}] kJ, safety events {self.safety_events}"
        )


@dataclass(frozen=True)
class Rollout:
    """One episode step by step: positions [T+1, K, 2] m, remaining [T+1, N] bits, actions [T, K, 2]."""

    positions_m: np.ndarray
    remaining_bits: np.ndarray
    actions: np.ndarray
    result: EpisodeResult

    def tracks(self) -> list[np.ndarray]:
        """Per-UAV tracks [T+1, 2], as `policies.plots.draw_tracks` takes them."""
        return [self.positions_m[:, k] for k in range(self.positions_m.shape[1])]


def _episode_result(info: dict[str, torch.Tensor], row: int, reward: float) -> EpisodeResult:
    completed = bool(info["completed"][row])
    steps = int(info["episode_steps"][row])
    return EpisodeResult(
        collection_rate=float(info["collected_fraction"][row]),
        completion_steps=steps if completed else None,
        steps=steps,
        energy_kj=[float(v) / 1000.0 for v in info["energy_j"][row]],
        safety_events=[int(v) for v in info["safety_events"][row]],
        reward=reward,
    )


@torch.no_grad()
def evaluate(
    scenario: Scenario, policy: Policy, episodes: int = 1, seed: int = 0, start_jitter_m: float = 0.0
) -> EvalResult:
    """Run `episodes` copies at once with deterministic actions until each has ended once."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    env = sim.make_env(scenario, num_envs=episodes, start_jitter_m=start_jitter_m)
    obs = env.reset(seed)
    policy.reset()
    returns = torch.zeros(episodes, dtype=torch.float64)
    results: list[EpisodeResult | None] = [None] * episodes
    while any(r is None for r in results):
        actions = policy.act(obs, env.state.remaining_bits)
        obs, reward, _, _, info = env.step(actions)
        returns += reward.sum(-1).to(torch.float64)
        for row in info["done"].nonzero().flatten().tolist():
            if results[row] is None:
                results[row] = _episode_result(info, row, float(returns[row]))
        returns[info["done"]] = 0.0
    return EvalResult(scenario.name, policy.name, [r for r in results if r is not None])


@torch.no_grad()
def rollout(scenario: Scenario, policy: Policy, seed: int = 0, start_jitter_m: float = 0.0) -> Rollout:
    """One deterministic episode with every step's positions and remaining data recorded."""
    env = sim.make_env(scenario, num_envs=1, start_jitter_m=start_jitter_m)
    obs = env.reset(seed)
    policy.reset()
    positions = [env.state.xy_m[0].clone()]
    remaining = [env.state.remaining_bits[0].clone()]
    actions_taken = []
    total = 0.0
    while True:
        actions = policy.act(obs, env.state.remaining_bits)
        before = env.state
        obs, reward, _, _, info = env.step(actions)
        total += float(reward.sum())
        actions_taken.append(actions[0].clamp(-1.0, 1.0))
        if bool(info["done"][0]):
            # The env has already reset this copy; its last position is the one it ended on.
            final = sim.transition(before, actions.clamp(-1.0, 1.0), scenario, env.sensor_xy_m).state
            positions.append(final.xy_m[0])
            remaining.append(final.remaining_bits[0])
            return Rollout(
                torch.stack(positions).numpy(), torch.stack(remaining).numpy(),
                torch.stack(actions_taken).numpy(), _episode_result(info, 0, total),
            )
        positions.append(env.state.xy_m[0].clone())
        remaining.append(env.state.remaining_bits[0].clone())


def cli_main(args: argparse.Namespace) -> int:
    """`agrifleet eval SCENARIO --policy P --episodes N [--dynamics D] [--json] [--plot FILE]`.

    Bad input raises `ScenarioError` or `CheckpointError`; the command line prints them."""
    from policies.checkpoint import load_policy
    from sim.scenario import with_dynamics

    scenario = with_dynamics(sim.load_scenario(args.scenario), args.dynamics)
    policy = load_policy(args.policy, scenario)
    result = evaluate(scenario, policy, episodes=args.episodes, seed=args.seed, start_jitter_m=args.jitter)
    if args.plot:
        from policies.plots import save_trajectory_plot

        track = rollout(scenario, policy, seed=args.seed, start_jitter_m=args.jitter)
        steps = track.result.completion_steps
        title = f"{policy.name} on {scenario.name}: " + (f"{steps} steps" if steps else "not completed")
        save_trajectory_plot(scenario, track.tracks(), args.plot, title)
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
    else:
        print(result.summary())
        if args.plot:
            print(f"trajectory plot: {args.plot}")
    return 0
