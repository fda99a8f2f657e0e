"""Bad input and Ctrl-C on every verb, as a field engineer meets them: the `agrifleet`
command as a subprocess must answer with one line, `error: …`, that names what is wrong and
where, exit status 2 from every verb that runs something (1 from `scenario check`, which
judges files), and never a Python traceback. The README's "Exit status" table says the same."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fleet.cli.fly import free_base_port
from fleet.log.flight_log import FlightLog
from tests.support.synthetic_log import synthetic_mission
from sim.scenario import Scenario
from tests.support.paths import REPO_ROOT

ROOT = REPO_ROOT
AGRIFLEET = [sys.executable, "-m", "fleet.cli.main"]
BENCHMARK = str(ROOT / "scenarios" / "benchmark-10mb.toml")
LARGE = str(ROOT / "scenarios" / "large.toml")
SHIPPED = str(ROOT / "policies" / "pretrained" / "matrs-benchmark-10mb.pt")
UNWRITABLE = "/proc/agrifleet-test/out.png"  # /proc takes no new files, even for root


def agrifleet(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*AGRIFLEET, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def assert_refused(result: subprocess.CompletedProcess[str], *words: str, status: int | None = None) -> None:
    """Non-zero (or exactly `status`), every word in stderr, no traceback."""
    assert "Traceback" not in result.stderr, result.stderr
    assert result.returncode != 0, result.stdout + result.stderr
    if status is not None:
        assert result.returncode == status, result.stderr
    for word in words:
        assert word in result.stderr, f"{word!r} not in {result.stderr!r}"


def assert_bad_input(result: subprocess.CompletedProcess[str], *words: str) -> None:
    """Exit status 2 and exactly one line on stderr, `error: …` with every word in it."""
    assert_refused(result, *words, status=2)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("bad")
    text = Path(BENCHMARK).read_text()
    files = {
        "folder": folder / "a-folder",
        "missing_key": folder / "missing-key.toml",
        "wrong_type": folder / "wrong-type.toml",
        "corrupt_pt": folder / "corrupt.pt",
        "truncated_pt": folder / "truncated.pt",
        "empty_mcap": folder / "empty.mcap",
        "garbage_mcap": folder / "garbage.mcap",
    }
    files["folder"].mkdir()
    files["missing_key"].write_text(text.replace("[radio]", "[radio_typo]", 1))
    files["wrong_type"].write_text(text.replace("size_m = 200.0", 'size_m = "big"', 1))
    files["corrupt_pt"].write_bytes(b"this is not a checkpoint\n" * 40)
    files["truncated_pt"].write_bytes(Path(SHIPPED).read_bytes()[:3000])
    files["empty_mcap"].write_bytes(b"")
    files["garbage_mcap"].write_bytes(bytes(range(256)) * 20)
    return files


@pytest.fixture(scope="module")
def short_log(tmp_path_factory: pytest.TempPathFactory, benchmark: Scenario) -> Path:
    mission = synthetic_mission(benchmark, max_steps=30)
    path = tmp_path_factory.mktemp("log") / "run.mcap"
    with FlightLog(path, benchmark, {"algorithm": "greedy"}, ["agrifleet", "fly"]) as log:
        mission.play(log)
    return path


# --- scenario files: each verb that reads one, each kind of bad file once ---------------

@pytest.mark.parametrize("verb, case, words", [
    ("fly", "nonexistent", ["no such scenario file"]),
    ("mock", "folder", ["Is a directory"]),
    ("eval", "missing_key", ["radio"]),
    ("plan", "wrong_type", ["field.size_m", "must be a number"]),
    ("train", "missing_key", ["radio"]),
    ("fly", "wrong_type", ["field.size_m"]),
])
def test_bad_scenario_file(bad_inputs: dict[str, Path], tmp_path: Path, verb: str, case: str,
                           words: list[str]) -> None:
    path = str(tmp_path / "nowhere.toml") if case == "nonexistent" else str(bad_inputs[case])
    extra = ["--out", str(tmp_path / "run")] if verb == "train" else []
    assert_bad_input(agrifleet(verb, path, *extra), path, *words)


@pytest.mark.parametrize("verb", ["fly", "mock", "plan", "eval", "train"])
def test_malformed_scenario_is_status_2_and_one_line_for_every_verb(bad_inputs: dict[str, Path], tmp_path: Path,
                                                                    verb: str) -> None:
    extra = ["--out", str(tmp_path / "run")] if verb == "train" else []
    assert_bad_input(agrifleet(verb, str(bad_inputs["wrong_type"]), *extra), str(bad_inputs["wrong_type"]),
                     "field.size_m", "must be a number")


def test_replay_rescore_with_a_bad_scenario(bad_inputs: dict[str, Path], short_log: Path) -> None:
    assert_bad_input(agrifleet("replay", str(short_log), "--rescore", str(bad_inputs["wrong_type"])),
                     str(bad_inputs["wrong_type"]), "field.size_m")


def test_scenario_check_fails_a_malformed_file_with_status_1(bad_inputs: dict[str, Path]) -> None:
    """A linter's answer, not bad input: it judged the file and the file failed."""
    good, bad = BENCHMARK, str(bad_inputs["wrong_type"])
    result = agrifleet("scenario", "check", good, bad)
    assert_refused(result, bad, "field.size_m", status=1)
    assert "benchmark-10mb" in result.stdout and len(result.stderr.strip().splitlines()) == 1


# --- policies and checkpoints ------------------------------------------------------------

def test_corrupt_checkpoint_is_one_clear_line(bad_inputs: dict[str, Path]) -> None:
    result = agrifleet("eval", BENCHMARK, "--policy", str(bad_inputs["corrupt_pt"]))
    assert_bad_input(result, "corrupt.pt", "not a readable checkpoint")
    assert "weights_only" not in result.stderr, result.stderr


def test_a_run_folder_as_policy_says_it_is_a_directory(tmp_path: Path) -> None:
    assert_bad_input(agrifleet("eval", BENCHMARK, "--policy", str(tmp_path)), "is a directory", "best.pt")


def test_truncated_checkpoint_and_unknown_policy_for_fly(bad_inputs: dict[str, Path]) -> None:
    assert_bad_input(agrifleet("fly", BENCHMARK, "--policy", str(bad_inputs["truncated_pt"]), "--speedup", "5"),
                     "truncated.pt")
    assert_bad_input(agrifleet("fly", BENCHMARK, "--policy", "no-such-policy", "--speedup", "5"),
                     "no-such-policy", "planner")


def test_checkpoint_of_another_shape() -> None:
    assert_bad_input(agrifleet("eval", LARGE, "--policy", SHIPPED), "K=3", "K=4", "N=40")


def test_train_resume_from_a_folder_without_a_checkpoint(tmp_path: Path) -> None:
    assert_bad_input(agrifleet("train", BENCHMARK, "--resume", str(tmp_path)), str(tmp_path / "last.pt"),
                     "no such checkpoint file")


# --- flight logs -------------------------------------------------------------------------

def test_replay_refuses_empty_garbage_and_missing_logs(bad_inputs: dict[str, Path], tmp_path: Path) -> None:
    assert_bad_input(agrifleet("replay", str(bad_inputs["empty_mcap"])), "empty", "0 bytes")
    assert_bad_input(agrifleet("replay", str(bad_inputs["garbage_mcap"])), "garbage.mcap", "starts with")
    assert_bad_input(agrifleet("replay", str(tmp_path / "gone.mcap")), "gone.mcap")


def test_replay_of_a_truncated_log_says_what_was_recovered(short_log: Path, tmp_path: Path) -> None:
    """Not bad input: the log is read as far as it goes and the replay is done, but incomplete."""
    torn = tmp_path / "torn.mcap"
    data = short_log.read_bytes()
    torn.write_bytes(data[: len(data) // 2])
    assert_refused(agrifleet("replay", str(torn)), "incomplete", "recovered", "--salvage", status=1)


@pytest.mark.parametrize("args, words", [
    (["--salvage"], ["--salvage needs -o"]),
    (["-o", "fixed.mcap"], ["-o is the output of --salvage"]),
    (["--mqtt", "bogus://x"], ["bad MQTT URL", "bogus://x"]),
    (["--mqtt-prefix", "a/#"], ["--mqtt-prefix", "a/#"]),
    (["--speed", "0"], ["--speed", "> 0"]),
])
def test_replay_option_mistakes(short_log: Path, args: list[str], words: list[str]) -> None:
    assert_bad_input(agrifleet("replay", str(short_log), *args), *words)


def test_replay_mqtt_without_broker_is_a_failure_not_a_success(short_log: Path) -> None:
    result = agrifleet("replay", str(short_log), "--mqtt", "mqtt://127.0.0.1:1", "--speed", "100")
    assert_refused(result, "not reachable", "nothing re-published", status=1)
    assert "re-published 0" not in result.stderr and "mission goes on" not in result.stderr


# --- options -----------------------------------------------------------------------------

@pytest.mark.parametrize("args, words", [
    (["fly", BENCHMARK, "--connect", "udpin://0.0.0.0:14550"], ["--real"]),
    (["fly", BENCHMARK, "--connect", "tcp://nohost", "--real", "--yes"], ["tcp://nohost"]),
    (["fly", BENCHMARK, "--mqtt", "bogus://x"], ["bad MQTT URL", "bogus://x"]),
    (["fly", BENCHMARK, "--mqtt-prefix", "a/#"], ["--mqtt-prefix", "a/#"]),
    (["fly", BENCHMARK, "--speedup", "0"], ["--speedup", "> 0"]),
    (["fly", BENCHMARK, "--speedup", "inf"], ["--speedup", "finite"]),
    (["fly", BENCHMARK, "--base-port", "65534"], ["--base-port", "65536"]),
    (["fly", BENCHMARK, "--map", "7=uav9"], ["--map", "uav0..uav2"]),
    (["fly", BENCHMARK, "--trim-streams", "--backend", "mavsdk"], ["--trim-streams", "pymavlink"]),
    (["mock", BENCHMARK, "--autopilot", "ardupilot", "--streams", "sitl"], ["--streams sitl", "PX4"]),
    (["mock", BENCHMARK, "--vehicles", "0"], ["--vehicles"]),
    (["mock", BENCHMARK, "--speedup", "0"], ["--speedup", "> 0"]),
    (["mock", BENCHMARK, "--base-port", "65534"], ["--base-port", "65536"]),
    (["mock", BENCHMARK, "--gcs", "nohost"], ["--gcs", "HOST:PORT"]),
    (["mock", BENCHMARK, "--wind", "abc"], ["--wind", "abc"]),
    (["mock", BENCHMARK, "--latency-ms", "-5"], ["--latency-ms", ">= 0 ms", "-5"]),
    (["mock", BENCHMARK, "--cut-at", "10", "--restore-at", "5"], ["--restore-at", "after --cut-at"]),
    (["mock", BENCHMARK, "--vehicle-fault", "1:drain=-1"], ["--vehicle-fault 1:drain", "> 0"]),
    (["train", BENCHMARK, "--episodes", "0"], ["--episodes"]),
    (["train", BENCHMARK, "--threads", "0"], ["--threads"]),
    (["eval", BENCHMARK, "--episodes", "x"], ["--episodes", "'x'"]),
    (["plan", BENCHMARK, "--seed", "x"], ["--seed", "'x'"]),
])
def test_bad_option_values(args: list[str], words: list[str]) -> None:
    assert_bad_input(agrifleet(*args), *words)


@pytest.mark.parametrize("args", [
    ["fly", BENCHMARK, "--plot", UNWRITABLE],
    ["fly", BENCHMARK, "--log", UNWRITABLE],
    ["eval", BENCHMARK, "--plot", UNWRITABLE],
    ["train", BENCHMARK, "--out", UNWRITABLE],
    ["replay", "any.mcap", "--plot", UNWRITABLE],
    ["replay", "any.mcap", "--salvage", "-o", UNWRITABLE],
])
def test_unwritable_outputs_are_refused_before_any_work(args: list[str]) -> None:
    """Not after a whole mission or training run: the command line is checked first."""
    assert_bad_input(agrifleet(*args), "cannot write", UNWRITABLE)


def test_output_path_that_is_a_folder(bad_inputs: dict[str, Path]) -> None:
    assert_bad_input(agrifleet("plan", BENCHMARK, "--plot", str(bad_inputs["folder"])), "is a directory")


# --- Ctrl-C ------------------------------------------------------------------------------

def _fly_until_policy_loop(log: Path, speedup: float) -> subprocess.Popen[str]:
    proc = subprocess.Popen([*AGRIFLEET, "fly", BENCHMARK, "--policy", "planner", "--speedup", str(speedup),
                             "--landing", "land", "--log", str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    assert proc.stderr is not None
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if not line or "policy loop started" in line:
            return proc
    proc.kill()
    raise AssertionError("fly never started its policy loop")


def _wait_for(proc: subprocess.Popen[str], text: str) -> str:
    assert proc.stderr is not None
    seen = ""
    while text not in seen:
        line = proc.stderr.readline()
        if not line:
            break
        seen += line
    return seen


@pytest.mark.slow
def test_ctrl_c_mid_mission_lands_exits_130_and_leaves_a_readable_log(tmp_path: Path) -> None:
    log = tmp_path / "interrupted.mcap"
    proc = _fly_until_policy_loop(log, speedup=10.0)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=90)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupt" in err
    replay = agrifleet("replay", str(log))
    assert replay.returncode == 0 and "Traceback" not in replay.stderr, replay.stderr


@pytest.mark.slow
def test_second_ctrl_c_quits_at_once_without_traceback(tmp_path: Path) -> None:
    log = tmp_path / "quit.mcap"
    # Slow enough that the landing the first Ctrl-C starts is still going on at the second.
    proc = _fly_until_policy_loop(log, speedup=5.0)
    proc.send_signal(signal.SIGINT)
    seen = _wait_for(proc, "Ctrl-C again")
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    err = seen + err
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted again" in err
    replay = agrifleet("replay", str(log))
    assert "Traceback" not in replay.stderr, replay.stderr


def _ignore_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)


@pytest.mark.parametrize("inherited", ["default", "ignored"])
def test_ctrl_c_stops_mock_cleanly(inherited: str) -> None:
    """Also when started with SIGINT ignored, as a shell starts a background job (`… &`):
    the CLI restores Ctrl-C, which every verb's clean stop depends on."""
    base = free_base_port(3)
    proc = subprocess.Popen([*AGRIFLEET, "mock", BENCHMARK, "--speedup", "5", "--base-port", str(base)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                            preexec_fn=_ignore_sigint if inherited == "ignored" else None)
    assert proc.stdout is not None
    assert "Ctrl-C stops" in proc.stdout.readline()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0 and "Traceback" not in err and "stopped" in err, err


@pytest.mark.slow
def test_ctrl_c_in_training_saves_a_resumable_last_checkpoint(tmp_path: Path) -> None:
    out = tmp_path / "run"
    proc = subprocess.Popen([*AGRIFLEET, "train", BENCHMARK, "--algo", "masac", "--preset", "cpu", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    deadline = time.monotonic() + 60
    while not (out / "metrics.csv").exists() or len((out / "metrics.csv").read_text().splitlines()) < 2:
        assert proc.poll() is None and time.monotonic() < deadline, "training never finished an episode"
        time.sleep(0.2)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert f"--resume {out}" in err
    resumed = agrifleet("train", BENCHMARK, "--resume", str(out), "--episodes", "2", timeout=120)
    assert resumed.returncode == 0, resumed.stderr


# --- entry points ------------------------------------------------------------------------

@pytest.mark.parametrize("group, name", [
    ("agrifleet.verbs", "mock"), ("agrifleet.verbs", "plan"), ("agrifleet.verbs", "train"),
    ("agrifleet.verbs", "eval"), ("agrifleet.mocks", "mavlink"),
])
def test_the_installed_entry_points_load(group: str, name: str) -> None:
    from fleet.cli import entry_points

    assert callable(entry_points.load(group, name))


def test_a_verb_whose_entry_point_is_not_installed_says_so(monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    from fleet.cli import entry_points
    from fleet.cli.main import main

    monkeypatch.setattr(entry_points, "entry_points", lambda **_: ())
    assert main(["plan", BENCHMARK]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: agrifleet plan: ") and "agrifleet.verbs" in err and "pip install" in err, err


def test_train_on_cuda_without_a_cuda_device_is_bad_input(tmp_path: Path) -> None:
    import torch

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    assert_bad_input(agrifleet("train", BENCHMARK, "--device", "cuda", "--out", str(tmp_path / "run")),
                     "--device cuda", "no CUDA device")
