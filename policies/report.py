"""README tables made from committed result files: `python -m policies.report`.

README.md holds three generated blocks, each between `<!-- generated:NAME -->` and
`<!-- /generated:NAME -->`, which this module rewrites in place (the typed text around them
explains them and stays typed):

- `table4`: the paper's Table 4, minimum completion steps to 100 % collection per load, with
  one row per algorithm variant found in any `results/*/runs.csv` (what `agrifleet sweep` and
  `--runs` below write; the variant as the sweep names it, e.g. 'matrs cpu demo_episodes=16'),
  the shipped checkpoints (`results/shipped.csv`), the classical planner and the lower bound
  (`results/planner.csv`) and the paper's own numbers (`PAPER_TABLE4`, typed once). A cell of
  several seeds gives the best seed, then mean ± sd over the seeds that completed; '–' means
  not completed (the best collection beside it), 'n/t' no run, '*' a run still under way.
- `ablation`: the ablation's two halves, `agrifleet sweep sweeps/ablation-10mb.toml --results
  results/ablation-10mb` and the same for `ablation-30mb`, as one table (made again from their
  runs.csv, `policies.sweep.markdown_table`) and their learning curves.
- `shipped`: for every scenario in scenarios/, what `agrifleet eval SCENARIO --policy default
  --json` gives (or that it refuses) beside `agrifleet plan SCENARIO --json`, with the
  checkpoint it flew and how that was trained (from its JSON sidecar in policies/pretrained/).

The files, all under RESULTS (default `results/`):

- `planner.csv` (`--refresh-planner`): scenario, planner_steps, lower_bound_steps,
  collection_rate, energy_kj, jittered_completed — `agrifleet plan`'s measured episode (seed
  0) and how many of the jittered starts below the planner completes; planner_steps is
  empty where it did not complete; energy_kj is the team's Σ_k E_k (Eq. 4), kJ;
  tuned_steps and tuned_jittered_completed the same two for `agrifleet plan --tune`.
- `shipped.csv` (`--refresh-shipped`): one row per scenario: the checkpoint `--policy default`
  resolves to and its sha256, or the error it refuses with (`outcome`); the evaluation
  (`policies.evaluate.evaluate`, one deterministic episode, seed 0: completion_steps, empty
  when not completed, collection_rate, energy_kj as above, safety_events); jittered_completed
  of jittered_starts: how many starts jittered as the cpu presets' evaluations jitter them
  (`JITTERED_STARTS`, seed 0; `agrifleet eval … --episodes 8 --jitter 5`) it completes; the sidecar's record
  (algorithm, preset, seed, trained_dynamics, first 100 %, best, episodes, wall time).
- `NAME/runs.csv`, `runs.md`, `learning_curves.png`: `agrifleet sweep --results`, or
  `--runs RUN_DIR... --results DIR` for plain `agrifleet train` folders (those with a
  summary.json; a run's variant is its algorithm and preset with the config fields where it
  differs from that preset), through the sweep's own `policies.sweep.write_results`.

`--check` rewrites nothing: it exits 1 naming each block that differs from what the files
give, and shipped.csv when a checkpoint in policies/pretrained/ is not the one it records.
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from collections.abc import Iterable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

from policies.checkpoint import read_checkpoint, recorded_dynamics
from policies.config import CPU_PRESET, config_from_dict, make_config
from policies.sweep import RunFolder, _spread, markdown_table, read_summary, variant_name, write_results
from sim.scenario import Scenario, load_scenario

if TYPE_CHECKING:
    from policies.base import Policy
    from policies.evaluate import EvalResult

BLOCKS = ("table4", "ablation", "shipped")
ABLATION = ("ablation-10mb", "ablation-30mb")
"""The results folders of the ablation's halves, sweeps/ablation-10mb.toml and
sweeps/ablation-30mb.toml (each the name its config's comment gives `--results`)."""

LOADS = {"benchmark-10mb": "10 MB", "benchmark-20mb": "20 MB", "benchmark-30mb": "30 MB",
         "benchmark-40mb": "40 MB", "benchmark-50mb": "50 MB", "medium": "medium", "large": "large"}
"""Table 4's columns: the paper's five loads, then our two larger layouts (the paper's Table 5
scales); a scenario of a runs.csv that is not here gets a column of its own after them."""

PAPER_TABLE4: dict[str, dict[str, int | None]] = {
    # Ge et al., Sensors 2025, 25, 7463: Table 4 (minimum steps to 100 % collection; None: "–",
    # the algorithm did not complete), and for MATRS on medium and large, Table 6 (minimum steps).
    "MADDPG": {"benchmark-10mb": 317, "benchmark-20mb": 373, "benchmark-30mb": 333, "benchmark-40mb": 340, "benchmark-50mb": 356},
    "MATD3": {"benchmark-10mb": None, "benchmark-20mb": 349, "benchmark-30mb": 387, "benchmark-40mb": None, "benchmark-50mb": 464},
    "MASAC": {"benchmark-10mb": 428, "benchmark-20mb": 404, "benchmark-30mb": 400, "benchmark-40mb": 376, "benchmark-50mb": 490},
    "MATRS": {"benchmark-10mb": 309, "benchmark-20mb": 317, "benchmark-30mb": 322, "benchmark-40mb": 337, "benchmark-50mb": 343,
              "medium": 709, "large": 746},
}

PLANNER_FIELDS = ["scenario", "planner_steps", "lower_bound_steps", "collection_rate", "energy_kj", "jittered_completed",
                  "tuned_steps", "tuned_jittered_completed"]
SHIPPED_FIELDS = ["scenario", "checkpoint", "sha256", "outcome", "eval_dynamics", "completion_steps", "collection_rate",
                  "energy_kj", "safety_events", "jittered_completed", "jittered_starts", "algorithm", "preset", "seed",
                  "trained_dynamics", "first_100_episode", "first_100_wall_s", "first_100_steps", "best_episode",
                  "best_wall_s", "episodes_trained", "wall_s_total"]
JITTERED_STARTS = (CPU_PRESET["eval_jitter_starts"], CPU_PRESET["start_jitter_m"])
"""How many starts, jittered by how many metres, a shipped checkpoint is also flown from: the
ones every evaluation of the cpu presets' training flies."""
NOT_VARIANT = ("seed", "episodes", "threads", "log_every_updates")
"""Config fields that do not make a plain run another variant (the seed is a run of it; a run
stopped early, or finished early with `--resume … --episodes N`, is the recipe trained less,
its episodes in runs.csv; the other two change speed and logging, not what is learned)."""
FLOWN = "flown"
DASH = "–"
NOT_TRAINED = "n/t"


# ---- the files --------------------------------------------------------------------------------

def read_csv(path: Path) -> list[dict[str, str]] | None:
    """The rows of a CSV file; None when there is none."""
    try:
        with path.open(newline="") as f:
            return list(csv.DictReader(f))
    except FileNotFoundError:
        return None


def write_csv(path: Path, fieldnames: list[str], rows: Iterable[dict[str, Any]]) -> Path:
    rows = list(rows)  # all of them first: a failure half-way leaves the old file
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fieldnames)
        writer.writeheader()
        writer.writerows(rows)
    return path


def read_runs(path: Path) -> list[dict[str, Any]] | None:
    """A runs.csv as `policies.sweep.markdown_table` takes its rows (`finished` a bool again)."""
    rows = read_csv(path)
    if rows is None:
        return None
    return [row | {"finished": row["finished"] == "True"} for row in rows]


def scenario_files(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.toml"))


def _team_energy_kj(per_uav_kj: Sequence[float]) -> float:
    """Σ_k E_k (Eq. 4) in kJ, rounded to the joule the CSV keeps."""
    return round(sum(per_uav_kj), 3)


def planner_row(scenario: Scenario) -> dict[str, Any]:
    """What `agrifleet plan SCENARIO --json` measures (`run_planner`, seed 0), and `--tune --json`
    beside it, as a planner.csv row."""
    from policies.planner.policy import PlannerPolicy, run_planner
    from policies.planner.tune import make_tuned_plan

    result = run_planner(scenario, seed=0)
    tuned = PlannerPolicy(scenario, make_tuned_plan(scenario))
    tuned_result = run_planner(scenario, seed=0, policy=tuned)
    return {
        "scenario": result.scenario_name,
        "planner_steps": "" if result.planner_steps is None else result.planner_steps,
        "lower_bound_steps": result.lower_bound_steps,
        "collection_rate": round(result.collection_rate, 6),
        "energy_kj": _team_energy_kj([e / 1e3 for e in result.energy_j]),
        "jittered_completed": _jittered(scenario, PlannerPolicy(scenario)).completed,
        "tuned_steps": "" if tuned_result.planner_steps is None else tuned_result.planner_steps,
        "tuned_jittered_completed": _jittered(scenario, tuned).completed,
    }


def _jittered(scenario: Scenario, policy: Policy) -> EvalResult:
    """`policy` flown from the `JITTERED_STARTS` (seed 0), as `agrifleet eval … --episodes 8 --jitter 5` flies it."""
    from policies.evaluate import evaluate

    starts, jitter_m = JITTERED_STARTS
    return evaluate(scenario, policy, episodes=starts, seed=0, start_jitter_m=jitter_m)


def _sidecar_fields(checkpoint: Path) -> dict[str, Any]:
    """How a shipped checkpoint was made, from the JSON sidecar `policies.checkpoint.ship_run` wrote."""
    import json

    sidecar = json.loads(checkpoint.with_suffix(".json").read_text())
    first = sidecar.get("first_100_percent") or {}
    return {
        "algorithm": sidecar["algorithm"], "preset": sidecar["preset"], "seed": sidecar["seed"],
        "trained_dynamics": sidecar.get("dynamics", "ideal"),
        "first_100_episode": first.get("episode", ""), "first_100_wall_s": first.get("wall_s", ""),
        "first_100_steps": first.get("completion_steps") or "",
        "best_episode": sidecar.get("best_at_episode", ""), "best_wall_s": sidecar.get("best_at_wall_s", ""),
        "episodes_trained": sidecar["episodes_trained"], "wall_s_total": sidecar["wall_s_total"],
    }


def default_checkpoint(scenario: Scenario) -> tuple[Any, str]:
    """`--policy default` for `scenario`, as `agrifleet eval` resolves it: the policy (None
    where it refuses) and 'flown' or the error it refuses with."""
    from policies.checkpoint import CheckpointError, load_policy

    try:
        return load_policy("default", scenario), FLOWN
    except CheckpointError as exc:
        return None, str(exc)


def shipped_row(scenario: Scenario) -> dict[str, Any]:
    """What `agrifleet eval SCENARIO --policy default --json` gives (seed 0, one episode), as a shipped.csv row."""
    from policies.evaluate import evaluate

    policy, outcome = default_checkpoint(scenario)
    row: dict[str, Any] = {"scenario": scenario.name, "outcome": outcome, "eval_dynamics": scenario.dynamics.model}
    if policy is None:
        return row
    result = evaluate(scenario, policy, episodes=1, seed=0)
    jittered = _jittered(scenario, policy)
    return row | {
        "checkpoint": policy.source_path.stem, "sha256": policy.sha256,
        "completion_steps": "" if result.completion_steps is None else result.completion_steps,
        "collection_rate": round(result.collection_rate, 6), "energy_kj": _team_energy_kj(result.energy_kj),
        "safety_events": result.safety_events, "jittered_completed": jittered.completed, "jittered_starts": len(jittered.episodes),
    } | _sidecar_fields(policy.source_path)


def stale_shipped(rows: list[dict[str, str]], scenarios: list[Scenario]) -> list[str]:
    """Scenarios whose `--policy default` today is not what shipped.csv records (another
    checkpoint file, a new one, or one gone)."""
    recorded = {row["scenario"]: row for row in rows}
    stale = []
    for scenario in scenarios:
        policy, outcome = default_checkpoint(scenario)
        row = recorded.get(scenario.name)
        now = (outcome, None if policy is None else policy.sha256)
        if row is None or now != (row["outcome"], row["sha256"] or None):
            stale.append(scenario.name)
    return stale


def plain_run(run_dir: Path) -> RunFolder | None:
    """An `agrifleet train` folder as a results row source; None before its first summary.json."""
    summary = read_summary(run_dir)
    if summary is None:
        return None
    config = config_from_dict(summary["config"])
    try:
        preset = asdict(make_config(config.preset, algorithm=config.algorithm))
    except ValueError:
        preset = asdict(config)  # a preset this version does not know: name it as recorded
    axes = {k: v for k, v in asdict(config).items() if k not in NOT_VARIANT and v != preset[k]}
    if config.init_checkpoint:
        # A fine-tuned run: named by what it started from; no cloning is what --init implies.
        for implied in ("init_checkpoint", "bc_pretrain_updates"):
            axes.pop(implied, None)
        axes["init"] = Path(config.init_checkpoint).stem
    # The response it trained (and was evaluated) on is part of the variant: runs on px4 and
    # ardupilot are not seeds of one another, nor comparable with the paper's ideal model.
    best = run_dir / "best.pt"
    dynamics = recorded_dynamics(read_checkpoint(best)).model if best.exists() else "ideal"
    if dynamics != "ideal":
        axes = {"dynamics": dynamics, **axes}
    return RunFolder(run_dir, run_dir.name, variant_name(config.algorithm, config.preset, axes), summary["scenario"], config)


# ---- the tables -------------------------------------------------------------------------------

def _steps(value: str | int | None) -> str:
    return DASH if value in (None, "") else str(int(value))


def _percent(rate: str | float) -> str:
    return f"{100.0 * float(rate):.1f} %"


def _started(row: dict[str, Any]) -> bool:
    """Whether a sweep's run has begun (a run not started yet has no episodes in runs.csv)."""
    return row.get("episodes") not in (None, "")


def _cell(group: list[dict[str, Any]]) -> str:
    """One variant on one load: best over seeds; mean ± sd over the seeds that completed.
    A run of a sweep that has not started yet (no episodes) is no run."""
    group = [r for r in group if _started(r)]
    if not group:
        return NOT_TRAINED
    done = [float(r["best_steps"]) for r in group if r.get("best_steps") not in (None, "")]
    rates = [float(r["best_collection_rate"]) for r in group if r.get("best_collection_rate") not in (None, "")]
    if not done:
        text = DASH + (f" ({_percent(max(rates))} best)" if rates else "")
    elif len(group) == 1:
        text = f"{min(done):.0f}"
    elif len(done) == 1:
        text = f"{min(done):.0f} (1/{len(group)} seeds)"
    else:
        text = f"{min(done):.0f} ({_spread(done)}, {len(done)}/{len(group)} seeds)"
    return text + (" *" if not all(r["finished"] for r in group) else "")


def _columns(scenarios: Iterable[str]) -> list[str]:
    return list(LOADS) + [s for s in dict.fromkeys(scenarios) if s not in LOADS]


def _line(cells: Iterable[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def table4(runs: dict[str, list[dict[str, Any]]], shipped: list[dict[str, str]] | None,
           planner: list[dict[str, str]] | None) -> str:
    """Table 4 as Markdown; `runs` maps each results folder's label to its runs.csv rows."""
    unique: dict[str, tuple[str, dict[str, Any]]] = {}
    for label, rows in runs.items():
        for row in rows:
            unique.setdefault(row["run_id"], (label, row))  # one run collected into two folders counts once
    columns = _columns(row["scenario"] for _, row in unique.values())
    lines = [_line(["", *(LOADS.get(c, c) for c in columns), "from"]), _line(["---"] * (len(columns) + 2))]
    for variant in sorted({row["variant"] for _, row in unique.values()}):
        mine = [(label, row) for label, row in unique.values() if row["variant"] == variant]
        cells = [_cell([row for _, row in mine if row["scenario"] == c]) for c in columns]
        sources = ", ".join(f"`{label}`" for label in dict.fromkeys(label for label, _ in mine))
        lines.append(_line([f"ours: {variant}", *cells, sources]))
    lines += _shipped_rows(shipped, columns) + _planner_rows(planner, columns)
    for algorithm, steps in PAPER_TABLE4.items():
        lines.append(_line([f"paper: {algorithm}", *(_steps(steps[c]) if c in steps else "" for c in columns),
                            "paper, Table 4" + (" and 6" if "medium" in steps else "")]))
    notes = [f"{DASH}: not completed (best collection in brackets); {NOT_TRAINED}: no run here; "
             "several seeds: the best, then mean ± sd over the seeds that completed; empty: not in the paper."]
    if any(not row["finished"] and _started(row) for _, row in unique.values()):
        notes.append("*: a run still under way when its folder was collected (its best so far).")
    return "\n".join(lines) + "\n\n" + " ".join(notes) + "\n"


def _shipped_rows(shipped: list[dict[str, str]] | None, columns: list[str]) -> list[str]:
    by_scenario = {row["scenario"]: row for row in shipped or []}

    def cell(scenario: str) -> str:
        row = by_scenario.get(scenario)
        if row is None or row["outcome"] != FLOWN:
            return NOT_TRAINED
        if row["completion_steps"]:
            return row["completion_steps"]
        return f"{DASH} ({_percent(row['collection_rate'])})"

    return [_line(["ours: shipped checkpoints (`--policy default`)", *(cell(c) for c in columns), "`results/shipped.csv`"])]


def _planner_rows(planner: list[dict[str, str]] | None, columns: list[str]) -> list[str]:
    by_scenario = {row["scenario"]: row for row in planner or []}

    def cell(scenario: str, key: str) -> str:
        row = by_scenario.get(scenario)
        return NOT_TRAINED if row is None or row.get(key) is None else _steps(row[key])

    return [_line(["ours: classical planner", *(cell(c, "planner_steps") for c in columns), "`results/planner.csv`"]),
            _line(["ours: classical planner, tuned (`plan --tune`)", *(cell(c, "tuned_steps") for c in columns),
                   "`results/planner.csv`"]),
            _line(["ours: lower bound", *(cell(c, "lower_bound_steps") for c in columns), "`results/planner.csv`"])]


def ablation(results: Path) -> str:
    """The ablation's halves as one runs.md table with their learning curves; for a half not
    run yet, how to make it."""
    rows: list[dict[str, Any]] = []
    missing, figures = [], []
    for half in ABLATION:
        where = f"{results.name}/{half}"
        found = read_runs(results / half / "runs.csv")
        if found is None:
            missing.append(f"{NOT_TRAINED}: no `{where}/runs.csv` yet; `agrifleet sweep sweeps/{half}.toml "
                           f"--results {where}` makes it.\n")
            continue
        rows += found
        if (results / half / "learning_curves.png").is_file():
            figures.append(f"![learning curves of the ablation, {half}]({where}/learning_curves.png)\n")
    text = markdown_table(rows) if rows else ""
    return "\n".join(part for part in [text, *missing, *figures] if part)


def _versus(row: dict[str, str], planner: dict[str, str] | None, key: str = "planner_steps") -> str:
    """'met' when the policy completes in no more steps than the planner (`key`: planner_steps
    or tuned_steps), else 'missed'."""
    if planner is None or not planner.get(key):
        return NOT_TRAINED
    if not row["completion_steps"]:
        return "missed (not completed)"
    diff = int(row["completion_steps"]) - int(planner[key])
    if diff < 0:
        return f"met ({-diff} fewer step{'s' if diff < -1 else ''})"
    return "met (ties)" if diff == 0 else f"missed ({diff} more step{'s' if diff > 1 else ''})"


def _of(row: dict[str, str], planner: dict[str, str] | None) -> str:
    """'5 of 8 (8, 7)': the jittered starts the checkpoint completes, the planner's and the tuned
    planner's beside them; n/t for a row recorded before the files had the columns."""
    completed, starts = row.get("jittered_completed", ""), row.get("jittered_starts", "")
    if completed == "" or starts == "":
        return NOT_TRAINED
    theirs = [v for v in ((planner or {}).get(k) or "" for k in ("jittered_completed", "tuned_jittered_completed")) if v]
    return f"{completed} of {starts}" + (f" ({', '.join(theirs)})" if theirs else "")


def _first_clause(error: str) -> str:
    """An error up to its first bracket or semicolon (shipped.csv keeps it whole)."""
    return re.split(r" \(|; ", error, maxsplit=1)[0]


def _trained_with(row: dict[str, str]) -> str:
    return f"{row['algorithm'].upper()} {row['preset']}, seed {row['seed']}, {row['trained_dynamics']} dynamics"


def shipped_table(shipped: list[dict[str, str]] | None, planner: list[dict[str, str]] | None) -> str:
    """`--policy default` on every scenario beside the planner, then how each checkpoint was trained."""
    if shipped is None:
        return f"{NOT_TRAINED}: no `results/shipped.csv` yet; `python -m policies.report --refresh-shipped` makes it.\n"
    plans = {row["scenario"]: row for row in planner or []}
    lines = [
        "| scenario | `--policy default` | trained with | completion steps | collection | energy Σ UAVs | planner "
        "| tuned planner | lower bound | vs planner | vs tuned planner "
        f"| completes from {JITTERED_STARTS[0]} starts ±{JITTERED_STARTS[1]:g} m (planner, tuned) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in shipped:
        plan = plans.get(row["scenario"])
        bound = [NOT_TRAINED] * 3
        if plan:
            tuned = NOT_TRAINED if plan.get("tuned_steps") is None else _steps(plan["tuned_steps"])  # older files lack it
            bound = [_steps(plan["planner_steps"]), tuned, plan["lower_bound_steps"]]
        if row["outcome"] != FLOWN:
            lines.append(_line([row["scenario"], f"refused, nothing flown: {_first_clause(row['outcome'])}", NOT_TRAINED, NOT_TRAINED,
                                NOT_TRAINED, NOT_TRAINED, *bound, NOT_TRAINED, NOT_TRAINED, NOT_TRAINED]))
            continue
        planner_energy = f" ({float(plan['energy_kj']):.2f} kJ)" if plan else ""
        lines.append(_line([
            row["scenario"], f"`{row['checkpoint']}`", _trained_with(row), _steps(row["completion_steps"]),
            _percent(row["collection_rate"]), f"{float(row['energy_kj']):.2f} kJ", bound[0] + planner_energy, *bound[1:],
            _versus(row, plan), _versus(row, plan, "tuned_steps"), _of(row, plan),
        ]))
    lines += ["", "| checkpoint | first 100 % (episode, wall time, steps) | best evaluation (episode, wall time) "
              "| episodes trained | wall time | sha256 |", "|---|---|---|---|---|---|"]
    for row in shipped:
        if row["outcome"] == FLOWN:
            first = (f"{row['first_100_episode']}, {float(row['first_100_wall_s']):.0f} s, {row['first_100_steps']} steps"
                     if row["first_100_episode"] else DASH)
            lines.append(_line([f"`{row['checkpoint']}`", first, f"{row['best_episode']}, {float(row['best_wall_s']):.0f} s",
                                row["episodes_trained"], f"{float(row['wall_s_total']):.0f} s", f"`{row['sha256'][:12]}`"]))
    return "\n".join(lines) + "\n"


def blocks(results: Path) -> dict[str, str]:
    """Every generated block's text, from the files under `results`."""
    planner = read_csv(results / "planner.csv")
    shipped = read_csv(results / "shipped.csv")
    runs = {f"{results.name}/{path.parent.name}": rows for path in sorted(results.glob("*/runs.csv"))
            if (rows := read_runs(path)) is not None}
    return {
        "table4": table4(runs, shipped, planner),
        "ablation": ablation(results),
        "shipped": shipped_table(shipped, planner),
    }


# ---- the README -------------------------------------------------------------------------------

def _pattern(name: str) -> re.Pattern[str]:
    return re.compile(rf"(<!-- generated:{name} -->\n)(.*?)(<!-- /generated:{name} -->)", re.DOTALL)


def _body(text: str) -> str:
    return f"<!-- made by `python -m policies.report` from results/: edit those files, not this block -->\n{text}"


def replace_blocks(readme: str, texts: dict[str, str]) -> tuple[str, list[str]]:
    """README text with every block replaced; also the names of the blocks that changed.
    Raises ValueError naming a block whose markers are missing."""
    changed = []
    for name, text in texts.items():
        pattern = _pattern(name)
        found = pattern.search(readme)
        if found is None:
            raise ValueError(f"no <!-- generated:{name} --> … <!-- /generated:{name} --> block")
        body = _body(text)
        if found.group(2) != body:
            changed.append(name)
            readme = readme[: found.start(2)] + body + readme[found.end(2):]
    return readme, changed


# ---- the command line -------------------------------------------------------------------------

def cli_main(args: argparse.Namespace) -> int:
    """`python -m policies.report [--runs RUN_DIR... --results DIR] [--refresh-planner] [--refresh-shipped] [--check]`."""
    root = Path(args.root)
    if args.runs:
        found = [run for path in args.runs if (run := plain_run(Path(path))) is not None]
        for path in args.runs:
            if read_summary(Path(path)) is None:
                print(f"{path}: no summary.json yet: left out")
        target = Path(args.results) if args.results else root / "checkpoints"
        print("results: " + ", ".join(str(p) for p in write_results(found, target)))
    scenarios = [load_scenario(path) for path in scenario_files(Path(args.scenarios))]
    if args.refresh_planner or args.refresh_shipped:
        import torch

        torch.set_num_threads(1)  # as `agrifleet plan` measures
    if args.refresh_planner:
        print(f"written {write_csv(root / 'planner.csv', PLANNER_FIELDS, (planner_row(s) for s in scenarios))}")
    if args.refresh_shipped:
        print(f"written {write_csv(root / 'shipped.csv', SHIPPED_FIELDS, (shipped_row(s) for s in scenarios))}")
    readme_path = Path(args.readme)
    try:
        readme, changed = replace_blocks(readme_path.read_text(encoding="utf-8"), blocks(root))
    except ValueError as exc:
        print(f"error: {readme_path}: {exc}", file=sys.stderr)
        return 1
    if args.check:
        return _check(readme_path, changed, root, scenarios)
    readme_path.write_text(readme, encoding="utf-8")
    print(f"{readme_path}: " + (f"rewrote {', '.join(changed)}" if changed else "every block up to date"))
    return 0


def _check(readme_path: Path, changed: list[str], root: Path, scenarios: list[Scenario]) -> int:
    problems = [f"{readme_path}: block '{name}' differs from what {root}/ gives; run `python -m policies.report`"
                for name in changed]
    shipped = read_csv(root / "shipped.csv")
    stale = [] if shipped is None else stale_shipped(shipped, scenarios)
    if stale:
        problems.append(f"{root / 'shipped.csv'}: `--policy default` on {', '.join(stale)} is not the checkpoint it "
                        "records; run `python -m policies.report --refresh-shipped`")
    for problem in problems:
        print(problem, file=sys.stderr)
    if not problems:
        print(f"{readme_path}: {', '.join(BLOCKS)} match {root}/")
    return 1 if problems else 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m policies.report", description=__doc__.split("\n")[0])
    parser.add_argument("--root", default="results", metavar="RESULTS", help="the results folder the tables come from (default results)")
    parser.add_argument("--readme", default="README.md", help="the README whose generated blocks to rewrite (default README.md)")
    parser.add_argument("--scenarios", default="scenarios", metavar="DIR", help="the scenario files of planner.csv and shipped.csv (default scenarios)")
    parser.add_argument("--runs", nargs="+", default=None, metavar="RUN_DIR",
                        help="collect these `agrifleet train` folders into --results first (runs.csv, runs.md, learning_curves.png)")
    parser.add_argument("--results", default=None, metavar="DIR", help="where --runs writes (default RESULTS/checkpoints)")
    parser.add_argument("--refresh-planner", action="store_true", help="run the planner on every scenario into RESULTS/planner.csv")
    parser.add_argument("--refresh-shipped", action="store_true", help="evaluate --policy default on every scenario into RESULTS/shipped.csv")
    parser.add_argument("--check", action="store_true", help="rewrite nothing; exit 1 naming each block the files would change")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    return cli_main(build_parser().parse_args(argv))


__all__ = ["PAPER_TABLE4", "blocks", "cli_main", "planner_row", "plain_run", "replace_blocks", "shipped_row", "table4"]

if __name__ == "__main__":
    raise SystemExit(main())
