"""policies.report: README tables from results files, and `--check` against the committed README."""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import pytest

from policies.config import make_config
from policies.evaluate import evaluate
from policies.planner.policy import PlannerPolicy, run_planner
from policies.report import (
    JITTERED_STARTS,
    PLANNER_FIELDS,
    SHIPPED_FIELDS,
    blocks,
    main,
    plain_run,
    read_csv,
    read_runs,
    replace_blocks,
    write_csv,
)
from policies.sweep import RUNS_FIELDS, write_results
from sim.scenario import load_scenario
from tests.support.paths import REPO_ROOT


def run_row(variant: str, scenario: str, seed: int, best_steps: int | str, rate: float, finished: bool = True) -> dict[str, Any]:
    algorithm, preset = variant.split()[:2]
    return {"run_id": f"{variant.replace(' ', '-')}-{scenario}-s{seed}", "variant": variant, "algorithm": algorithm,
            "scenario": scenario, "preset": preset, "seed": seed, "finished": finished, "episodes": 600,
            "env_steps": 100_000, "wall_s": 500.0, "solved_episode": 368 if best_steps else "", "solved_wall_s": 300.0 if best_steps else "",
            "solved_steps": best_steps, "best_collection_rate": rate, "best_steps": best_steps, "device": "cpu"}


def table_lines(text: str) -> dict[str, str]:
    """A Markdown table's rows by their first cell."""
    return {line.split(" | ")[0].removeprefix("| "): line for line in text.splitlines() if line.startswith("| ")}


@pytest.fixture
def synthetic(tmp_path: Path) -> Path:
    results = tmp_path / "results"
    write_csv(results / "ablation-10mb" / "runs.csv", RUNS_FIELDS, [
        run_row("masac cpu", "benchmark-10mb", 0, 222, 1.0),
        run_row("masac cpu", "benchmark-10mb", 1, 307, 1.0),
        run_row("masac cpu", "benchmark-10mb", 2, 321, 1.0),
        run_row("fatcritic cpu", "benchmark-10mb", 0, 249, 1.0),
        run_row("fatcritic cpu", "benchmark-10mb", 1, "", 0.909),
        run_row("fatcritic cpu", "benchmark-10mb", 2, 241, 1.0),
    ])
    write_csv(results / "checkpoints" / "runs.csv", RUNS_FIELDS, [
        run_row("matrs cpu-demos", "benchmark-30mb", 0, "", 0.945),
        run_row("matrs cpu-demos", "benchmark-40mb", 0, 301, 1.0, finished=False),
    ])
    write_csv(results / "planner.csv", PLANNER_FIELDS, [
        {"scenario": "benchmark-10mb", "planner_steps": 196, "lower_bound_steps": 172, "collection_rate": 1.0, "energy_kj": 7.554,
         "jittered_completed": 8, "tuned_steps": 183, "tuned_jittered_completed": 7},
        {"scenario": "medium", "planner_steps": "", "lower_bound_steps": 297, "collection_rate": 0.98, "energy_kj": 12.5},
    ])
    write_csv(results / "shipped.csv", SHIPPED_FIELDS, [
        {"scenario": "benchmark-10mb", "checkpoint": "matrs-benchmark-10mb", "sha256": "c527c078cda1e3db", "outcome": "flown",
         "eval_dynamics": "ideal", "completion_steps": 200, "collection_rate": 1.0, "energy_kj": 7.5, "safety_events": 0,
         "jittered_completed": 7, "jittered_starts": 8, "algorithm": "matrs", "preset": "cpu-demos", "seed": 0, "trained_dynamics": "ideal", "first_100_episode": 16,
         "first_100_wall_s": 18.64, "first_100_steps": 202, "best_episode": 369, "best_wall_s": 383.93,
         "episodes_trained": 600, "wall_s_total": 555.8},
        {"scenario": "medium", "outcome": "no shipped MATRS checkpoint for scenario 'medium'", "eval_dynamics": "ideal"},
    ])
    return results


def test_table4_cells_give_best_mean_sd_dash_and_not_trained(synthetic: Path) -> None:
    table = blocks(synthetic)["table4"]
    rows = table_lines(table)
    assert rows[""] == "|  | 10 MB | 20 MB | 30 MB | 40 MB | 50 MB | medium | large | from |"
    # Best of three seeds, then mean ± sd: 283.3 ± 53.6 over (222, 307, 321).
    assert rows["ours: masac cpu"] == ("| ours: masac cpu | 222 (283 ± 54, 3/3 seeds) | n/t | n/t | n/t | n/t | n/t | n/t "
                                       "| `results/ablation-10mb` |")
    assert rows["ours: fatcritic cpu"].startswith("| ours: fatcritic cpu | 241 (245 ± 6, 2/3 seeds) | n/t |")
    assert rows["ours: matrs cpu-demos"] == ("| ours: matrs cpu-demos | n/t | n/t | – (94.5 % best) | 301 * | n/t | n/t | n/t "
                                             "| `results/checkpoints` |")
    assert rows["ours: shipped checkpoints (`--policy default`)"].startswith("| ours: shipped checkpoints (`--policy default`) | 200 | n/t |")
    assert rows["ours: classical planner"].startswith("| ours: classical planner | 196 | n/t | n/t | n/t | n/t | – | n/t |")
    assert rows["ours: classical planner, tuned (`plan --tune`)"].startswith(
        "| ours: classical planner, tuned (`plan --tune`) | 183 | n/t | n/t | n/t | n/t | – | n/t |")
    assert rows["ours: lower bound"].startswith("| ours: lower bound | 172 | n/t | n/t | n/t | n/t | 297 | n/t |")
    assert rows["paper: MATD3"] == "| paper: MATD3 | – | 349 | 387 | – | 464 |  |  | paper, Table 4 |"
    assert rows["paper: MATRS"] == "| paper: MATRS | 309 | 317 | 322 | 337 | 343 | 709 | 746 | paper, Table 4 and 6 |"
    assert "*: a run still under way" in table


def test_ablation_is_the_sweeps_runs_md_and_says_how_to_make_it_when_absent(synthetic: Path, tmp_path: Path) -> None:
    text = blocks(synthetic)["ablation"]
    rows = table_lines(text)
    assert rows["masac cpu"] == "| masac cpu | benchmark-10mb | 3/3 | 3/3 | 368 ± 0 | 300 ± 0 | 283 ± 54 |"
    assert rows["fatcritic cpu"] == "| fatcritic cpu | benchmark-10mb | 3/3 | 2/3 | 368 ± 0 | 300 ± 0 | 245 ± 6 |"
    # The heavier load's half is not in the synthetic results: the block says how to make it.
    assert ("n/t: no `results/ablation-30mb/runs.csv` yet; `agrifleet sweep sweeps/ablation-30mb.toml "
            "--results results/ablation-30mb` makes it.") in text
    empty = tmp_path / "empty" / "results"
    empty.mkdir(parents=True)
    assert blocks(empty)["ablation"].startswith("n/t: no `results/ablation-10mb/runs.csv` yet; "
                                                "`agrifleet sweep sweeps/ablation-10mb.toml --results results/ablation-10mb`")


def test_ablation_joins_both_halves_into_one_table(synthetic: Path) -> None:
    heavier = [row | {"scenario": "benchmark-30mb", "run_id": row["run_id"].replace("10mb", "30mb")}
               for row in read_runs(synthetic / "ablation-10mb" / "runs.csv") or []]
    write_csv(synthetic / "ablation-30mb" / "runs.csv", RUNS_FIELDS, heavier)
    text = blocks(synthetic)["ablation"]
    assert "n/t" not in text
    scenarios = [line.split(" | ")[1] for line in text.splitlines() if line.startswith("| masac cpu ")]
    assert scenarios == ["benchmark-10mb", "benchmark-30mb"]


def test_shipped_table_sets_the_policy_beside_the_planner_and_says_where_default_refuses(synthetic: Path) -> None:
    rows = table_lines(blocks(synthetic)["shipped"])
    assert rows["benchmark-10mb"] == ("| benchmark-10mb | `matrs-benchmark-10mb` | MATRS cpu-demos, seed 0, ideal dynamics | 200 "
                                      "| 100.0 % | 7.50 kJ | 196 (7.55 kJ) | 183 | 172 | missed (4 more steps) "
                                      "| missed (17 more steps) | 7 of 8 (8, 7) |")
    assert rows["medium"] == ("| medium | refused, nothing flown: no shipped MATRS checkpoint for scenario 'medium' "
                              "| n/t | n/t | n/t | n/t | – | – | 297 | n/t | n/t | n/t |")
    assert rows["`matrs-benchmark-10mb`"] == "| `matrs-benchmark-10mb` | 16, 19 s, 202 steps | 369, 384 s | 600 | 556 s | `c527c078cda1` |"


def test_plain_run_folders_are_collected_as_the_sweep_collects_its_runs(tmp_path: Path) -> None:
    def summary(config: Any, best_steps: int | None, finished: bool) -> dict[str, Any]:
        best = {"episode": 400, "wall_s": 900.0, "collection_rate": 1.0 if best_steps else 0.9, "completion_steps": best_steps}
        return {"finished": finished, "scenario": "benchmark-30mb", "algorithm": config.algorithm, "preset": config.preset,
                "seed": config.seed, "device": "cpu", "episodes": 400, "env_steps": 90_000, "wall_s": 901.0,
                "first_solved": None, "best": best, "last_eval": best, "config": asdict(config)}

    preset = make_config("cpu-demos", algorithm="matrs", seed=0)
    folders = {"matrs-benchmark-30mb-cpu-demos-s0": summary(replace(preset, threads=1), 275, True),
               # Trained for fewer episodes: the same recipe, so not a variant of its own for that.
               "custom": summary(replace(preset, seed=1, episodes=400, stop_after_solved_episodes=100), None, False)}
    for name, content in folders.items():
        (tmp_path / "runs" / name).mkdir(parents=True)
        (tmp_path / "runs" / name / "summary.json").write_text(json.dumps(content))
    (tmp_path / "runs" / "not-started").mkdir()
    runs = [run for path in sorted((tmp_path / "runs").iterdir()) if (run := plain_run(path)) is not None]
    assert [(run.run_id, run.variant) for run in runs] == [
        ("custom", "matrs cpu-demos stop_after_solved_episodes=100"),
        ("matrs-benchmark-30mb-cpu-demos-s0", "matrs cpu-demos"),  # threads do not make another variant
    ]
    write_results(runs, tmp_path / "results" / "checkpoints")
    rows = read_runs(tmp_path / "results" / "checkpoints" / "runs.csv")
    assert rows is not None
    assert [(r["variant"], r["finished"], r["best_steps"]) for r in rows] == [
        ("matrs cpu-demos stop_after_solved_episodes=100", False, ""), ("matrs cpu-demos", True, "275")]
    table = table_lines(blocks(tmp_path / "results")["table4"])
    assert table["ours: matrs cpu-demos"].startswith("| ours: matrs cpu-demos | n/t | n/t | 275 | n/t |")
    assert table["ours: matrs cpu-demos stop_after_solved_episodes=100"].startswith(
        "| ours: matrs cpu-demos stop_after_solved_episodes=100 | n/t | n/t | – (90.0 % best) * | n/t |")


def check(readme: Path, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    status = main(["--check", "--readme", str(readme), "--root", str(REPO_ROOT / "results"),
                   "--scenarios", str(REPO_ROOT / "scenarios")])
    return status, capsys.readouterr().err


def test_check_passes_on_the_committed_readme(capsys: pytest.CaptureFixture[str]) -> None:
    assert check(REPO_ROOT / "README.md", capsys) == (0, "")


def test_check_fails_naming_the_block_whose_number_was_changed(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    readme = tmp_path / "README.md"
    shutil.copy(REPO_ROOT / "README.md", readme)
    text = readme.read_text()
    start, end = text.index("<!-- generated:table4 -->"), text.index("<!-- /generated:table4 -->")
    block = text[start:end]
    edited = block.replace("| paper: MATRS | 309 |", "| paper: MATRS | 308 |")
    assert edited != block
    readme.write_text(text[:start] + edited + text[end:])
    status, err = check(readme, capsys)
    assert status == 1
    assert "block 'table4' differs" in err
    assert "'shipped'" not in err and "'ablation'" not in err
    assert readme.read_text() == text[:start] + edited + text[end:]  # --check writes nothing


def test_a_readme_without_a_blocks_markers_is_refused_naming_the_block() -> None:
    with pytest.raises(ValueError, match="generated:shipped"):
        replace_blocks("<!-- generated:table4 -->\n<!-- /generated:table4 -->\n", {"table4": "x\n", "shipped": "y\n"})


def test_committed_planner_rows_are_what_the_planner_measures() -> None:
    rows = read_csv(REPO_ROOT / "results" / "planner.csv")
    assert rows is not None
    row = {r["scenario"]: r for r in rows}["benchmark-10mb"]
    result = run_planner(load_scenario(REPO_ROOT / "scenarios" / "benchmark-10mb.toml"), seed=0)
    assert int(row["planner_steps"]) == result.planner_steps
    assert int(row["lower_bound_steps"]) == result.lower_bound_steps
    assert float(row["collection_rate"]) == pytest.approx(result.collection_rate, abs=1e-6)
    assert float(row["energy_kj"]) == pytest.approx(sum(result.energy_j) / 1e3, abs=1e-3)
    starts, jitter_m = JITTERED_STARTS
    scenario = load_scenario(REPO_ROOT / "scenarios" / "benchmark-10mb.toml")
    jittered = evaluate(scenario, PlannerPolicy(scenario), episodes=starts, seed=0, start_jitter_m=jitter_m)
    assert int(row["jittered_completed"]) == jittered.completed
    # Tuning (a minute a scenario, `planner_row`) is not redone here; it only ever gains on the plan.
    for each in rows:
        assert int(each["lower_bound_steps"]) <= int(each["tuned_steps"]) <= int(each["planner_steps"])
        assert 0 <= int(each["tuned_jittered_completed"]) <= starts


def test_a_sweep_run_not_started_yet_is_no_run_in_table4(tmp_path: Path) -> None:
    """A killed sweep's runs.csv lists the runs it never started (not finished, no episodes):
    those cells are n/t, and they are not runs under way (no '*')."""
    results = tmp_path / "results"
    started = run_row("masac cpu", "benchmark-30mb", 0, 372, 1.0)
    waiting = {key: "" for key in RUNS_FIELDS} | {k: started[k] for k in ("variant", "algorithm", "scenario", "preset")}
    write_csv(results / "ablation-30mb" / "runs.csv", RUNS_FIELDS, [
        started,
        waiting | {"run_id": "masac-cpu-benchmark-30mb-s1", "seed": 1, "finished": False},
        {key: "" for key in RUNS_FIELDS} | {"run_id": "fatcritic-cpu-benchmark-30mb-s0", "variant": "fatcritic cpu",
                                            "algorithm": "fatcritic", "scenario": "benchmark-30mb", "preset": "cpu",
                                            "seed": 0, "finished": False},
    ])
    table = blocks(results)["table4"]
    rows = table_lines(table)
    assert rows["ours: masac cpu"].startswith("| ours: masac cpu | n/t | n/t | 372 | n/t |")
    assert rows["ours: fatcritic cpu"].startswith("| ours: fatcritic cpu | n/t | n/t | n/t | n/t |")
    assert "*: a run still under way" not in table
