"""Shared fixtures: scenarios, and a real MQTT broker (Mosquitto) for the MQTT tests."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from sim.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "scenarios"


@pytest.fixture(scope="session")
def benchmark_path() -> Path:
    return SCENARIOS / "benchmark-10mb.toml"


@pytest.fixture(scope="session")
def benchmark(benchmark_path: Path) -> Scenario:
    return load_scenario(benchmark_path)


@dataclass(frozen=True)
class Broker:
    host: str
    port: int

    @property
    def url(self) -> str:
        return f"mqtt://{self.host}:{self.port}"


def _answers(host: str, port: int, timeout: float = 0.5) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _no_broker(reason: str) -> None:
    """Skip, or fail under AGRIFLEET_REQUIRE_BROKER=1 (as `.ci/run` sets)."""
    if os.environ.get("AGRIFLEET_REQUIRE_BROKER") == "1":
        pytest.fail(reason + " (AGRIFLEET_REQUIRE_BROKER=1)")
    pytest.skip(reason)


class PrivateBroker:
    """A Mosquitto of our own on one loopback port, to stop and start under a live client."""

    def __init__(self, port: int, workdir: Path) -> None:
        binary = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
        if not Path(binary).exists():
            _no_broker("no mosquitto binary to run a private broker")
        self.binary = binary
        self.port = port
        self.conf = workdir / "mosquitto.conf"
        # No persistence: a restarted broker has forgotten every retained message.
        self.conf.write_text(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
        self._process: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"mqtt://127.0.0.1:{self.port}"

    def _launch(self) -> None:
        self._process = subprocess.Popen(
            [self.binary, "-c", str(self.conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )

    def _ready(self) -> bool:
        assert self._process is not None
        if self._process.poll() is not None:
            pytest.fail(f"mosquitto exited on start (port {self.port})")
        return _answers("127.0.0.1", self.port, timeout=0.2)

    def start_blocking(self, timeout_s: float = 10.0) -> None:
        self._launch()
        deadline = time.monotonic() + timeout_s
        while not self._ready():
            if time.monotonic() > deadline:
                pytest.fail(f"mosquitto did not answer on port {self.port}")
            time.sleep(0.025)

    async def start(self, timeout_s: float = 10.0) -> None:
        """Start without blocking the event loop (a live client shares it)."""
        import asyncio

        self._launch()
        deadline = time.monotonic() + timeout_s
        while not self._ready():
            if time.monotonic() > deadline:
                pytest.fail(f"mosquitto did not answer on port {self.port}")
            await asyncio.sleep(0.025)

    def stop(self) -> None:
        if self._process is not None and self._process.poll() is None:
            self._process.terminate()
            self._process.wait(timeout=10)


@pytest.fixture
def private_broker(tmp_path: Path) -> Iterator[PrivateBroker]:
    """A stopped private broker on a free port: `await start()`, `stop()`, start again."""
    broker = PrivateBroker(free_port(), tmp_path)
    yield broker
    broker.stop()


@pytest.fixture(scope="session")
def mqtt_broker(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Broker]:
    """127.0.0.1:1883 when it answers; else a private `mosquitto` on a free loopback port;
    else skip (or fail, under AGRIFLEET_REQUIRE_BROKER=1 as `.ci/run` sets)."""
    if _answers("127.0.0.1", 1883):
        yield Broker("127.0.0.1", 1883)
        return
    broker = PrivateBroker(free_port(), tmp_path_factory.mktemp("mosquitto"))
    broker.start_blocking()
    try:
        yield Broker("127.0.0.1", broker.port)
    finally:
        broker.stop()


def dump_toml(doc: dict) -> str:
    """Write the subset of TOML our scenario files use (top-level scalars, tables of scalars
    and arrays), so tests can build variants of a shipped scenario."""

    def value(v: object) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        if isinstance(v, float):
            return repr(v)
        return str(v)

    lines = [f"{k} = {value(v)}" for k, v in doc.items() if not isinstance(v, dict)]
    for name, table in doc.items():
        if isinstance(table, dict):
            lines.append(f"\n[{name}]")
            lines.extend(f"{k} = {value(v)}" for k, v in table.items())
    return "\n".join(lines) + "\n"


@pytest.fixture
def scenario_doc(benchmark_path: Path) -> dict:
    """The benchmark scenario as a fresh, editable dict."""
    import tomllib

    return tomllib.loads(benchmark_path.read_text())


@pytest.fixture
def write_scenario(tmp_path: Path):
    """write_scenario(doc) -> Path of a TOML file holding `doc`."""
    counter = iter(range(1_000_000))

    def write(doc: dict) -> Path:
        path = tmp_path / f"scenario-{next(counter)}.toml"
        path.write_text(dump_toml(doc))
        return path

    return write
