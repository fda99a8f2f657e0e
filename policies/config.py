"""What a training run is made of: the algorithms, `TrainConfig` and its presets.

`TrainConfig`'s defaults are the paper's Table 3 (`--preset paper`); `cpu` resizes it for a
2-core laptop. The learners (`sac`, `ddpg`) read their hyperparameters from it and the
trainer (`train`) builds it from the command line or from a checkpoint's `config`. It is
plain data and imports neither, so the learners never depend on the trainer.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

SAC_CRITICS = {"masac": "mlp", "matrs": "transformer", "fatcritic": "fat"}
"""The soft actor-critic algorithms (`policies.sac`), each with its critic kind."""
DDPG_ALGORITHMS = ("maddpg", "matd3")
"""The deterministic baselines (`policies.ddpg`)."""
ALGORITHMS = (*SAC_CRITICS, *DDPG_ALGORITHMS)
"""Every algorithm `agrifleet train --algo` accepts."""


@dataclass(frozen=True)
class TrainConfig:
    """Every knob of a training run; the defaults are the paper's Table 3 (`--preset paper`)."""

    algorithm: str = "matrs"
    """matrs | masac | fatcritic | maddpg | matd3."""
    preset: str = "paper"
    """Name of the preset these values came from (recorded in checkpoints)."""
    seed: int = 0
    """Seeds torch (networks, sampling) and the env's start jitter."""
    episodes: int = 2000
    """M_episodes: training episodes (summed over the parallel copies)."""
    num_envs: int = 1
    """E: env copies stepped at once; every step adds E transitions."""
    start_jitter_m: float = 0.0
    """Uniform ± jitter of the UAV start positions per training episode (0 = the paper's fixed starts)."""
    dynamics_spread: float = 0.0
    """s in [0, 1): every training episode draws each UAV's response parameters uniformly in
    p(1 ± s) for the dead time and time constant, p(1 ± s/6) for the speed gain and p(1 ± 2s/3)
    for the limits (`sim.dynamics.Spread.of`), around the scenario's non-ideal `[dynamics]`;
    evaluation flies the nominal ones (0 = no randomisation)."""
    updates_per_step: float = 1.0
    """Gradient updates per vector env step (E transitions); fractions accumulate."""
    batch_size: int = 256
    """Mini-batch size."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity |𝒟|."""
    warmup_steps: int = 0
    """Env transitions with uniform random actions before the actors act (0 = act from the start)."""
    demo_episodes: int = 0
    """Planner episodes (`policies.demonstrations`) in a demonstration buffer beside the online one (0 = none)."""
    demo_fraction: float = 0.5
    """Share of every mini-batch drawn from the demonstration buffer when there is one (RLPD's symmetric 0.5)."""
    demo_action_noise: float = 0.0
    """σ of Gaussian noise on the demonstrator's actions while the demonstrations are flown (DART;
    `policies.demonstrations`): they then show the way back from a clone's own errors (0 = none)."""
    demo_plan_tuning: int = 0
    """CEM iterations refining the demonstrating planner's plan in the world model first
    (`policies.planner.tune`, as `agrifleet plan --tune`); 0 = the plan as `agrifleet plan` makes it."""
    bc_pretrain_updates: int = 0
    """Behaviour-cloning steps of the actors on the demonstration buffer before the first env step (SAC only)."""
    bc_weight: float = 0.0
    """λ₀ of the actor's behaviour-cloning term λ·mean|Q|·‖tanh μ(o) − a_demo‖² on the demonstration rows (SAC only)."""
    bc_decay_updates: int = 0
    """Learner updates after the critic warm-up over which λ falls linearly from λ₀ to 0 (0 = it stays at λ₀)."""
    critic_warmup_updates: int = 0
    """First learner updates that train only the critic, actors and α held (SAC only; 0 = none)."""
    learning_starts: int = 256
    """Transitions in the buffer before the first update (Algorithm 1 line 13: |𝒟| > batch)."""
    gamma: float = 0.99
    """Discount factor γ."""
    tau: float = 0.005
    """Polyak rate τ for the target networks (Eq. 27)."""
    actor_lr: float = 1e-4
    """Actor learning rate."""
    critic_lr: float = 1e-4
    """Critic learning rate."""
    critic_layer_norm: bool = False
    """LayerNorm after every hidden layer of the critics' MLPs (RLPD; the Transformer's own norms stay)."""
    alpha_lr: float = 1e-4
    """Temperature learning rate (SAC only)."""
    initial_alpha: float = 1.0
    """Initial temperature α (SAC only)."""
    target_entropy: float = -2.0
    """H̄ per UAV in the temperature loss (Eq. 29; −dim(A) = −2 is the paper's) (SAC only)."""
    policy_delay: int = 2
    """Critic updates per actor/temperature/target update (Algorithm 1 line 18; MATD3's delay)."""
    reward_scale: float = 1.0
    """Multiplier on the team reward inside the TD target (1 = the paper's raw reward)."""
    actor_width: int = 512
    """Hidden width of every actor's two layers."""
    critic_width: int = 512
    """Hidden width of the MLP critic's two layers (MASAC, MADDPG, MATD3)."""
    d_model: int = 512
    """Transformer critic embedding width."""
    heads: int = 4
    """Transformer critic attention heads."""
    layers: int = 2
    """Transformer critic encoder layers."""
    feedforward: int = 2048
    """Transformer critic feed-forward width."""
    head_width: int = 256
    """Hidden width of the Transformer critic's output MLP (K·d_model → head_width → 1)."""
    exploration_noise: float = 0.1
    """σ of the Gaussian exploration noise of MADDPG / MATD3."""
    target_noise: float = 0.2
    """σ of MATD3's target policy smoothing noise."""
    target_noise_clip: float = 0.5
    """Clip of MATD3's target policy smoothing noise."""
    eval_every_episodes: int = 20
    """Deterministic evaluation period, in finished training episodes."""
    eval_jitter_starts: int = 0
    """Starts jittered by ±`start_jitter_m` also flown at every evaluation (the same starts each
    time), so `best.pt` is not a policy that completes only the fixed start (0 = none)."""
    init_checkpoint: str = ""
    """Warm start: a checkpoint whose actors the run starts from (same algorithm family, K, N
    and actor width; "" = from scratch). Its first evaluation is at episode 0, so `best.pt`
    starts at what the checkpoint flies on this scenario's response and can only improve."""
    stop_after_solved_episodes: int = -1
    """Stop this many episodes after the first 100 % deterministic evaluation (−1 = never stop early)."""
    log_every_updates: int = 500
    """How often learner statistics are copied off the device for the progress bar."""
    threads: int = 0
    """torch intra-op threads on CPU (0 = min(cores, 4))."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.dynamics_spread < 1.0:
            raise ValueError(f"dynamics_spread must be in [0, 1), got {self.dynamics_spread}")
        if self.demo_action_noise < 0.0:
            raise ValueError(f"demo_action_noise must be >= 0, got {self.demo_action_noise}")
        if self.demo_plan_tuning < 0:
            raise ValueError(f"demo_plan_tuning must be >= 0, got {self.demo_plan_tuning}")
        if self.demo_plan_tuning > 0 and self.init_checkpoint:
            raise ValueError("demo_plan_tuning tunes the planner's plan, but a run from init_checkpoint is demonstrated "
                             "by the policy it starts from")
        if not 0.0 <= self.demo_fraction <= 1.0:
            raise ValueError(f"demo_fraction must be in [0, 1], got {self.demo_fraction}")
        if self.eval_jitter_starts < 0:
            raise ValueError(f"eval_jitter_starts must be >= 0, got {self.eval_jitter_starts}")
        if self.eval_jitter_starts > 0 and self.start_jitter_m <= 0.0:
            raise ValueError(f"eval_jitter_starts = {self.eval_jitter_starts} needs start_jitter_m > 0 (it jitters by that much)")
        if self.algorithm in DDPG_ALGORITHMS and (self.bc_weight > 0.0 or self.bc_pretrain_updates > 0):
            raise ValueError(f"behaviour cloning (bc_weight, bc_pretrain_updates) is for the SAC learners, not {self.algorithm}")


# Sized for a 2-core laptop CPU, where arithmetic (not op overhead) bounds an update:
# - 8 env copies with 5 m start jitter: 8x the transitions per actor pass and varied starts;
# - one update per vector step (1 update per 8 transitions), batch 128;
# - widths 128 (actor), 256 (MLP critic), d_model 64 / ff 128 / head 128 (Transformer):
#   about 20x less arithmetic per update than Table 3's sizes;
# - lr 3e-4 (the SAC paper's), so fewer updates go further;
# - reward ×0.1 in the target, so the entropy term at α₀ = 1 is not lost beside Q-values
#   in the thousands (the team reward of one episode is ~4000);
# - 4000 random-action transitions to seed the buffer; 600 episodes at most;
# - every evaluation also flies 8 starts jittered like the training ones (see eval_key);
# - one torch thread: layers this small gain little from a second thread, and on a
#   shared 2-core machine two spinning OpenMP threads per process cost several-fold.
CPU_PRESET: dict[str, Any] = {
    "num_envs": 8,
    "start_jitter_m": 5.0,
    "updates_per_step": 1.0,
    "batch_size": 128,
    "buffer_size": 200_000,
    "warmup_steps": 4000,
    "learning_starts": 4000,
    "actor_lr": 3e-4,
    "critic_lr": 3e-4,
    "alpha_lr": 3e-4,
    "reward_scale": 0.1,
    "actor_width": 128,
    "critic_width": 256,
    "d_model": 64,
    "feedforward": 128,
    "head_width": 128,
    "episodes": 600,
    "eval_every_episodes": 16,
    "eval_jitter_starts": 8,
    "threads": 1,
}

# cpu with the planner's flights as demonstrations (RLPD, BC pre-training and a decayed BC term).
CPU_DEMOS_PRESET: dict[str, Any] = {
    **CPU_PRESET,
    "demo_episodes": 16,
    "demo_fraction": 0.5,
    "critic_layer_norm": True,
    "warmup_steps": 0,
    "learning_starts": 0,
    "bc_pretrain_updates": 2000,
    "bc_weight": 10.0,
    "bc_decay_updates": 40000,
    "critic_warmup_updates": 2000,
    "initial_alpha": 0.05,
    "target_entropy": -5.0,
}

PRESETS: dict[str, dict[str, Any]] = {
    # Table 3 exactly: one env, one update per env step, batch 256, lr 1e-4, widths 512,
    # d_model 512, 4 heads, 2 layers, buffer 10⁶, γ 0.99, τ 0.005, α₀ 1, 2000 episodes.
    "paper": {},
    "cpu": CPU_PRESET,
    "cpu-demos": CPU_DEMOS_PRESET,
    # cpu-demos with demonstrations that show the way back (DART noise σ 0.3, four times as
    # many episodes) and a clone trained five times as long: on `large` the clone alone then
    # completes, where cpu-demos' clone of 16 noise-free episodes collects 25 % and the RL
    # from it stalls below 90 %.
    "cpu-dart": {
        **CPU_DEMOS_PRESET,
        "demo_episodes": 64,
        "demo_action_noise": 0.3,
        "bc_pretrain_updates": 10000,
    },
}
# cpu-dart demonstrated by the planner with its plan tuned in the world model first
# (`agrifleet plan --tune`): on benchmark-10mb the clone alone then completes in 185 steps
# (the tuned plan 183, the untuned one 196).
PRESETS["cpu-dart-tuned"] = {**PRESETS["cpu-dart"], "demo_plan_tuning": 25}


def make_config(preset: str, **overrides: Any) -> TrainConfig:
    """The preset's values with `overrides` on top (None means "the preset's"); raises
    ValueError naming an unknown preset or algorithm."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    values = {**PRESETS[preset], "preset": preset, **{k: v for k, v in overrides.items() if v is not None}}
    config = TrainConfig(**values)
    if config.algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {config.algorithm!r}; expected one of {', '.join(ALGORITHMS)}")
    return config


FIELD_KINDS: dict[str, str] = {f.name: str(f.type) for f in fields(TrainConfig)}
"""Every TrainConfig field's type as written ('int', 'float', 'str', 'bool')."""


def field_value(key: str, value: Any) -> Any:
    """`value` as TrainConfig field `key` (an int is a float where one is wanted); raises
    ValueError naming the field and what it expected (a sweep config or `--set` gives the place)."""
    if key not in FIELD_KINDS:
        raise ValueError(f"{key}: not a TrainConfig field")
    kind = FIELD_KINDS[key]
    if kind == "float" and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if kind == "int" and isinstance(value, int) and not isinstance(value, bool):
        return value
    if kind == "str" and isinstance(value, str) or kind == "bool" and isinstance(value, bool):
        return value
    expected = {"float": "a number", "int": "an integer", "str": "a string", "bool": "true or false"}[kind]
    raise ValueError(f"{key}: expected {expected}, got {value!r}")


def config_from_dict(values: dict[str, Any]) -> TrainConfig:
    """The config a checkpoint recorded; keys this version no longer knows are dropped."""
    return TrainConfig(**{k: v for k, v in values.items() if k in FIELD_KINDS})
