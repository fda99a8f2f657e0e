"""The SITL launcher (`agrifleet sitl`, `fly --sitl`) against a stand-in firmware: a small
executable the test writes, which records its command line, working directory and environment
and then runs until signalled. It checks what each instance is started with (ports, homes as
the geodetic of each UAV's start, system ids), the per-instance logs, an instance that exits
early, Ctrl-C stopping them all, and the one-line error for a bad `--firmware`."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from fleet.cli.fly import free_base_port
from fleet.cli.sitl import (
    FirmwareError,
    Instance,
    SitlError,
    SitlFleet,
    find_firmware,
    plan_instances,
)
from fleet.mavlink.geo import FieldFrame
from sim.scenario import Scenario
from tests.support.paths import REPO_ROOT

AGRIFLEET = [sys.executable, "-m", "fleet.cli.main"]
BENCHMARK = str(REPO_ROOT / "scenarios" / "benchmark-10mb.toml")
RECORD = "stand-in.json"

STAND_IN = f"""#!{sys.executable}
import json, os, signal, sys, time

args = sys.argv[1:]
flag = "-i" if "-i" in args else "--instance"
instance = args[args.index(flag) + 1]
record = {{"argv": sys.argv, "cwd": os.getcwd(), "env": dict(os.environ), "pid": os.getpid(), "signals": []}}
ignored = os.environ.get("STAND_IN_IGNORE", "").split(",")

def save():
    with open("{RECORD}.tmp", "w") as f:
        json.dump(record, f)
    os.replace("{RECORD}.tmp", "{RECORD}")

def on_signal(number, frame):
    name = signal.Signals(number).name
    record["signals"].append(name)
    save()
    if name not in ignored:
        print("stand-in stopping on", name, flush=True)
        sys.exit(0)

signal.signal(signal.SIGINT, on_signal)
signal.signal(signal.SIGTERM, on_signal)
print("stand-in firmware up, instance", instance, flush=True)
if os.environ.get("STAND_IN_FAIL") == instance:
    print("boom: cannot open port", flush=True)
    sys.exit(3)
save()
while True:
    time.sleep(0.05)
"""


def _write_executable(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(STAND_IN)
    path.chmod(0o755)
    return path


@pytest.fixture
def px4_build(tmp_path: Path) -> Path:
    """A folder shaped like PX4's build/px4_sitl_default, its bin/px4 the stand-in."""
    build = tmp_path / "PX4-Autopilot" / "build" / "px4_sitl_default"
    _write_executable(build / "bin" / "px4")
    airframes = build / "etc" / "init.d-posix" / "airframes"
    airframes.mkdir(parents=True)
    (build / "etc" / "init.d-posix" / "rcS").write_text("# stand-in\n")
    (airframes / "10040_sihsim_quadx").write_text("# stand-in\n")
    return build


@pytest.fixture
def ardupilot_checkout(tmp_path: Path) -> Path:
    """A folder shaped like an ardupilot checkout after `./waf copter`, arducopter the stand-in."""
    root = tmp_path / "ardupilot"
    _write_executable(root / "build" / "sitl" / "bin" / "arducopter")
    parm = root / "Tools" / "autotest" / "default_params" / "copter.parm"
    parm.parent.mkdir(parents=True)
    parm.write_text("FRAME_CLASS 1\n")
    return root


def _records(instances: list[Instance], timeout_s: float = 30.0) -> list[dict]:
    """Each stand-in's record, once every one has written it."""
    paths = [i.cwd / RECORD for i in instances]
    deadline = time.monotonic() + timeout_s
    while not all(p.exists() for p in paths):
        assert time.monotonic() < deadline, f"stand-ins did not start: {[str(p) for p in paths if not p.exists()]}"
        time.sleep(0.05)
    return [json.loads(p.read_text()) for p in paths]


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _start_geodetic(scenario: Scenario, k: int) -> tuple[float, float]:
    x, y = scenario.uav_start_xy_m[k]
    return FieldFrame(scenario.origin).field_to_geodetic(float(x), float(y))


def test_px4_instances_run_sih_homed_at_each_start_with_system_id_k_plus_1(
        px4_build: Path, benchmark: Scenario, tmp_path: Path) -> None:
    instances = plan_instances(find_firmware("px4", str(px4_build)), benchmark, tmp_path / "run")
    assert len(instances) == benchmark.num_uavs == 3
    for k, instance in enumerate(instances):
        cwd = tmp_path / "run" / f"uav{k}"
        assert instance.argv == [str(px4_build / "bin" / "px4"), "-i", str(k), "-d", "-w", str(cwd),
                                 str(px4_build / "etc")]
        assert instance.cwd == cwd and instance.log_path == tmp_path / "run" / f"uav{k}.log"
        assert instance.system_id == k + 1
        assert instance.url == f"udpin://127.0.0.1:{14540 + k}"
        lat, lon = _start_geodetic(benchmark, k)
        env = instance.env
        assert env["PX4_SYS_AUTOSTART"] == "10040" and env["PX4_SIM_MODEL"] == "sihsim_quadx"
        assert float(env["PX4_HOME_LAT"]) == pytest.approx(lat, abs=1e-8)
        assert float(env["PX4_HOME_LON"]) == pytest.approx(lon, abs=1e-8)
        assert float(env["PX4_HOME_ALT"]) == pytest.approx(benchmark.origin.altitude_m, abs=0.01)
        assert "PX4_SIM_SPEED_FACTOR" not in env
    # Three vehicles at three distinct homes, uav1 15 m east of uav0 (bearing 0).
    north, east = FieldFrame(benchmark.origin).geodetic_to_ne(*instances[1].home[:2])
    north0, east0 = FieldFrame(benchmark.origin).geodetic_to_ne(*instances[0].home[:2])
    assert (north - north0, east - east0) == pytest.approx((0.0, 15.0), abs=1e-3)


def test_px4_speedup_sets_the_sim_speed_factor(px4_build: Path, benchmark: Scenario, tmp_path: Path) -> None:
    instances = plan_instances(find_firmware("px4", str(px4_build.parent.parent)), benchmark, tmp_path, speedup=4.0)
    assert {i.env["PX4_SIM_SPEED_FACTOR"] for i in instances} == {"4"}


def test_ardupilot_instances_take_home_heading_sysid_and_tcp_port_per_instance(
        ardupilot_checkout: Path, benchmark: Scenario, tmp_path: Path) -> None:
    binary = ardupilot_checkout / "build" / "sitl" / "bin" / "arducopter"
    parm = ardupilot_checkout / "Tools" / "autotest" / "default_params" / "copter.parm"
    for firmware in (binary, ardupilot_checkout):  # the binary itself, or the checkout holding it
        instances = plan_instances(find_firmware("ardupilot", str(firmware)), benchmark, tmp_path, speedup=2.0)
        for k, instance in enumerate(instances):
            lat, lon = _start_geodetic(benchmark, k)
            argv = instance.argv
            assert argv[0] == str(binary)
            options = dict(zip(argv[1::2], argv[2::2]))
            assert options["--model"] == "+" and options["--speedup"] == "2"
            assert options["--instance"] == str(k) and options["--sysid"] == str(k + 1)
            assert Path(options["--defaults"]).samefile(parm)
            assert argv[-1] == "-w"
            home = [float(v) for v in options["--home"].split(",")]
            # Heading: the start heading θ as a compass yaw (θ = π/4 from +x → 45° with bearing 0).
            expected_yaw = math.degrees(math.pi / 2 - benchmark.uav_start_heading_rad[k]) % 360.0
            assert home == pytest.approx([lat, lon, benchmark.origin.altitude_m, expected_yaw], abs=1e-6 + 0.05)
            assert instance.url == f"tcp://127.0.0.1:{5760 + 10 * k}"
            assert instance.system_id == k + 1 and instance.env == {}


@pytest.mark.parametrize(("autopilot", "make", "expected"), [
    ("px4", lambda tmp: tmp, "make px4_sitl_default"),
    ("px4", lambda tmp: tmp / "missing", "no bin/px4 under"),
    ("ardupilot", lambda tmp: tmp, "./waf configure --board sitl && ./waf copter"),
    ("ardupilot", lambda tmp: tmp / "arducopter-missing", "no arducopter binary"),
])
def test_a_wrong_firmware_says_what_was_expected(autopilot: str, make, expected: str, tmp_path: Path) -> None:
    with pytest.raises(FirmwareError, match=expected.replace(".", r"\.").replace("&", "&")):
        find_firmware(autopilot, str(make(tmp_path)))


def test_px4_build_without_the_sih_airframe_and_arducopter_without_copter_parm_are_refused(
        px4_build: Path, tmp_path: Path) -> None:
    (px4_build / "etc" / "init.d-posix" / "airframes" / "10040_sihsim_quadx").unlink()
    with pytest.raises(FirmwareError, match="10040_sihsim_quadx"):
        find_firmware("px4", str(px4_build))
    lone = _write_executable(tmp_path / "elsewhere" / "arducopter")
    with pytest.raises(FirmwareError, match="copter.parm"):
        find_firmware("ardupilot", str(lone))
    with pytest.raises(FirmwareError, match="required"):
        find_firmware("px4", None)


def _px4_on_free_ports(px4_build: Path, scenario: Scenario, run_dir: Path) -> list[Instance]:
    """PX4 instances whose client ports are free ones (14540.. may be in use on a shared machine)."""
    base = free_base_port(scenario.num_uavs)
    return [dataclasses.replace(i, url=f"udpin://127.0.0.1:{base + i.index}")
            for i in plan_instances(find_firmware("px4", str(px4_build)), scenario, run_dir)]


def test_each_instance_runs_with_its_command_line_environment_working_dir_and_log(
        px4_build: Path, benchmark: Scenario, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("PX4_SIMULATOR", "gz")  # a stray variable would change PX4's simulator
    instances = _px4_on_free_ports(px4_build, benchmark, tmp_path / "run")
    with SitlFleet(instances, grace_s=5.0) as fleet:
        records = _records(instances)
        for instance, record in zip(instances, records, strict=True):
            assert record["argv"] == instance.argv
            assert Path(record["cwd"]) == instance.cwd
            assert {k: record["env"][k] for k in instance.env} == instance.env
            assert "PX4_SIMULATOR" not in record["env"]
            assert record["env"]["PATH"] == os.environ["PATH"]  # the rest is inherited
        assert fleet.newly_exited() == []
    for instance, record in zip(instances, _records(instances), strict=True):
        assert record["signals"] == ["SIGINT"]
        assert _gone(record["pid"])
        log = instance.log_path.read_text()
        assert f"stand-in firmware up, instance {instance.index}" in log and "stopping on SIGINT" in log


@pytest.mark.parametrize(("ignored", "signals", "status"), [
    ("SIGINT", ["SIGINT", "SIGTERM"], 0),
    ("SIGINT,SIGTERM", ["SIGINT", "SIGTERM"], -signal.SIGKILL),
])
def test_stop_escalates_to_sigterm_then_sigkill_after_the_grace_period(
        ignored: str, signals: list[str], status: int, ardupilot_checkout: Path, benchmark: Scenario,
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STAND_IN_IGNORE", ignored)
    instances = plan_instances(find_firmware("ardupilot", str(ardupilot_checkout)), benchmark, tmp_path / "run")
    with SitlFleet(instances, grace_s=0.3) as fleet:
        _records(instances)
    assert [p.returncode for p in fleet.processes] == [status] * len(instances)
    assert all(r["signals"] == signals for r in _records(instances))


def test_an_instance_that_exits_early_is_reported_once_with_the_end_of_its_log(
        ardupilot_checkout: Path, benchmark: Scenario, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STAND_IN_FAIL", "1")
    instances = plan_instances(find_firmware("ardupilot", str(ardupilot_checkout)), benchmark, tmp_path / "run")
    with SitlFleet(instances) as fleet:
        fleet.processes[1].wait(timeout=30)
        (message,) = fleet.newly_exited()
        assert fleet.newly_exited() == []
        assert fleet.processes[0].poll() is None and fleet.processes[2].poll() is None  # the others run on
    assert message.startswith("uav1 (system id 2, tcp://127.0.0.1:5770) exited early with status 3")
    assert str(instances[1].log_path) in message and "boom: cannot open port" in message


def test_a_taken_px4_client_port_is_refused_before_anything_starts(
        px4_build: Path, benchmark: Scenario, tmp_path: Path) -> None:
    import socket

    instances = _px4_on_free_ports(px4_build, benchmark, tmp_path / "run")
    port = int(instances[2].url.rsplit(":", 1)[1])
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", port))
        with pytest.raises(SitlError, match=f"uav2: UDP port {port}"), SitlFleet(instances):
            pass
    assert not (tmp_path / "run" / "uav0.log").exists()


SitlCli = Callable[..., "subprocess.Popen[str]"]


@pytest.fixture
def sitl_cli() -> Iterator[SitlCli]:
    """Starts `agrifleet sitl BENCHMARK ARGS` in a folder; at teardown kills whatever is left of
    it and of the stand-ins it started, whether or not the test's SIGINT was honoured (a test
    that fails half-way, or a run whose SIGINT is ignored, must not leave processes behind)."""
    started: list[tuple[subprocess.Popen[str], Path]] = []

    def start(args: list[str], cwd: Path, env: dict[str, str] | None = None) -> subprocess.Popen[str]:
        process = subprocess.Popen([*AGRIFLEET, "sitl", BENCHMARK, *args], cwd=cwd, text=True, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": str(REPO_ROOT), **(env or {})})
        started.append((process, cwd))
        return process

    yield start
    for process, cwd in started:
        if process.poll() is None:
            process.kill()
            process.communicate(timeout=30)
        for record in (cwd / "runs").glob(f"sitl-*/uav*/{RECORD}"):
            with contextlib.suppress(ProcessLookupError, ValueError, KeyError, OSError):
                os.kill(int(json.loads(record.read_text())["pid"]), signal.SIGKILL)


def _wait_for_records(run_root: Path, count: int, timeout_s: float = 60.0) -> list[dict]:
    deadline = time.monotonic() + timeout_s
    while len(paths := sorted(run_root.glob(f"sitl-*/uav*/{RECORD}"))) < count:
        assert time.monotonic() < deadline, "agrifleet sitl did not start its instances"
        time.sleep(0.1)
    return [json.loads(p.read_text()) for p in paths]


def test_agrifleet_sitl_prints_the_urls_and_ctrl_c_stops_every_instance(ardupilot_checkout: Path, tmp_path: Path,
                                                                       sitl_cli: SitlCli) -> None:
    process = sitl_cli(["--autopilot", "ardupilot", "--firmware", str(ardupilot_checkout)], cwd=tmp_path)
    records = _wait_for_records(tmp_path / "runs", 3)
    process.send_signal(signal.SIGINT)
    out, err = process.communicate(timeout=60)
    assert process.returncode == 0, err
    assert "Traceback" not in err and "stopped" in err
    assert "--connect tcp://127.0.0.1:5760 tcp://127.0.0.1:5770 tcp://127.0.0.1:5780" in out
    assert "uav2: system id 3" in out
    for record in _wait_for_records(tmp_path / "runs", 3):
        assert record["signals"] == ["SIGINT"]
        assert _gone(record["pid"])
    assert len({r["pid"] for r in records}) == 3
    (run_dir,) = (tmp_path / "runs").glob("sitl-benchmark-10mb-ardupilot-*")
    assert sorted(p.name for p in run_dir.glob("*.log")) == ["uav0.log", "uav1.log", "uav2.log"]


def test_agrifleet_sitl_says_which_instance_exited_early_and_exits_1(ardupilot_checkout: Path, tmp_path: Path,
                                                                    sitl_cli: SitlCli) -> None:
    process = sitl_cli(["--autopilot", "ardupilot", "--firmware", str(ardupilot_checkout)], cwd=tmp_path,
                        env={"STAND_IN_FAIL": "0"})
    _wait_for_records(tmp_path / "runs", 2)
    assert process.stderr is not None
    deadline = time.monotonic() + 60
    seen = ""
    while "exited early" not in seen:
        assert time.monotonic() < deadline, seen
        seen += process.stderr.readline()
    process.send_signal(signal.SIGINT)
    process.wait(timeout=60)
    seen += process.stderr.read()  # the same buffered reader: communicate() would skip what it holds
    assert process.returncode == 1
    assert "error: uav0 (system id 1, tcp://127.0.0.1:5760) exited early with status 3" in seen
    assert "boom: cannot open port" in seen and "Traceback" not in seen


@pytest.mark.parametrize("verb", [
    ["sitl", BENCHMARK, "--autopilot", "px4", "--firmware"],
    ["fly", BENCHMARK, "--sitl", "px4", "--firmware"],
])
def test_bad_firmware_is_one_line_and_exit_2(verb: list[str], tmp_path: Path) -> None:
    result = subprocess.run([*AGRIFLEET, *verb, str(tmp_path / "nowhere")], capture_output=True, text=True,
                            timeout=60, cwd=REPO_ROOT)
    assert result.returncode == 2, result.stderr
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr
    assert "no bin/px4 under" in result.stderr and "make px4_sitl_default" in result.stderr
    assert not (tmp_path / "runs").exists()


def test_fly_sitl_without_firmware_or_with_speedup_is_refused(px4_build: Path) -> None:
    missing = subprocess.run([*AGRIFLEET, "fly", BENCHMARK, "--sitl", "ardupilot"], capture_output=True,
                             text=True, timeout=60, cwd=REPO_ROOT)
    assert missing.returncode == 2 and "--firmware PATH is required with ardupilot" in missing.stderr
    fast = subprocess.run([*AGRIFLEET, "fly", BENCHMARK, "--sitl", "px4", "--firmware", str(px4_build),
                           "--speedup", "5"], capture_output=True, text=True, timeout=60, cwd=REPO_ROOT)
    assert fast.returncode == 2 and "--speedup is for mocks only" in fast.stderr
