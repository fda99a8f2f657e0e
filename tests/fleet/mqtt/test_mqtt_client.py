"""MQTT telemetry against a real Mosquitto broker: the topic tree, retained state, the Last
Will of a killed manager, commands and replies, a broker that restarts or starts late (a
private mosquitto), and MQTT switched off.

Every test works under its own random prefix and clears the retained messages it left."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import signal
import subprocess
import sys
import uuid
from collections.abc import AsyncIterator, Callable

import aiomqtt
import pytest
from paho.mqtt.subscribeoptions import SubscribeOptions

from tests.support.broker import PrivateBroker, free_port
from fleet.mqtt.client import Command, MqttTelemetry
from tests.support.paths import REPO_ROOT

ROOT = REPO_ROOT
VEHICLES = ["uav0", "uav1"]


class Recorder:
    """Everything one subscriber received, with a way to wait for a particular message."""

    def __init__(self, client: aiomqtt.Client) -> None:
        self.client = client
        self.messages: list[aiomqtt.Message] = []
        self._new = asyncio.Event()

    async def pump(self) -> None:
        async for message in self.client.messages:
            self.messages.append(message)
            self._new.set()

    async def wait_for(self, match: Callable[[aiomqtt.Message], bool], timeout_s: float = 5.0) -> aiomqtt.Message:
        async def scan() -> aiomqtt.Message:
            seen = 0
            while True:
                for message in self.messages[seen:]:
                    if match(message):
                        return message
                seen = len(self.messages)
                self._new.clear()
                await self._new.wait()

        return await asyncio.wait_for(scan(), timeout_s)

    def on(self, topic: str) -> list[aiomqtt.Message]:
        return [m for m in self.messages if m.topic.value == topic]


@contextlib.asynccontextmanager
async def recording(host: str, port: int, topic: str) -> AsyncIterator[Recorder]:
    """An MQTT 5 subscriber that sees each message's QoS and retain flag as published."""
    async with aiomqtt.Client(host, port, protocol=aiomqtt.ProtocolVersion.V5) as client:
        await client.subscribe(topic, options=SubscribeOptions(qos=2, retainAsPublished=True))
        recorder = Recorder(client)
        pump = asyncio.create_task(recorder.pump())
        try:
            yield recorder
        finally:
            pump.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await pump


async def retained_under(host: str, port: int, prefix: str) -> dict[str, aiomqtt.Message]:
    """What a subscriber arriving now is handed: the retained messages under `prefix`."""
    marker = f"{prefix}/_test/end-of-retained"
    async with recording(host, port, f"{prefix}/#") as recorder:
        # Retained messages are queued to us at subscription, ahead of anything published later.
        await recorder.client.publish(marker, b"", qos=1)
        await recorder.wait_for(lambda m: m.topic.value == marker)
        return {m.topic.value: m for m in recorder.messages if m.retain and m.topic.value != marker}


def payload_text(message: aiomqtt.Message) -> str:
    assert isinstance(message.payload, bytes)
    return message.payload.decode()


@pytest.fixture
async def prefix(mqtt_broker) -> AsyncIterator[str]:
    value = f"test-{uuid.uuid4().hex[:12]}"
    yield value
    left = await retained_under(mqtt_broker.host, mqtt_broker.port, value)
    async with aiomqtt.Client(mqtt_broker.host, mqtt_broker.port) as client:
        for topic in left:
            await client.publish(topic, b"", qos=1, retain=True)


async def test_subscriber_sees_the_topic_tree_with_its_qos_retain_flags_and_json(mqtt_broker, prefix: str) -> None:
    async with recording(mqtt_broker.host, mqtt_broker.port, f"{prefix}/#") as seen:
        async with MqttTelemetry(mqtt_broker.url, prefix=prefix, vehicles=VEHICLES, logger=lambda _: None) as mqtt:
            assert await mqtt.wait_connected(5.0)
            mqtt.vehicle_status("uav0", "online")
            mqtt.vehicle_event("uav0", {"time_s": 1.5, "kind": "armed", "message": "uav0 armed"})
            mqtt.mission_progress({"collected_fraction": 0.25, "step": 10})
            for seq in range(20):
                mqtt.vehicle_telemetry("uav0", {"seq": seq, "x_m": 1.0 + seq})
                await asyncio.sleep(0.02)
            assert await mqtt.flush(5.0)
            await seen.wait_for(lambda m: m.topic.value.endswith("telemetry") and json.loads(m.payload)["seq"] == 19)

            expected = {  # topic: (QoS, retained)
                f"{prefix}/manager/status": (1, True),
                f"{prefix}/uav0/status": (1, True),
                f"{prefix}/uav0/events": (1, False),
                f"{prefix}/mission/progress": (1, True),
                f"{prefix}/uav0/telemetry": (0, False),
            }
            for topic, (qos, retain) in expected.items():
                messages = seen.on(topic)
                assert messages, f"nothing on {topic}"
                assert {(m.qos, m.retain) for m in messages} == {(qos, retain)}, topic
            assert payload_text(seen.on(f"{prefix}/manager/status")[0]) == "online"
            assert payload_text(seen.on(f"{prefix}/uav0/status")[0]) == "online"
            assert json.loads(seen.on(f"{prefix}/uav0/events")[0].payload)["kind"] == "armed"
            assert json.loads(seen.on(f"{prefix}/mission/progress")[0].payload) == {"collected_fraction": 0.25, "step": 10}
            # Every telemetry message the caller published arrives, in order: no decimation.
            assert [json.loads(m.payload)["seq"] for m in seen.on(f"{prefix}/uav0/telemetry")] == list(range(20))
            assert mqtt.stats.dropped == 0 and mqtt.stats.published >= 24


async def test_late_subscriber_gets_retained_statuses_and_a_clean_exit_leaves_offline(mqtt_broker, prefix: str) -> None:
    async with MqttTelemetry(mqtt_broker.url, prefix=prefix, vehicles=VEHICLES, logger=lambda _: None) as mqtt:
        mqtt.vehicle_status("uav0", "online")
        mqtt.vehicle_status("uav1", "online")
        mqtt.vehicle_status("uav1", "lost")
        mqtt.mission_progress({"collected_fraction": 0.5})
        assert await mqtt.wait_connected(5.0) and await mqtt.flush(5.0)

        retained = await retained_under(mqtt_broker.host, mqtt_broker.port, prefix)
        assert {topic: payload_text(m) for topic, m in retained.items()} == {
            f"{prefix}/manager/status": "online",
            f"{prefix}/uav0/status": "online",
            f"{prefix}/uav1/status": "lost",
            f"{prefix}/mission/progress": '{"collected_fraction":0.5}',
        }

    after_exit = await retained_under(mqtt_broker.host, mqtt_broker.port, prefix)
    assert payload_text(after_exit[f"{prefix}/manager/status"]) == "offline"
    assert payload_text(after_exit[f"{prefix}/uav0/status"]) == "offline"  # nothing watches it now
    assert payload_text(after_exit[f"{prefix}/uav1/status"]) == "lost"


MANAGER_SCRIPT = """
import asyncio, sys
from fleet.mqtt.client import MqttTelemetry

async def main() -> None:
    async with MqttTelemetry(sys.argv[1], prefix=sys.argv[2], keepalive_s=2, vehicles=["uav0"]) as mqtt:
        mqtt.vehicle_status("uav0", "online")
        if not (await mqtt.wait_connected(10.0) and await mqtt.flush(10.0)):
            sys.exit("no broker")
        print("ready", flush=True)
        await asyncio.sleep(60.0)

asyncio.run(main())
"""


async def test_killed_manager_shows_offline_through_its_last_will(mqtt_broker, prefix: str) -> None:
    status_topic = f"{prefix}/manager/status"
    async with recording(mqtt_broker.host, mqtt_broker.port, status_topic) as seen:
        manager = subprocess.Popen(
            [sys.executable, "-c", MANAGER_SCRIPT, mqtt_broker.url, prefix],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        )
        try:
            assert manager.stdout is not None and manager.stderr is not None
            line = await asyncio.wait_for(asyncio.to_thread(manager.stdout.readline), 20.0)
            assert line.strip() == b"ready", manager.stderr.read().decode()
            await seen.wait_for(lambda m: m.payload == b"online")
            manager.send_signal(signal.SIGKILL)
            will = await seen.wait_for(lambda m: m.payload == b"offline", timeout_s=10.0)
        finally:
            manager.kill()
            manager.wait(timeout=10)
            manager.stdout.close()
            manager.stderr.close()
    assert will.qos == 1 and will.retain
    assert manager.returncode == -signal.SIGKILL
    retained = await retained_under(mqtt_broker.host, mqtt_broker.port, prefix)
    assert payload_text(retained[status_topic]) == "offline"


async def test_land_command_reaches_the_manager_and_its_reply_carries_the_id(mqtt_broker, prefix: str) -> None:
    replies_topic = f"{prefix}/cmd/reply"
    async with recording(mqtt_broker.host, mqtt_broker.port, replies_topic) as replies:
        async with MqttTelemetry(mqtt_broker.url, prefix=prefix, vehicles=VEHICLES, logger=lambda _: None) as mqtt:
            assert await mqtt.wait_connected(5.0)
            received: list[Command] = []

            async def manager() -> None:
                async for command in mqtt.commands():
                    received.append(command)
                    await mqtt.reply(command, True, f"{command.vehicle or 'all'} {command.action}")

            consumer = asyncio.create_task(manager())
            await replies.client.publish(f"{prefix}/cmd", b'{"id": "op-1", "action": "land", "vehicle": "uav1"}', qos=1)
            reply = await replies.wait_for(lambda m: json.loads(m.payload)["id"] == "op-1")
            assert json.loads(reply.payload) == {
                "id": "op-1", "ok": True, "message": "uav1 land", "action": "land", "vehicle": "uav1",
            }
            assert reply.qos == 1 and not reply.retain

            await replies.client.publish(f"{prefix}/cmd", b'{"id": "op-2", "action": "hold"}', qos=1)
            reply = await replies.wait_for(lambda m: json.loads(m.payload)["id"] == "op-2")
            assert json.loads(reply.payload)["vehicle"] == "all"

        await asyncio.wait_for(consumer, 5.0)  # the command stream ends when the context closes
    assert received == [Command("op-1", "land", "uav1"), Command("op-2", "hold", None)]


async def test_a_command_received_twice_runs_once_and_is_answered_once(mqtt_broker, prefix: str) -> None:
    """QoS 1 is at least once, and an operator's tool may publish again while it waits: one id, one run."""
    replies_topic = f"{prefix}/cmd/reply"
    said: list[str] = []
    async with recording(mqtt_broker.host, mqtt_broker.port, replies_topic) as replies:
        async with MqttTelemetry(mqtt_broker.url, prefix=prefix, vehicles=VEHICLES, logger=said.append) as mqtt:
            assert await mqtt.wait_connected(5.0)
            received: list[Command] = []

            async def manager() -> None:
                async for command in mqtt.commands():
                    received.append(command)
                    await mqtt.reply(command, True, f"{command.vehicle} {command.action}")

            consumer = asyncio.create_task(manager())
            for _ in range(3):
                await replies.client.publish(f"{prefix}/cmd", b'{"id": "op-7", "action": "land", "vehicle": "uav1"}', qos=1)
            await replies.client.publish(f"{prefix}/cmd", b'{"id": "op-8", "action": "land", "vehicle": "uav1"}', qos=1)
            await replies.wait_for(lambda m: json.loads(m.payload)["id"] == "op-8")
        await asyncio.wait_for(consumer, 5.0)
    assert received == [Command("op-7", "land", "uav1"), Command("op-8", "land", "uav1")]
    assert [json.loads(m.payload)["id"] for m in replies.messages] == ["op-7", "op-8"]
    assert sum("'op-7' received again" in line for line in said) == 2


async def test_malformed_commands_are_answered_not_ok_and_never_reach_the_manager(mqtt_broker, prefix: str) -> None:
    cmd_topic = f"{prefix}/cmd"
    async with aiomqtt.Client(mqtt_broker.host, mqtt_broker.port) as operator:
        # A retained command would fire again on every reconnect: it must be refused.
        await operator.publish(cmd_topic, b'{"id": "stale", "action": "abort"}', qos=1, retain=True)
    async with recording(mqtt_broker.host, mqtt_broker.port, f"{prefix}/cmd/reply") as replies:
        async with MqttTelemetry(mqtt_broker.url, prefix=prefix, vehicles=VEHICLES, logger=lambda _: None) as mqtt:
            assert await mqtt.wait_connected(5.0)
            stale = await replies.wait_for(lambda m: json.loads(m.payload)["id"] == "stale")
            assert "retained command ignored" in json.loads(stale.payload)["message"]

            bad = {
                b"land uav1": "not valid JSON",
                b'{"id": "m2", "action": "dance"}': "unknown action 'dance'",
                b'{"id": "m3", "action": "land", "vehicle": "uav9"}': "unknown vehicle 'uav9'",
                b'{"action": "land"}': "needs a non-empty string 'id'",
            }
            for payload in bad:
                await replies.client.publish(cmd_topic, payload, qos=1)
            await replies.client.publish(cmd_topic, b'{"id": "good", "action": "rtl", "vehicle": "uav0"}', qos=1)
            command = await asyncio.wait_for(anext(aiter(mqtt.commands())), 5.0)
            assert command == Command("good", "rtl", "uav0")  # the bad ones never got here
            await replies.wait_for(lambda m: len(replies.messages) >= 1 + len(bad))

    rejections = [json.loads(m.payload) for m in replies.messages]
    assert all(r["ok"] is False for r in rejections)
    messages = [r["message"] for r in rejections[1:]]
    for why, message in zip(bad.values(), messages, strict=True):
        assert why in message
    assert [r["id"] for r in rejections] == ["stale", None, "m2", "m3", None]


async def test_without_url_mqtt_is_off_and_every_call_is_a_no_op(caplog: pytest.LogCaptureFixture) -> None:
    said: list[str] = []
    async with MqttTelemetry(None, logger=said.append, vehicles=VEHICLES) as mqtt:
        assert not mqtt.enabled and not mqtt.connected
        mqtt.vehicle_telemetry("uav0", {"x_m": 1.0})
        mqtt.vehicle_status("uav0", "lost")
        mqtt.vehicle_event("uav0", {"kind": "armed"})
        mqtt.mission_progress({"collected_fraction": 1.0})
        await mqtt.reply(Command("x", "land", None), True, "ok")
        assert [command async for command in mqtt.commands()] == []
        assert not await mqtt.wait_connected(0.1)
        assert await mqtt.flush(0.1)
        with pytest.raises(ValueError, match="must be one of online, offline, lost"):
            mqtt.vehicle_status("uav0", "crashed")  # type: ignore[arg-type]
    assert said == ["MQTT is off (no --mqtt URL)"]
    assert (mqtt.stats.published, mqtt.stats.dropped, mqtt.stats.reconnects) == (0, 0, 0)

    caplog.set_level(logging.INFO, logger="agrifleet.test")
    async with MqttTelemetry(None, logger=logging.getLogger("agrifleet.test")):
        pass
    assert [r.getMessage() for r in caplog.records] == ["MQTT is off (no --mqtt URL)"]


async def _until(condition: Callable[[], bool], timeout_s: float = 10.0) -> None:
    async def poll() -> None:
        while not condition():
            await asyncio.sleep(0.02)

    await asyncio.wait_for(poll(), timeout_s)


def _telemetry_seq(message: aiomqtt.Message) -> int:
    return int(json.loads(message.payload)["seq"])


async def test_broker_restart_mid_stream_never_stops_the_publisher(private_broker: PrivateBroker) -> None:
    prefix = f"test-{uuid.uuid4().hex[:12]}"
    said: list[str] = []
    await private_broker.start()
    async with MqttTelemetry(private_broker.url, prefix=prefix, vehicles=VEHICLES, logger=said.append) as mqtt:
        assert await mqtt.wait_connected(5.0)
        mqtt.vehicle_status("uav0", "online")
        mqtt.vehicle_status("uav1", "lost")
        mqtt.mission_progress({"collected_fraction": 0.4})
        calls = 0

        async def mission() -> None:
            nonlocal calls
            while True:
                # Plain calls: if any raised, the task would end and the test would see it.
                mqtt.vehicle_telemetry("uav0", {"seq": calls})
                mqtt.vehicle_event("uav0", {"seq": calls})
                calls += 1
                await asyncio.sleep(0.02)

        publisher = asyncio.create_task(mission())
        async with recording("127.0.0.1", private_broker.port, f"{prefix}/uav0/telemetry") as before:
            await before.wait_for(lambda m: _telemetry_seq(m) >= 5)

        private_broker.stop()
        await _until(lambda: not mqtt.connected)
        calls_at_stop = calls
        await asyncio.sleep(1.0)
        assert calls > calls_at_stop + 10, "the publishing side stalled while the broker was away"
        await private_broker.start()
        assert await mqtt.wait_connected(10.0)
        assert not publisher.done()
        calls_at_restart = calls

        async with recording("127.0.0.1", private_broker.port, f"{prefix}/#") as after:
            await after.wait_for(lambda m: m.topic.value.endswith("telemetry") and _telemetry_seq(m) > calls_at_restart)
            # This broker never saw the retained state: the reconnect re-published it.
            retained = {m.topic.value: payload_text(m) for m in after.messages if m.retain}
        publisher.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await publisher

    assert retained == {
        f"{prefix}/manager/status": "online",
        f"{prefix}/uav0/status": "online",
        f"{prefix}/uav1/status": "lost",
        f"{prefix}/mission/progress": '{"collected_fraction":0.4}',
    }
    assert len([line for line in said if "reconnecting" in line]) == 1
    assert len([line for line in said if line.startswith("MQTT reconnected after")]) == 1
    assert mqtt.stats.reconnects == 1 and mqtt.stats.dropped > 0


async def test_mission_starts_before_the_broker_and_mqtt_joins_when_it_is_up(private_broker: PrivateBroker) -> None:
    prefix = f"test-{uuid.uuid4().hex[:12]}"
    said: list[str] = []
    async with MqttTelemetry(private_broker.url, prefix=prefix, vehicles=VEHICLES, logger=said.append) as mqtt:
        mqtt.vehicle_status("uav0", "online")
        mqtt.vehicle_event("uav0", {"kind": "armed"})
        mqtt.vehicle_telemetry("uav0", {"seq": 0})
        await _until(lambda: any("not reachable" in line for line in said))
        assert not mqtt.connected
        await private_broker.start()
        assert await mqtt.wait_connected(10.0)
        assert await mqtt.flush(5.0)
        retained = await retained_under("127.0.0.1", private_broker.port, prefix)
        assert payload_text(retained[f"{prefix}/uav0/status"]) == "online"
        assert payload_text(retained[f"{prefix}/manager/status"]) == "online"
    assert len([line for line in said if "not reachable" in line]) == 1
    assert any(line.startswith(f"MQTT connected to {private_broker.url} after") for line in said)
    assert mqtt.stats.reconnects == 0 and mqtt.stats.dropped == 1  # the telemetry sent before the broker was up


async def test_exit_without_a_broker_returns_at_once_and_says_the_final_state_was_not_sent() -> None:
    said: list[str] = []
    async with MqttTelemetry(f"mqtt://127.0.0.1:{free_port()}", logger=said.append, vehicles=VEHICLES) as mqtt:
        mqtt.vehicle_status("uav0", "online")
        mqtt.vehicle_event("uav0", {"kind": "armed"})
        await _until(lambda: any("not reachable" in line for line in said))
    assert said[-1] == "MQTT broker not reachable at exit: the final statuses were not published"
    assert mqtt.stats.published == 0
