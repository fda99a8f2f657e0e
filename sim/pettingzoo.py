"""A PettingZoo `ParallelEnv` over one copy of the batched env (E = 1).

Agents are `uav0 … uav{K-1}`; observations are the normalised o_k (Eq. 13), actions
(a_v, a_θ) ∈ [-1, 1]². When the episode ends (all collected or E_max: terminated; T_max:
truncated) every agent leaves together and the final observation is returned, as PettingZoo
expects; call `reset` to start again.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from pettingzoo.utils.env import ParallelEnv as _PettingZooParallelEnv

from sim.env import BatchedEnv
from sim.scenario import Scenario


class ParallelEnv(_PettingZooParallelEnv):
    metadata = {"name": "agrifleet_v0", "render_modes": []}

    def __init__(self, scenario: Scenario, start_jitter_m: float = 0.0) -> None:
        self.scenario = scenario
        self._env = BatchedEnv(scenario, num_envs=1, start_jitter_m=start_jitter_m)
        self.possible_agents = [f"uav{k}" for k in range(scenario.num_uavs)]
        self.agents: list[str] = []
        # Positions and volumes normalise into [0, 1], heading into [-1, 1].
        obs_space = spaces.Box(-1.0, 1.0, shape=(scenario.obs_dim,), dtype=np.float32)
        act_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.observation_spaces = {a: obs_space for a in self.possible_agents}
        self.action_spaces = {a: act_space for a in self.possible_agents}

    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    def _split(self, obs: torch.Tensor) -> dict[str, np.ndarray]:
        rows = obs[0].numpy().astype(np.float32)
        return {a: rows[k] for k, a in enumerate(self.possible_agents)}

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[dict, dict]:
        if seed is not None:
            for space in (*self.observation_spaces.values(), *self.action_spaces.values()):
                space.seed(seed)
        obs = self._env.reset(seed)
        self.agents = list(self.possible_agents)
        return self._split(obs), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"actions missing for agents {missing}")
        batch = torch.as_tensor(np.stack([np.asarray(actions[a], dtype=np.float32) for a in self.possible_agents]))
        _, reward, terminated, truncated, info = self._env.step(batch[None])
        obs = self._split(info["final_obs"])
        term, trunc = bool(terminated[0]), bool(truncated[0])
        rewards = {a: float(reward[0, k]) for k, a in enumerate(self.possible_agents)}
        infos = {
            a: {
                "collected_fraction": float(info["collected_fraction"][0]),
                "energy_j": float(info["energy_j"][0, k]),
                "safety_events": int(info["safety_events"][0, k]),
                "episode_steps": int(info["episode_steps"][0]),
            }
            for k, a in enumerate(self.possible_agents)
        }
        terminations = {a: term for a in self.possible_agents}
        truncations = {a: trunc for a in self.possible_agents}
        if term or trunc:
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def render(self) -> None:
        return None

    def close(self) -> None:
        return None

    def state(self) -> np.ndarray:
        return self._env.observe()[0].numpy().reshape(-1)
