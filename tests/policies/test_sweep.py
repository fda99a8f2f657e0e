"""`agrifleet sweep`: a grid of training runs on the embedded Ray, killed and resumed."""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import pytest
import ray

from policies.sweep import SweepConfigError, cli_main, load_sweep, run_sweep
from tests.support.paths import REPO_ROOT

ROOT = REPO_ROOT
TINY = {
    "num_envs": 4, "warmup_steps": 40, "learning_starts": 64, "batch_size": 32, "actor_width": 16, "critic_width": 32,
    "eval_every_episodes": 4,
}
HANG_S = 400.0
"""Only a hang guard: two tiny runs take ~40 s on an idle 2-core machine and several times that
on a loaded one (Ray's worker shares the cores with whatever else runs)."""
# The sweep verb as a user runs it.
SWEEP = "from fleet.cli.main import main; import sys; sys.exit(main(['sweep', *sys.argv[1:]]))"


def write_config(folder: Path, benchmark_path: Path) -> Path:
    """Two masac runs on the benchmark cut to T_max = 40: 8 episodes, then 48 (which is still
    training when the first has finished). One task takes every core, so they run in turn."""
    scenario = folder / "short.toml"
    scenario.write_text(benchmark_path.read_text().replace("max_steps = 500", "max_steps = 40"))
    train = "\n".join(f"{key} = {value}" for key, value in TINY.items())
    config = folder / "tiny.toml"
    config.write_text(f"""
[sweep]
out = "sweep-out"
device = "cpu"
cpus_per_task = {os.cpu_count()}

[grid]
algorithm = ["masac"]
scenario = ["short.toml"]
preset = ["cpu"]
episodes = [8, 48]

[train]
{train}
""")
    return config


def sweep(config: Path, cwd: Path) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-c", SWEEP, str(config), "--results", "results"], cwd=cwd, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"})


def lines_until(process: subprocess.Popen[str], wanted: str) -> list[str]:
    """The process's output lines up to the first that holds `wanted` (the sweep has
    then reported that run finished, not merely written its files)."""
    assert process.stdout is not None
    seen: list[str] = []
    for line in process.stdout:
        seen.append(line)
        if wanted in line:
            return seen
    raise AssertionError(f"the sweep ended without {wanted!r}:\n{''.join(seen)}")


def finished(summary: Path) -> bool:
    try:
        return bool(json.loads(summary.read_text())["finished"])
    except (FileNotFoundError, json.JSONDecodeError):
        return False


@pytest.mark.timeout(3 * HANG_S)
def test_sweep_killed_after_its_first_run_resumes_the_rest_and_collects_results(tmp_path: Path, benchmark_path: Path) -> None:
    config = write_config(tmp_path, benchmark_path)
    runs = tmp_path / "sweep-out" / "runs"
    first, second = runs / "masac-benchmark-10mb-cpu-episodes8-s0", runs / "masac-benchmark-10mb-cpu-episodes48-s0"

    killed = sweep(config, tmp_path)
    before = "".join(lines_until(killed, "finished masac-benchmark-10mb-cpu-episodes8-s0: 8 episodes"))
    killed.send_signal(signal.SIGTERM)
    killed.communicate(timeout=HANG_S)
    assert "started  masac-benchmark-10mb-cpu-episodes8-s0" in before
    assert finished(first / "summary.json")
    assert not finished(second / "summary.json")

    resumed = sweep(config, tmp_path)
    output, _ = resumed.communicate(timeout=HANG_S)
    assert resumed.returncode == 0, output
    assert "skipped  masac-benchmark-10mb-cpu-episodes8-s0: 8 episodes" in output
    assert "masac-benchmark-10mb-cpu-episodes48-s0" in output
    assert "finished masac-benchmark-10mb-cpu-episodes48-s0: 48 episodes" in output
    with (second / "metrics.csv").open() as f:
        assert [int(r["episode"]) for r in csv.DictReader(f)] == list(range(1, 49))

    results = tmp_path / "results"
    with (results / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [(r["variant"], r["finished"], r["episodes"]) for r in rows] == [
        ("masac cpu episodes=8", "True", "8"), ("masac cpu episodes=48", "True", "48")]
    table = (results / "runs.md").read_text()
    assert "| masac cpu episodes=8 | benchmark-10mb | 1/1 |" in table
    assert (results / "learning_curves.png").stat().st_size > 1000


def test_a_sweep_with_every_run_finished_skips_them_without_starting_ray(
    tmp_path: Path, benchmark_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    config = write_config(tmp_path, benchmark_path)
    for episodes in (8, 48):
        run = tmp_path / "sweep-out" / "runs" / f"masac-benchmark-10mb-cpu-episodes{episodes}-s0"
        run.mkdir(parents=True)
        planned = next(r for r in load_sweep(config, tmp_path / "sweep-out").runs if r.config.episodes == episodes)
        run.joinpath("summary.json").write_text(json.dumps({
            "finished": True, "scenario": "benchmark-10mb", "episodes": episodes, "env_steps": 40 * episodes, "wall_s": 1.0,
            "first_solved": None, "best": {"collection_rate": 0.5, "completion_steps": ""}, "config": asdict(planned.config)}))
    monkeypatch.chdir(tmp_path)
    args = argparse.Namespace(config=str(config), address=None, out=None, results="results")
    assert cli_main(args) == 0
    output = capsys.readouterr().out
    assert output.count("skipped") == 2 and "best collection 50.0 %" in output
    assert "sweep " not in output and not ray.is_initialized()
    assert (tmp_path / "results" / "runs.md").exists()


@pytest.mark.parametrize(("text", "message"), [
    ("[grid]\nscenario = ['short.toml']\n", "grid.algorithm: missing"),
    ("[grid]\nalgorithm = ['sac']\nscenario = ['short.toml']\n", "grid.algorithm: unknown algorithm 'sac'"),
    ("[grid]\nalgorithm = ['matrs']\nscenario = ['nowhere.toml']\n", "grid.scenario: .*nowhere.toml: no such scenario file"),
    ("[grid]\nalgorithm = ['matrs']\nscenario = ['short.toml']\nbatch = [1]\n", "grid.batch: not a TrainConfig field"),
    ("[grid]\nalgorithm = ['matrs']\nscenario = ['short.toml']\nbatch_size = 64\n", "grid.batch_size: expected a non-empty list"),
    ("[grid]\nalgorithm = ['matrs']\nscenario = ['short.toml']\nseed = [0, 0]\n", "grid.seed: lists a value twice"),
    ("[grid]\nalgorithm = ['matrs']\nscenario = ['short.toml']\n[train]\ngamma = 'high'\n", "train.gamma: expected a number"),
    ("[grid]\nalgorithm = ['matrs']\nscenario = ['short.toml']\n[train]\nseed = 3\n", r"train.seed: not a TrainConfig field that \[train\] may set"),
    ("[sweep]\ndevice = 'tpu'\n[grid]\nalgorithm = ['matrs']\nscenario = ['short.toml']\n", "sweep.device: expected one of auto, cpu, cuda"),
    ("[sweep]\nworkers = 2\n", "sweep.workers: unknown key"),
    ("[runs]\n", "runs: unknown key"),
])
def test_bad_sweep_configs_name_the_key(tmp_path: Path, benchmark_path: Path, text: str, message: str) -> None:
    (tmp_path / "short.toml").write_text(benchmark_path.read_text())
    config = tmp_path / "bad.toml"
    config.write_text(text)
    with pytest.raises(SweepConfigError, match=message) as caught:
        load_sweep(config)
    assert str(caught.value).startswith(str(config))


def test_a_run_folder_made_with_another_config_is_refused(tmp_path: Path, benchmark_path: Path) -> None:
    config = write_config(tmp_path, benchmark_path)
    planned = load_sweep(config).runs[0]
    run = tmp_path / "sweep-out" / "runs" / planned.run_id
    run.mkdir(parents=True)
    run.joinpath("summary.json").write_text(json.dumps({
        "finished": True, "scenario": "benchmark-10mb", "config": {**asdict(planned.config), "batch_size": 64}}))
    with pytest.raises(SweepConfigError, match="batch_size: 64 there, 32 here"):
        run_sweep(load_sweep(config, tmp_path / "sweep-out"))


def test_the_shipped_ablation_is_three_algorithms_with_and_without_demonstrations() -> None:
    halves = {name: load_sweep(ROOT / "sweeps" / f"ablation-{name}.toml") for name in ("10mb", "30mb")}
    for name, sweep in halves.items():
        runs = sweep.runs
        assert len(runs) == 3 * 2 * 3
        assert {r.variant for r in runs} == {f"{a} cpu demo_episodes={d}" for a in ("matrs", "masac", "fatcritic") for d in (0, 16)}
        assert {r.scenario.name for r in runs} == {f"benchmark-{name}"}
        assert {r.config.seed for r in runs} == {0, 1, 2} and {r.config.threads for r in runs} == {1}
    # Same grid but the load: the halves compare.
    assert [r.config for r in halves["10mb"].runs] == [r.config for r in halves["30mb"].runs]
    # The heavier half keeps its run folders under results/, where their summaries are committed.
    assert halves["30mb"].out == Path("results/ablation-30mb")
