"""`agrifleet plan SCENARIO [--json] [--plot FILE] [--tune]`: plan (and tune), fly through the env, report."""

from __future__ import annotations

import argparse
import json

import torch

from policies.planner.plan import Plan
from policies.planner.policy import PlannerPolicy, PlanResult, run_planner
from policies.planner.tune import make_tuned_plan
from sim.scenario import load_scenario, with_dynamics


def result_json(result: PlanResult) -> dict[str, object]:
    plan = result.plan
    return {
        "scenario": result.scenario_name,
        "lower_bound_steps": result.lower_bound_steps,
        "planner_steps": result.planner_steps,
        "bound_ratio": result.bound_ratio,
        "episode_steps": result.episode_steps,
        "completed": result.completed,
        "collection_rate": result.collection_rate,
        "energy_kj": [e / 1e3 for e in result.energy_j],
        "safety_events": sum(result.safety_events),
        "safety_events_per_uav": list(result.safety_events),
        "assignment": [list(a) for a in plan.assignment],
        "station_radius_m": plan.station_radius_m,
        "tours": [
            [{"sensors": list(plan.stations[s].sensors), "hold_xy_m": list(hold_point_m(plan, s)),
              "leave_fraction": plan.leave_fractions[s] if plan.leave_fractions else 0.0} for s in tour]
            for tour in plan.tours
        ],
        "estimated_steps": list(plan.estimated_steps),
        "tuned": plan.tuned,
        "helper_shifts_m": [list(v) for v in plan.helper_shifts_m],
    }


def hold_point_m(plan: Plan, station: int) -> tuple[float, float]:
    """Where the owner holds at `station` while all its sensors hold data (tuned shift included)."""
    x, y = plan.stations[station].centre_xy_m
    dx, dy = plan.hold_offsets_m[station] if plan.hold_offsets_m else (0.0, 0.0)
    return (x + dx, y + dy)


def result_report(result: PlanResult) -> str:
    plan = result.plan
    tuned = ", tuned in the world model" if plan.tuned else ""
    lines = [f"{result.scenario_name}: classical planner (station radius {plan.station_radius_m:.1f} m{tuned})"]
    for k, tour in enumerate(plan.tours):
        legs = " -> ".join(
            f"[{','.join(str(n) for n in plan.stations[s].sensors)}]@({hold_point_m(plan, s)[0]:.0f},"
            f"{hold_point_m(plan, s)[1]:.0f})" + (f" leave {plan.leave_fractions[s]:.0%}" if plan.tuned else "")
            for s in tour
        ) or "(no stations: helps the others)"
        lines.append(f"  UAV {k}: {legs}  (cost model {plan.estimated_steps[k]} steps)")
    steps = "not completed" if result.planner_steps is None else f"{result.planner_steps} steps"
    ratio = "" if result.bound_ratio is None else f", {result.bound_ratio:.2f} x the bound"
    lines += [
        f"  planner completion    {steps} (episode {result.episode_steps} steps)",
        f"  lower bound           {result.lower_bound_steps} steps{ratio}",
        f"  collection rate       {100.0 * result.collection_rate:.1f} %",
        "  energy per UAV        " + ", ".join(f"{e / 1e3:.2f} kJ" for e in result.energy_j),
        f"  safety events         {sum(result.safety_events)} ({', '.join(str(c) for c in result.safety_events)} per UAV)",
    ]
    return "\n".join(lines)


def cli_main(args: argparse.Namespace) -> int:
    """`agrifleet plan SCENARIO [--json] [--plot FILE] [--seed N] [--dynamics D] [--tune]`; a bad
    scenario or `--dynamics` raises `ScenarioError`, which the command line prints."""
    scenario = with_dynamics(load_scenario(args.scenario), args.dynamics)
    torch.set_num_threads(1)
    policy = PlannerPolicy(scenario, make_tuned_plan(scenario)) if args.tune else None
    result = run_planner(scenario, seed=args.seed, policy=policy)
    if args.plot:
        from policies.plots import save_trajectory_plot

        title = f"{scenario.name}: planner, " + (
            f"{result.planner_steps} steps (bound {result.lower_bound_steps})" if result.completed
            else f"{100.0 * result.collection_rate:.1f} % in {result.episode_steps} steps"
        )
        save_trajectory_plot(scenario, result.tracks_xy_m, args.plot, title)
    if args.json:
        print(json.dumps(result_json(result)))
    else:
        print(result_report(result))
        if args.plot:
            print(f"  plot                  {args.plot}")
    return 0
