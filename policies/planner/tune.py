"""Refining a plan in the world model: where each station is held, when its owner moves on
and where helpers wait, searched by the cross-entropy method.

`make_plan` prices tours with a cost model that cannot see data collected from afar: with a
link range of ≈ 55.7 m a UAV still collects while it leaves a station, or from the next
one. So the plan's hold points (the centres of its sensors' circles) and its rule "move on
once the station is empty" leave time on the table. `tune_plan` keeps the plan's stations
and tours and searches three sets of numbers, flying every candidate through the world
model (`simulate_plan`, the env's own step) from the scenario's start:

- per station, a shift of the owner's hold point (x, y), m;
- per station, the leave fraction λ_s ∈ [0, `MAX_LEAVE_FRACTION`]: the owner moves on
  once each member holds at most λ_s V_n;
- per UAV, a shift (x, y) of its helper offset, m.

The search is the cross-entropy method (Rubinstein 1999; de Boer et al. 2005): each
iteration draws `POPULATION` candidates from a diagonal Gaussian, ranks them by the same
key as `make_plan` (completes, then free of separation conflicts, then fewest steps, then
most data), and moves the Gaussian to the `ELITE` best with the spread smoothed by
`SPREAD_KEPT`. The plan it starts from is the first candidate, so the result is never worse
in the world model than that plan. Seeded: the same scenario, plan and seed
give the same tuned plan.

On benchmark-10mb the 196 steps of the plan become 183 after 25 iterations (600 flights,
≈ 36 s on one core; `agrifleet plan --tune`), and from 16 starts jittered ±5 m
(`agrifleet eval … --policy planner-tuned --episodes 16 --jitter 5 --seed 7`) 180–189 where
the plan takes 192–199: the gain is in the plan, not in the one start it was tuned from.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from policies.planner.plan import Plan, make_plan, run_key, simulate_plan
from sim.scenario import Scenario, with_dynamics

ITERATIONS = 25
"""Default CEM iterations (`agrifleet plan --tune`, `TrainConfig.demo_plan_tuning`)."""
POPULATION = 24
ELITE = 6
SPREAD_KEPT = 0.8
"""Each iteration's spread: this share of the last one plus the rest of the elite's."""
HOLD_SPREAD_M = 8.0
LEAVE_SPREAD = 0.15
HELPER_SPREAD_M = 4.0
SPREAD_FLOOR = 1e-3
"""Added to every spread so the search never collapses onto one point."""
MAX_LEAVE_FRACTION = 0.9
"""An owner never leaves a station with more than this share of a member's data still in it."""


def with_tuning(plan: Plan, params: np.ndarray) -> Plan:
    """`plan` with the hold shifts, leave fractions and helper shifts of a parameter vector
    [2 S + S + 2 K] (S stations, K UAVs); leave fractions are |λ| clipped to the maximum."""
    count, uavs = len(plan.stations), len(plan.tours)
    holds = params[: 2 * count].reshape(count, 2)
    leave = np.clip(np.abs(params[2 * count : 3 * count]), 0.0, MAX_LEAVE_FRACTION)
    helpers = params[3 * count : 3 * count + 2 * uavs].reshape(uavs, 2)
    return replace(
        plan,
        hold_offsets_m=tuple((float(x), float(y)) for x, y in holds),
        leave_fractions=tuple(float(v) for v in leave),
        helper_shifts_m=tuple((float(x), float(y)) for x, y in helpers),
        simulated_steps=None,
    )


def tuning_of(plan: Plan) -> np.ndarray:
    """The parameter vector of `plan`'s tuning (zeros where it has none): `with_tuning`'s inverse."""
    count, uavs = len(plan.stations), len(plan.tours)
    holds = np.array(plan.hold_offsets_m, dtype=np.float64).reshape(-1) if plan.hold_offsets_m else np.zeros(2 * count)
    leave = np.array(plan.leave_fractions, dtype=np.float64) if plan.leave_fractions else np.zeros(count)
    helpers = np.array(plan.helper_shifts_m, dtype=np.float64).reshape(-1) if plan.helper_shifts_m else np.zeros(2 * uavs)
    return np.concatenate([holds, leave, helpers])


def tune_plan(scenario: Scenario, plan: Plan, iterations: int | None = None, seed: int = 0) -> Plan:
    """The best of `plan` and `iterations` (None: `ITERATIONS`) × `POPULATION` tuned variants,
    flown in the world model; the search is centred on `plan`'s own tuning where it has one."""
    iterations = ITERATIONS if iterations is None else iterations
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    count, uavs = len(plan.stations), scenario.num_uavs
    spread = np.concatenate([np.full(2 * count, HOLD_SPREAD_M), np.full(count, LEAVE_SPREAD),
                             np.full(2 * uavs, HELPER_SPREAD_M)])
    mean = tuning_of(plan)
    first = simulate_plan(scenario, plan)
    best_key, best = run_key(first), (plan, first)
    rng = np.random.default_rng(seed)
    for _ in range(iterations):
        draws = mean + spread * rng.standard_normal((POPULATION, len(mean)))
        draws[:, 2 * count : 3 * count] = np.abs(draws[:, 2 * count : 3 * count])  # λ ≥ 0
        flown = []
        for params in draws:
            candidate = with_tuning(plan, params)
            run = simulate_plan(scenario, candidate)
            flown.append((run_key(run), candidate, run))
        order = sorted(range(POPULATION), key=lambda i: flown[i][0])
        if flown[order[0]][0] < best_key:
            best_key, best = flown[order[0]][0], flown[order[0]][1:]
        elite = draws[order[:ELITE]]
        mean = elite.mean(0)
        spread = SPREAD_KEPT * spread + (1.0 - SPREAD_KEPT) * elite.std(0) + SPREAD_FLOOR
    chosen, run = best
    return replace(chosen, simulated_steps=run.steps if run.completed else None)


def make_tuned_plan(scenario: Scenario, iterations: int | None = None, seed: int = 0) -> Plan:
    """`make_plan`'s plan for `scenario`, tuned.

    With a lagging response (any `[dynamics]` but ideal) a search centred on the untuned plan
    finds little: on benchmark-10mb under px4 none of its 600 flights beat the plan's 223
    steps, while the plan tuned for the ideal response flies 214 there. So the plan is tuned
    for the ideal response first and the search goes on from that one under the scenario's
    own; the untuned plan is kept if the tuned one does not beat it."""
    plan = make_plan(scenario)
    if scenario.dynamics.model == "ideal":
        return tune_plan(scenario, plan, iterations, seed)
    ideal = with_dynamics(scenario, "ideal")
    tuned = tune_plan(scenario, tune_plan(ideal, make_plan(ideal), iterations, seed), iterations, seed)
    return tuned if run_key(simulate_plan(scenario, tuned)) <= run_key(simulate_plan(scenario, plan)) else plan


__all__ = ["ITERATIONS", "make_tuned_plan", "tune_plan", "tuning_of", "with_tuning"]
