"""Env throughput: agent-steps/s of the batched torch env for E = 1, 64, 1024, 4096 copies,
beside a plain per-copy Python loop over the same physics (`sim.env.transition` on numpy
arrays, one copy at a time) measured in the same run.

Target (issue 2): ≥ 1,000,000 agent-steps/s at E = 4096 on 2 CPU cores, ≥ 100× the loop.
The eager torch step is bound by memory passes over [E, K, N]; `make_env(..., compile=True)`
fuses them (the last rows), at the price of ~30 s of compilation per shape.

`--dynamics px4` flies a vehicle response model instead of the scenario's; with
`--dynamics-spread S` every row is measured twice, on the nominal response and with every
UAV's response parameters drawn per episode (`sim.env.BatchedEnv(dynamics_spread=S)`), the
cost of domain randomisation. `--envs 8 256` picks the rows.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

import sim
from sim.env import initial_state, transition
from sim.scenario import with_dynamics

ROOT = Path(__file__).resolve().parent.parent


def batched_rate(
    scenario: sim.Scenario, num_envs: int, seconds: float, compile: bool = False, dynamics_spread: float = 0.0,
) -> float:
    env = sim.make_env(scenario, num_envs=num_envs, compile=compile, dynamics_spread=dynamics_spread)
    env.reset(0)
    gen = torch.Generator().manual_seed(0)
    actions = [torch.rand(num_envs, scenario.num_uavs, 2, generator=gen) * 2 - 1 for _ in range(16)]
    for a in actions[:3]:
        env.step(a)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(actions[steps % len(actions)])
        steps += 1
    elapsed = time.perf_counter() - start
    return steps * num_envs * scenario.num_uavs / elapsed


def per_copy_loop_rate(scenario: sim.Scenario, num_envs: int, seconds: float) -> float:
    """The same physics, one copy at a time in a Python loop (numpy, no batching)."""
    rng = np.random.default_rng(0)
    states = [initial_state(scenario, np.zeros(())) for _ in range(num_envs)]
    fresh = initial_state(scenario, np.zeros(()))
    sensors = scenario.sensor_xy_m
    agent_steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for e in range(num_envs):
            result = transition(states[e], rng.uniform(-1, 1, (scenario.num_uavs, 2)), scenario, sensors)
            states[e] = fresh if (result.terminated or result.truncated) else result.state
        agent_steps += num_envs * scenario.num_uavs
    return agent_steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenario", default=str(ROOT / "scenarios" / "benchmark-10mb.toml"))
    parser.add_argument("--seconds", type=float, default=3.0, help="measuring time per row")
    parser.add_argument("--quick", action="store_true", help="0.5 s per row")
    parser.add_argument("--no-compile", action="store_true", help="skip the torch.compile'd rows (~30 s compile each)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's, one per core)")
    parser.add_argument("--dynamics", default=None, metavar="px4|ardupilot|FILE", help="vehicle response model (default: the scenario's)")
    parser.add_argument("--dynamics-spread", type=float, default=0.0, metavar="S",
                        help="also measure every row with per-episode randomised response parameters (spread S)")
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 64, 1024, 4096], metavar="E", help="rows: env copies")
    args = parser.parse_args()
    seconds = 0.5 if args.quick else args.seconds
    if args.threads:
        torch.set_num_threads(args.threads)
    scenario = with_dynamics(sim.load_scenario(args.scenario), args.dynamics)
    print(f"env throughput on {scenario.name} (K={scenario.num_uavs}, N={scenario.num_sensors}, "
          f"{scenario.dynamics.model} dynamics), torch {torch.__version__}, {torch.get_num_threads()} threads")
    baseline = per_copy_loop_rate(scenario, 64, seconds)
    print(f"  baseline: per-copy Python loop (numpy transition): {baseline:>12,.0f} agent-steps/s")
    print(f"  {'E':>6} {'agent-steps/s':>15} {'x baseline':>11}")
    for num_envs in args.envs:
        rate = batched_rate(scenario, num_envs, seconds)
        print(f"  {num_envs:>6} {rate:>15,.0f} {rate / baseline:>10.1f}x")
        if args.dynamics_spread > 0.0:
            randomised = batched_rate(scenario, num_envs, seconds, dynamics_spread=args.dynamics_spread)
            print(f"  {num_envs:>6} {randomised:>15,.0f} {randomised / baseline:>10.1f}x  "
                  f"(randomised ±{args.dynamics_spread:g}: {randomised / rate - 1:+.1%})")
    if not args.no_compile:
        for num_envs in [e for e in args.envs if e >= 1024]:
            rate = batched_rate(scenario, num_envs, seconds, compile=True)
            print(f"  {num_envs:>6} {rate:>15,.0f} {rate / baseline:>10.1f}x  (torch.compile)")


if __name__ == "__main__":
    main()
