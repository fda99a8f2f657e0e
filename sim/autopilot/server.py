"""K mock autopilots in one process: their UDP or TCP links, injected link faults, one tick loop.

PX4 SITL's convention (UDP, the default): vehicle i (0-based) has system id i+1 and sends
from its own UDP socket to host:(base_port + i), where a client listens (`udpin`); it
answers to the address packets come from. An optional second link per vehicle goes to a
ground station. ArduPilot SITL's (`tcp=True`): vehicle i listens on TCP host:(base_port +
10·i) (5760, 5770, ... as `sim_vehicle.py -I i` opens SERIAL0) and serves every client that
connects; `open_after_s` keeps the ports closed for that long after start, as a SITL that is
still booting does. Everything runs as tasks in the caller's event loop (`async with`), or in
a loop of its own in a daemon thread (`running_in_thread`) for synchronous tests and the CLI.
"""

from __future__ import annotations

import abc
import asyncio
import contextlib
import dataclasses
import functools
import math
import random
import socket
import threading
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np

from sim.clock import ScaledClock
from sim.autopilot.faults import Faults
from sim.autopilot.frames import FrameReader, StreamFramer
from sim.autopilot.personality import StreamProfile, personality
from sim.autopilot.vehicle import MockVehicle
from sim.scenario import Scenario

RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024
"""SO_RCVBUF asked for: a burst of commands must reach the parser, not die in the kernel."""
TICK_S = 0.02
"""Physics and telemetry tick in clock seconds (50 Hz) ..."""
MIN_REAL_TICK_S = 0.004
"""... but never more often than every 4 ms of real time, so a high speedup thins the
telemetry (fewer messages per simulated second) instead of starving the CPU."""
TCP_PORT_STRIDE = 10
"""ArduPilot SITL instance i serves SERIAL0 on TCP 5760 + 10·i."""


class _FaultedLink(abc.ABC):
    """What a UDP and a TCP link share: the vehicle, its frame reader, counters, and the
    injected loss, latency and cuts applied to every frame each way."""

    def __init__(self, vehicle: MockVehicle, clock: ScaledClock, seed: int) -> None:
        self.vehicle = vehicle
        self.clock = clock
        self.reader = FrameReader()
        self.counters: Counter[str] = Counter()
        self._rng = random.Random(seed)
        self._loop: asyncio.AbstractEventLoop | None = None

    def _fault(self, direction: str) -> bool:
        """True when the injected faults swallow this frame (and count it)."""
        faults = self.vehicle.faults
        if faults.link_cut_at(self.clock.now()):
            self.counters[f"{direction}_cut"] += 1
            return True
        if faults.packet_loss > 0.0 and self._rng.random() < faults.packet_loss:
            self.counters[f"{direction}_lost"] += 1
            return True
        return False

    def _later(self, action: Callable[..., None], *args: Any) -> None:
        """Run `action` after the injected latency (now when there is none)."""
        latency = self.vehicle.faults.latency_s
        if latency > 0.0 and self._loop is not None:
            self._loop.call_later(self.clock.real_seconds(latency), action, *args)
        else:
            action(*args)

    def send(self, frame: bytes) -> None:
        if not self._open() or self._fault("tx"):
            return
        self.counters["tx"] += 1
        self._later(self._write, frame)

    def _received(self, data: bytes) -> bool:
        """Hand `data` to the vehicle unless the faults swallow it; False when they do."""
        if self._fault("rx"):
            return False
        self.counters["rx"] += 1
        self._later(self.vehicle.receive, data, self)
        return True

    @abc.abstractmethod
    def _open(self) -> bool:
        """Whether the transport can carry a frame now."""

    @abc.abstractmethod
    def _write(self, frame: bytes) -> None:
        """Put one frame on the transport (after the injected latency)."""


class UdpLink(_FaultedLink, asyncio.DatagramProtocol):
    """One vehicle's socket to one peer."""

    def __init__(self, vehicle: MockVehicle, peer: tuple[str, int], clock: ScaledClock, seed: int) -> None:
        super().__init__(vehicle, clock, seed)
        self.peer = peer
        self.transport: asyncio.DatagramTransport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self._loop = asyncio.get_running_loop()

    def _open(self) -> bool:
        return self.transport is not None

    def _write(self, frame: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(frame, self.peer)

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if self._received(data):
            # Answer to wherever the client speaks from (PX4 SITL learns its partner the same way).
            self.peer = addr

    def error_received(self, exc: Exception) -> None:
        # ICMP port-unreachable while no client listens yet: normal, and not fatal.
        self.counters["socket_errors"] += 1


class TcpLink(_FaultedLink, asyncio.Protocol):
    """One client's TCP connection to one vehicle: the stream cut into frames, each then
    treated as a datagram is."""

    def __init__(self, vehicle: MockVehicle, clock: ScaledClock, seed: int) -> None:
        super().__init__(vehicle, clock, seed)
        self.transport: asyncio.Transport | None = None
        self._framer = StreamFramer()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]
        self._loop = asyncio.get_running_loop()
        self.vehicle.links.append(self)

    def connection_lost(self, exc: Exception | None) -> None:
        if self in self.vehicle.links:
            self.vehicle.links.remove(self)
        self.transport = None

    def _open(self) -> bool:
        return self.transport is not None

    def _write(self, frame: bytes) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.write(frame)

    def data_received(self, data: bytes) -> None:
        for frame in self._framer.feed(data):
            self._received(frame)


@dataclass
class TickStats:
    """How well the tick loop keeps its deadlines (for the benchmark)."""

    ticks: int = 0
    late_ticks: int = 0
    """Ticks that started more than one tick period late."""
    lateness_sum_s: float = 0.0
    lateness_max_s: float = 0.0


class MockFleet:
    """K simulated autopilots speaking MAVLink 2 over UDP (see the module docstring)."""

    def __init__(
        self,
        scenario: Scenario,
        autopilot: str = "px4",
        num_vehicles: int | None = None,
        base_port: int = 14540,
        host: str = "127.0.0.1",
        gcs: tuple[str, int] | None = None,
        clock: ScaledClock | None = None,
        faults: dict[int, Faults] | None = None,
        tcp: bool = False,
        open_after_s: float = 0.0,
        ekf_startup_s: float | None = None,
        first_vehicle: int = 0,
        stream_profile: StreamProfile = "default",
    ) -> None:
        """`tcp`: serve ArduPilot SITL's TCP ports instead of sending UDP; `open_after_s`
        (clock seconds, TCP only): open them that late; `ekf_startup_s`: seconds from boot
        until the estimator is ready (default: the personality's); `first_vehicle`: these
        mocks are the scenario's vehicles first_vehicle, first_vehicle + 1, … (their start
        points), with system ids 1..K all the same: a fleet larger than MAVLink's 8-bit id
        space runs as several such shards, each its own id space on its own ports;
        `stream_profile` 'sitl': a PX4 streams from boot all that PX4 SITL sends on its API
        port (~220 frames/s, `personality.SITL_API_PORT_RATES_HZ`) instead of the mock's
        modest default set."""
        count = scenario.num_uavs if num_vehicles is None else num_vehicles
        if not 1 <= count <= 250:
            raise ValueError(f"num_vehicles must be 1..250 (MAVLink system ids), got {count}")
        if first_vehicle < 0:
            raise ValueError(f"first_vehicle must be >= 0, got {first_vehicle}")
        self.tcp = tcp
        self.base_port = base_port
        if not (1 <= base_port and self.port_of(count - 1) <= 65535):
            raise ValueError(f"base_port {base_port} + {count} vehicles leaves the port range")
        if not (math.isfinite(open_after_s) and open_after_s >= 0.0) or (open_after_s > 0.0 and not tcp):
            raise ValueError(f"open_after_s must be >= 0 and is for TCP only, got {open_after_s!r}")
        if ekf_startup_s is not None and not (math.isfinite(ekf_startup_s) and ekf_startup_s >= 0.0):
            raise ValueError(f"ekf_startup_s must be finite and >= 0, got {ekf_startup_s!r}")
        self.open_after_s = open_after_s
        faults = dict(faults or {})
        for i in faults:
            if not 0 <= i < count:
                raise ValueError(f"faults given for vehicle {i}, but there are vehicles 0..{count - 1}")
        self.scenario = _starts_from(scenario, first_vehicle, count)
        self.personality = personality(autopilot)
        if ekf_startup_s is not None:
            self.personality = dataclasses.replace(self.personality, estimator_ready_s=ekf_startup_s)
        if stream_profile != "default":
            if self.personality.streams_on_request:
                raise ValueError(f"stream_profile {stream_profile!r}: {autopilot} streams only what a client asks for")
            self.personality = dataclasses.replace(self.personality, stream_profile=stream_profile)
        self.host = host
        self.gcs = gcs
        self.clock = clock if clock is not None else ScaledClock(1.0)
        self.tick_s = max(TICK_S, MIN_REAL_TICK_S * self.clock.speedup)
        self.vehicles = [
            MockVehicle(i, self.scenario, self.personality, self.clock, faults.get(i, Faults())) for i in range(count)
        ]
        self.tick_stats = TickStats()
        self._transports: list[asyncio.BaseTransport] = []
        self._servers: list[asyncio.Server] = []
        self._tasks: list[asyncio.Task[None]] = []

    def set_faults(self, index: int, faults: Faults) -> None:
        """Replace vehicle `index`'s faults now; safe from any thread (one reference store)."""
        self.vehicles[index].faults = faults

    def port_of(self, index: int) -> int:
        """Vehicle `index`'s client port (UDP, where the client listens) or server port (TCP)."""
        return self.base_port + (TCP_PORT_STRIDE * index if self.tcp else index)

    async def __aenter__(self) -> MockFleet:
        loop = asyncio.get_running_loop()
        try:
            if self.tcp and self.open_after_s == 0.0:
                await self._open_tcp()
            for vehicle in self.vehicles:
                peers = [] if self.tcp else [(self.host, self.port_of(vehicle.index))]
                if self.gcs is not None:
                    peers.append(self.gcs)
                for k, peer in enumerate(peers):
                    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER_BYTES)
                    sock.bind((self.host if k == 0 else _bind_address_for(peer[0]), 0))
                    sock.setblocking(False)
                    link = UdpLink(vehicle, peer, self.clock, seed=vehicle.system_id * 7919 + k)
                    transport, _ = await loop.create_datagram_endpoint(functools.partial(_same, link), sock=sock)
                    self._transports.append(transport)
                    vehicle.links.append(link)
        except BaseException:
            self._close()
            raise
        self._tasks.append(asyncio.create_task(self._run(), name="mock-autopilot-ticks"))
        if self.tcp and self.open_after_s > 0.0:
            self._tasks.append(asyncio.create_task(self._open_tcp_later(), name="mock-autopilot-tcp"))
        return self

    async def _open_tcp(self) -> None:
        loop = asyncio.get_running_loop()
        for vehicle in self.vehicles:
            connect = functools.partial(self._tcp_link, vehicle)
            self._servers.append(await loop.create_server(connect, self.host, self.port_of(vehicle.index)))

    def _tcp_link(self, vehicle: MockVehicle) -> TcpLink:
        """A new client connected to `vehicle`'s port: its own link (and loss draws)."""
        return TcpLink(vehicle, self.clock, seed=vehicle.system_id * 7919 + len(vehicle.links))

    async def _open_tcp_later(self) -> None:
        await self.clock.sleep_until(self.vehicles[0].boot_s + self.open_after_s)
        await self._open_tcp()

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        for task in self._tasks:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks.clear()
        servers = list(self._servers)
        self._close()
        for server in servers:
            await server.wait_closed()

    def _close(self) -> None:
        for server in self._servers:
            server.close()
        self._servers.clear()
        for transport in self._transports:
            transport.close()
        self._transports.clear()
        for vehicle in self.vehicles:
            for link in list(vehicle.links):
                if isinstance(link, TcpLink) and link.transport is not None:
                    link.transport.close()
            vehicle.links.clear()

    async def _run(self) -> None:
        clock, stats = self.clock, self.tick_stats
        deadline = clock.now()
        while True:
            deadline += self.tick_s
            await clock.sleep_until(deadline)
            now = clock.now()
            lateness = max(now - deadline, 0.0)
            stats.ticks += 1
            stats.lateness_sum_s += lateness
            stats.lateness_max_s = max(stats.lateness_max_s, lateness)
            if lateness > self.tick_s:
                stats.late_ticks += 1
                # Fallen behind: restart the schedule from now rather than run a burst of ticks.
                deadline = now
            for vehicle in self.vehicles:
                vehicle.tick(now)

    @contextlib.contextmanager
    def running_in_thread(self) -> Iterator[MockFleet]:
        """Run the fleet in its own event loop in a daemon thread for the `with` block."""
        started = threading.Event()
        failure: list[BaseException] = []
        holder: dict[str, object] = {}

        async def main() -> None:
            stop = asyncio.Event()
            holder["loop"], holder["stop"] = asyncio.get_running_loop(), stop
            async with self:
                started.set()
                await stop.wait()

        def run() -> None:
            try:
                asyncio.run(main())
            except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
                failure.append(exc)
            finally:
                started.set()

        thread = threading.Thread(target=run, name="mock-autopilots", daemon=True)
        thread.start()
        started.wait()
        if failure:
            raise failure[0]
        try:
            yield self
        finally:
            loop, stop = holder["loop"], holder["stop"]
            assert isinstance(loop, asyncio.AbstractEventLoop) and isinstance(stop, asyncio.Event)
            loop.call_soon_threadsafe(stop.set)
            thread.join(timeout=10.0)
            if failure:
                raise failure[0]


def _same(link: UdpLink) -> UdpLink:
    """The protocol factory of a datagram endpoint whose protocol already exists."""
    return link


def _bind_address_for(peer_host: str) -> str:
    """Loopback for a ground station on this machine, every interface for one elsewhere."""
    return "127.0.0.1" if peer_host.startswith("127.") or peer_host == "localhost" else "0.0.0.0"


def _starts_from(scenario: Scenario, first: int, count: int) -> Scenario:
    """The scenario with the start points of its vehicles first..first+count-1 (on the grid of
    `_with_more_starts` past the ones it lists) as vehicles 0..count-1."""
    total = first + count
    wide = scenario if total <= scenario.num_uavs else _with_more_starts(scenario, total)
    if first == 0:
        return wide  # vehicle i is the scenario's vehicle i already
    return dataclasses.replace(wide, uav_start_xy_m=wide.uav_start_xy_m[first:total],
                               uav_start_heading_rad=wide.uav_start_heading_rad[first:total])


def _with_more_starts(scenario: Scenario, count: int) -> Scenario:
    """A scenario with start points for `count` vehicles (more than it lists): the extra ones
    on a grid d_safe·2 apart from the field's corner, so tests can run 20 mocks on any field."""
    spacing = max(2.0 * scenario.flight.safe_distance_m, 5.0)
    per_row = max(1, int(scenario.field_size_m // spacing))
    extra = [
        ((k % per_row) * spacing + spacing / 2, (k // per_row) * spacing + spacing / 2)
        for k in range(count - scenario.num_uavs)
    ]
    starts = np.vstack([scenario.uav_start_xy_m, np.asarray(extra, dtype=np.float64)])
    headings = np.concatenate([scenario.uav_start_heading_rad, np.zeros(len(extra))])
    return dataclasses.replace(scenario, uav_start_xy_m=starts, uav_start_heading_rad=headings)
