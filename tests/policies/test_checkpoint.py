"""Checkpoints: round trip, shape refusal, corrupt files, policy resolution and identity."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from policies import checkpoint
from policies.checkpoint import (
    CheckpointError,
    LearnedPolicy,
    export_actor,
    load_policy,
    policy_identity,
    read_checkpoint,
    recorded_dynamics,
    save_checkpoint,
)
from policies.networks import DeterministicActors, GaussianActors
from sim.dynamics import IDEAL, PRESETS
from sim.scenario import Scenario, load_scenario, parse_scenario, with_dynamics
from tests.support.paths import REPO_ROOT

ROOT = REPO_ROOT


def write(path: Path, scenario: Scenario, actors: torch.nn.Module, width: int, with_learner: bool = False) -> Path:
    return save_checkpoint(
        path, algorithm="matrs", config={"preset": "cpu", "seed": 3, "actor_width": width}, scenario=scenario,
        actors=actors, actor_width=width, progress={"episodes": 1},
        learner_state={"updates": 1} if with_learner else None, revision="abc123",
    )


@pytest.mark.parametrize("cls", [GaussianActors, DeterministicActors])
def test_round_trip_gives_the_same_actions(cls: type, benchmark: Scenario, tmp_path: Path) -> None:
    actors = cls(3, benchmark.obs_dim, 24)
    path = write(tmp_path / "a.pt", benchmark, actors, 24)
    policy = load_policy(str(path), benchmark)
    obs = torch.rand(5, 3, benchmark.obs_dim)
    remaining = torch.ones(5, benchmark.num_sensors)
    with torch.no_grad():
        assert torch.equal(policy.act(obs, remaining), actors.deterministic(obs))
    for k in range(3):
        assert torch.allclose(policy.act_agent(k, obs[0, k], remaining[0]), policy.act(obs, remaining)[0, k], atol=1e-6)
    payload = read_checkpoint(path)
    assert payload["scenario"]["toml"] == benchmark.source_text and payload["git_revision"] == "abc123"


def test_other_shape_is_refused_naming_both(benchmark: Scenario, tmp_path: Path) -> None:
    large = load_scenario(ROOT / "scenarios" / "large.toml")
    path = write(tmp_path / "large.pt", large, GaussianActors(large.num_uavs, large.obs_dim, 8), 8)
    with pytest.raises(CheckpointError, match=r"K=4 UAVs, N=40 sensors.*'benchmark-10mb' has K=3, N=15"):
        load_policy(str(path), benchmark)


def test_truncated_and_foreign_files_are_checkpoint_errors(benchmark: Scenario, tmp_path: Path) -> None:
    good = write(tmp_path / "good.pt", benchmark, GaussianActors(3, benchmark.obs_dim, 8), 8)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="truncated.pt: not a readable checkpoint"):
        load_policy(str(truncated), benchmark)
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"\x00not torch at all" * 10)
    with pytest.raises(CheckpointError, match="garbage.pt"):
        read_checkpoint(garbage)
    foreign = tmp_path / "foreign.pt"
    torch.save({"state_dict": {}}, foreign)
    with pytest.raises(CheckpointError, match="not an agrifleet checkpoint"):
        read_checkpoint(foreign)


def test_unknown_spec_and_missing_default_list_what_is_shipped(benchmark: Scenario) -> None:
    with pytest.raises(CheckpointError, match="'no-such-policy': no such file"):
        load_policy("no-such-policy", benchmark)
    # A layout of the user's own: the large field under another name, for which nothing is shipped.
    text = (ROOT / "scenarios" / "large.toml").read_text().replace('name = "large"', 'name = "north-orchard"', 1)
    orchard = parse_scenario(text, "north-orchard.toml")
    with pytest.raises(CheckpointError, match="no shipped MATRS checkpoint for scenario 'north-orchard'.*shipped:.*matrs-large"):
        load_policy("default", orchard)


def test_export_drops_learner_state_and_identity_names_the_file(benchmark: Scenario, tmp_path: Path) -> None:
    full = write(tmp_path / "full.pt", benchmark, GaussianActors(3, benchmark.obs_dim, 8), 8, with_learner=True)
    small = export_actor(full, tmp_path / "small.pt")
    assert "learner" not in read_checkpoint(small) and "learner" in read_checkpoint(full)
    policy = load_policy(str(small), benchmark)
    assert isinstance(policy, LearnedPolicy)
    identity = policy_identity(policy)
    assert identity["algorithm"] == "matrs" and identity["preset"] == "cpu" and identity["scenario"] == "benchmark-10mb"
    assert len(identity["sha256"]) == 64 and identity["file"].endswith("small.pt")


def test_checkpoint_records_the_dynamics_it_was_trained_with(benchmark: Scenario, tmp_path: Path) -> None:
    px4 = with_dynamics(benchmark, "px4")
    path = write(tmp_path / "px4.pt", px4, GaussianActors(3, benchmark.obs_dim, 8), 8)
    assert recorded_dynamics(read_checkpoint(path)) == PRESETS["px4"]
    shipped = read_checkpoint(ROOT / "policies" / "pretrained" / "matrs-benchmark-10mb.pt")
    assert recorded_dynamics(shipped) == IDEAL
    # A checkpoint from before dynamics were recorded: read from its scenario TOML.
    legacy = {**shipped, "scenario": {k: v for k, v in shipped["scenario"].items() if k != "dynamics"}}
    assert recorded_dynamics(legacy) == IDEAL


def test_default_policy_matches_the_dynamics_else_flies_the_ideal_one_with_a_warning(
    benchmark: Scenario, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
) -> None:
    monkeypatch.setattr(checkpoint, "PRETRAINED_DIR", tmp_path)
    shutil.copy(ROOT / "policies" / "pretrained" / "matrs-benchmark-10mb.pt", tmp_path)
    px4 = with_dynamics(benchmark, "px4")
    fallback = load_policy("default", px4)
    assert isinstance(fallback, LearnedPolicy) and fallback.source_path == tmp_path / "matrs-benchmark-10mb.pt"
    assert "warning: no shipped checkpoint matrs-benchmark-10mb-px4 for the px4 dynamics" in capsys.readouterr().err
    write(tmp_path / "matrs-benchmark-10mb-px4.pt", px4, GaussianActors(3, benchmark.obs_dim, 8), 8)
    matched = load_policy("default", px4)
    assert isinstance(matched, LearnedPolicy) and matched.source_path == tmp_path / "matrs-benchmark-10mb-px4.pt"
    ideal = load_policy("default", benchmark)
    assert isinstance(ideal, LearnedPolicy) and ideal.source_path == tmp_path / "matrs-benchmark-10mb.pt"
    assert capsys.readouterr().err == ""


SHIPPED = sorted(
    (json.loads(p.read_text())["scenario"], json.loads(p.read_text())["dynamics"])
    for p in (REPO_ROOT / "policies" / "pretrained").glob("matrs-*.json")
)
"""(scenario, dynamics) of every shipped checkpoint, from its sidecar."""


@pytest.mark.parametrize(("name", "dynamics"), SHIPPED, ids=[f"{s}-{d}" for s, d in SHIPPED])
def test_every_shipped_default_collects_everything_on_its_scenario(name: str, dynamics: str) -> None:
    """`--policy default` under the dynamics a checkpoint was trained for picks it and completes."""
    from policies.evaluate import evaluate

    scenario = with_dynamics(load_scenario(REPO_ROOT / "scenarios" / f"{name}.toml"), dynamics)
    policy = load_policy("default", scenario)
    assert policy_identity(policy)["algorithm"] == "matrs"
    suffix = "" if dynamics == "ideal" else f"-{dynamics}"
    assert policy_identity(policy)["file"].endswith(f"matrs-{name}{suffix}.pt")
    assert policy.name == f"matrs:{name}{suffix}"  # what logs and summaries call it
    result = evaluate(scenario, policy)
    assert result.collection_rate == pytest.approx(1.0)
    assert result.completion_steps is not None and result.completion_steps < scenario.max_steps
