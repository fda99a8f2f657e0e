"""`agrifleet fly` as a user runs it: a subprocess against in-process mocks."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tests.support.paths import REPO_ROOT

ROOT = REPO_ROOT
AGRIFLEET = [sys.executable, "-m", "fleet.cli.main"]
BENCHMARK = str(ROOT / "scenarios" / "benchmark-10mb.toml")


def run(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*AGRIFLEET, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def fly_usage(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str]:
    from fleet.cli.main import main

    code = main(["fly", BENCHMARK, *args])
    return code, capsys.readouterr().err


def test_connect_needs_real(capsys: pytest.CaptureFixture[str]) -> None:
    code, err = fly_usage(capsys, "--connect", "udpin://0.0.0.0:14550")
    assert code == 2 and "--real" in err


def test_bad_url_and_map_are_usage_errors(capsys: pytest.CaptureFixture[str]) -> None:
    code, err = fly_usage(capsys, "--connect", "carrier-pigeon://x", "--real", "--yes")
    assert code == 2 and "carrier-pigeon" in err
    code, err = fly_usage(capsys, "--map", "7=uav9")
    assert code == 2 and "uav0..uav2" in err


def test_speedup_is_for_mocks_only(capsys: pytest.CaptureFixture[str]) -> None:
    code, err = fly_usage(capsys, "--connect", "udpin://0.0.0.0:14550", "--real", "--yes", "--speedup", "5")
    assert code == 2 and "1x" in err


def test_map_completes_the_default_ids() -> None:
    from fleet.cli.fly import parse_system_map

    assert parse_system_map(["7=uav0"], 3) == {7: 0, 2: 1, 3: 2}
    assert parse_system_map(None, 3) is None


@pytest.mark.slow
def test_fly_json_completes_and_writes_plot_and_log(tmp_path: Path) -> None:
    plot, log = tmp_path / "map.png", tmp_path / "flight.mcap"
    # 5× as `make demo` flies: at 8× a machine busy with two CPU hogs and a second test suite
    # left the loop so many slots behind that the mission reached T_max before completing.
    r = run("fly", BENCHMARK, "--policy", "planner", "--speedup", "5", "--landing", "land", "--json",
            "--plot", str(plot), "--log", str(log))
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    for key in ("collection_rate", "completion_steps", "energy_kj", "lost_vehicles", "shield_interventions",
                "tick_lateness_ms"):
        assert key in summary
    assert summary["collection_rate"] == 1.0 and summary["lost_vehicles"] == []
    assert summary["simulation"]["collection_rate"] == 1.0
    assert set(summary["tick_lateness_ms"]) >= {"p50", "p99", "max"}
    assert plot.stat().st_size > 10_000 and log.stat().st_size > 10_000


@pytest.mark.slow
def test_ctrl_c_lands_every_vehicle_and_exits_non_zero() -> None:
    proc = subprocess.Popen([*AGRIFLEET, "fly", BENCHMARK, "--policy", "planner", "--speedup", "5", "--no-log"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.stderr is not None
    lines: list[str] = []
    deadline = time.monotonic() + 90.0
    for line in proc.stderr:
        lines.append(line)
        if "policy loop started" in line or time.monotonic() > deadline:
            break
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=90.0)
    text = "".join(lines) + err
    assert proc.returncode == 130, text
    for k in range(3):
        assert f"uav{k} landed: landed" in text
        assert f"uav{k} landing: land" in text
    assert "interrupted" in out
