"""`agrifleet replay`: summary from the log, re-scoring, torn files, exports, MQTT re-publishing."""

from __future__ import annotations

import asyncio
import csv
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import matplotlib.image
import pytest
from pymavlink import mavutil

from fleet.cli.main import main
from fleet.log.flight_log import FlightLog
from fleet.replay.republish import republish
from fleet.replay.rescore import replay_summary, rescore
from fleet.replay.export import mavlink_statistics
from fleet.replay.read import LogReadError, read_log, salvage
from tests.support.synthetic_log import SyntheticMission, synthetic_mission
from fleet.records.summary import summarize
from sim.scenario import Scenario, parse_scenario
from tests.support.paths import REPO_ROOT

ROOT = REPO_ROOT
POLICY = {"algorithm": "greedy", "preset": "test"}


@pytest.fixture(scope="module")
def mission(benchmark: Scenario) -> SyntheticMission:
    return synthetic_mission(benchmark)


@pytest.fixture(scope="module")
def live_summary(mission: SyntheticMission) -> dict:
    return summarize(mission.scenario, mission.ticks, mission.snapshots, mission.events, mission.link_stats).to_json()


@pytest.fixture(scope="module")
def log_path(tmp_path_factory: pytest.TempPathFactory, mission: SyntheticMission, live_summary: dict) -> Path:
    path = tmp_path_factory.mktemp("replay") / "run.mcap"
    with FlightLog(path, mission.scenario, POLICY, ["agrifleet", "fly"]) as log:
        mission.play(log)
        log.summary(live_summary)
    return path


def worse_radio(scenario: Scenario, threshold_dbm: float) -> Scenario:
    text = scenario.source_text.replace("rx_threshold_dbm = -60.0", f"rx_threshold_dbm = {threshold_dbm}")
    assert text != scenario.source_text
    return parse_scenario(text, where="worse radio")


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    status = main(["replay", *argv])
    out, err = capsys.readouterr()
    return status, out, err


def test_replay_summary_equals_the_live_summary(log_path: Path, live_summary: dict) -> None:
    contents = read_log(log_path)
    assert replay_summary(contents).to_json() == live_summary
    assert live_summary["completion_steps"] is not None and live_summary["collection_rate"] == 1.0


def test_replay_json_prints_the_fly_json_keys_and_values(log_path: Path, live_summary: dict,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    status, out, _ = run_cli(capsys, str(log_path), "--json")
    assert status == 0
    printed = json.loads(out)
    for key in ("collection_rate", "completion_steps", "energy_kj", "lost_vehicles", "shield_interventions",
                "tick_lateness_ms", "link", "sensors", "vehicles", "result"):
        assert printed[key] == live_summary[key]


def test_text_summary_shows_vehicles_sensors_and_events(log_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, out, err = run_cli(capsys, str(log_path))
    assert status == 0 and err == ""
    assert "complete: 100 % collected" in out
    assert "UAV 2 (sysid 3)" in out and "sensor 14" in out and "preflight UAV 0" in out
    assert "setpoints 10.0 Hz" in out and "frames_rx" in out
    assert "MAVLink (from the logged frames)" in out and "0 gaps > 1.5 s" in out


def test_rescore_with_the_same_scenario_reproduces_the_log(log_path: Path, live_summary: dict) -> None:
    contents = read_log(log_path)
    result = rescore(contents, contents.scenario)
    assert result.reproduces_log
    assert result.summary.to_json() == live_summary


def test_rescore_with_a_worse_radio_collects_less(log_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    contents = read_log(log_path)
    worse = worse_radio(contents.scenario, -50.0)
    result = rescore(contents, worse)
    assert not result.reproduces_log
    assert result.summary.collection_rate < replay_summary(contents).collection_rate
    assert result.summary.completion_steps is None
    # energy comes from the measured speeds only, so a radio change leaves it alone
    assert result.summary.energy_kj == replay_summary(contents).energy_kj


def test_rescore_cli_prints_old_and_new(log_path: Path, tmp_path: Path, benchmark: Scenario,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    worse = tmp_path / "worse.toml"
    worse.write_text(benchmark.source_text.replace("rx_threshold_dbm = -60.0", "rx_threshold_dbm = -50.0"))
    status, out, _ = run_cli(capsys, str(log_path), "--rescore", str(worse))
    assert status == 0
    assert "logged" in out and "re-scored" in out and "reproduces the logged figures: yes" in out
    status, out, _ = run_cli(capsys, str(log_path), "--rescore", str(worse), "--json")
    figures = json.loads(out)
    assert figures["rescored"]["collection_rate"] < figures["logged"]["collection_rate"] == 1.0


def test_rescore_rejects_a_different_layout(log_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, _, err = run_cli(capsys, str(log_path), "--rescore", str(ROOT / "scenarios" / "large.toml"))
    assert status == 2 and "sensors" in err and "Traceback" not in err


def test_lost_vehicle_is_in_the_summary(benchmark: Scenario, tmp_path: Path) -> None:
    lost = synthetic_mission(benchmark, max_steps=80, lose_vehicle_at=(1, 40))
    with FlightLog(tmp_path / "lost.mcap", benchmark, POLICY, []) as log:
        lost.play(log)
    summary = replay_summary(read_log(tmp_path / "lost.mcap"))
    assert summary.lost_vehicles == [1]
    assert summary.vehicles[1].ticks == 40 and summary.vehicles[1].lost
    assert "lost UAV 1" in summary.result


def test_mavlink_statistics_count_heartbeat_gaps_and_setpoint_rate(benchmark: Scenario, tmp_path: Path) -> None:
    mission = synthetic_mission(benchmark, max_steps=100)
    # drop UAV 0's HEARTBEATs at steps 30 and 40 (mission time 15.0 and 16.0 s): one 3 s gap
    dropped = [i for i, (kind, p) in enumerate(mission.items)
               if kind == "mavlink" and p[0] == 0 and p[1] == "rx" and p[2][7] == 0 and 14.9 < p[3] < 16.1]
    assert len(dropped) == 2
    mission.items = [item for i, item in enumerate(mission.items) if i not in dropped]
    with FlightLog(tmp_path / "gaps.mcap", benchmark, POLICY, []) as log:
        mission.play(log)
    stats = mavlink_statistics(read_log(tmp_path / "gaps.mcap"))
    assert stats["0"]["heartbeats"] == 8 and stats["1"]["heartbeats"] == 10
    assert stats["0"]["heartbeat_gaps"] == 1 and stats["0"]["max_heartbeat_gap_s"] == pytest.approx(3.0, abs=0.01)
    assert stats["1"]["heartbeat_gaps"] == 0
    assert stats["2"]["setpoints_sent"] == 100 and stats["2"]["setpoint_rate_hz"] == pytest.approx(10.0, rel=0.01)
    assert stats["2"]["messages_rx"] == {"GLOBAL_POSITION_INT": 100, "HEARTBEAT": 10}


def test_tlog_export_reads_back_in_pymavlink(log_path: Path, tmp_path: Path, mission: SyntheticMission,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    tlog = tmp_path / "run.tlog"
    status, _, err = run_cli(capsys, str(log_path), "--export-tlog", str(tlog))
    assert status == 0 and "MAVLink frames" in err
    connection = mavutil.mavlink_connection(str(tlog))
    names: Counter[str] = Counter()
    while (message := connection.recv_match()) is not None:
        names[message.get_type()] += 1
    connection.close()
    assert sum(names.values()) == len(mission.of("mavlink"))
    assert names["SET_POSITION_TARGET_LOCAL_NED"] == len(mission.ticks)
    assert names["HEARTBEAT"] > 0 and names["GLOBAL_POSITION_INT"] == len(mission.ticks)


def test_tlog_export_of_a_log_without_frames_says_why(tmp_path: Path, mission: SyntheticMission,
                                                    live_summary: dict, capsys: pytest.CaptureFixture[str]) -> None:
    """item 11: a --backend mavsdk flight logs no MAVLink frames (MAVSDK owns the link); the
    export says so instead of writing an empty .tlog."""
    path = tmp_path / "mavsdk.mcap"
    without_frames = SyntheticMission(mission.scenario, [i for i in mission.items if i[0] != "mavlink"])
    with FlightLog(path, mission.scenario, POLICY, ["agrifleet", "fly", "--backend", "mavsdk"]) as log:
        without_frames.play(log)
        log.summary(live_summary)
    tlog = tmp_path / "run.tlog"
    status, _, err = run_cli(capsys, str(path), "--export-tlog", str(tlog))
    assert status != 0 and "no MAVLink frames" in err and "--backend mavsdk" in err
    assert not tlog.exists()


def test_csv_export_writes_one_file_per_channel(log_path: Path, tmp_path: Path, mission: SyntheticMission,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    out_dir = tmp_path / "csv"
    status, _, _ = run_cli(capsys, str(log_path), "--export-csv", str(out_dir))
    assert status == 0
    contents = read_log(log_path)
    assert len(list(out_dir.glob("*.csv"))) == len(contents.channels)
    with open(out_dir / "uav0_telemetry.csv") as stream:
        rows = list(csv.DictReader(stream))
    ticks = [t for t in mission.ticks if t.vehicle == 0]
    assert len(rows) == len(ticks)
    assert float(rows[5]["xy_m.0"]) == ticks[5].xy_m[0] and rows[5]["mode"] == "OFFBOARD"
    with open(out_dir / "uav0_mavlink_tx.csv") as stream:
        tx = list(csv.DictReader(stream))
    assert len(tx) == len(ticks) and tx[0]["name"] == "SET_POSITION_TARGET_LOCAL_NED"


def test_plot_writes_one_figure(log_path: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "mission.png"
    status, _, _ = run_cli(capsys, str(log_path), "--plot", str(png), "--json")
    assert status == 0
    height, width, _ = matplotlib.image.imread(png).shape
    assert width > 1200 and height > 700


def test_zero_byte_random_and_header_only_files_give_clear_errors(log_path: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    noise = tmp_path / "noise.mcap"
    noise.write_bytes(os.urandom(4096))
    stub = tmp_path / "stub.mcap"
    stub.write_bytes(log_path.read_bytes()[:40])
    expected = {empty: "empty", noise: "starts with", stub: "before its scenario metadata",
                tmp_path / "missing.mcap": "cannot read"}
    for path, words in expected.items():
        status, out, err = run_cli(capsys, str(path))
        assert status == 2 and words in err and "Traceback" not in err, (path, err)
        assert out == ""


def test_truncated_file_is_read_as_far_as_it_goes(log_path: Path, tmp_path: Path, mission: SyntheticMission,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    data = log_path.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) // 2])
    status, out, err = run_cli(capsys, str(torn))
    assert status == 1
    assert "is incomplete: it stops at byte" in err and "--salvage" in err and "Traceback" not in err
    assert "mission benchmark-10mb" in out
    contents = read_log(torn)
    assert 0 < len(contents.ticks) < len(mission.ticks)
    assert contents.ticks == mission.ticks[: len(contents.ticks)]

    fixed = tmp_path / "fixed.mcap"
    status, _, err = run_cli(capsys, str(torn), "--salvage", "-o", str(fixed))
    assert status == 0 and "salvaged" in err
    again = read_log(fixed)
    assert again.recovery.complete and again.ticks == contents.ticks
    status, _, _ = run_cli(capsys, str(fixed))
    assert status == 0


def test_salvage_refuses_to_overwrite_its_input(log_path: Path) -> None:
    with pytest.raises(LogReadError, match="other than the log itself"):
        salvage(read_log(log_path), log_path)


CHILD = """
import sys, time
from sim import load_scenario
from fleet.log.flight_log import FlightLog
from tests.support.synthetic_log import synthetic_mission
scenario = load_scenario(sys.argv[1])
mission = synthetic_mission(scenario)
start = mission.ticks[0].time_s
with FlightLog(sys.argv[2], scenario, {"algorithm": "greedy"}, sys.argv) as log:
    t0 = time.monotonic()
    for kind, payload in mission.items:
        time_s = payload[3] if kind == "mavlink" else payload.time_s
        wait = (time_s - start) - (time.monotonic() - t0)
        if wait > 0:
            time.sleep(wait)
        getattr(log, {"tick": "tick", "sensors": "sensors", "event": "event", "mavlink": "mavlink"}[kind])(
            *(payload if kind == "mavlink" else (payload,)))
        if kind == "tick":
            print(payload.time_s, flush=True)
"""


def _start_mission(benchmark_path: Path, path: Path) -> tuple[subprocess.Popen[str], float]:
    """A process logging the synthetic mission in real time; returns it and the first tick's time."""
    child = subprocess.Popen([sys.executable, "-c", CHILD, str(benchmark_path), str(path)],
                             stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert child.stdout is not None
    first = float(child.stdout.readline())
    while float(child.stdout.readline()) < first + 2.5:
        pass
    return child, first


def _last_written(child: subprocess.Popen[str], first: float) -> float:
    child.wait(timeout=30)
    assert child.stdout is not None
    return max([first, *(float(line) for line in child.stdout.read().split())])


def _writer_pid(pid: int) -> int:
    children = [int(c) for task in Path(f"/proc/{pid}/task").iterdir() for c in (task / "children").read_text().split()]
    assert len(children) == 1, children
    return children[0]


def test_sigkilled_mission_still_gets_a_finished_log(tmp_path: Path, benchmark_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    child, first = _start_mission(benchmark_path, path)
    os.kill(child.pid, signal.SIGKILL)
    last_written = _last_written(child, first)
    deadline = time.monotonic() + 30.0
    while not read_log(path).recovery.complete and time.monotonic() < deadline:
        time.sleep(0.1)  # the writer process finishes the file once it sees the pipe close
    contents = read_log(path)
    assert contents.recovery.complete
    assert last_written - contents.ticks[-1].time_s <= 0.3, (last_written, contents.ticks[-1].time_s)


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="finds the writer process through /proc")
def test_sigkilled_mission_and_writer_lose_under_a_second(tmp_path: Path, benchmark_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "torn.mcap"
    child, first = _start_mission(benchmark_path, path)
    os.kill(_writer_pid(child.pid), signal.SIGKILL)
    os.kill(child.pid, signal.SIGKILL)
    last_written = _last_written(child, first)
    contents = read_log(path)
    assert not contents.recovery.complete
    assert last_written - contents.ticks[-1].time_s <= 1.0, (last_written, contents.ticks[-1].time_s)
    status, _, err = run_cli(capsys, str(path), "--salvage", "-o", str(tmp_path / "fixed.mcap"))
    assert status == 0 and "salvaged" in err
    fixed = read_log(tmp_path / "fixed.mcap")
    assert fixed.recovery.complete and fixed.ticks == contents.ticks


def test_mqtt_republish_reaches_a_subscriber(benchmark: Scenario, tmp_path: Path, mqtt_broker) -> None:  # type: ignore[no-untyped-def]
    import aiomqtt

    short = synthetic_mission(benchmark, max_steps=30)
    with FlightLog(tmp_path / "short.mcap", benchmark, POLICY, []) as log:
        short.play(log)
    contents = read_log(tmp_path / "short.mcap")
    prefix = f"replaytest{os.getpid()}"

    async def scenario() -> Counter[str]:
        seen: Counter[str] = Counter()
        async with aiomqtt.Client(mqtt_broker.host, mqtt_broker.port) as client:
            await client.subscribe(f"{prefix}/#", qos=1)

            async def listen() -> None:
                async for message in client.messages:
                    seen[str(message.topic).split("/", 1)[1]] += 1

            listener = asyncio.create_task(listen())
            await republish(contents, mqtt_broker.url, prefix, speed=50.0, say=print)
            await asyncio.sleep(0.5)
            listener.cancel()
        return seen

    seen = asyncio.run(scenario())
    assert seen["uav0/telemetry"] == 30
    assert seen["mission/progress"] >= 1 and seen["uav1/events"] >= 3 and seen["uav2/status"] >= 1


def test_exported_frames_are_named_in_ardupilots_dialect_too() -> None:
    """The CSV export names an ArduPilot-only frame (EKF_STATUS_REPORT, 193) as ArduPilot does,
    not MSG_193; a common one is unchanged."""
    from pymavlink.dialects.v20 import ardupilotmega

    from fleet.replay.export import mavlink_header

    mav = ardupilotmega.MAVLink(None, srcSystem=1, srcComponent=1)
    ekf = ardupilotmega.MAVLink_ekf_status_report_message(0x1FF, 0.1, 0.1, 0.1, 0.1, 0.0)
    heartbeat = ardupilotmega.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3)
    assert mavlink_header(ekf.pack(mav))["name"] == "EKF_STATUS_REPORT"
    assert mavlink_header(heartbeat.pack(mav))["name"] == "HEARTBEAT"
