"""TrainConfig and its presets: Table 3 as `paper`, refusals that name the bad value."""

from __future__ import annotations

from dataclasses import replace

import pytest

from policies.config import ALGORITHMS, TrainConfig, config_from_dict, make_config


def test_paper_preset_is_table_3() -> None:
    c = make_config("paper")
    assert (c.num_envs, c.updates_per_step, c.batch_size, c.buffer_size, c.episodes) == (1, 1.0, 256, 1_000_000, 2000)
    assert (c.actor_lr, c.critic_lr, c.alpha_lr, c.gamma, c.tau, c.initial_alpha, c.policy_delay) == (1e-4, 1e-4, 1e-4, 0.99, 0.005, 1.0, 2)
    assert (c.actor_width, c.critic_width, c.d_model, c.heads, c.layers, c.feedforward) == (512, 512, 512, 4, 2, 2048)
    assert c.reward_scale == 1.0 and c.warmup_steps == 0


def test_unknown_preset_and_algorithm_are_named() -> None:
    with pytest.raises(ValueError, match="unknown preset 'gpu'"):
        make_config("gpu")
    with pytest.raises(ValueError, match="unknown algorithm 'sac2'; expected one of " + ", ".join(ALGORITHMS)):
        make_config("cpu", algorithm="sac2")


def test_overrides_of_none_keep_the_preset_and_the_preset_is_recorded() -> None:
    c = make_config("cpu", algorithm="matd3", seed=None, episodes=None)
    assert (c.algorithm, c.preset, c.seed, c.episodes, c.num_envs) == ("matd3", "cpu", 0, 600, 8)


def test_config_from_a_checkpoint_drops_keys_it_no_longer_knows() -> None:
    assert config_from_dict({"algorithm": "masac", "batch_size": 64, "retired_knob": 1}) == TrainConfig(algorithm="masac", batch_size=64)



def test_demonstrations_are_off_in_the_paper_and_cpu_presets_and_on_in_cpu_demos() -> None:
    for preset in ("paper", "cpu"):
        c = make_config(preset)
        assert (c.demo_episodes, c.bc_pretrain_updates, c.bc_weight, c.critic_warmup_updates) == (0, 0, 0.0, 0)
        assert not c.critic_layer_norm and c.target_entropy == -2.0
    demos = make_config("cpu-demos")
    assert demos.demo_episodes > 0 and demos.demo_fraction == 0.5 and demos.critic_layer_norm
    assert demos.bc_pretrain_updates > 0 and demos.bc_weight > 0.0 and demos.warmup_steps == 0
    assert (demos.num_envs, demos.actor_width, demos.d_model) == (8, 128, 64)


def test_behaviour_cloning_is_refused_for_the_deterministic_learners_and_a_share_outside_0_1() -> None:
    with pytest.raises(ValueError, match="behaviour cloning .* SAC learners, not maddpg"):
        make_config("cpu-demos", algorithm="maddpg")
    with pytest.raises(ValueError, match=r"demo_fraction must be in \[0, 1\], got 1.5"):
        make_config("cpu", demo_fraction=1.5)
    assert make_config("cpu-demos", algorithm="matd3", bc_weight=0.0, bc_pretrain_updates=0).demo_episodes == 16


def test_jittered_evaluation_starts_need_a_jitter() -> None:
    assert make_config("cpu").eval_jitter_starts == 8 and make_config("paper").eval_jitter_starts == 0
    with pytest.raises(ValueError, match="eval_jitter_starts = 4 needs start_jitter_m > 0"):
        make_config("paper", eval_jitter_starts=4)
    with pytest.raises(ValueError, match="eval_jitter_starts must be >= 0, got -1"):
        make_config("cpu", eval_jitter_starts=-1)


def test_cpu_dart_is_cpu_demos_with_noisy_demonstrations_and_a_longer_clone() -> None:
    dart, demos = make_config("cpu-dart"), make_config("cpu-demos")
    assert (dart.demo_action_noise, dart.demo_episodes, dart.bc_pretrain_updates) == (0.3, 64, 10000)
    assert demos.demo_action_noise == 0.0
    assert replace(dart, preset="cpu-demos", demo_action_noise=0.0, demo_episodes=16, bc_pretrain_updates=2000) == demos
    with pytest.raises(ValueError, match="demo_action_noise must be >= 0, got -0.3"):
        make_config("cpu-dart", demo_action_noise=-0.3)


def test_cpu_dart_tuned_is_cpu_dart_with_the_plan_tuned() -> None:
    tuned, dart = make_config("cpu-dart-tuned"), make_config("cpu-dart")
    assert dart.demo_plan_tuning == 0 and tuned.demo_plan_tuning == 25
    assert replace(tuned, preset="cpu-dart", demo_plan_tuning=0) == dart
