"""MQTT for a running mission: a digest of every vehicle, operator commands, and the
manager's own status, published through one aiomqtt connection that never holds up the
mission (SPEC §6).

Topic tree (PREFIX is `fleet` unless the manager was given another prefix, which may have
several levels such as `farm3/fleet`; vehicles are named `uav0`, `uav1`, … after their
index k in the scenario):

=============================  ===  ========  ==============================================
topic                          QoS  retained  payload
=============================  ===  ========  ==============================================
PREFIX/manager/status          1    yes       `online` while the manager runs; `offline` on
                                              a clean exit, and (Last Will) when the manager
                                              dies or its connection drops
PREFIX/{vehicle}/status        1    yes       `online`, `offline` or `lost` (silent ≥ 2 s);
                                              on a clean exit a vehicle still `online` becomes
                                              `offline`, `lost` stays `lost`
PREFIX/{vehicle}/telemetry     0    no        JSON object, one per policy tick the manager
                                              forwards (≥ 2 Hz); see `tick_digest` below
PREFIX/{vehicle}/events        1    no        JSON object, one per mission event
                                              (`fleet.records.records.MissionEvent` fields: time_s,
                                              kind, message, vehicle, level, data)
PREFIX/mission/progress        1    yes       JSON object: the latest progress, see
                                              `progress_digest` below
PREFIX/cmd                     1    never     operator → manager: JSON command (below)
PREFIX/cmd/reply               1    no        manager → operator: JSON reply (below)
=============================  ===  ========  ==============================================

The status topics carry the bare word (`online`, not `"online"`), so `mosquitto_sub -v -t
'fleet/#'` reads plainly; everything else is compact UTF-8 JSON, with NaN/∞ sent as null.
A retained vehicle status is only current while PREFIX/manager/status is `online`: a killed
manager leaves its vehicles' last statuses behind.

Telemetry (from `tick_digest`, one policy tick of one vehicle): `step`, `time_s` (mission
clock), `x_m`, `y_m` (field frame: x east, y north), `altitude_m` (above home),
`speed_mps`, `heading_rad` (field frame, from +x counter-clockwise), `battery_pct`, `mode`,
`setpoint_ned_mps` [n, e, d] as sent after the shield, `shield` (why the shield changed the
setpoint, or null), `safety_flag`, `collected_bits` (this vehicle's total), `energy_j`,
`lateness_ms` (how late the tick started).

Progress (from `progress_digest`, after a mission step): `step`, `time_s`,
`collected_fraction` (0…1 of all the field's data), `remaining_bits` (per sensor, in the
scenario's order), `complete` (true once every sensor is empty), `lost` (names of the
vehicles marked lost).

Commands, published (not retained) on PREFIX/cmd::

    {"id": "op-17", "action": "land", "vehicle": "uav1"}

`action` is one of hold, land, rtl, abort; `vehicle` names one vehicle, or is "all" or
omitted for every vehicle; `id` is any non-empty string and comes back in the reply. No
other fields are accepted: a misspelt `vehicle` must not turn into "every vehicle"::

    {"id": "op-17", "ok": true, "message": "uav1 landing", "action": "land", "vehicle": "uav1"}

A command that cannot be carried out (bad JSON, unknown action or vehicle, missing id, a
retained command) gets `"ok": false` with a message saying what is wrong; `id`, `action`
and `vehicle` then echo whatever the request had (null when absent).

QoS 1 is "at least once": the broker may deliver a command twice, and an operator's tool may
publish it again while waiting for the answer. A command runs once per id: a valid command
whose id was already received (of the last RECENT_COMMAND_IDS) is not run again and gets no
second reply; the first one's reply answers it. Give every new command a new id.

From a laptop on the same network::

    mosquitto_sub -h BROKER -v -t 'fleet/#'
    mosquitto_pub -h BROKER -q 1 -t fleet/cmd -m '{"id": "op-1", "action": "hold"}'

The broker going away never stops the mission: calls only queue (bounded) and return;
telemetry is dropped while disconnected (counted in `stats`); events and replies wait in
the queue; retained state (manager, vehicle statuses, progress) is re-published on every
(re)connect; the connection is retried with exponential backoff (0.5 s doubling to 5 s).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import secrets
import sys
import time
from collections import OrderedDict, deque
from collections.abc import AsyncIterator, Callable, Iterable, Mapping
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import aiomqtt

from fleet.mqtt.protocol import (
    COMMAND_ACTIONS,
    VEHICLE_STATUSES,
    Command,
    MqttUrl,
    MqttUrlError,
    OperatorCommandError,
    Topics,
    VehicleStatus,
    check_prefix,
    check_topic_level,
    command_reply,
    encode_json,
    parse_command,
    parse_mqtt_url,
    progress_digest,
    rejection_reply,
    tick_digest,
)

__all__ = [
    "COMMAND_ACTIONS",
    "VEHICLE_STATUSES",
    "Command",
    "MqttTelemetry",
    "MqttUrl",
    "MqttUrlError",
    "TelemetryStats",
    "VehicleStatus",
    "parse_mqtt_url",
    "progress_digest",
    "tick_digest",
]

Logger = Callable[[str], object] | logging.Logger

ONLINE = b"online"
OFFLINE = b"offline"
BROKER_TIMEOUT_S = 5.0
"""How long a connect, subscribe or QoS 1 acknowledgement may take before the connection
counts as lost."""
MAX_PENDING_COMMANDS = 64
RECENT_COMMAND_IDS = 1024
"""How many received command ids are remembered, so that a redelivered command runs once."""
"""Commands not yet taken by the manager; beyond this an operator is told the manager is busy."""


@dataclass(frozen=True)
class TelemetryStats:
    published: int
    """Messages the broker accepted (QoS 0: written to the socket; QoS 1: acknowledged)."""
    dropped: int
    """Messages given up: telemetry while disconnected, and the oldest when a queue is full."""
    reconnects: int
    """Successful connections after the broker was lost (the first connection is not one)."""


@dataclass(frozen=True)
class _Outgoing:
    topic: str
    payload: bytes
    qos: int


def _stderr(message: str) -> None:
    # stderr, so `agrifleet fly --json` keeps stdout to its one JSON object.
    print(message, file=sys.stderr, flush=True)


def _reason(exc: BaseException) -> str:
    """Why the connection failed, in words: aiomqtt wraps the cause, and paho reports a
    socket closed under it as the unhelpful 'Unspecified error' (code 128)."""
    cause = exc.__cause__ or exc
    if isinstance(cause, aiomqtt.MqttCodeError) and getattr(cause.rc, "value", cause.rc) == 128:
        return "connection closed"
    return str(cause) or type(cause).__name__


class MqttTelemetry:
    """The mission's MQTT publisher and command listener, as an async context manager.

    `url` None turns MQTT off: every method is then a no-op (arguments are still checked).
    `vehicles` (or `set_vehicles`) are the names commands may address. Publishing methods
    are plain functions that queue and return at once; call them from the event loop's
    thread. Entering does not wait for the broker: MQTT joins when the broker answers.
    """

    def __init__(
        self,
        url: str | None,
        prefix: str = "fleet",
        client_id: str | None = None,
        logger: Logger | None = None,
        *,
        vehicles: Iterable[str] = (),
        keepalive_s: int = 10,
        backoff_initial_s: float = 0.5,
        backoff_max_s: float = 5.0,
        queue_size: int = 1000,
        close_timeout_s: float = 2.0,
    ) -> None:
        self._url: MqttUrl | None = parse_mqtt_url(url) if url is not None else None
        self._topics = Topics(check_prefix(prefix))
        self._client_id = client_id or f"agrifleet-{os.getpid()}-{secrets.token_hex(3)}"
        self._logger: Logger = logger if logger is not None else _stderr
        if keepalive_s < 1:
            raise ValueError(f"MQTT keepalive_s must be ≥ 1 s, got {keepalive_s}")
        if not 0.0 < backoff_initial_s <= backoff_max_s:
            raise ValueError(f"MQTT backoff needs 0 < initial ≤ max, got {backoff_initial_s}, {backoff_max_s}")
        if queue_size < 1:
            raise ValueError(f"MQTT queue_size must be ≥ 1, got {queue_size}")
        self._keepalive_s = int(keepalive_s)
        self._backoff_initial_s = backoff_initial_s
        self._backoff_max_s = backoff_max_s
        self._queue_size = queue_size
        self._close_timeout_s = close_timeout_s
        self._known_vehicles: frozenset[str] = frozenset()
        self.set_vehicles(vehicles)

        # Latest value per retained topic, re-sent on every connect; `_dirty` are those not
        # yet on the broker, in the order they were set.
        self._retained: dict[str, bytes] = {self._topics.manager_status: ONLINE}
        self._dirty: dict[str, None] = {}
        self._vehicle_status: dict[str, VehicleStatus] = {}
        self._reliable: deque[_Outgoing] = deque()
        self._telemetry: deque[_Outgoing] = deque()
        self._wake = asyncio.Event()
        self._idle = asyncio.Event()
        self._connected = asyncio.Event()
        self._closing = asyncio.Event()
        self._commands: asyncio.Queue[Command | None] = asyncio.Queue()
        self._received_ids: OrderedDict[str, None] = OrderedDict()
        self._runner: asyncio.Task[None] | None = None

        self._published = 0
        self._dropped = 0
        self._reconnects = 0
        self._dropped_at_loss = 0
        self._ever_connected = False
        self._closed_cleanly = False
        self._down_since: float | None = None

    # --- lifecycle -------------------------------------------------------------------

    @property
    def enabled(self) -> bool:
        return self._url is not None

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    @property
    def stats(self) -> TelemetryStats:
        return TelemetryStats(self._published, self._dropped, self._reconnects)

    async def __aenter__(self) -> MqttTelemetry:
        if self._url is None:
            self._say("MQTT is off (no --mqtt URL)")
            return self
        self._runner = asyncio.create_task(self._run(self._url), name="mqtt-telemetry")
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._commands.put_nowait(None)
        if self._runner is None:
            return
        for name, status in self._vehicle_status.items():
            # Nothing watches a vehicle once the manager has gone.
            self._set_retained(self._topics.vehicle_status(name), OFFLINE if status == "online" else status.encode())
        self._closing.set()
        self._wake.set()
        try:
            await asyncio.wait({self._runner}, timeout=self._close_timeout_s)
        finally:
            # Also when this exit is itself cancelled (a second Ctrl-C): never leave it running.
            self._runner.cancel()
        await asyncio.wait({self._runner})
        if not self._closed_cleanly:
            self._say("MQTT broker not reachable at exit: the final statuses were not published", warning=True)

    async def wait_connected(self, timeout_s: float) -> bool:
        """Whether the broker connection is up within `timeout_s` (False when MQTT is off)."""
        if not self.enabled:
            return False
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self._connected.wait(), timeout_s)
        return self.connected

    async def flush(self, timeout_s: float) -> bool:
        """Whether everything queued reached the broker within `timeout_s`."""
        if not self.enabled:
            return True
        with contextlib.suppress(asyncio.TimeoutError):
            await asyncio.wait_for(self._wait_flushed(), timeout_s)
            return True
        return False

    async def _wait_flushed(self) -> None:
        while not (self.connected and self._idle.is_set()):
            await self._connected.wait()
            await self._idle.wait()

    def set_vehicles(self, names: Iterable[str]) -> None:
        """The vehicle names commands may address (replaces any earlier set)."""
        self._known_vehicles = frozenset(check_topic_level(n, "vehicle name") for n in names)

    # --- what the mission publishes ---------------------------------------------------

    def vehicle_telemetry(self, name: str, payload: Mapping[str, Any]) -> None:
        """One telemetry message (QoS 0), dropped while the broker is away."""
        topic = self._topics.vehicle_telemetry(check_topic_level(name, "vehicle name"))
        data = encode_json(payload, topic)
        if not self.enabled:
            return
        if not self.connected:
            self._dropped += 1
            return
        self._enqueue(self._telemetry, _Outgoing(topic, data, 0))

    def vehicle_status(self, name: str, status: VehicleStatus) -> None:
        """The vehicle's retained status: online, offline or lost."""
        topic = self._topics.vehicle_status(check_topic_level(name, "vehicle name"))
        if status not in VEHICLE_STATUSES:
            raise ValueError(f"vehicle status for {name} must be one of {', '.join(VEHICLE_STATUSES)}, got {status!r}")
        if not self.enabled:
            return
        self._vehicle_status[name] = status
        self._set_retained(topic, status.encode())

    def vehicle_event(self, name: str, payload: Mapping[str, Any]) -> None:
        """One mission event for a vehicle (QoS 1); queued while the broker is away."""
        topic = self._topics.vehicle_events(check_topic_level(name, "vehicle name"))
        data = encode_json(payload, topic)
        if self.enabled:
            self._enqueue(self._reliable, _Outgoing(topic, data, 1))

    def mission_progress(self, payload: Mapping[str, Any]) -> None:
        """The mission's retained progress (QoS 1); only the latest is kept."""
        data = encode_json(payload, self._topics.mission_progress)
        if self.enabled:
            self._set_retained(self._topics.mission_progress, data)

    # --- commands ---------------------------------------------------------------------

    async def commands(self) -> AsyncIterator[Command]:
        """Valid operator commands as they arrive, until this context closes (at once when
        MQTT is off). Malformed ones never get here: they are answered ok=false."""
        if not self.enabled:
            return
        while True:
            command = await self._commands.get()
            if command is None:
                self._commands.put_nowait(None)  # so any other iterator ends too
                return
            yield command

    async def reply(self, command: Command, ok: bool, message: str) -> None:
        """Answer `command` on PREFIX/cmd/reply with its id (queued, never waits for the broker)."""
        if self.enabled:
            self._queue_reply(command_reply(command, ok, message))

    def _queue_reply(self, payload: dict[str, Any]) -> None:
        topic = self._topics.command_reply
        self._enqueue(self._reliable, _Outgoing(topic, encode_json(payload, topic), 1))

    def _handle_command(self, message: aiomqtt.Message) -> None:
        raw = message.payload
        payload = bytes(raw) if isinstance(raw, (bytes, bytearray)) else str(raw or "").encode()
        try:
            command = parse_command(payload, self._known_vehicles)
            if message.retain:
                # A retained command would fire again on every reconnect.
                raise OperatorCommandError(
                    "retained command ignored: publish commands with retain off",
                    command.id,
                    command.action,
                    command.vehicle,
                )
            if self._commands.qsize() >= MAX_PENDING_COMMANDS:
                raise OperatorCommandError(
                    f"manager busy: {MAX_PENDING_COMMANDS} commands already waiting",
                    command.id,
                    command.action,
                    command.vehicle,
                )
        except OperatorCommandError as exc:
            self._queue_reply(rejection_reply(exc))
            return
        if command.id in self._received_ids:
            self._say(f"MQTT command {command.id!r} received again (a QoS 1 redelivery or a repeat): it runs once")
            return
        self._received_ids[command.id] = None
        if len(self._received_ids) > RECENT_COMMAND_IDS:
            self._received_ids.popitem(last=False)
        self._commands.put_nowait(command)

    # --- the queues -------------------------------------------------------------------

    def _enqueue(self, queue: deque[_Outgoing], item: _Outgoing) -> None:
        if len(queue) >= self._queue_size:
            queue.popleft()
            self._dropped += 1
        queue.append(item)
        self._idle.clear()
        self._wake.set()

    def _set_retained(self, topic: str, payload: bytes) -> None:
        self._retained[topic] = payload
        self._dirty[topic] = None
        self._idle.clear()
        self._wake.set()

    async def _send(self, client: aiomqtt.Client) -> None:
        """Publish what is queued, retained state first; return once drained after close."""
        while True:
            if self._dirty:
                topic = next(iter(self._dirty))
                del self._dirty[topic]
                payload = self._retained[topic]
                try:
                    await client.publish(topic, payload, qos=1, retain=True)
                except BaseException:
                    self._dirty.setdefault(topic, None)
                    raise
            elif self._reliable:
                item = self._reliable.popleft()
                try:
                    await client.publish(item.topic, item.payload, qos=item.qos)
                except BaseException:
                    self._reliable.appendleft(item)
                    raise
            elif self._telemetry:
                item = self._telemetry.popleft()
                try:
                    await client.publish(item.topic, item.payload, qos=item.qos)
                except BaseException:
                    self._dropped += 1
                    raise
            elif self._closing.is_set():
                return
            else:
                self._idle.set()
                self._wake.clear()
                await self._wake.wait()
                continue
            self._published += 1

    # --- the connection ---------------------------------------------------------------

    async def _run(self, url: MqttUrl) -> None:
        """Connect, serve, and on any failure retry with capped exponential backoff."""
        backoff_s = self._backoff_initial_s
        started = time.monotonic()
        while not self._closing.is_set():
            try:
                client = aiomqtt.Client(
                    url.host,
                    url.port,
                    username=url.username,
                    password=url.password,
                    identifier=self._client_id,
                    will=aiomqtt.Will(self._topics.manager_status, OFFLINE, qos=1, retain=True),
                    keepalive=self._keepalive_s,
                    timeout=BROKER_TIMEOUT_S,
                )
                async with client:
                    self._announce_connected(url, started)
                    backoff_s = self._backoff_initial_s
                    await self._serve(client)
                return
            except Exception as exc:  # noqa: BLE001 — aiomqtt.MqttError mostly; nothing here may reach the mission
                self._announce_failure(url, exc)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._closing.wait(), backoff_s)
            backoff_s = min(2.0 * backoff_s, self._backoff_max_s)

    async def _serve(self, client: aiomqtt.Client) -> None:
        await client.subscribe(self._topics.command, qos=1)
        # The broker may have restarted without persistence, or fired our Last Will.
        self._dirty = dict.fromkeys(self._retained)
        self._idle.clear()
        self._connected.set()
        self._wake.set()
        receiver = asyncio.create_task(self._receive(client))
        sender = asyncio.create_task(self._send(client))
        try:
            done, _ = await asyncio.wait({receiver, sender}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            self._connected.clear()
            for task in (receiver, sender):
                task.cancel()
            await asyncio.gather(receiver, sender, return_exceptions=True)
        for task in done:
            if task.exception() is not None:
                raise task.exception()  # type: ignore[misc]
        await client.publish(self._topics.manager_status, OFFLINE, qos=1, retain=True)
        self._published += 1
        self._closed_cleanly = True

    async def _receive(self, client: aiomqtt.Client) -> None:
        async for message in client.messages:
            self._handle_command(message)

    def _announce_connected(self, url: MqttUrl, started: float) -> None:
        now = time.monotonic()
        if not self._ever_connected:
            waited = f" after {now - started:.1f} s" if self._down_since is not None else ""
            self._say(f"MQTT connected to {url.display()}{waited}, topics under {self._topics.prefix}/")
            self._ever_connected = True
        else:
            down_s = now - (self._down_since or now)
            dropped = self._dropped - self._dropped_at_loss
            self._say(f"MQTT reconnected after {down_s:.1f} s ({dropped} messages dropped meanwhile)")
            self._reconnects += 1
        self._down_since = None

    def _announce_failure(self, url: MqttUrl, exc: BaseException) -> None:
        """Say once per outage that the broker is away; retries after that are silent."""
        if self._down_since is not None:
            return
        reason = _reason(exc)
        if self._ever_connected:
            self._say(f"MQTT broker lost ({reason}), reconnecting…", warning=True)
        else:
            self._say(
                f"MQTT broker {url.display()} not reachable ({reason}); "
                "the mission goes on and MQTT joins when the broker is up",
                warning=True,
            )
        self._down_since = time.monotonic()
        self._dropped_at_loss = self._dropped

    def _say(self, message: str, warning: bool = False) -> None:
        if isinstance(self._logger, logging.Logger):
            self._logger.log(logging.WARNING if warning else logging.INFO, message)
        else:
            self._logger(message)
