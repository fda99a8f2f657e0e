"""The planner's demonstrations are transitions the env reproduces, in the learners' format."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
import torch

import sim
from policies.buffer import ReplayBuffer
from policies.checkpoint import read_checkpoint
from policies.config import SAC_CRITICS, make_config
from policies.demonstrations import demonstration_buffer, record_demonstrations
from policies.planner.policy import PlannerPolicy
from policies.sac import SACLearner
from policies.train import train
from sim.scenario import Scenario, parse_scenario


def test_planner_demonstrations_replay_exactly_in_the_env(benchmark: Scenario) -> None:
    copies, seed, jitter = 2, 3, 5.0
    demos = demonstration_buffer(benchmark, episodes=2, num_envs=copies, seed=seed, start_jitter_m=jitter)
    assert len(demos) % copies == 0 and len(demos) > 0
    planner = PlannerPolicy(benchmark)
    env = sim.make_env(benchmark, copies, start_jitter_m=jitter)
    obs = env.reset(seed)
    finished = 0
    for step in range(len(demos) // copies):
        rows = slice(step * copies, (step + 1) * copies)
        assert torch.equal(demos.obs[rows], obs)
        actions = demos.actions[rows]
        assert torch.equal(actions, planner.act(obs, env.state.remaining_bits))
        assert float(actions.abs().max()) <= 1.0
        next_obs, reward, terminated, _truncated, info = env.step(actions)
        done = info["done"]
        assert torch.equal(demos.next_obs[rows], torch.where(done[:, None, None], info["final_obs"], next_obs))
        assert torch.equal(demos.reward[rows], reward.sum(-1))
        assert torch.equal(demos.terminated[rows], terminated.float())
        finished += int(done.sum())
        obs = next_obs
    # It stopped at the step the second episode ended, and the planner completed the field.
    assert finished >= 2 and bool(done.any())
    assert float(demos.terminated[: len(demos)].sum()) >= 1.0


def test_noisy_demonstrations_store_the_noisy_actions_the_env_applied(benchmark: Scenario) -> None:
    """DART: the planner flies with noise on its actions; each row is what the env applied, so
    stepping the env with the stored actions reproduces the stored o' and r."""
    copies, seed = 2, 1
    demos = demonstration_buffer(benchmark, episodes=2, num_envs=copies, seed=seed, start_jitter_m=5.0, action_noise=0.3)
    again = demonstration_buffer(benchmark, episodes=2, num_envs=copies, seed=seed, start_jitter_m=5.0, action_noise=0.3)
    assert torch.equal(demos.actions[: len(demos)], again.actions[: len(again)])
    planner = PlannerPolicy(benchmark)
    env = sim.make_env(benchmark, copies, start_jitter_m=5.0)
    obs = env.reset(seed)
    offsets = []
    for step in range(len(demos) // copies):
        rows = slice(step * copies, (step + 1) * copies)
        assert torch.equal(demos.obs[rows], obs)
        actions = demos.actions[rows]
        assert float(actions.abs().max()) <= 1.0
        offsets.append(actions - planner.act(obs, env.state.remaining_bits).clamp(-1.0, 1.0))
        next_obs, reward, _terminated, _truncated, info = env.step(actions)
        assert torch.equal(demos.next_obs[rows], torch.where(info["done"][:, None, None], info["final_obs"], next_obs))
        assert torch.equal(demos.reward[rows], reward.sum(-1))
        obs = next_obs
    # The noise is there and about σ where the clip leaves it alone; a noisy planner still completes.
    offsets_t = torch.cat(offsets).flatten()
    assert 0.15 < float(offsets_t.std()) < 0.35 and abs(float(offsets_t.mean())) < 0.05
    assert float(demos.terminated[: len(demos)].sum()) >= 1.0
    with pytest.raises(ValueError, match="action_noise must be >= 0, got -0.1"):
        demonstration_buffer(benchmark, episodes=1, action_noise=-0.1)


def test_demonstrations_fill_a_given_buffer_after_what_it_holds(benchmark: Scenario) -> None:
    buffer = ReplayBuffer(2000, benchmark.num_uavs, benchmark.obs_dim)
    filler = torch.zeros(5, benchmark.num_uavs, benchmark.obs_dim)
    buffer.add(filler, torch.zeros(5, benchmark.num_uavs, 2), torch.zeros(5), filler, torch.zeros(5))
    added = record_demonstrations(benchmark, 1, buffer)
    assert len(buffer) == 5 + added
    assert 0 < added <= benchmark.max_steps
    assert torch.equal(buffer.obs[5], sim.make_env(benchmark, 1).reset(0)[0])


def test_demonstrations_need_at_least_one_episode(benchmark: Scenario) -> None:
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        demonstration_buffer(benchmark, episodes=0)


def test_training_with_demonstrations_updates_from_its_first_step(benchmark_path: Path, tmp_path: Path) -> None:
    """40 planner steps × 4 copies already exceed learning_starts, so every env step updates."""
    short = parse_scenario(benchmark_path.read_text().replace("max_steps = 500", "max_steps = 40"), "short")
    tiny = {"num_envs": 4, "warmup_steps": 0, "learning_starts": 64, "batch_size": 32, "actor_width": 16,
            "critic_width": 32, "eval_every_episodes": 4, "episodes": 4}
    updates = {}
    for demos in (0, 1):
        config = make_config("cpu", algorithm="masac", demo_episodes=demos, **tiny)
        train(short, config, tmp_path / f"demos{demos}", device="cpu", show_progress=False)
        updates[demos] = read_checkpoint(tmp_path / f"demos{demos}" / "last.pt")["learner"]["updates"]
    assert updates == {0: 40 - 64 // 4 + 1, 1: 40}


@pytest.mark.parametrize("algorithm", SAC_CRITICS)
def test_cpu_demos_preset_trains_end_to_end_and_starts_from_the_planner(algorithm: str, benchmark_path: Path, tmp_path: Path) -> None:
    """The preset's whole path (demonstration buffer, BC pre-training, critic warm-up, mixed
    batches, the decayed BC term) at toy sizes: the actors end nearer the planner's actions
    than the same actors untrained."""
    short = parse_scenario(benchmark_path.read_text().replace("max_steps = 500", "max_steps = 40"), "short")
    tiny = {"num_envs": 4, "batch_size": 32, "actor_width": 32, "critic_width": 32, "d_model": 16, "heads": 2,
            "feedforward": 16, "head_width": 16, "eval_every_episodes": 4, "episodes": 8, "demo_episodes": 1,
            "bc_pretrain_updates": 200, "critic_warmup_updates": 10, "bc_decay_updates": 20}
    config = make_config("cpu-demos", algorithm=algorithm, **tiny)
    assert config.critic_layer_norm and config.demo_fraction == 0.5 and config.bc_weight > 0.0
    train(short, config, tmp_path, device="cpu", show_progress=False)
    payload = read_checkpoint(tmp_path / "last.pt")
    assert payload["learner"]["updates"] == 80 and payload["config"]["preset"] == "cpu-demos"
    # The clone is evaluated before any RL: eval.csv starts at episode 0, then every 4 episodes.
    with (tmp_path / "eval.csv").open() as f:
        assert [int(row["episode"]) for row in csv.DictReader(f)] == [0, 4, 8]
    demos = demonstration_buffer(short, 1, num_envs=4)
    trained = SACLearner(algorithm, config, 3, short.obs_dim, torch.device("cpu"))
    torch.manual_seed(config.seed)
    untrained = SACLearner(algorithm, config, 3, short.obs_dim, torch.device("cpu"))
    trained.load_state_dict(payload["learner"])
    rows = slice(0, len(demos))
    with torch.no_grad():
        errors = [float(learner.bc_loss(demos.obs[rows], demos.actions[rows])) for learner in (trained, untrained)]
    assert errors[0] < 0.5 * errors[1]
