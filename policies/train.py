"""Training: `agrifleet train SCENARIO --algo {matrs,masac,fatcritic,maddpg,matd3}`.

The loop is Algorithm 1 over E parallel copies of the env: act (sampled), step, store the
joint transitions, update. Finished copies are reset by the env in place; their transition
stores `info["final_obs"]` as o' so a truncated episode bootstraps from where it really
ended, while `terminated` (completion or energy) stops the bootstrap.

With `demo_episodes` the planner's flights (`policies.demonstrations`) fill a second buffer
and every mini-batch draws `demo_fraction` of its rows from it (RLPD); a SAC actor may first
be behaviour-cloned on them for `bc_pretrain_updates` steps (the clone is evaluated at episode 0),
and with `demo_action_noise` they are flown with noise on the planner's actions (DART);
with `demo_plan_tuning` the planner's plan is tuned in the world model first (`policies.planner.tune`).

With `dynamics_spread` s > 0 every training episode flies vehicles whose response parameters
are drawn around the scenario's `[dynamics]` (`sim.env.BatchedEnv`), so one checkpoint copes
with the real vehicle's lag and latency rather than only the fitted ones.

Every `eval_every_episodes` finished episodes the actors are evaluated deterministically
from the scenario's fixed start, on its nominal dynamics (as a flight would fly them), and
from `eval_jitter_starts` starts jittered like the training ones; `best.pt` keeps the best
evaluation (`eval_key`: full collection first, then enough jittered starts completed, then
fewest steps) and `summary.json` records the first time it reached 100 % collection.

Outputs in --out: metrics.csv (one row per finished training episode), eval.csv,
learning_curve.png (Figure 4/5 style), last.pt (full learner state, for --resume), best.pt,
summary.json. The replay buffer is not saved: a resumed run refills it from the restored
policy before it updates again.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Self

import torch

import sim
from policies.buffer import Batch, ReplayBuffer, mixed_batch
from policies.checkpoint import (
    CheckpointError,
    LearnedPolicy,
    actor_kind,
    checkpoint_file,
    policy_from_file,
    read_checkpoint,
    recorded_dynamics,
    save_checkpoint,
    trained_name,
)
from policies.config import SAC_CRITICS, TrainConfig, config_from_dict, make_config
from policies.ddpg import DDPGLearner
from policies.demonstrations import demonstration_buffer
from policies.evaluate import EvalResult, evaluate
from policies.planner.policy import PlannerPolicy
from policies.planner.tune import make_tuned_plan
from policies.sac import SACLearner
from sim.scenario import Scenario, with_dynamics


def make_learner(config: TrainConfig, scenario: Scenario, device: torch.device) -> SACLearner | DDPGLearner:
    cls = SACLearner if config.algorithm in SAC_CRITICS else DDPGLearner
    return cls(config.algorithm, config, scenario.num_uavs, scenario.obs_dim, device)


def warm_start(learner: SACLearner | DDPGLearner, start: LearnedPolicy, config: TrainConfig) -> None:
    """Load `start`'s actors into `learner` (fine-tuning a trained policy, e.g. the ideal
    response's checkpoint on a fitted one); the critics start fresh. Refuses, naming what
    differs, another actor kind or width (policy_from_file has checked the scenario shape)."""
    want = actor_kind(learner.actors)
    if actor_kind(start.actors) != want:
        raise CheckpointError(f"--init {start.source_path}: holds {actor_kind(start.actors)} actors ({start.algorithm}), "
                              f"but {config.algorithm} trains {want} ones")
    width = int(start.actors.trunk.fc1.weight.shape[-1])
    if width != config.actor_width:
        raise CheckpointError(f"--init {start.source_path}: actor width {width}, but the {config.preset} preset "
                              f"trains width {config.actor_width}")
    learner.actors.load_state_dict(start.actors.state_dict())
    if isinstance(learner, DDPGLearner):
        learner.target_actors.load_state_dict(start.actors.state_dict())


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda asked for, but torch sees no CUDA device")
    return torch.device(name)


METRICS_FIELDS = ["episode", "env_steps", "wall_s", "reward", "collection_rate", "completion_steps", "energy_kj", "safety_events"]
EVAL_FIELDS = ["episode", "env_steps", "wall_s", "collection_rate", "completion_steps", "reward", "jittered_completed"]


@dataclass
class Progress:
    """Counters that survive --resume."""

    episodes: int = 0
    env_steps: int = 0
    wall_s: float = 0.0
    best_key: list[float] = field(default_factory=lambda: [-1.0, 0.0, -math.inf])
    best: dict[str, Any] | None = None
    first_solved: dict[str, Any] | None = None
    last_eval: dict[str, Any] | None = None


def eval_key(result: EvalResult, jittered: EvalResult | None = None) -> list[float]:
    """Ordering of evaluations: higher collection from the fixed start first; then jittered
    starts completed, counted up to half of them; then fewer completion steps.

    The cap: a policy that fails most of the starts a field gives it is no candidate whatever
    its fixed-start figure, but beyond half of them the fixed start's steps (Table 4's metric)
    decide, so robustness does not buy a slower checkpoint."""
    steps = result.completion_steps
    completed, enough = (jittered.completed, math.ceil(len(jittered.episodes) / 2)) if jittered is not None else (0, 0)
    return [round(result.collection_rate, 6), float(min(completed, enough)),
            -float(steps) if steps is not None else -math.inf]


def moving_average(values: list[float], window: int) -> list[float]:
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def save_learning_curve(metrics_path: Path, png_path: Path, title: str, window: int = 100) -> None:
    """Figure 4/5 style: the 100-episode moving average over the faint raw curve, for reward and collection."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with metrics_path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    episodes = [int(r["episode"]) for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for ax, key, label in ((axes[0], "reward", "episode reward (team)"), (axes[1], "collection_rate", "collection rate")):
        raw = [float(r[key]) for r in rows]
        ax.plot(episodes, raw, color="tab:red", alpha=0.2, linewidth=0.8, label="raw")
        ax.plot(episodes, moving_average(raw, window), color="tab:red", linewidth=2.0, label=f"{window}-episode moving average")
        ax.set_xlabel("episode")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=110)
    plt.close(fig)


class CsvLog:
    """Append-only CSV with a header written once (so --resume continues the same file)."""

    def __init__(self, path: Path, columns: list[str]) -> None:
        self.path = path
        self.columns = columns
        fresh = not path.exists() or path.stat().st_size == 0
        self.file = path.open("a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=columns)
        if fresh:
            self.writer.writeheader()

    def write(self, row: dict[str, Any]) -> None:
        self.writer.writerow(row)
        self.file.flush()

    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _truncate_csv(path: Path, episodes: int, columns: list[str]) -> None:
    """On --resume, drop rows written after the checkpoint (a killed run may have got further),
    and rewrite the rest in `columns` (a run begun before a column existed leaves it empty)."""
    if not path.exists():
        return
    with path.open() as f:
        rows = list(csv.DictReader(f))
    kept = [r for r in rows if int(r["episode"]) <= episodes]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, restval="", extrasaction="ignore")
        writer.writeheader()
        writer.writerows(kept)


@dataclass
class TrainResult:
    out_dir: Path
    progress: Progress
    config: TrainConfig


def train(
    scenario: Scenario,
    config: TrainConfig,
    out_dir: str | Path,
    device: str = "auto",
    resume: bool = False,
    show_progress: bool = True,
) -> TrainResult:
    """Train `config.algorithm` on `scenario`, writing everything into `out_dir`."""
    dev = resolve_device(device)
    threads_before = torch.get_num_threads()
    if dev.type == "cpu":
        torch.set_num_threads(config.threads or min(os.cpu_count() or 1, 4))
    try:
        return _train(scenario, config, Path(out_dir), dev, resume, show_progress)
    finally:
        torch.set_num_threads(threads_before)


def _train(scenario: Scenario, config: TrainConfig, out: Path, dev: torch.device, resume: bool, show_progress: bool) -> TrainResult:
    from tqdm import tqdm

    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)

    learner = make_learner(config, scenario, dev)
    progress = Progress()
    # Read once: the actors it starts from, and (with demonstrations) the policy that demonstrates.
    start = policy_from_file(config.init_checkpoint, scenario) if config.init_checkpoint else None
    if start is not None and not resume:
        warm_start(learner, start, config)
    if resume:
        payload = read_checkpoint(out / "last.pt")
        if "learner" not in payload:
            raise CheckpointError(f"{out / 'last.pt'}: holds no learner state to resume from")
        learner.load_state_dict(payload["learner"])
        progress = Progress(**payload["progress"]["counters"])
        if len(progress.best_key) == 2:  # recorded before jittered evaluations: none completed
            progress.best_key = [progress.best_key[0], 0.0, progress.best_key[1]]
        torch.set_rng_state(payload["learner"]["torch_rng"])
        for name, columns in (("metrics.csv", METRICS_FIELDS), ("eval.csv", EVAL_FIELDS)):
            _truncate_csv(out / name, progress.episodes, columns)

    # The wall clock starts before the demonstrations are flown: they are part of the cost.
    start_wall = time.perf_counter() - progress.wall_s
    env = sim.make_env(scenario, num_envs=config.num_envs, device=dev, start_jitter_m=config.start_jitter_m,
                       dynamics_spread=config.dynamics_spread)
    buffer = ReplayBuffer(config.buffer_size, scenario.num_uavs, scenario.obs_dim, device=dev)
    demos = None
    cloned = False  # the actors behaviour-cloned before the first env step
    if config.demo_episodes > 0:
        # RLPD's offline half of every batch: the planner's flights (flown again on --resume, like 𝒟 refilled).
        # A fine-tuned run is demonstrated by the policy it starts from (policies.demonstrations).
        demonstrator = start
        if config.demo_plan_tuning > 0:
            demonstrator = PlannerPolicy(scenario, make_tuned_plan(scenario, config.demo_plan_tuning, seed=config.seed))
        demos = demonstration_buffer(scenario, config.demo_episodes, num_envs=config.num_envs, seed=config.seed,
                                     start_jitter_m=config.start_jitter_m, device=dev, demonstrator=demonstrator,
                                     action_noise=config.demo_action_noise)
        cloned = not resume and isinstance(learner, SACLearner) and config.bc_pretrain_updates > 0
        for _ in range(config.bc_pretrain_updates if cloned else 0):
            learner.behaviour_clone(demos.sample(config.batch_size))

    def sample() -> Batch:
        if demos is None:
            return buffer.sample(config.batch_size)
        return mixed_batch(buffer, demos, config.batch_size, config.demo_fraction)

    # Demonstrations count towards learning_starts: with enough of them the first env step updates.
    demo_rows = len(demos) if demos is not None else 0
    policy = LearnedPolicy(f"{config.algorithm}:{scenario.name}", learner.actors, config.algorithm, config.preset, scenario.name)
    config_dict = asdict(config)

    def checkpoint(path: Path, with_learner: bool) -> None:
        state = None
        if with_learner:
            state = {**learner.state_dict(), "torch_rng": torch.get_rng_state()}
        save_checkpoint(
            path, algorithm=config.algorithm, config=config_dict, scenario=scenario, actors=learner.actors,
            actor_width=config.actor_width, learner_state=state,
            progress={"counters": asdict(progress), "best": progress.best, "first_solved": progress.first_solved},
        )

    def evaluate_now() -> None:
        """Evaluate the actors on the nominal dynamics (whatever the training episodes drew);
        keep best.pt, the first 100 % and the early stop it sets."""
        nonlocal stop_at
        result = evaluate(scenario, policy, episodes=1, seed=config.seed)
        jittered = None
        if config.eval_jitter_starts > 0:
            jittered = evaluate(scenario, policy, episodes=config.eval_jitter_starts, seed=config.seed,
                                start_jitter_m=config.start_jitter_m)
        record = {
            "episode": progress.episodes,
            "env_steps": progress.env_steps,
            "wall_s": round(time.perf_counter() - start_wall, 2),
            "collection_rate": round(result.collection_rate, 6),
            "completion_steps": result.completion_steps if result.completion_steps is not None else "",
            "reward": round(float(result.to_json()["reward"]), 3),
            "jittered_completed": jittered.completed if jittered is not None else "",
        }
        evals.write(record)
        progress.last_eval = record
        key = eval_key(result, jittered)
        if key > progress.best_key:
            progress.best_key = key
            progress.best = record
            checkpoint(out / "best.pt", with_learner=False)
        if result.completion_steps is not None and progress.first_solved is None:
            progress.first_solved = record
            if config.stop_after_solved_episodes >= 0:
                stop_at = min(stop_at, progress.episodes + config.stop_after_solved_episodes)
        checkpoint(out / "last.pt", with_learner=True)
        save_learning_curve(out / "metrics.csv", out / "learning_curve.png",
                            f"{config.algorithm.upper()} on {scenario.name} ({config.preset} preset, seed {config.seed})")
        _write_summary(out, scenario, config, progress, dev, finished=False)

    obs = env.reset(config.seed + progress.episodes)
    returns = torch.zeros(config.num_envs, device=dev)
    warmup_left = 0 if resume else config.warmup_steps
    update_credit = 0.0
    stats: dict[str, torch.Tensor] = {}
    shown: dict[str, float] = {}
    recent_rewards: list[float] = []
    recent_collection: list[float] = []
    steps_at_start, time_at_start = progress.env_steps, time.perf_counter()
    next_eval = progress.episodes + config.eval_every_episodes
    stop_at = config.episodes
    if progress.first_solved is not None and config.stop_after_solved_episodes >= 0:
        # A resumed run keeps the early stop its first 100 % evaluation set.
        stop_at = min(stop_at, progress.first_solved["episode"] + config.stop_after_solved_episodes)

    bar = tqdm(total=config.episodes, initial=progress.episodes, disable=not show_progress, unit="ep",
               mininterval=2.0, dynamic_ncols=True, file=sys.stderr)
    with CsvLog(out / "metrics.csv", METRICS_FIELDS) as metrics, CsvLog(out / "eval.csv", EVAL_FIELDS) as evals:
        try:
            if (config.init_checkpoint or cloned) and progress.episodes == 0 and not resume:
                evaluate_now()  # the warm start's or the clone's own figure: what training has to beat
            while progress.episodes < stop_at:
                if warmup_left > 0:
                    actions = torch.rand(config.num_envs, scenario.num_uavs, 2, device=dev) * 2.0 - 1.0
                    warmup_left -= config.num_envs
                else:
                    actions = learner.explore(obs)
                next_obs, reward, terminated, _truncated, info = env.step(actions)
                done = info["done"]
                # CRUCIAL: a finished copy's next_obs is already the fresh episode's; store the real o'.
                real_next = torch.where(done[:, None, None], info["final_obs"], next_obs)
                team_reward = reward.sum(-1)
                buffer.add(obs, actions, team_reward, real_next, terminated)
                obs = next_obs
                returns += team_reward
                progress.env_steps += config.num_envs

                if demo_rows + len(buffer) >= max(config.learning_starts, config.batch_size):
                    update_credit += config.updates_per_step
                    while update_credit >= 1.0:
                        update_credit -= 1.0
                        stats = learner.update(sample())
                        if learner.updates % config.log_every_updates == 0:
                            shown = {k: float(v) for k, v in stats.items()}

                if bool(done.any()):
                    rows = done.nonzero().flatten().tolist()
                    wall = time.perf_counter() - start_wall
                    for row in rows:
                        progress.episodes += 1
                        completed = bool(info["completed"][row])
                        episode_reward = float(returns[row])
                        collection = float(info["collected_fraction"][row])
                        metrics.write({
                            "episode": progress.episodes,
                            "env_steps": progress.env_steps,
                            "wall_s": round(wall, 2),
                            "reward": round(episode_reward, 3),
                            "collection_rate": round(collection, 6),
                            "completion_steps": int(info["episode_steps"][row]) if completed else "",
                            "energy_kj": round(float(info["energy_j"][row].mean()) / 1000.0, 3),
                            "safety_events": int(info["safety_events"][row].sum()),
                        })
                        recent_rewards = (recent_rewards + [episode_reward])[-100:]
                        recent_collection = (recent_collection + [collection])[-100:]
                    returns[done] = 0.0
                    progress.wall_s = wall
                    rate = (progress.env_steps - steps_at_start) / max(time.perf_counter() - time_at_start, 1e-9)
                    bar.update(len(rows))
                    bar.set_postfix(
                        coll=f"{recent_collection[-1]:.2f}",
                        ma_reward=f"{sum(recent_rewards) / len(recent_rewards):.0f}",
                        steps_s=f"{rate:.0f}",
                        alpha=f"{shown.get('alpha', float('nan')):.3f}",
                        eval=_eval_text(progress.last_eval),
                    )

                    if progress.episodes >= next_eval or progress.episodes >= stop_at:
                        next_eval = progress.episodes + config.eval_every_episodes
                        evaluate_now()
        except KeyboardInterrupt:
            # Keep what was learned: last.pt at the last finished episode, resumable as is.
            bar.close()
            progress.wall_s = time.perf_counter() - start_wall
            checkpoint(out / "last.pt", with_learner=True)
            _write_summary(out, scenario, config, progress, dev, finished=False)
            print(f"\ninterrupted at episode {progress.episodes}: saved {out / 'last.pt'}; "
                  f"continue with: agrifleet train {scenario.path or scenario.name} --resume {out}", file=sys.stderr)
            raise
    bar.close()
    progress.wall_s = time.perf_counter() - start_wall
    checkpoint(out / "last.pt", with_learner=True)
    save_learning_curve(out / "metrics.csv", out / "learning_curve.png",
                        f"{config.algorithm.upper()} on {scenario.name} ({config.preset} preset, seed {config.seed})")
    _write_summary(out, scenario, config, progress, dev, finished=True)
    return TrainResult(out, progress, config)


def _eval_text(record: dict[str, Any] | None) -> str:
    if record is None:
        return "-"
    steps, jittered = record["completion_steps"], record.get("jittered_completed", "")
    return (f"{100 * record['collection_rate']:.0f}%" + (f"/{steps}" if steps != "" else "")
            + (f" jit {jittered}" if jittered != "" else ""))


def _write_summary(
    out: Path, scenario: Scenario, config: TrainConfig, progress: Progress, device: torch.device, finished: bool
) -> None:
    summary = {
        # False while the run is under way or was interrupted: a sweep skips only finished runs.
        "finished": finished,
        "scenario": scenario.name,
        "algorithm": config.algorithm,
        "preset": config.preset,
        "seed": config.seed,
        "device": str(device),
        "episodes": progress.episodes,
        "env_steps": progress.env_steps,
        "wall_s": round(progress.wall_s, 1),
        "first_solved": progress.first_solved,
        "best": progress.best,
        "last_eval": progress.last_eval,
        "config": asdict(config),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")


def dynamics_spread_option(spread: float | None, scenario: Scenario) -> float | None:
    """`--dynamics-spread FRACTION`, checked: in [0, 1), and only on a non-ideal response."""
    if spread is None:
        return None
    if not (0.0 <= spread < 1.0):
        raise argparse.ArgumentTypeError(f"--dynamics-spread {spread}: must be a fraction in [0, 1) (0.3 = ±30 % lag and latency)")
    if spread > 0.0 and scenario.dynamics.is_ideal:
        raise argparse.ArgumentTypeError(
            "--dynamics-spread: the scenario flies the ideal response, which has no dead time, lag or gain "
            "to randomise; give a response model too (--dynamics px4, ardupilot or a fitted FILE)")
    return spread


OWN_OPTIONS = {"algorithm": "--algo", "preset": "--preset", "seed": "--seed", "episodes": "--episodes",
               "init_checkpoint": "--init", "stop_after_solved_episodes": "--stop-after-solved", "threads": "--threads",
               "dynamics_spread": "--dynamics-spread"}
"""TrainConfig fields `agrifleet train` sets with an option of their own, not with --set."""


def config_settings(settings: list[str]) -> dict[str, Any]:
    """`--set FIELD=VALUE ...` as TrainConfig overrides, each VALUE read as a TOML value;
    raises ArgumentTypeError naming the setting that is wrong."""
    import tomllib

    from policies.config import field_value

    overrides: dict[str, Any] = {}
    for setting in settings:
        key, equals, text = setting.partition("=")
        key = key.strip()
        if not equals or not key:
            raise argparse.ArgumentTypeError(f"--set {setting!r}: expected FIELD=VALUE, e.g. actor_lr=3e-5")
        if key in OWN_OPTIONS:
            raise argparse.ArgumentTypeError(f"--set {key}: has its own option, {OWN_OPTIONS[key]}")
        try:
            value = tomllib.loads(f"value = {text.strip()}")["value"]
        except tomllib.TOMLDecodeError:
            raise argparse.ArgumentTypeError(f"--set {setting!r}: {text!r} is not a TOML value "
                                             "(a number, true or false, or a \"quoted\" string)") from None
        try:
            overrides[key] = field_value(key, value)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"--set {exc}") from None
    return overrides


def cli_main(args: argparse.Namespace) -> int:
    """`agrifleet train SCENARIO --algo A [--preset paper|cpu] [--seed S] [--episodes M] [--out DIR] [--resume DIR]
    [--dynamics px4|ardupilot|FILE] [--dynamics-spread FRACTION]`.

    Bad input raises `ScenarioError`, `CheckpointError` or `argparse.ArgumentTypeError`
    (an option value); the command line prints them."""
    try:
        resolve_device(args.device)  # checked before any work; `train` resolves it again
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    scenario = with_dynamics(sim.load_scenario(args.scenario), args.dynamics)
    spread = dynamics_spread_option(getattr(args, "dynamics_spread", None), scenario)
    if args.resume and getattr(args, "init", None) is not None:
        raise argparse.ArgumentTypeError("--init with --resume: a resumed run continues from its own last.pt")
    settings = config_settings(getattr(args, "settings", []))
    if args.resume and settings:
        raise argparse.ArgumentTypeError("--set with --resume: a resumed run keeps the config it was started with")
    if args.resume:
        out = Path(args.resume)
        payload = read_checkpoint(out / "last.pt")
        config = config_from_dict(payload["config"])
        if payload["scenario"]["name"] != scenario.name:
            raise CheckpointError(f"{out}: run was for scenario '{payload['scenario']['name']}', not '{scenario.name}'")
        trained_on = recorded_dynamics(payload)
        if trained_on != scenario.dynamics:
            other = " with other parameters" if trained_on.model == scenario.dynamics.model else ""
            raise CheckpointError(f"{out}: run was trained on the {trained_on.model} dynamics{other}, not "
                                  f"{scenario.dynamics.model}; resume it with the --dynamics it was started with")
        if spread is not None and spread != config.dynamics_spread:
            raise CheckpointError(f"{out}: run was trained with --dynamics-spread {config.dynamics_spread}, not {spread}; "
                                  f"resume it with the spread it was started with")
        if args.episodes is not None:
            config = replace(config, episodes=args.episodes)
        resume = True
    else:
        overrides = {**settings, "algorithm": args.algo, "seed": args.seed, "episodes": args.episodes}
        if args.stop_after_solved is not None:
            overrides["stop_after_solved_episodes"] = args.stop_after_solved
        if args.threads is not None:
            overrides["threads"] = args.threads
        overrides["dynamics_spread"] = spread
        init = getattr(args, "init", None)
        if init is not None:
            # The actors are already what cloning would make them: the demonstrations (if the
            # preset has any) are their own flights, and the BC term anchors them there.
            overrides.update(init_checkpoint=str(checkpoint_file(init, "--init")), bc_pretrain_updates=0)
        try:
            config = make_config(args.preset, **overrides)
        except ValueError as exc:  # a --set value TrainConfig refuses, e.g. demo_fraction=1.5
            raise argparse.ArgumentTypeError(str(exc)) from None
        # A randomised run gets its own default folder beside the nominal one (…-px4-spread0.3-cpu-s0).
        randomised = f"-spread{config.dynamics_spread:g}" if config.dynamics_spread > 0.0 else ""
        warm = f"-from-{Path(config.init_checkpoint).stem}" if config.init_checkpoint else ""
        out = Path(args.out or f"runs/{config.algorithm}-{trained_name(scenario)}{randomised}{warm}-{config.preset}-s{config.seed}")
        resume = False
    result = train(scenario, config, out, device=args.device, resume=resume)
    p = result.progress
    solved = p.first_solved
    print(f"wrote {out}: {p.episodes} episodes, {p.env_steps} env steps, {p.wall_s:.0f} s")
    if solved:
        print(f"first 100 % (deterministic): episode {solved['episode']}, {solved['wall_s']:.0f} s, "
              f"{solved['completion_steps']} steps; best {p.best['completion_steps'] if p.best else '-'} steps")
    else:
        best = p.best or {}
        print(f"never reached 100 % deterministically; best collection {100 * float(best.get('collection_rate', 0)):.1f} %")
    return 0
