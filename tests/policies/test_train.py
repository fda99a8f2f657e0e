"""Short end-to-end training runs of every algorithm through the real entry points."""

from __future__ import annotations

import csv
import json
import re
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from fleet.cli.main import main as agrifleet
from policies.checkpoint import read_checkpoint
from policies.config import ALGORITHMS, make_config
from policies.evaluate import EpisodeResult, EvalResult
from policies.train import eval_key, train
from sim.scenario import Scenario, parse_scenario, with_dynamics

TINY = {
    "num_envs": 4, "warmup_steps": 40, "learning_starts": 64, "batch_size": 32, "actor_width": 16, "critic_width": 32,
    "d_model": 16, "heads": 2, "feedforward": 16, "head_width": 16, "eval_every_episodes": 4, "episodes": 8,
}


@pytest.fixture(scope="module")
def short_path(tmp_path_factory: pytest.TempPathFactory, benchmark_path: Path) -> Path:
    """The benchmark with T_max = 40 steps, so an episode is short."""
    text = benchmark_path.read_text().replace("max_steps = 500", "max_steps = 40")
    path = tmp_path_factory.mktemp("scenario") / "short.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def short(short_path: Path) -> Scenario:
    return parse_scenario(short_path.read_text(), str(short_path), short_path)


def rows(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


@pytest.mark.parametrize("algorithm", ALGORITHMS)
def test_each_algorithm_trains_end_to_end(algorithm: str, short: Scenario, tmp_path: Path) -> None:
    config = make_config("cpu", algorithm=algorithm, **TINY)
    result = train(short, config, tmp_path, device="cpu", show_progress=False)
    metrics = rows(tmp_path / "metrics.csv")
    assert [int(r["episode"]) for r in metrics] == list(range(1, 9))
    assert int(metrics[-1]["env_steps"]) == 8 * 40
    assert 0.0 <= float(metrics[-1]["collection_rate"]) <= 1.0
    evals = rows(tmp_path / "eval.csv")
    assert len(evals) == 2 and all(0 <= int(r["jittered_completed"]) <= 8 for r in evals)
    assert (tmp_path / "learning_curve.png").stat().st_size > 1000
    payload = read_checkpoint(tmp_path / "last.pt")
    assert payload["algorithm"] == algorithm
    assert payload["scenario"]["name"] == short.name and "max_steps = 40" in payload["scenario"]["toml"]
    assert payload["shape"] == {"num_agents": 3, "num_sensors": 15, "obs_dim": 50}
    assert payload["config"]["actor_width"] == 16 and payload["git_revision"]
    assert payload["learner"]["updates"] > 0
    assert (tmp_path / "best.pt").exists()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["episodes"] == result.progress.episodes == 8


def test_same_seed_same_run(short: Scenario, tmp_path: Path) -> None:
    config = make_config("cpu", algorithm="masac", **TINY)
    train(short, config, tmp_path / "a", device="cpu", show_progress=False)
    train(short, config, tmp_path / "b", device="cpu", show_progress=False)
    reward = lambda run: [r["reward"] for r in rows(tmp_path / run / "metrics.csv")]
    assert reward("a") == reward("b")


def test_resume_continues_the_run(short: Scenario, tmp_path: Path) -> None:
    config = make_config("cpu", algorithm="matrs", **TINY)
    train(short, config, tmp_path, device="cpu", show_progress=False)
    updates = read_checkpoint(tmp_path / "last.pt")["learner"]["updates"]
    train(short, make_config("cpu", algorithm="matrs", **{**TINY, "episodes": 12}), tmp_path, device="cpu",
          resume=True, show_progress=False)
    assert [int(r["episode"]) for r in rows(tmp_path / "metrics.csv")] == list(range(1, 13))
    assert read_checkpoint(tmp_path / "last.pt")["learner"]["updates"] > updates


def test_a_run_begun_before_the_jittered_column_resumes_with_it(short: Scenario, tmp_path: Path) -> None:
    config = make_config("cpu", algorithm="masac", **TINY)
    train(short, config, tmp_path, device="cpu", show_progress=False)
    # eval.csv as a run of the previous version wrote it, and its best key of two figures.
    old = [{k: v for k, v in r.items() if k != "jittered_completed"} for r in rows(tmp_path / "eval.csv")]
    with (tmp_path / "eval.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(old[0]))
        writer.writeheader()
        writer.writerows(old)
    payload = torch.load(tmp_path / "last.pt", weights_only=False)
    payload["progress"]["counters"]["best_key"] = [1.0, -30.0]
    torch.save(payload, tmp_path / "last.pt")
    result = train(short, replace(config, episodes=12), tmp_path, device="cpu", resume=True, show_progress=False)
    evals = rows(tmp_path / "eval.csv")
    assert [r["jittered_completed"] for r in evals[:2]] == ["", ""] and evals[2]["jittered_completed"] != ""
    assert len(result.progress.best_key) == 3


def test_eval_key_counts_jittered_starts_up_to_half() -> None:
    def result(*steps: int | None) -> EvalResult:
        return EvalResult("s", "p", [EpisodeResult(1.0 if s else 0.9, s, s or 40, [0.0], [0], 0.0) for s in steps])

    brittle, sound, sounder = result(None, None, None, 30), result(None, None, 33, 30), result(39, 38, 33, 30)
    # A faster fixed start does not beat completing half the jittered ones ...
    assert eval_key(result(25), brittle) < eval_key(result(29), sound)
    # ... but past half of them the fixed start's steps decide.
    assert eval_key(result(29), sound) > eval_key(result(31), sounder)
    assert eval_key(result(29), sounder) == eval_key(result(29), sound)
    # Full collection from the fixed start still comes first, and no jittered starts count 0.
    assert eval_key(result(None), sounder) < eval_key(result(35), brittle) and eval_key(result(35))[1] == 0.0


def test_cli_train_then_eval(short_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert agrifleet(["train", str(short_path), "--algo", "maddpg", "--preset", "cpu", "--episodes", "8", "--out", str(out), "--device", "cpu"]) == 0
    assert "wrote" in capsys.readouterr().out
    plot = tmp_path / "tracks.png"
    assert agrifleet(["eval", str(short_path), "--policy", str(out / "best.pt"), "--json", "--plot", str(plot)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert {"collection_rate", "completion_steps", "energy_kj", "safety_events"} <= set(report)
    assert plot.stat().st_size > 1000


def test_cli_errors_are_messages(short_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert agrifleet(["train", str(tmp_path / "missing.toml"), "--preset", "cpu"]) == 2
    assert "error:" in capsys.readouterr().err
    assert agrifleet(["train", str(short_path), "--resume", str(tmp_path)]) == 2
    assert "no such checkpoint" in capsys.readouterr().err
    assert agrifleet(["train", str(short_path), "--resume", str(tmp_path), "--set", "actor_lr=1e-4"]) == 2
    assert "--set with --resume: a resumed run keeps the config it was started with" in capsys.readouterr().err


def test_cli_set_overrides_any_config_field(short_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert agrifleet(["train", str(short_path), "--algo", "masac", "--preset", "cpu", "--episodes", "4", "--out", str(out),
                      "--device", "cpu", "--set", "actor_lr=3e-5", "--set", "critic_warmup_updates=8",
                      "--set", "critic_layer_norm=true", "--set", "eval_jitter_starts=2"]) == 0
    config = read_checkpoint(out / "last.pt")["config"]
    assert (config["actor_lr"], config["critic_warmup_updates"], config["critic_layer_norm"]) == (3e-5, 8, True)
    assert int(rows(out / "eval.csv")[0]["jittered_completed"]) <= 2
    capsys.readouterr()


@pytest.mark.parametrize(("setting", "message"), [
    ("actor_lr", "--set 'actor_lr': expected FIELD=VALUE"),
    ("actor_lrr=1e-4", "--set actor_lrr: not a TrainConfig field"),
    ("critic_warmup_updates=1.5", "--set critic_warmup_updates: expected an integer, got 1.5"),
    ("demo_fraction=1.5", r"demo_fraction must be in \[0, 1\], got 1.5"),
    ("seed=3", "--set seed: has its own option, --seed"),
    ("preset=cpu-demos", "--set preset: has its own option, --preset"),
    ("actor_lr=fast", "--set 'actor_lr=fast': 'fast' is not a TOML value"),
])
def test_cli_set_names_what_is_wrong(setting: str, message: str, short_path: Path, tmp_path: Path,
                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert agrifleet(["train", str(short_path), "--preset", "cpu", "--out", str(tmp_path / "run"), "--set", setting]) == 2
    assert re.search(message, capsys.readouterr().err)
    assert not (tmp_path / "run").exists()



def test_cli_trains_on_randomised_px4_dynamics(short_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert agrifleet(["train", str(short_path), "--algo", "matrs", "--preset", "cpu", "--episodes", "2", "--out", str(out),
                      "--device", "cpu", "--dynamics", "px4", "--dynamics-spread", "0.3"]) == 0
    payload = read_checkpoint(out / "last.pt")
    assert payload["config"]["dynamics_spread"] == 0.3
    assert payload["scenario"]["dynamics"]["model"] == "px4"  # the nominal preset, what eval and fly use
    assert len(rows(out / "eval.csv")) == 1
    capsys.readouterr()
    # A resume must keep the spread it was started with.
    assert agrifleet(["train", str(short_path), "--resume", str(out), "--dynamics", "px4", "--dynamics-spread", "0.1"]) == 2
    assert "--dynamics-spread 0.3" in capsys.readouterr().err


def test_randomised_dynamics_change_the_training_episodes(short: Scenario, tmp_path: Path) -> None:
    px4 = with_dynamics(short, "px4")
    for spread in (0.0, 0.3):
        config = make_config("cpu", algorithm="matrs", **{**TINY, "episodes": 4, "dynamics_spread": spread})
        train(px4, config, tmp_path / str(spread), device="cpu", show_progress=False)
    reward = lambda run: [r["reward"] for r in rows(tmp_path / run / "metrics.csv")]
    assert reward("0.0") != reward("0.3")


@pytest.mark.parametrize(("extra", "message"), [
    (["--dynamics-spread", "0.3"], "ideal response"),
    (["--dynamics", "px4", "--dynamics-spread", "1.0"], "[0, 1)"),
    (["--dynamics", "px4", "--dynamics-spread", "-0.1"], "[0, 1)"),
])
def test_cli_refuses_a_meaningless_dynamics_spread(extra: list[str], message: str, short_path: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert agrifleet(["train", str(short_path), "--preset", "cpu", "--out", str(tmp_path / "run"), *extra]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_init_starts_from_the_checkpoints_actors_and_evaluates_them_first(short: Scenario, tmp_path: Path) -> None:
    train(short, make_config("cpu", algorithm="matrs", **TINY), tmp_path / "first", device="cpu", show_progress=False)
    first_best = rows(tmp_path / "first" / "eval.csv")
    start = read_checkpoint(tmp_path / "first" / "best.pt")
    config = make_config("cpu", algorithm="matrs", **{**TINY, "episodes": 4,
                                                      "init_checkpoint": str(tmp_path / "first" / "best.pt")})
    train(short, config, tmp_path / "tuned", device="cpu", show_progress=False)
    evals = rows(tmp_path / "tuned" / "eval.csv")
    assert [int(r["episode"]) for r in evals] == [0, 4]
    # Episode 0 flies the warm start's actors: the same deterministic evaluation as their own best.
    best_of_first = max(first_best, key=lambda r: (float(r["collection_rate"]), float(r["reward"])))
    assert evals[0]["reward"] == best_of_first["reward"]
    tuned = read_checkpoint(tmp_path / "tuned" / "last.pt")
    assert tuned["config"]["init_checkpoint"] == str(tmp_path / "first" / "best.pt")
    # Training moved them on from there.
    assert any(not (tuned["actor"]["state_dict"][k] == v).all() for k, v in start["actor"]["state_dict"].items())


def test_cli_init_from_a_shipped_checkpoint(short_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    assert agrifleet(["train", str(short_path), "--preset", "cpu-demos", "--episodes", "1", "--out", str(out), "--device", "cpu",
                      "--dynamics", "px4", "--init", "matrs-benchmark-10mb"]) == 0
    config = read_checkpoint(out / "last.pt")["config"]
    assert config["init_checkpoint"].endswith("policies/pretrained/matrs-benchmark-10mb.pt")
    # The actors are already what cloning would make them; the BC term stays, as an anchor.
    assert config["bc_pretrain_updates"] == 0 and config["bc_weight"] == 10.0
    assert int(rows(out / "eval.csv")[0]["episode"]) == 0


def test_a_fine_tuned_run_is_demonstrated_by_the_policy_it_starts_from(short: Scenario) -> None:
    import torch

    from policies.checkpoint import load_policy
    from policies.demonstrations import demonstration_buffer

    start = load_policy("matrs-benchmark-10mb", short)
    buffer = demonstration_buffer(short, 1, demonstrator=start)
    rows_ = slice(0, 5)
    obs, actions = buffer.obs[rows_], buffer.actions[rows_]
    assert torch.allclose(actions, start.act(obs, torch.zeros(short.num_sensors)), atol=1e-6)
    planner = demonstration_buffer(short, 1)
    assert not torch.allclose(planner.actions[rows_], actions)


def test_demo_plan_tuning_demonstrates_with_the_tuned_plan(short: Scenario, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    import policies.train as train_module
    from policies.planner.policy import PlannerPolicy

    demonstrators = []
    real = train_module.demonstration_buffer

    def spy(*args: object, **kwargs: object) -> object:
        demonstrators.append(kwargs["demonstrator"])
        return real(*args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(train_module, "demonstration_buffer", spy)
    config = make_config("cpu-dart-tuned", **TINY, demo_plan_tuning=1, demo_episodes=4, bc_pretrain_updates=4)
    train(short, config, tmp_path, device="cpu", show_progress=False)
    [demonstrator] = demonstrators
    assert isinstance(demonstrator, PlannerPolicy) and demonstrator.plan.tuned


@pytest.mark.parametrize(("extra", "message"), [
    (["--init", "matrs-medium"], "trained for K=3 UAVs, N=20 sensors"),  # another scenario's shape
    (["--algo", "maddpg", "--init", "matrs-benchmark-10mb"], "gaussian actors"),
    (["--init", "no-such-checkpoint"], "not a shipped name"),
])
def test_cli_init_refuses_a_checkpoint_that_does_not_fit(extra: list[str], message: str, short_path: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    assert agrifleet(["train", str(short_path), "--preset", "cpu", "--episodes", "1", "--out", str(tmp_path / "run"), *extra]) == 2
    assert message in capsys.readouterr().err


def test_cli_init_and_resume_are_exclusive(short_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert agrifleet(["train", str(short_path), "--resume", str(tmp_path), "--init", "matrs-benchmark-10mb"]) == 2
    assert "--init with --resume" in capsys.readouterr().err


def test_shipping_a_fine_tuned_run_records_what_it_started_from(short: Scenario, tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    import policies.checkpoint as checkpoint_module
    from policies.checkpoint import file_sha256, ship_run

    monkeypatch.setattr(checkpoint_module, "PRETRAINED_DIR", tmp_path / "pretrained")
    train(short, make_config("cpu", algorithm="matrs", **TINY), tmp_path / "first", device="cpu", show_progress=False)
    start = ship_run(tmp_path / "first", "matrs-short")
    start_sha = file_sha256(start)
    config = make_config("cpu", algorithm="matrs", **{**TINY, "episodes": 4, "init_checkpoint": str(start)})
    train(short, config, tmp_path / "tuned", device="cpu", show_progress=False)
    shipped = ship_run(tmp_path / "tuned", "matrs-short")  # replaces the checkpoint it started from
    sidecar = json.loads(shipped.with_suffix(".json").read_text())
    assert sidecar["fine_tuned_from"]["checkpoint"] == "matrs-short"
    assert sidecar["fine_tuned_from"]["sha256"] == start_sha != sidecar["sha256"]
    assert sidecar["fine_tuned_from"]["episodes_trained"] == 8
    assert sidecar["episodes_trained"] == 8 + 4
