"""Checkpoints: save and load learners and actors with the scenario and config that made them.

A checkpoint is a `torch.save`d dict of plain values and tensors (loaded with
`weights_only=True`, so opening a file never runs code from it):
- `format`, `version`; `algorithm`, `preset`, `seed`, `config` (the full TrainConfig as a dict);
- `scenario`: name, TOML text and `dynamics` (the vehicle response trained with, as the fields
  of `sim.dynamics.Dynamics`: the file's `[dynamics]` or what `--dynamics` replaced it with);
  `shape`: num_agents K, num_sensors N, obs_dim;
- `git_revision`; `progress` (episodes, env steps, wall seconds, eval figures);
- `actor`: kind ('gaussian' | 'deterministic'), width, state_dict — all a flight needs;
- `learner`: the full learner state for `--resume` (networks, targets, optimisers, α), or
  absent in actor-only files such as the shipped ones. The replay buffer is never stored.

`load_policy` resolves what a user types after `--policy`: a path, a shipped name, `default`
(the shipped MATRS checkpoint of the scenario and its dynamics: `matrs-SCENARIO` for the
ideal response, `matrs-SCENARIO-MODEL` for another, falling back with a warning to the ideal
one where none is shipped) or `planner`.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import nn

from policies.base import Policy
from policies.networks import DeterministicActors, GaussianActors
from sim.dynamics import Dynamics
from sim.scenario import Scenario, parse_scenario

FORMAT = "agrifleet-checkpoint"
VERSION = 1
PRETRAINED_DIR = Path(__file__).resolve().parent / "pretrained"
DEFAULT_ALGORITHM = "matrs"


class CheckpointError(Exception):
    """A checkpoint that cannot be used: missing, corrupt, or made for another scenario shape."""


def git_revision(cwd: Path | None = None) -> str:
    """`git rev-parse HEAD` of the working tree, or 'unknown' outside git or before the first commit."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=cwd or Path(__file__).resolve().parent,
            capture_output=True, text=True, timeout=5, check=False,
        )
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    revision = out.stdout.strip()
    return revision if out.returncode == 0 and revision else "unknown"


def scenario_shape(scenario: Scenario) -> dict[str, int]:
    return {"num_agents": scenario.num_uavs, "num_sensors": scenario.num_sensors, "obs_dim": scenario.obs_dim}


def trained_name(scenario: Scenario) -> str:
    """The scenario's name, with its dynamics model appended where it is not the ideal response:
    what run folders and shipped checkpoints are named after (`benchmark-10mb-px4`)."""
    return scenario.name if scenario.dynamics.is_ideal else f"{scenario.name}-{scenario.dynamics.model}"


def recorded_dynamics(payload: dict[str, Any]) -> Dynamics:
    """The vehicle response a checkpoint was trained with; for a checkpoint that predates the
    record, the `[dynamics]` of its scenario TOML (absent: ideal)."""
    recorded = payload["scenario"].get("dynamics")
    if recorded is None:
        return parse_scenario(payload["scenario"]["toml"], "checkpoint scenario").dynamics
    try:
        return Dynamics(**recorded)
    except TypeError as exc:
        raise CheckpointError(f"checkpoint records unreadable dynamics {recorded!r} ({exc})") from None


def actor_kind(actors: nn.Module) -> str:
    return "gaussian" if isinstance(actors, GaussianActors) else "deterministic"


def save_checkpoint(
    path: str | Path,
    *,
    algorithm: str,
    config: dict[str, Any],
    scenario: Scenario,
    actors: nn.Module,
    actor_width: int,
    progress: dict[str, Any],
    learner_state: dict[str, Any] | None = None,
    revision: str | None = None,
) -> Path:
    """Write a checkpoint atomically (temp file, then rename, so a killed run never leaves half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "algorithm": algorithm,
        "preset": config.get("preset", "custom"),
        "seed": config.get("seed"),
        "config": config,
        "scenario": {"name": scenario.name, "toml": scenario.source_text, "dynamics": asdict(scenario.dynamics)},
        "shape": scenario_shape(scenario),
        "git_revision": revision if revision is not None else git_revision(),
        "progress": progress,
        "actor": {"kind": actor_kind(actors), "width": actor_width, "state_dict": actors.state_dict()},
    }
    if learner_state is not None:
        payload["learner"] = learner_state
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(path)
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and check a checkpoint file; every failure is a `CheckpointError` naming the file."""
    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path}: is a directory, not a checkpoint file (a run folder holds best.pt and last.pt)")
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint file")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except Exception:  # noqa: BLE001 - torch.load raises anything from IndexError to UnpicklingError on junk
        # torch's own message is many lines and advises weights_only=False, which would be unsafe.
        raise CheckpointError(f"{path}: not a readable checkpoint (corrupt, truncated, or not written by agrifleet train)") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an agrifleet checkpoint (no '{FORMAT}' header)")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {payload.get('version')!r}, this agrifleet reads {VERSION}")
    for key in ("algorithm", "config", "scenario", "shape", "actor"):
        if key not in payload:
            raise CheckpointError(f"{path}: checkpoint lacks '{key}'")
    return payload


def check_shape(payload: dict[str, Any], scenario: Scenario, where: str) -> None:
    """Refuse a checkpoint made for another K or N, saying which shape it needs."""
    got = payload["shape"]
    want = scenario_shape(scenario)
    if any(got.get(key) != want[key] for key in want):
        raise CheckpointError(
            f"{where}: checkpoint was trained for K={got.get('num_agents')} UAVs, N={got.get('num_sensors')} sensors "
            f"(obs {got.get('obs_dim')}), but scenario '{scenario.name}' has K={want['num_agents']}, "
            f"N={want['num_sensors']} (obs {want['obs_dim']}); train one for this scenario or pick a matching checkpoint"
        )


def build_actors(payload: dict[str, Any], where: str) -> GaussianActors | DeterministicActors:
    actor = payload["actor"]
    shape = payload["shape"]
    cls = GaussianActors if actor.get("kind") == "gaussian" else DeterministicActors
    actors = cls(shape["num_agents"], shape["obs_dim"], int(actor["width"]))
    try:
        actors.load_state_dict(actor["state_dict"])
    except (RuntimeError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{where}: actor weights do not fit the recorded shape ({exc})") from None
    actors.eval()
    return actors


@dataclass
class LearnedPolicy(Policy):
    """A trained set of per-UAV actors as a flyable `Policy`: actor k drives
    UAV k on its own observation, deterministically (tanh μ); remaining data is not used."""

    name: str
    actors: GaussianActors | DeterministicActors
    algorithm: str
    preset: str
    scenario_name: str
    source_path: Path | None = None
    sha256: str | None = None

    def reset(self) -> None:
        """Actors are memoryless: nothing to forget."""

    @torch.no_grad()
    def act(self, obs: torch.Tensor, remaining_bits: torch.Tensor) -> torch.Tensor:
        # Actors may live on a GPU (during training) while the caller's env is on the CPU.
        device = self.actors.trunk.fc1.weight.device
        return self.actors.deterministic(obs.to(device, torch.float32)).to(obs.device)

    @torch.no_grad()
    def act_agent(self, agent: int, obs: torch.Tensor, remaining_bits: torch.Tensor) -> torch.Tensor:
        device = self.actors.trunk.fc1.weight.device
        return self.actors.deterministic_agent(agent, obs.to(device, torch.float32)).to(obs.device)

    @torch.no_grad()
    def act_agents(self, agents: Sequence[int], obs: torch.Tensor, remaining_bits: torch.Tensor) -> torch.Tensor:
        """tanh μ_k(o_k) for each of `agents`, obs [M, D] → [M, 2]: every layer one batched
        matmul over the members' own weights (a view where the agents are consecutive, as
        the mission's phase groups are; gathered otherwise)."""
        ks = [int(k) for k in agents]
        if len(ks) == 1:  # one vehicle's group: exactly its act_agent
            return self.act_agent(ks[0], obs[0], remaining_bits)[None, :]
        device = self.actors.trunk.fc1.weight.device
        consecutive = ks == list(range(ks[0], ks[0] + len(ks)))
        rows: slice | torch.Tensor = slice(ks[0], ks[0] + len(ks)) if consecutive else torch.as_tensor(ks, device=device)
        head = self.actors.mean if isinstance(self.actors, GaussianActors) else self.actors.head
        x = obs.to(device, torch.float32)[:, None, :]
        for layer in (self.actors.trunk.fc1, self.actors.trunk.fc2):
            x = torch.relu(torch.baddbmm(layer.bias[rows], x, layer.weight[rows]))
        return torch.tanh(torch.baddbmm(head.bias[rows], x, head.weight[rows]))[:, 0, :].to(obs.device)


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def policy_from_file(path: str | Path, scenario: Scenario) -> LearnedPolicy:
    path = Path(path)
    payload = read_checkpoint(path)
    check_shape(payload, scenario, str(path))
    actors = build_actors(payload, str(path))
    dynamics = recorded_dynamics(payload)
    # The response it was trained for is part of its identity: two checkpoints of one
    # scenario differ by it, and logs and summaries name the policy by this string.
    suffix = "" if dynamics.is_ideal else f"-{dynamics.model}"
    return LearnedPolicy(
        name=f"{payload['algorithm']}:{payload['scenario'].get('name', '?')}{suffix}",
        actors=actors,
        algorithm=str(payload["algorithm"]),
        preset=str(payload.get("preset", "custom")),
        scenario_name=str(payload["scenario"].get("name", "?")),
        source_path=path,
        sha256=file_sha256(path),
    )


def shipped_checkpoints() -> list[str]:
    """Names of the checkpoints in policies/pretrained/ (file stems)."""
    return sorted(p.stem for p in PRETRAINED_DIR.glob("*.pt"))


def load_policy(spec: str, scenario: Scenario) -> Policy:
    """Resolve `--policy SPEC` for `scenario` into a `Policy`.

    SPEC is 'planner' (the classical reference), 'planner-tuned' (its plan tuned in the world
    model first, `policies.planner.tune`), 'default' (the shipped MATRS checkpoint for
    scenario.name and its dynamics, else the ideal one with a warning), the name of a shipped checkpoint (e.g. 'matrs-benchmark-10mb') or a path.
    Raises CheckpointError with what is available when nothing matches.
    """
    if spec in ("planner", "planner-tuned"):
        # lazily: the planner is its own module
        from policies.planner.policy import PlannerPolicy
        from policies.planner.tune import make_tuned_plan

        if spec == "planner":
            return PlannerPolicy(scenario)
        print(f"tuning the planner's plan for {scenario.name} in the world model (a minute or more)", file=sys.stderr)
        return PlannerPolicy(scenario, make_tuned_plan(scenario))
    if spec == "default":
        name = f"{DEFAULT_ALGORITHM}-{trained_name(scenario)}"
        ideal = f"{DEFAULT_ALGORITHM}-{scenario.name}"
        if name != ideal and not (PRETRAINED_DIR / f"{name}.pt").is_file() and (PRETRAINED_DIR / f"{ideal}.pt").is_file():
            print(f"warning: no shipped checkpoint {name} for the {scenario.dynamics.model} dynamics; "
                  f"flying {ideal}, trained on the ideal response", file=sys.stderr)
            name = ideal
        if not (PRETRAINED_DIR / f"{name}.pt").is_file():
            shipped = ", ".join(shipped_checkpoints()) or "none"
            raise CheckpointError(
                f"no shipped {DEFAULT_ALGORITHM.upper()} checkpoint for scenario '{scenario.name}' "
                f"(shipped: {shipped}); train one with `agrifleet train` or pass --policy PATH or --policy planner"
            )
        return policy_from_file(PRETRAINED_DIR / f"{name}.pt", scenario)
    return policy_from_file(checkpoint_file(spec, "--policy", also="'planner', 'planner-tuned', 'default' or "), scenario)


def checkpoint_file(spec: str, option: str, also: str = "") -> Path:
    """The file an option's SPEC names: a shipped checkpoint's name (e.g. matrs-benchmark-10mb, a
    file stem in policies/pretrained/) or a path. A directory is returned as it is, for
    read_checkpoint's own message. Raises CheckpointError naming `option` and what is shipped;
    `also` lists the option's other accepted words."""
    shipped = PRETRAINED_DIR / f"{spec}.pt"
    if Path(spec).suffix != ".pt" and shipped.is_file():
        return shipped
    if Path(spec).exists():
        return Path(spec)
    names = ", ".join(shipped_checkpoints()) or "none"
    raise CheckpointError(f"{option} {spec!r}: no such file, and not {also}a shipped name ({names})")


def policy_identity(policy: Policy) -> dict[str, Any]:
    """What a flight log records about the policy: name, algorithm, preset, scenario, file and sha256."""
    if isinstance(policy, LearnedPolicy):
        return {
            "name": policy.name,
            "algorithm": policy.algorithm,
            "preset": policy.preset,
            "scenario": policy.scenario_name,
            "file": str(policy.source_path) if policy.source_path else None,
            "sha256": policy.sha256,
        }
    return {"name": policy.name, "algorithm": policy.name, "preset": None, "scenario": None, "file": None, "sha256": None}


def export_actor(source: str | Path, destination: str | Path) -> Path:
    """Copy a training checkpoint without its learner state (what `policies/pretrained/` ships)."""
    payload = read_checkpoint(source)
    payload.pop("learner", None)
    destination = Path(destination)
    destination.parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, destination)
    return destination


def ship_run(run_dir: str | Path, name: str | None = None) -> Path:
    """Export a run's best.pt into policies/pretrained/NAME.pt with a NAME.json sidecar taken
    from the run's summary.json (scenario, algorithm, preset, seed, wall time, episodes,
    completion steps, dynamics). NAME defaults to ALGORITHM-SCENARIO, with -MODEL appended
    for a run trained on dynamics other than the ideal (what `--policy default` looks for)."""
    run = Path(run_dir)
    summary = json.loads((run / "summary.json").read_text())
    payload = read_checkpoint(run / "best.pt")
    dynamics = recorded_dynamics(payload)
    suffix = "" if dynamics.is_ideal else f"-{dynamics.model}"
    name = name or f"{summary['algorithm']}-{summary['scenario']}{suffix}"
    # Read before exporting: a fine-tuned run usually replaces the very checkpoint it started from.
    start = _lineage(Path(init)) if (init := payload["config"].get("init_checkpoint")) else None
    destination = export_actor(run / "best.pt", PRETRAINED_DIR / f"{name}.pt")
    best, solved = summary.get("best") or {}, summary.get("first_solved") or {}
    sidecar = {
        "scenario": summary["scenario"],
        "algorithm": summary["algorithm"],
        "preset": summary["preset"],
        "seed": summary["seed"],
        "dynamics": dynamics.model,
        "dynamics_spread": float(payload["config"].get("dynamics_spread", 0.0)),
        "completion_steps": best.get("completion_steps") or None,
        "collection_rate": best.get("collection_rate"),
        "best_at_episode": best.get("episode"),
        "best_at_wall_s": best.get("wall_s"),
        "first_100_percent": solved or None,
        "episodes_trained": summary["episodes"],
        "wall_s_total": summary["wall_s"],
        "sha256": file_sha256(destination),
    }
    if start is not None:
        # The checkpoint's whole making: the start's training, then this run's, counted on.
        episodes, wall = start["episodes_trained"], start["wall_s_total"]
        sidecar |= {
            "fine_tuned_from": start,
            "first_100_percent": start.get("first_100_percent") or sidecar["first_100_percent"],
            "best_at_episode": episodes + int(best.get("episode") or 0),
            "best_at_wall_s": round(wall + float(best.get("wall_s") or 0.0), 2),
            "episodes_trained": episodes + summary["episodes"],
            "wall_s_total": round(wall + summary["wall_s"], 1),
        }
    destination.with_suffix(".json").write_text(json.dumps(sidecar, indent=2) + "\n")
    return destination


def _lineage(init: Path) -> dict[str, Any]:
    """What a fine-tuned run started from: its file, sha256 and (from its sidecar, where it
    has one) how it was made."""
    start: dict[str, Any] = {"checkpoint": init.stem, "sha256": file_sha256(init), "episodes_trained": 0, "wall_s_total": 0.0}
    sidecar = init.with_suffix(".json")
    if sidecar.is_file():
        made = json.loads(sidecar.read_text())
        start |= {key: made[key] for key in ("preset", "seed", "dynamics", "completion_steps", "first_100_percent",
                                             "episodes_trained", "wall_s_total") if key in made}
    return start
