"""Demonstrations: the classical planner's own transitions, in the learners' replay format.

A fine-tuned run (`--init`) is demonstrated by the policy it starts from instead, flown on the
run's own response: the demonstrations are then its own behaviour, and the BC term anchors the
actors to where they started while the fresh critics learn (rather than pulling them back
to the planner, which they had already passed).

The planner (`policies.planner.policy.PlannerPolicy`) is a policy already, so its flights
are offline data for the learners (RLPD, Ball et al., 2023). `record_demonstrations` flies
it through E copies of the batched env (`sim.make_env`) exactly as the trainer steps its
own copies, and stores each step's joint transitions (o, a, r = Σ_k r_k, o', f) in a
`policies.buffer.ReplayBuffer`: the actions are the ones the env applied, in [-1, 1]², and
a finished copy's o' is its `final_obs`, not the fresh episode the env already reset it to.

With `action_noise` σ > 0 the demonstrator flies with Gaussian noise on its actions (DART,
Laskey et al., 2017, "DART: Noise Injection for Robust Imitation Learning"): the flights then
pass through the states a clone's own small errors lead to, and show the way back from them,
which a clone of noise-free flights never sees. The noisy actions are the ones applied and
stored, so the rows stay transitions the env reproduces; cloning them by squared error learns
their mean, the demonstrator's own action.
"""

from __future__ import annotations

import math

import torch

import sim
from policies.base import Policy
from policies.buffer import ReplayBuffer
from policies.planner.policy import PlannerPolicy
from sim.scenario import Scenario


def _check_episodes(episodes: int) -> None:
    if episodes < 1:
        raise ValueError(f"demonstration episodes must be >= 1, got {episodes}")


def record_demonstrations(
    scenario: Scenario,
    episodes: int,
    buffer: ReplayBuffer,
    num_envs: int = 1,
    seed: int = 0,
    start_jitter_m: float = 0.0,
    demonstrator: Policy | None = None,
    action_noise: float = 0.0,
) -> int:
    """Fly the planner (or `demonstrator`) until `episodes` episodes have finished, adding every step's E
    transitions to `buffer` (on the buffer's device); returns the transitions added.

    `env.reset(seed)` then the stored actions, step by step, reproduce the stored rows. With
    no start jitter the E copies fly the same episode, so E > 1 pays only with jitter (or noise:
    `action_noise` is σ of the noise on every action, drawn from a generator seeded with `seed`).
    """
    _check_episodes(episodes)
    if action_noise < 0.0:
        raise ValueError(f"action_noise must be >= 0, got {action_noise}")
    noise = torch.Generator(device=buffer.device).manual_seed(seed)
    planner = demonstrator if demonstrator is not None else PlannerPolicy(scenario)
    planner.reset()
    env = sim.make_env(scenario, num_envs=num_envs, device=buffer.device, start_jitter_m=start_jitter_m)
    obs = env.reset(seed)
    finished = added = 0
    while finished < episodes:
        actions = planner.act(obs, env.state.remaining_bits)
        if action_noise > 0.0:
            actions = actions + action_noise * torch.randn(actions.shape, generator=noise, device=buffer.device)
        actions = actions.clamp(-1.0, 1.0)
        next_obs, reward, terminated, _truncated, info = env.step(actions)
        done = info["done"]
        real_next = torch.where(done[:, None, None], info["final_obs"], next_obs)
        buffer.add(obs, actions, reward.sum(-1), real_next, terminated)
        obs = next_obs
        finished += int(done.sum())
        added += num_envs
    return added


def demonstration_buffer(
    scenario: Scenario,
    episodes: int,
    num_envs: int = 1,
    seed: int = 0,
    start_jitter_m: float = 0.0,
    device: str | torch.device = "cpu",
    demonstrator: Policy | None = None,
    action_noise: float = 0.0,
) -> ReplayBuffer:
    """A replay buffer holding `episodes` planner (or `demonstrator`) episodes (and the partial ones flown beside them)."""
    _check_episodes(episodes)
    # Every copy finishes an episode at least every T_max steps, so this many rows always suffice.
    capacity = num_envs * math.ceil(episodes / num_envs) * scenario.max_steps
    buffer = ReplayBuffer(capacity, scenario.num_uavs, scenario.obs_dim, device=device)
    record_demonstrations(scenario, episodes, buffer, num_envs=num_envs, seed=seed, start_jitter_m=start_jitter_m,
                          demonstrator=demonstrator, action_noise=action_noise)
    return buffer
