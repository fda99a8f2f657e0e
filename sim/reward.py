"""The five reward terms of paper Sec. 3.3, per agent per step.

R_k(t) = r_safety + r_guide + r_collect + r_comp + r_step, with
- r_safety  = −10 if C_k(t) = 1
- r_guide   = +0.5 if UAV k got closer to its nearest un-serviced sensor, −5 if its move
              tried to leave the task area (the −5 replaces the +0.5), else 0
- r_collect = 50 ΔD_k / D_unit, D_unit = volume / 5
- r_comp    = +200 to every agent in the step the last bit is collected
- r_step    = −0.1
"""

from __future__ import annotations

from typing import Any

from sim.scenario import Reward


def reward_terms(
    safety_flag: Any,
    left_field: Any,
    approached: Any,
    collected_bits: Any,
    completed_now: Any,
    unit_bits: float,
    weights: Reward,
) -> dict[str, Any]:
    """Each term separately, [..., K]; `completed_now` is [...] and broadcasts to all agents."""
    # Masks as multiplications: cheaper than `where` on torch CPU, and exact for finite weights.
    zero = 0.0 * collected_bits
    return {
        "safety": safety_flag * weights.safety_penalty + zero,
        "guide": left_field * weights.guide_outside + (approached & ~left_field) * weights.guide_approach + zero,
        "collect": weights.collect_per_unit * collected_bits / unit_bits,
        "completion": completed_now[..., None] * weights.completion_bonus + zero,
        "step": zero + weights.step_penalty,
    }


def step_reward(*args: Any, **kwargs: Any) -> Any:
    """R_k(t): the sum of `reward_terms` (same arguments), [..., K]."""
    terms = reward_terms(*args, **kwargs)
    return terms["safety"] + terms["guide"] + terms["collect"] + terms["completion"] + terms["step"]
