"""What every policy the fleet can fly offers: deterministic actions from observations.

Learned actors use only the local observation o_k (decentralised execution); the classical
planner also reads the sensors' remaining data, which the fleet's ledger and the env both
know. Both calls are deterministic: evaluation and flight never sample.

`evaluate`, `rollout` and the fleet's mission loop take a `Policy`; `load_policy` makes one
(a `LearnedPolicy` from a checkpoint or the `PlannerPolicy`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import torch


@runtime_checkable
class Policy(Protocol):
    name: str
    """Short identity for logs and summaries, e.g. 'matrs:benchmark-10mb' or 'planner'."""

    def reset(self) -> None:
        """Forget any per-episode state; evaluation calls it before each run, the mission loop
        before the first tick."""

    def act(self, obs: torch.Tensor, remaining_bits: torch.Tensor) -> torch.Tensor:
        """Actions for all agents of E copies: obs [E, K, 5+3N] normalised, remaining [E, N]
        → actions [E, K, 2] in [-1, 1]."""

    def act_agent(self, agent: int, obs: torch.Tensor, remaining_bits: torch.Tensor) -> torch.Tensor:
        """Action of one agent `agent` from its own observation [5+3N] and remaining [N] → [2].

        It must equal row `agent` of `act` for the same inputs.
        """

    def act_agents(self, agents: Sequence[int], obs: torch.Tensor, remaining_bits: torch.Tensor) -> torch.Tensor:
        """Actions of the distinct agents `agents` [M], each from its own observation (obs
        [M, 5+3N], row i that of agents[i]) and the one ledger remaining [N] → [M, 2].

        The fleet's mission loop calls this once per phase group of vehicles; row i must
        equal `act_agent(agents[i], obs[i], remaining_bits)`.
        """
