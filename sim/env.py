"""The batched multi-agent environment: E independent copies of one scenario stepped at once.

`transition` is the whole world step as one pure function over arrays (numpy for a single
copy, torch for a batch); `BatchedEnv` holds torch state for E copies, validates actions,
and resets finished copies in place, handing back their final observation so a trainer can
bootstrap truncated episodes.

Episode end: terminated when every sensor is empty or a UAV's energy reaches E_max;
truncated (bootstrap) at T_max steps.

The scenario's `[dynamics]` decides how the UAVs fly the commanded velocity: `ideal` steps
the paper's kinematics as they are (`sim.kinematics.advance`); any other model carries a
`VehicleState` per UAV and moves the UAVs, and charges their energy, at the flown velocity
(`sim.kinematics.advance_responding`, `sim.dynamics`).

Domain randomisation: `BatchedEnv(..., dynamics_spread=s)` gives every UAV of every copy its
own response parameters (`sim.dynamics.sample_dynamics`, `Spread.of(s)`), drawn afresh from
the env's generator whenever the copy resets, so each training episode flies a slightly
different vehicle; they travel in `WorldState.dynamics`. The single-copy numpy `transition`
and every env built with s = 0 fly the scenario's nominal `Dynamics`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from sim.arrays import namespace
from sim.dynamics import SampledDynamics, Spread, VehicleState, rest_state, sample_dynamics
from sim.collection import collect, nearest_unserviced_sq, pair_distance_sq_m2, served_rates_bps
from sim.energy import step_energy_j
from sim.kinematics import advance, advance_responding, safety_flag, separation_conflict
from sim.observation import observe
from sim.reward import step_reward
from sim.scenario import Scenario


@dataclass(frozen=True)
class WorldState:
    """The state of one or many copies; leading axes are the batch."""

    xy_m: Any  # [..., K, 2]
    speed_mps: Any  # [..., K]
    heading_rad: Any  # [..., K]
    safety_flag: Any  # [..., K] bool, C_k from the last step
    collected_bits: Any  # [..., K, N] D_kn
    remaining_bits: Any  # [..., N]
    energy_j: Any  # [..., K] E_k so far
    steps: Any  # [...] slots elapsed
    safety_events: Any  # [..., K] steps with C_k = 1 so far
    distance_sq_m2: Any  # [..., K, N] d²_kn at xy_m, kept so the next step need not recompute it
    vehicle: VehicleState | None = None  # [..., K, ...] the response model's state; None when ideal
    dynamics: SampledDynamics | None = None  # [..., K] per-UAV response parameters; None: the scenario's


@dataclass(frozen=True)
class StepResult:
    state: WorldState
    reward: Any  # [..., K]
    terminated: Any  # [...]
    truncated: Any  # [...]
    completed: Any  # [...] every sensor empty


def initial_state(
    scenario: Scenario, like: Any, batch: tuple[int, ...] = (), start_xy_m: Any = None,
    dynamics: SampledDynamics | None = None,
) -> WorldState:
    """Start of an episode: UAVs at their start positions, at rest, sensors full; `dynamics`
    (per UAV, [*batch, K]) replaces the scenario's response model for this episode."""
    xp = namespace(like)
    k, n = scenario.num_uavs, scenario.num_sensors

    def full(shape: tuple[int, ...], value: Any, dtype: Any = None) -> Any:
        if xp is torch:
            src = torch.as_tensor(value, dtype=dtype or like.dtype, device=like.device)
            return src.expand(batch + shape).clone()
        return np.broadcast_to(np.asarray(value, dtype=dtype or np.float64), batch + shape).copy()

    bool_t = torch.bool if xp is torch else bool
    int_t = torch.int64 if xp is torch else np.int64
    xy = full((k, 2), scenario.uav_start_xy_m) if start_xy_m is None else start_xy_m
    sensors = torch.as_tensor(scenario.sensor_xy_m, dtype=like.dtype, device=like.device) if xp is torch else scenario.sensor_xy_m
    return WorldState(
        xy_m=xy,
        speed_mps=full((k,), 0.0),
        heading_rad=full((k,), scenario.uav_start_heading_rad),
        safety_flag=full((k,), False, bool_t),
        collected_bits=full((k, n), 0.0),
        remaining_bits=full((n,), scenario.sensor_volume_bits),
        energy_j=full((k,), 0.0),
        steps=full((), 0, int_t),
        safety_events=full((k,), 0, int_t),
        distance_sq_m2=pair_distance_sq_m2(xy, sensors, scenario.radio.altitude_m),
        vehicle=None if scenario.dynamics.is_ideal else rest_state(like, batch + (k,), dynamics or scenario.dynamics, scenario.step_s),
        dynamics=dynamics,
    )


def transition(state: WorldState, action: Any, scenario: Scenario, sensor_xy_m: Any) -> StepResult:
    """One slot δt of the world for actions a_k ∈ [-1, 1]² ([..., K, 2], already clipped)."""
    flight = scenario.flight
    unserviced = state.remaining_bits > 0.0
    altitude = scenario.radio.altitude_m
    before = nearest_unserviced_sq(state.distance_sq_m2, unserviced)
    vehicle = state.vehicle
    if vehicle is None:
        xy, speed, heading, left_field = advance(
            state.xy_m, state.speed_mps, state.heading_rad, action, flight, scenario.step_s, scenario.field_size_m
        )
        flown_speed = speed
    else:
        xy, speed, heading, vehicle, left_field = advance_responding(
            state.xy_m, state.speed_mps, state.heading_rad, vehicle, action, flight, state.dynamics or scenario.dynamics,
            scenario.step_s, scenario.field_size_m,
        )
        flown_speed = namespace(speed).sqrt((vehicle.velocity_mps * vehicle.velocity_mps).sum(-1))
    flag = safety_flag(left_field, separation_conflict(xy, flight.safe_distance_m))
    distance_sq = pair_distance_sq_m2(xy, sensor_xy_m, altitude)
    rates = served_rates_bps(distance_sq, state.remaining_bits, scenario.radio)
    delta, remaining = collect(rates, state.remaining_bits, scenario.step_s)
    after = nearest_unserviced_sq(distance_sq, unserviced)
    energy = state.energy_j + step_energy_j(flown_speed, scenario.step_s, scenario.rotor)

    completed = (remaining <= 0.0).all(-1)
    completed_now = completed & unserviced.any(-1)
    unit_bits = float(scenario.sensor_volume_bits.max()) / scenario.reward.collect_units_per_volume
    reward = step_reward(flag, left_field, after < before, delta.sum(-1), completed_now, unit_bits, scenario.reward)

    steps = state.steps + 1
    terminated = completed | (energy >= flight.energy_max_j).any(-1)
    truncated = (steps >= scenario.max_steps) & ~terminated
    new_state = WorldState(
        xy_m=xy,
        speed_mps=speed,
        heading_rad=heading,
        safety_flag=flag,
        collected_bits=state.collected_bits + delta,
        remaining_bits=remaining,
        energy_j=energy,
        steps=steps,
        safety_events=state.safety_events + flag,
        distance_sq_m2=distance_sq,
        vehicle=vehicle,
        dynamics=state.dynamics,
    )
    return StepResult(new_state, reward, terminated, truncated, completed)


def observe_state(state: WorldState, scenario: Scenario, sensor_xy_m: Any, volume_bits: Any) -> Any:
    """Normalised observations [..., K, 5 + 3N] of a state (Eq. 13)."""
    return observe(
        state.xy_m, state.speed_mps, state.heading_rad, state.safety_flag, state.collected_bits,
        sensor_xy_m, volume_bits, scenario.field_size_m, scenario.flight.max_speed_mps,
    )


class BatchedEnv:
    """E copies of a scenario on torch tensors (CPU or CUDA).

    reset(seed) → obs [E, K, 5+3N]; step(actions [E, K, 2]) → obs, reward [E, K],
    terminated [E], truncated [E], info. Actions outside [-1, 1] are clipped (documented
    clip); NaN or infinite actions and wrong shapes raise ValueError.

    `dynamics_spread` s in [0, 1): 0 flies the scenario's response model; s > 0 draws every
    UAV's parameters per episode (`Spread.of(s)`), seeded by `reset(seed)` like the jitter.

    info carries, for every copy, the figures of the episode as of this step (for copies
    that just finished: of the episode that ended, before the reset):
    `final_obs` [E, K, D], `collected_fraction` [E], `energy_j` [E, K],
    `safety_events` [E, K], `episode_steps` [E], `completed` [E].
    """

    def __init__(
        self,
        scenario: Scenario,
        num_envs: int = 1,
        device: str | torch.device = "cpu",
        start_jitter_m: float = 0.0,
        dtype: torch.dtype = torch.float32,
        compile: bool = False,
        dynamics_spread: float = 0.0,
    ) -> None:
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        self.spread = randomisation(scenario, dynamics_spread)
        self.scenario = scenario
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.start_jitter_m = float(start_jitter_m)
        self._like = torch.zeros((), dtype=dtype, device=self.device)
        self.sensor_xy_m = torch.as_tensor(scenario.sensor_xy_m, dtype=dtype, device=self.device)
        self.volume_bits = torch.as_tensor(scenario.sensor_volume_bits, dtype=dtype, device=self.device)
        self.total_bits = float(scenario.total_bits)
        self._generator = torch.Generator(device=self.device)
        self.state = self._fresh(num_envs)
        # torch.compile fuses the step's elementwise passes into a few kernels: worth its
        # ~30 s start-up only for long runs with thousands of copies.
        self._transition = torch.compile(transition, dynamic=False) if compile else transition

    @property
    def num_agents(self) -> int:
        return self.scenario.num_uavs

    @property
    def obs_dim(self) -> int:
        return self.scenario.obs_dim

    def _fresh(self, count: int) -> WorldState:
        start = None
        if self.start_jitter_m > 0.0:
            base = torch.as_tensor(self.scenario.uav_start_xy_m, dtype=self._like.dtype, device=self.device)
            noise = torch.empty((count,) + tuple(base.shape), dtype=base.dtype, device=self.device)
            noise.uniform_(-self.start_jitter_m, self.start_jitter_m, generator=self._generator)
            start = (base + noise).clamp(0.0, self.scenario.field_size_m)
        dynamics = None
        if self.spread is not None:
            dynamics = sample_dynamics(self.scenario.dynamics, self.spread, (count, self.num_agents), self._generator)
        return initial_state(self.scenario, self._like, (count,), start, dynamics)

    def observe(self, state: WorldState | None = None) -> torch.Tensor:
        return observe_state(state or self.state, self.scenario, self.sensor_xy_m, self.volume_bits)

    def reset(self, seed: int | None = None) -> torch.Tensor:
        """Start every copy afresh; `seed` fixes the start jitter and the drawn dynamics (if any)."""
        if seed is not None:
            self._generator.manual_seed(int(seed))
        self.state = self._fresh(self.num_envs)
        return self.observe()

    def _check_actions(self, actions: torch.Tensor) -> torch.Tensor:
        expected = (self.num_envs, self.num_agents, 2)
        actions = torch.as_tensor(actions, device=self.device)
        if tuple(actions.shape) != expected:
            raise ValueError(f"actions must have shape {list(expected)} [envs, uavs, (a_v, a_theta)], got {list(actions.shape)}")
        actions = actions.to(self._like.dtype)
        finite = torch.isfinite(actions)
        if not bool(finite.all()):
            env, uav, _ = (~finite).nonzero()[0].tolist()
            raise ValueError(f"actions contain NaN or infinity (first at env {env}, uav {uav})")
        return actions.clamp(-1.0, 1.0)

    def step(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
        result = self._transition(self.state, self._check_actions(actions), self.scenario, self.sensor_xy_m)
        state = result.state
        final_obs = self.observe(state)
        done = result.terminated | result.truncated
        info = {
            "final_obs": final_obs,
            "collected_fraction": 1.0 - state.remaining_bits.sum(-1) / self.total_bits,
            "energy_j": state.energy_j,
            "safety_events": state.safety_events,
            "episode_steps": state.steps,
            "completed": result.completed,
            "done": done,
        }
        if bool(done.any()):
            fresh = self._fresh(self.num_envs)
            state = _where(done, fresh, state)
            obs = self.observe(state)
        else:
            obs = final_obs
        self.state = state
        return obs, result.reward, result.terminated, result.truncated, info


def randomisation(scenario: Scenario, dynamics_spread: float) -> Spread | None:
    """The spread a `BatchedEnv` draws its vehicles with (None for s = 0); ValueError for s
    outside [0, 1) or s > 0 on the ideal response, which has nothing to vary."""
    if not 0.0 <= dynamics_spread < 1.0:
        raise ValueError(f"dynamics_spread must be in [0, 1) (a fraction of each parameter), got {dynamics_spread}")
    if dynamics_spread == 0.0:
        return None
    if scenario.dynamics.is_ideal:
        raise ValueError("dynamics_spread needs a response model (e.g. --dynamics px4): the ideal response "
                         "has no dead time, lag or gain to randomise")
    return Spread.of(dynamics_spread)


def _where(done: torch.Tensor, fresh: Any, old: Any) -> Any:
    """`fresh` where `done` [E], else `old`, field by field through (nested) state dataclasses;
    a leaf that is not a tensor (None, a scalar parameter, the model name) is the same in both."""
    if isinstance(old, torch.Tensor):
        return torch.where(done.view((-1,) + (1,) * (old.dim() - 1)), fresh, old)
    if not hasattr(old, "__dataclass_fields__"):
        return old
    return type(old)(**{name: _where(done, getattr(fresh, name), getattr(old, name)) for name in old.__dataclass_fields__})


def make_env(
    scenario: Scenario,
    num_envs: int = 1,
    device: str | torch.device = "cpu",
    start_jitter_m: float = 0.0,
    compile: bool = False,
    dynamics_spread: float = 0.0,
) -> BatchedEnv:
    """E independent copies of `scenario` stepped at once on torch tensors (`dynamics_spread`:
    per-episode randomised response parameters, see `BatchedEnv`)."""
    return BatchedEnv(scenario, num_envs=num_envs, device=device, start_jitter_m=start_jitter_m, compile=compile,
                      dynamics_spread=dynamics_spread)


__all__ = ["BatchedEnv", "StepResult", "WorldState", "initial_state", "make_env", "observe_state", "transition"]
