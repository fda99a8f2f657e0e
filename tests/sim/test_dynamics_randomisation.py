"""Domain randomisation of the vehicle response: the draws, the per-UAV path, the env's resets."""

import dataclasses
import math

import numpy as np
import pytest
import torch

import sim
from sim.dynamics import PRESETS, SampledDynamics, Spread, custom, respond, rest_state, sample_dynamics
from sim.env import initial_state, transition
from sim.scenario import with_dynamics

STEP_S = 0.1
NO_SPREAD = Spread(dead_time=0.0, time_constant=0.0, speed_gain=0.0, limits=0.0)
# Every parameter finite and non-zero, a fractional dead time and the second-order lag: the
# per-UAV path exercised in every branch.
EVERYTHING = custom(dead_time_s=0.13, time_constant_s=0.3, lag_order=2, accel_max_mps2=3.0, jerk_max_mps3=9.0,
                    speed_max_mps=6.0, speed_gain=0.93)
RANDOMISED = ("dead_time_s", "time_constant_s", "accel_max_mps2", "jerk_max_mps3", "speed_max_mps")


def _spread_of(spread: Spread, name: str) -> float:
    return {"dead_time_s": spread.dead_time, "time_constant_s": spread.time_constant,
            "speed_gain": spread.speed_gain}.get(name, spread.limits)


@pytest.mark.parametrize("name", ["px4", "ardupilot"])
def test_draws_lie_in_their_bounds_and_differ_between_uavs(name):
    nominal, spread = PRESETS[name], Spread.of(0.3)
    drawn = sample_dynamics(nominal, spread, (64, 3), torch.Generator().manual_seed(0))
    assert (drawn.model, drawn.lag_order) == (nominal.model, nominal.lag_order)
    for field in (*RANDOMISED, "speed_gain"):
        p, value, s = getattr(nominal, field), getattr(drawn, field), _spread_of(spread, field)
        if p == 0.0 or math.isinf(p):
            assert value == p  # nothing to scale: the preset's scalar
            continue
        assert value.shape == (64, 3) and value.dtype == torch.float64
        assert bool((value >= p * (1 - s)).all() and (value <= p * (1 + s)).all()), field
        assert len(torch.unique(value)) == value.numel()  # every UAV its own vehicle
        assert float(value.max() - value.min()) > p * s  # and they spread over the range
    assert drawn.history_steps(STEP_S) == int(math.floor(nominal.dead_time_s * 1.3 / STEP_S + 1e-9)) + 2


def test_the_spread_proportions_and_their_bounds():
    assert dataclasses.astuple(Spread.of(0.3)) == pytest.approx(dataclasses.astuple(Spread()), abs=1e-15)
    assert dataclasses.astuple(Spread.of(0.6)) == pytest.approx((0.6, 0.6, 0.1, 0.4), abs=1e-15)
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match=r"\[0, 1\)"):
            Spread.of(bad)
    with pytest.raises(ValueError, match="ideal"):
        sample_dynamics(PRESETS["ideal"], Spread(), (2, 3), torch.Generator())


def test_a_seed_gives_the_same_vehicles():
    draw = lambda seed: sample_dynamics(EVERYTHING, Spread(), (4, 3), torch.Generator().manual_seed(seed))
    a, b, c = draw(5), draw(5), draw(6)
    assert all(torch.equal(getattr(a, f), getattr(b, f)) for f in RANDOMISED)
    assert not torch.equal(a.time_constant_s, c.time_constant_s)


def _fly_both(dynamics, commands):
    """The scalar and the zero-spread per-UAV path side by side; every state equal, every step."""
    per_uav = sample_dynamics(dynamics, NO_SPREAD, commands.shape[1:-1], torch.Generator().manual_seed(0))
    assert any(isinstance(getattr(per_uav, f), torch.Tensor) for f in RANDOMISED)
    like = commands[0]
    scalar_state = rest_state(like, commands.shape[1:-1], dynamics, STEP_S)
    per_uav_state = rest_state(like, commands.shape[1:-1], per_uav, STEP_S)
    if not isinstance(like, torch.Tensor):  # the single-vehicle numpy path takes numpy parameters
        per_uav = dataclasses.replace(per_uav, **{f: getattr(per_uav, f).numpy() for f in (*RANDOMISED, "speed_gain")
                                                  if isinstance(getattr(per_uav, f), torch.Tensor)})
    equal = torch.equal if isinstance(like, torch.Tensor) else np.array_equal
    for command in commands:
        scalar_state = respond(scalar_state, command, dynamics, STEP_S)
        per_uav_state = respond(per_uav_state, command, per_uav, STEP_S)
        for field in dataclasses.fields(scalar_state):
            assert equal(getattr(scalar_state, field.name), getattr(per_uav_state, field.name)), field.name


@pytest.mark.parametrize("dynamics", [PRESETS["px4"], PRESETS["ardupilot"], EVERYTHING], ids=["px4", "ardupilot", "all"])
def test_zero_spread_per_uav_path_is_the_scalar_path_exactly(dynamics):
    gen = torch.Generator().manual_seed(1)
    commands = (torch.rand(300, 8, 3, 2, generator=gen) * 2 - 1) * 12.0  # float32, as the env
    _fly_both(dynamics, commands)
    _fly_both(dynamics, commands[:, 0].double().numpy())  # one copy's UAVs, numpy float64


def test_zero_spread_through_the_world_step_is_the_nominal_world(benchmark):
    scenario = with_dynamics(benchmark, "ardupilot")
    like = torch.zeros(())
    sensors = torch.as_tensor(scenario.sensor_xy_m, dtype=torch.float32)
    per_uav = sample_dynamics(scenario.dynamics, NO_SPREAD, (4, 3), torch.Generator().manual_seed(0))
    nominal, drawn = initial_state(scenario, like, (4,)), initial_state(scenario, like, (4,), dynamics=per_uav)
    gen = torch.Generator().manual_seed(2)
    for _ in range(200):
        action = torch.rand(4, 3, 2, generator=gen) * 2 - 1
        a, b = transition(nominal, action, scenario, sensors), transition(drawn, action, scenario, sensors)
        assert torch.equal(a.state.xy_m, b.state.xy_m) and torch.equal(a.reward, b.reward)
        nominal, drawn = a.state, b.state


def test_a_longer_dead_time_answers_a_step_later():
    # Two vehicles, no lag: τ_d = 0.1 s (1 step) and 0.35 s (3.5 steps, the mean of 3 and 4).
    two = SampledDynamics("custom", 1, dead_time_s=torch.tensor([0.1, 0.35], dtype=torch.float64),
                          time_constant_s=0.0, accel_max_mps2=math.inf, jerk_max_mps3=math.inf,
                          speed_max_mps=math.inf, speed_gain=1.0, dead_time_max_s=0.4)
    state = rest_state(torch.zeros((), dtype=torch.float64), (2,), two, STEP_S)
    assert state.commands_mps.shape == (2, 6, 2)
    flown = []
    for _ in range(6):
        state = respond(state, torch.tensor([[1.0, 0.0], [1.0, 0.0]], dtype=torch.float64), two, STEP_S)
        flown.append(state.velocity_mps[:, 0].tolist())
    assert [f[0] for f in flown] == [0.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    assert [f[1] for f in flown] == pytest.approx([0.0, 0.0, 0.0, 0.5, 1.0, 1.0], abs=1e-12)


def test_drawn_lags_fly_differently():
    drawn = sample_dynamics(PRESETS["px4"], Spread(), (1, 2), torch.Generator().manual_seed(0))
    state = rest_state(torch.zeros(()), (1, 2), drawn, STEP_S)
    for _ in range(10):
        state = respond(state, torch.tensor([[[5.0, 0.0], [5.0, 0.0]]]), drawn, STEP_S)
    faster = int(torch.argmin(drawn.time_constant_s[0] / drawn.speed_gain[0]))  # the shorter τ and higher K
    assert float(state.velocity_mps[0, faster, 0]) > float(state.velocity_mps[0, 1 - faster, 0])


def _env(benchmark, spread=0.3, num_envs=4, dynamics="px4"):
    env = sim.make_env(with_dynamics(benchmark, dynamics), num_envs=num_envs, dynamics_spread=spread)
    env.reset(11)
    return env


def test_resets_draw_new_vehicles_for_the_reset_copies_only(benchmark):
    env = _env(benchmark)
    before = env.state.dynamics
    # Copies 0 and 2 one step short of T_max: the next step truncates them, and only them.
    last = benchmark.max_steps - 1
    env.state = dataclasses.replace(env.state, steps=torch.tensor([last, 5, last, 5]))
    _, _, _, truncated, _ = env.step(torch.zeros(4, 3, 2))
    assert truncated.tolist() == [True, False, True, False]
    after = env.state.dynamics
    for field in ("time_constant_s", "jerk_max_mps3", "speed_gain"):
        old, new = getattr(before, field), getattr(after, field)
        assert torch.equal(old[[1, 3]], new[[1, 3]]), field
        assert not (old[[0, 2]] == new[[0, 2]]).any(), field
    assert after.dead_time_s == 0.0 and after.accel_max_mps2 == math.inf  # px4 identified neither


def test_the_env_seed_fixes_the_vehicles(benchmark):
    a, b = _env(benchmark), _env(benchmark)
    assert torch.equal(a.state.dynamics.time_constant_s, b.state.dynamics.time_constant_s)
    b.reset(12)
    assert not torch.equal(a.state.dynamics.time_constant_s, b.state.dynamics.time_constant_s)


def test_without_spread_the_env_flies_the_nominal_response(benchmark):
    assert _env(benchmark, spread=0.0).state.dynamics is None
    with pytest.raises(ValueError, match="ideal response"):
        _env(benchmark, dynamics="ideal")
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        _env(benchmark, spread=1.0)


def test_randomised_env_steps_with_per_uav_dead_times(benchmark):
    env = _env(benchmark, dynamics="ardupilot", num_envs=3)
    n_max = int(math.floor(0.2 * 1.3 / benchmark.step_s + 1e-9))
    assert env.state.vehicle.commands_mps.shape == (3, 3, n_max + 2, 2)
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        obs, reward, *_ = env.step(torch.rand(3, 3, 2, generator=gen) * 2 - 1)
    assert torch.isfinite(obs).all() and torch.isfinite(reward).all()
    speeds = env.state.vehicle.velocity_mps.norm(dim=-1)
    assert len(torch.unique(speeds)) == speeds.numel()
