"""Experiment sweeps: `agrifleet sweep CONFIG.toml` trains a grid of runs as Ray tasks.

Every combination of the `[grid]` lists is one run of the trainer (`policies.train.train`)
into `OUT/runs/<run-id>/` (its metrics.csv, eval.csv, summary.json, last.pt, best.pt). By
default the sweep starts an embedded Ray on this machine with one task per core (its workers at
niceness 0, not Ray's default 15, so that other busy processes do not starve the runs); with
`--address` it submits the same tasks to an existing Ray cluster (whose nodes need this
project's dependencies installed, and OUT on a filesystem they all write; the code of `sim`
and `policies` is shipped with the job). Where the cluster has GPUs, each task takes one.

It is resumable: a run whose summary.json says it finished is skipped, one that has a
last.pt continues from it with the trainer's `--resume` machinery, and any other restarts
from scratch, so a killed sweep is continued by running the same command again. One line
per run says it started, resumed, finished (with its headline figures), was skipped, or
failed (with the error). At the end every run's summary is collected into RESULTS
(`results/` or `--results DIR`): `runs.csv` (one row per run), `runs.md` (per algorithm
variant × scenario: episodes and wall time to the first 100 % evaluation, best completion
steps, mean ± standard deviation over seeds) and `learning_curves.png` (one panel per
scenario, one line per variant: the mean over seeds of the 100-episode moving average of
the training collection rate, the seeds' range shaded).

The config file (TOML; every table but `[grid]` optional):

    [sweep]
    out = "."                 # OUT, relative to the working directory (--out overrides)
    device = "auto"           # auto | cpu | cuda: torch device of every run
    cpus_per_task = 1         # CPUs Ray reserves per run; also the torch threads of a run
                              # whose preset leaves `threads` at 0

    [grid]                    # each key a list; every combination is one run
    algorithm = ["matrs", "masac"]               # required: matrs masac fatcritic maddpg matd3
    scenario = ["../scenarios/benchmark-10mb.toml"]  # required: paths, relative to this file
    seed = [0, 1, 2]          # default [0]
    preset = ["cpu"]          # default ["paper"]
    demo_episodes = [0, 16]   # any other TrainConfig field is one more axis

    [train]                   # TrainConfig fields fixed for every run (over the preset's)
    stop_after_solved_episodes = 0

A run's id is `ALGORITHM-SCENARIO-PRESET[-FIELDVALUE…]-sSEED` (the trainer's own default run
folder when the grid has no other axis); an existing run folder made with another config is
an error, not a silent mix. The variant of a run, a line in the tables and the figure, is its
algorithm with its preset and other axes' values.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import os
import shutil
import signal
import statistics
import sys
import time
import tomllib
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

from policies.config import (
    ALGORITHMS,
    FIELD_KINDS,
    PRESETS,
    TrainConfig,
    config_from_dict,
    field_value,
    make_config,
)

if TYPE_CHECKING:
    from sim.scenario import Scenario

FIXED_AXES = ("algorithm", "scenario", "seed", "preset")
"""The `[grid]` keys that are not TrainConfig overrides (`seed` and `preset` are fields, but
they name the run, so they are axes only)."""
TABLES = {"sweep": ("out", "device", "cpus_per_task"), "grid": None, "train": None}
DEVICES = ("auto", "cpu", "cuda")


class SweepConfigError(argparse.ArgumentTypeError):
    """A sweep config that cannot be run; the message names the file and the key. An
    `ArgumentTypeError`, so `agrifleet` prints it as one line with exit status 2."""


@dataclass(frozen=True)
class RunSpec:
    """One training run of the grid."""

    run_id: str
    variant: str
    """Algorithm, preset and the other axes' values, e.g. 'matrs cpu demo_episodes=16'."""
    scenario: Scenario
    config: TrainConfig


@dataclass(frozen=True)
class RunFolder:
    """A run as the results tables see it: a sweep's run or a plain `agrifleet train` folder."""

    run_dir: Path
    run_id: str
    variant: str
    scenario: str
    """The scenario's name."""
    config: TrainConfig


def variant_name(algorithm: str, preset: str, axes: dict[str, Any]) -> str:
    """A run's variant, a line in the tables and the figure: 'matrs cpu demo_episodes=16'."""
    return " ".join([algorithm, preset, *(f"{k}={v}" for k, v in axes.items())])


@dataclass(frozen=True)
class Sweep:
    path: Path
    out: Path
    device: str
    cpus_per_task: int
    runs: tuple[RunSpec, ...]


def _field_value(where: str, key: str, value: Any) -> Any:
    """`value` as the TrainConfig field that `key` ('grid.seed', 'train.actor_lr') names, or an error."""
    try:
        return field_value(key.split(".")[-1], value)
    except ValueError as exc:
        raise SweepConfigError(f"{where}: {key.rsplit('.', 1)[0]}.{exc}") from None


def _axis(where: str, grid: dict[str, Any], key: str, default: list[Any] | None) -> list[Any]:
    values = grid.get(key, default)
    if values is None:
        raise SweepConfigError(f"{where}: grid.{key}: missing (a list of values)")
    if not isinstance(values, list) or not values:
        raise SweepConfigError(f"{where}: grid.{key}: expected a non-empty list, got {values!r}")
    if len({json.dumps(v) for v in values}) != len(values):
        raise SweepConfigError(f"{where}: grid.{key}: lists a value twice: {values!r}")
    return values


def _scenarios(where: str, base: Path, values: list[Any]) -> list[Scenario]:
    from sim.scenario import ScenarioError, load_scenario

    scenarios = []
    for value in values:
        if not isinstance(value, str):
            raise SweepConfigError(f"{where}: grid.scenario: expected scenario file paths, got {value!r}")
        try:
            scenarios.append(load_scenario(base / value))
        except ScenarioError as exc:
            raise SweepConfigError(f"{where}: grid.scenario: {exc}") from None
    names = [s.name for s in scenarios]
    if len(set(names)) != len(names):
        raise SweepConfigError(f"{where}: grid.scenario: two files share a scenario name ({', '.join(names)})")
    return scenarios


def load_sweep(path: str | Path, out: str | Path | None = None) -> Sweep:
    """Read and validate a sweep config; raises SweepConfigError naming the file and key."""
    path = Path(path)
    where = str(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SweepConfigError(f"{where}: no such sweep config") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SweepConfigError(f"{where}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise SweepConfigError(f"{where}: not valid TOML: {exc}") from None
    for name, value in doc.items():
        if name not in TABLES:
            raise SweepConfigError(f"{where}: {name}: unknown key; expected the tables [{'], ['.join(TABLES)}]")
        if not isinstance(value, dict):
            raise SweepConfigError(f"{where}: {name}: expected a table [{name}], got {value!r}")
    sweep = doc.get("sweep", {})
    for key in sweep:
        if key not in TABLES["sweep"]:
            raise SweepConfigError(f"{where}: sweep.{key}: unknown key; expected one of {', '.join(TABLES['sweep'])}")
    device = sweep.get("device", "auto")
    if device not in DEVICES:
        raise SweepConfigError(f"{where}: sweep.device: expected one of {', '.join(DEVICES)}, got {device!r}")
    cpus = sweep.get("cpus_per_task", 1)
    if isinstance(cpus, bool) or not isinstance(cpus, int) or cpus < 1:
        raise SweepConfigError(f"{where}: sweep.cpus_per_task: expected an integer >= 1, got {cpus!r}")
    out_value = sweep.get("out", ".")
    if not isinstance(out_value, str) or not out_value:
        raise SweepConfigError(f"{where}: sweep.out: expected a folder name, got {out_value!r}")

    if "grid" not in doc:
        raise SweepConfigError(f"{where}: grid: missing table [grid] (at least grid.algorithm and grid.scenario)")
    grid = doc["grid"]
    fixed = doc.get("train", {})
    for key in grid:
        if key not in FIXED_AXES and key not in FIELD_KINDS:
            raise SweepConfigError(f"{where}: grid.{key}: not a TrainConfig field nor one of {', '.join(FIXED_AXES)}")
    for key in fixed:
        if key in FIXED_AXES or key not in FIELD_KINDS:
            raise SweepConfigError(f"{where}: train.{key}: not a TrainConfig field that [train] may set "
                                   f"({', '.join(FIXED_AXES)} belong in [grid])")
        if key in grid:
            raise SweepConfigError(f"{where}: train.{key}: also a grid axis; set it in one place")
    algorithms = _axis(where, grid, "algorithm", None)
    for value in algorithms:
        if value not in ALGORITHMS:
            raise SweepConfigError(f"{where}: grid.algorithm: unknown algorithm {value!r}; expected one of {', '.join(ALGORITHMS)}")
    presets = _axis(where, grid, "preset", ["paper"])
    for value in presets:
        if value not in PRESETS:
            raise SweepConfigError(f"{where}: grid.preset: unknown preset {value!r}; expected one of {', '.join(PRESETS)}")
    seeds = [_field_value(where, "grid.seed", v) for v in _axis(where, grid, "seed", [0])]
    scenarios = _scenarios(where, path.parent, _axis(where, grid, "scenario", None))
    extra = {key: [_field_value(where, f"grid.{key}", v) for v in _axis(where, grid, key, None)]
             for key in grid if key not in FIXED_AXES}
    overrides = {key: _field_value(where, f"train.{key}", value) for key, value in fixed.items()}

    runs = []
    for algorithm, scenario, preset, *options, seed in itertools.product(algorithms, scenarios, presets, *extra.values(), seeds):
        axes = dict(zip(extra, options, strict=True))
        config = make_config(preset, algorithm=algorithm, seed=seed, **overrides, **axes)
        if config.threads == 0:
            # One torch thread per reserved core, not min(cores, 4) in each of several tasks.
            config = replace(config, threads=cpus)
        named = "".join(f"-{key}{value}" for key, value in axes.items())
        runs.append(RunSpec(
            run_id=f"{algorithm}-{scenario.name}-{preset}{named}-s{seed}",
            variant=variant_name(algorithm, preset, axes),
            scenario=scenario,
            config=config,
        ))
    return Sweep(path=path, out=Path(out if out is not None else out_value), device=device, cpus_per_task=cpus, runs=tuple(runs))


def read_summary(run_dir: Path) -> dict[str, Any] | None:
    """The trainer's summary.json of a run folder; None when absent or torn by a kill."""
    try:
        return json.loads((run_dir / "summary.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def check_run_folder(run: RunSpec, run_dir: Path) -> None:
    """Refuse a run folder whose summary records another config (or scenario) than the sweep's."""
    summary = read_summary(run_dir)
    if summary is None:
        return
    theirs = config_from_dict(summary.get("config", {}))
    if summary.get("scenario") != run.scenario.name or theirs != run.config:
        ours = asdict(run.config)
        differ = [f"{k}: {v!r} there, {ours[k]!r} here" for k, v in asdict(theirs).items() if v != ours[k]]
        if summary.get("scenario") != run.scenario.name:
            differ.insert(0, f"scenario: {summary.get('scenario')!r} there, {run.scenario.name!r} here")
        raise SweepConfigError(f"{run_dir}: holds a run made with another config ({'; '.join(differ)}); "
                               "give the sweep another --out")


def run_training(run: RunSpec, run_dir: str, device: str) -> dict[str, Any]:
    """One Ray task: train `run` into `run_dir`, continuing its last.pt if it has one."""
    from policies.checkpoint import CheckpointError, read_checkpoint
    from policies.train import train

    out = Path(run_dir)
    resume = (out / "last.pt").exists()
    if resume:
        try:
            read_checkpoint(out / "last.pt")
        except CheckpointError:
            resume = False  # torn by the kill: start again
    if not resume and out.exists():
        # CSV rows of an attempt without a checkpoint would otherwise precede the new ones.
        shutil.rmtree(out)
    train(run.scenario, run.config, out, device=device, resume=resume, show_progress=False)
    summary = read_summary(out)
    assert summary is not None, "the trainer writes summary.json before it returns"
    return summary


def headline(summary: dict[str, Any]) -> str:
    """A run's figures in one line: its length, the first 100 % evaluation and the best one."""
    text = f"{summary['episodes']} episodes, {summary['wall_s']:.0f} s"
    solved = summary.get("first_solved")
    if solved:
        text += f"; first 100 % at episode {solved['episode']} ({solved['wall_s']:.0f} s)"
    best = summary.get("best") or {}
    if best.get("completion_steps") not in (None, ""):
        return text + f"; best {best['completion_steps']} steps"
    return text + f"; best collection {100 * float(best.get('collection_rate', 0.0)):.1f} %"


def _start_ray(address: str | None, cpus_per_task: int) -> tuple[int, int]:
    """Connect (or start the embedded Ray) quietly; returns how many runs fit at once, and
    the cluster's GPUs (one per run where there are any)."""
    import logging

    import ray

    import policies
    import sim

    if address is None:
        # The runs are the work here, not background chores: at Ray's default worker niceness
        # (15) any other busy process on the machine starves them (beside two CPU-bound
        # processes the suite's two-run sweep did not finish in 400 s). A value the user set wins.
        os.environ.setdefault("RAY_worker_niceness", "0")
        ray.init(num_cpus=os.cpu_count(), include_dashboard=False, logging_level=logging.WARNING, log_to_driver=False)
    else:
        # The cluster runs this checkout's sim and policies; their dependencies must be installed there.
        ray.init(address=address, logging_level=logging.WARNING, log_to_driver=False,
                 runtime_env={"py_modules": [sim, policies]})
    resources = ray.cluster_resources()
    gpus = int(resources.get("GPU", 0))
    slots = max(int(resources.get("CPU", 1)) // cpus_per_task, 1)
    return (min(slots, gpus) if gpus else slots), gpus


def run_sweep(sweep: Sweep, address: str | None = None, log: TextIO | None = None) -> dict[str, str]:
    """Run every unfinished run of `sweep`, printing a line per run to `log` (stdout);
    returns each run's outcome ('finished', 'skipped' or the error)."""
    import ray

    log = log or sys.stdout

    def say(index: int, text: str) -> None:
        print(f"[{index + 1:>{width}}/{len(sweep.runs)}] {text}", file=log, flush=True)

    width = len(str(len(sweep.runs)))
    outcome: dict[str, str] = {}
    todo: list[int] = []
    for index, run in enumerate(sweep.runs):
        run_dir = sweep.out / "runs" / run.run_id
        check_run_folder(run, run_dir)
        summary = read_summary(run_dir)
        if summary is not None and summary.get("finished"):
            outcome[run.run_id] = "skipped"
            say(index, f"skipped  {run.run_id}: {headline(summary)}")
        else:
            todo.append(index)
    if not todo:
        return outcome

    started = time.perf_counter()
    slots, gpus = _start_ray(address, sweep.cpus_per_task)
    try:
        task = ray.remote(num_cpus=sweep.cpus_per_task, num_gpus=1 if gpus else 0, max_retries=0)(run_training)
        print(f"sweep {sweep.path}: {len(todo)} of {len(sweep.runs)} runs to train, {slots} at once "
              f"({'GPU' if gpus else 'CPU'}) -> {sweep.out / 'runs'}", file=log, flush=True)
        pending: dict[Any, int] = {}
        queue = list(todo)
        while queue or pending:
            # Submit only what can start now, so "started" is true and a kill leaves nothing queued.
            while queue and len(pending) < slots:
                index = queue.pop(0)
                run = sweep.runs[index]
                run_dir = sweep.out / "runs" / run.run_id
                summary = read_summary(run_dir)
                if (run_dir / "last.pt").exists() and summary is not None:
                    say(index, f"resumed  {run.run_id} (from episode {summary['episodes']} of {run.config.episodes})")
                else:
                    say(index, f"started  {run.run_id}")
                # Absolute: a cluster's workers do not start in this folder.
                pending[task.remote(run, str(run_dir.absolute()), sweep.device)] = index
            done, _ = ray.wait(list(pending), num_returns=1)
            index = pending.pop(done[0])
            run = sweep.runs[index]
            try:
                summary = ray.get(done[0])
            except ray.exceptions.RayError as exc:
                cause = getattr(exc, "cause", None) or exc
                outcome[run.run_id] = f"{type(cause).__name__}: {cause}"
                say(index, f"failed   {run.run_id}: {outcome[run.run_id]}")
                continue
            outcome[run.run_id] = "finished"
            say(index, f"finished {run.run_id}: {headline(summary)}")
    finally:
        ray.shutdown()
    print(f"sweep done in {time.perf_counter() - started:.0f} s", file=log, flush=True)
    return outcome


def _spread(values: list[float], digits: int = 0) -> str:
    """'mean ± sd' over seeds ('mean' alone for one value, '-' for none)."""
    if not values:
        return "-"
    mean = statistics.fmean(values)
    if len(values) == 1:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {statistics.stdev(values):.{digits}f}"


RUNS_FIELDS = ["run_id", "variant", "algorithm", "scenario", "preset", "seed", "finished", "episodes", "env_steps",
               "wall_s", "solved_episode", "solved_wall_s", "solved_steps", "best_collection_rate", "best_steps", "device"]


def _row(run: RunFolder, summary: dict[str, Any] | None) -> dict[str, Any]:
    row: dict[str, Any] = {"run_id": run.run_id, "variant": run.variant, "algorithm": run.config.algorithm,
                           "scenario": run.scenario, "preset": run.config.preset, "seed": run.config.seed}
    if summary is None:
        return row | {"finished": False}
    solved = summary.get("first_solved") or {}
    best = summary.get("best") or {}
    return row | {
        "finished": bool(summary.get("finished")),
        "episodes": summary["episodes"],
        "env_steps": summary["env_steps"],
        "wall_s": summary["wall_s"],
        "solved_episode": solved.get("episode", ""),
        "solved_wall_s": solved.get("wall_s", ""),
        "solved_steps": solved.get("completion_steps", ""),
        "best_collection_rate": best.get("collection_rate", ""),
        "best_steps": best.get("completion_steps", ""),
        "device": summary.get("device", ""),
    }


def _numbers(rows: list[dict[str, Any]], key: str) -> list[float]:
    return [float(r[key]) for r in rows if r.get(key) not in (None, "")]


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """runs.md: per variant × scenario, seeds finished and at 100 %, the way to 100 % and the best steps."""
    lines = [
        "| variant | scenario | seeds finished | seeds at 100 % | episodes to 100 % | wall s to 100 % | best steps |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in rows:
        groups.setdefault((row["variant"], row["scenario"]), []).append(row)
    for (variant, scenario), group in groups.items():
        lines.append(
            f"| {variant} | {scenario} | {sum(bool(r['finished']) for r in group)}/{len(group)} "
            f"| {len(_numbers(group, 'solved_episode'))}/{len(group)} | {_spread(_numbers(group, 'solved_episode'))} "
            f"| {_spread(_numbers(group, 'solved_wall_s'))} | {_spread(_numbers(group, 'best_steps'))} |"
        )
    lines.append("")
    lines.append("Mean ± standard deviation over the seeds that reached it; best steps: fewest completion steps "
                 "of any deterministic evaluation.")
    return "\n".join(lines) + "\n"


def write_markdown(rows: list[dict[str, Any]], path: Path) -> None:
    path.write_text(markdown_table(rows))


def _curve(metrics_csv: Path, window: int = 100) -> list[float]:
    from policies.train import moving_average

    try:
        with metrics_csv.open() as f:
            values = [float(r["collection_rate"]) for r in csv.DictReader(f)]
    except FileNotFoundError:
        return []
    return moving_average(values, window)


def write_learning_curves(runs: list[RunFolder], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    scenarios = list(dict.fromkeys(run.scenario for run in runs)) or ["no runs"]
    fig, axes = plt.subplots(1, len(scenarios), figsize=(5.5 * len(scenarios), 4), squeeze=False)
    for ax, scenario in zip(axes[0], scenarios, strict=True):
        curves: dict[str, list[list[float]]] = {}
        for run in runs:
            if run.scenario == scenario:
                curve = _curve(run.run_dir / "metrics.csv")
                if curve:
                    curves.setdefault(run.variant, []).append(curve)
        for variant, seeds in curves.items():
            length = max(len(c) for c in seeds)
            table = np.full((len(seeds), length), np.nan)
            for i, c in enumerate(seeds):
                table[i, : len(c)] = c
            episodes = np.arange(1, length + 1)
            label = f"{variant} ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})"
            (line,) = ax.plot(episodes, np.nanmean(table, 0), linewidth=1.8, label=label)
            ax.fill_between(episodes, np.nanmin(table, 0), np.nanmax(table, 0), color=line.get_color(), alpha=0.2)
        ax.set_title(scenario)
        ax.set_xlabel("training episode")
        ax.set_ylabel("collection rate (100-episode moving average)")
        ax.set_ylim(0.0, 1.02)
        ax.grid(alpha=0.3)
        if curves:
            ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_folders(sweep: Sweep) -> list[RunFolder]:
    return [RunFolder(sweep.out / "runs" / run.run_id, run.run_id, run.variant, run.scenario.name, run.config)
            for run in sweep.runs]


def collect_results(sweep: Sweep, results: Path) -> list[Path]:
    """Write runs.csv, runs.md and learning_curves.png for every run of `sweep` into `results`."""
    return write_results(run_folders(sweep), results)


def write_results(runs: list[RunFolder], results: Path) -> list[Path]:
    """Write runs.csv, runs.md and learning_curves.png for `runs` into `results` (also what
    `python -m policies.report --runs` writes for plain run folders)."""
    results.mkdir(parents=True, exist_ok=True)
    rows = [_row(run, read_summary(run.run_dir)) for run in runs]
    with (results / "runs.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=RUNS_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    write_markdown(rows, results / "runs.md")
    write_learning_curves(runs, results / "learning_curves.png")
    return [results / "runs.csv", results / "runs.md", results / "learning_curves.png"]


def cli_main(args: argparse.Namespace) -> int:
    """`agrifleet sweep CONFIG.toml [--address ADDRESS] [--out OUT] [--results DIR]`."""
    sweep = load_sweep(args.config, args.out)
    # A terminated sweep shuts its embedded Ray down as Ctrl-C does; the runs resume next time.
    previous = signal.signal(signal.SIGTERM, signal.default_int_handler)
    try:
        outcome = run_sweep(sweep, args.address)
    finally:
        signal.signal(signal.SIGTERM, previous)
    written = collect_results(sweep, Path(args.results))
    print("results: " + ", ".join(str(p) for p in written))
    failed = [run_id for run_id, what in outcome.items() if what not in ("finished", "skipped")]
    if failed:
        print(f"{len(failed)} run(s) failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


__all__ = ["RunFolder", "RunSpec", "Sweep", "SweepConfigError", "cli_main", "collect_results", "load_sweep", "run_sweep",
           "variant_name", "write_results"]
