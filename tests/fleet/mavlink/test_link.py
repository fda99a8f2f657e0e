"""MAVLink links: URL parsing, system-id routing over real UDP, GCS heartbeat, frame sink."""

from __future__ import annotations

import asyncio
import logging
import socket
import struct
import threading
import time
from collections.abc import Callable
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pymavlink.generator.mavcrc import x25crc

from fleet.mavlink.link import DatagramPoller, LinkUrlError, MavlinkNetwork, parse_link_url
from sim.clock import ScaledClock


def test_parse_urls() -> None:
    assert parse_link_url("udpin://0.0.0.0:14550").scheme == "udpin"
    a = parse_link_url("udpout://10.0.0.5:14555")
    assert (a.scheme, a.host, a.port) == ("udpout", "10.0.0.5", 14555)
    t = parse_link_url("tcp://localhost:5760")
    assert (t.scheme, t.host, t.port) == ("tcp", "localhost", 5760)
    s = parse_link_url("serial:///dev/ttyUSB0:57600")
    assert (s.scheme, s.device, s.baud) == ("serial", "/dev/ttyUSB0", 57600)
    assert parse_link_url("udpin:127.0.0.1:14540").port == 14540


@pytest.mark.parametrize("url, words", [
    ("14550", "scheme"),
    ("http://x:1", "unknown scheme"),
    ("udpin://0.0.0.0", "HOST:PORT"),
    ("tcp://host:notaport", "port"),
    ("serial:///dev/ttyUSB0", "BAUD"),
    ("serial:///dev/ttyUSB0:fast", "baud"),
])
def test_bad_urls_name_the_url(url: str, words: str) -> None:
    with pytest.raises(LinkUrlError) as err:
        parse_link_url(url)
    assert url in str(err.value) and words in str(err.value)


class RawPeer:
    """A minimal vehicle side written with pymavlink directly: its own socket and codec."""

    def __init__(self, system_id: int, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", port)
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=1)
        self.rx = mavlink.MAVLink(None)

    def send(self, msg: object) -> None:
        self.sock.sendto(msg.pack(self.mav), self.dest)  # type: ignore[attr-defined]
        self.mav.seq = (self.mav.seq + 1) % 256

    def heartbeat(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 1, 0, mavlink.MAV_STATE_STANDBY, 3))

    def received(self) -> list[object]:
        out: list[object] = []
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return out
            out.extend(self.rx.parse_buffer(data) or [])


async def test_two_systems_on_one_udpin_port_are_routed_and_answered_separately() -> None:
    clock = ScaledClock(1.0)
    frames: list[tuple[int, str]] = []
    new: list[int] = []
    async with MavlinkNetwork(["udpin://127.0.0.1:0"], clock, frame_sink=lambda s, d, f, t: frames.append((s, d)),
                              on_new_system=lambda s, hb: new.append(s)) as net:
        port = net.links[0].local_port
        peers = {1: RawPeer(1, port), 2: RawPeer(2, port)}
        got: dict[int, list[str]] = {1: [], 2: []}
        for sid in peers:
            net.subscribe(sid, lambda m, t, sid=sid: got[sid].append(m.get_type()))
        # a message before the first heartbeat is not a vehicle yet
        peers[1].send(mavlink.MAVLink_system_time_message(0, 0))
        assert await net.wait_for_systems({1}, timeout_s=0.2) == {1}
        for p in peers.values():
            p.heartbeat()
        assert await net.wait_for_systems({1, 2}, timeout_s=2.0) == set()
        assert sorted(new) == [1, 2]
        net.send(2, mavlink.MAVLink_command_long_message(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        await asyncio.sleep(0.2)
        to_1 = [m.get_type() for m in peers[1].received()]
        to_2 = [m.get_type() for m in peers[2].received()]
        assert "COMMAND_LONG" in to_2 and "COMMAND_LONG" not in to_1
        assert "HEARTBEAT" in to_1  # our GCS heartbeat goes to every system heard
        assert got[1] == ["SYSTEM_TIME", "HEARTBEAT"] and got[2] == ["HEARTBEAT"]
        assert (2, "tx") in frames and (1, "rx") in frames
        stats = net.stats(2)
        assert stats["rx_messages"] == 1 and stats["tx_messages"] >= 1


async def test_lost_frames_counted_from_sequence_gaps_and_garbage_skipped() -> None:
    clock = ScaledClock(1.0)
    async with MavlinkNetwork(["udpin://127.0.0.1:0"], clock) as net:
        port = net.links[0].local_port
        peer = RawPeer(7, port)
        peer.heartbeat()
        peer.mav.seq = 10  # frames 1..9 "lost"
        peer.heartbeat()
        peer.sock.sendto(b"\xfd\x09garbage-not-mavlink", peer.dest)
        peer.heartbeat()
        await asyncio.sleep(0.2)
        stats = net.stats(7)
        assert stats["rx_messages"] == 3
        assert stats["rx_lost"] == 9


async def test_gcs_heartbeats_are_not_vehicles() -> None:
    clock = ScaledClock(1.0)
    async with MavlinkNetwork(["udpin://127.0.0.1:0"], clock) as net:
        peer = RawPeer(42, net.links[0].local_port)
        peer.send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))
        assert await net.wait_for_systems({42}, timeout_s=0.3) == {42}


def vehicle_heartbeat_frame(system_id: int) -> bytes:
    mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=1)
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 1, 4, 3, 3).pack(mav)


async def test_tcp_link_discovers_the_vehicle_and_carries_our_heartbeat() -> None:
    got: list[str] = []
    done = asyncio.Event()

    async def vehicle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(vehicle_heartbeat_frame(1))
        await writer.drain()
        parser = mavlink.MAVLink(None)
        while not done.is_set():
            data = await reader.read(4096)
            if not data:
                break
            got.extend(m.get_type() for m in parser.parse_buffer(data) or [])
            if "HEARTBEAT" in got:
                done.set()
        writer.close()

    server = await asyncio.start_server(vehicle, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    async with server:
        async with MavlinkNetwork([f"tcp://127.0.0.1:{port}"], ScaledClock(1.0)) as net:
            assert await net.wait_for_systems({1}, 2.0) == set()
            assert net.systems[1].autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
            await asyncio.wait_for(done.wait(), 2.0)
    assert "HEARTBEAT" in got


async def test_udpout_link_speaks_first_so_the_vehicle_learns_our_address() -> None:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    loop = asyncio.get_running_loop()
    async with MavlinkNetwork([f"udpout://127.0.0.1:{sock.getsockname()[1]}"], ScaledClock(1.0)) as net:
        data, addr = await asyncio.wait_for(loop.sock_recvfrom(sock, 4096), 2.0)
        assert [m.get_type() for m in mavlink.MAVLink(None).parse_buffer(data)] == ["HEARTBEAT"]
        sock.sendto(vehicle_heartbeat_frame(3), addr)
        assert await net.wait_for_systems({3}, 2.0) == set()
    sock.close()


def unknown_id_frame(mav: mavlink.MAVLink, msgid: int, payload: bytes) -> bytes:
    """A MAVLink 2 frame of an id the pinned dialect does not know (EVENT 410, CURRENT_MODE 436,
    …), with the sender's next sequence number; its CRC is made with an arbitrary extra byte."""
    header = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                         msgid & 0xFFFF, msgid >> 16)
    crc = x25crc(header[1:] + payload + bytes([42]))
    mav.seq = (mav.seq + 1) % 256
    return header + payload + struct.pack("<H", crc.crc)


async def test_frames_of_unknown_ids_count_in_the_sequence_not_as_loss() -> None:
    """item 7: ~10 % of PX4's frames are ids pymavlink does not know; they carry sequence numbers
    too, so a lossless link with them interleaved must show no loss, and a real gap still does."""
    assert 410 not in mavlink.mavlink_map and 436 not in mavlink.mavlink_map
    frames: list[tuple[int, str, bytes]] = []
    got: list[str] = []
    async with MavlinkNetwork(["udpin://127.0.0.1:0"], ScaledClock(1.0),
                              frame_sink=lambda s, d, f, t: frames.append((s, d, f))) as net:
        peer = RawPeer(5, net.links[0].local_port)
        net.subscribe(5, lambda m, t: got.append(m.get_type()))
        for i in range(10):
            peer.heartbeat()
            peer.sock.sendto(unknown_id_frame(peer.mav, 410 if i % 2 else 436, bytes(range(12))), peer.dest)
        peer.mav.seq += 3  # three frames really lost
        peer.heartbeat()
        await asyncio.sleep(0.2)
        stats = net.stats(5)
    assert stats["rx_messages"] == 21
    assert stats["rx_lost"] == 3
    assert got == ["HEARTBEAT"] * 11  # the unknown ones reach no handler
    assert sum(1 for s, d, f in frames if d == "rx" and f[7] | f[8] << 8 in (410, 436)) == 10  # but are logged


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def test_tcp_link_waits_for_an_instance_that_opens_its_port_late(caplog: pytest.LogCaptureFixture) -> None:
    """item 12: connecting before the instance listens retries (one line saying so) until it does."""
    port = free_tcp_port()

    async def vehicle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(vehicle_heartbeat_frame(1))
        await writer.drain()
        while await reader.read(4096):
            pass
        writer.close()

    caplog.set_level(logging.INFO)
    async with MavlinkNetwork([f"tcp://127.0.0.1:{port}"], ScaledClock(1.0)) as net:
        await asyncio.sleep(0.3)
        server = await asyncio.start_server(vehicle, "127.0.0.1", port)
        async with server:
            assert await net.wait_for_systems({1}, 5.0) == set()
    waiting = [r for r in caplog.records if f"tcp://127.0.0.1:{port}" in r.getMessage()]
    assert len(waiting) == 1 and "retrying" in waiting[0].getMessage()


async def test_reset_tcp_link_is_reported_once_without_a_traceback(caplog: pytest.LogCaptureFixture) -> None:
    """item 12: an instance that exits right after accepting (a TCP reset) is one clear line, not
    a ConnectionResetError traceback and a flood of "socket.send() raised exception."."""
    async def exit_at_once(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        writer.write(vehicle_heartbeat_frame(1))
        await writer.drain()
        await asyncio.sleep(0.05)
        writer.get_extra_info("socket").setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        writer.transport.abort()

    caplog.set_level(logging.INFO)
    server = await asyncio.start_server(exit_at_once, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    async with server:
        async with MavlinkNetwork([f"tcp://127.0.0.1:{port}"], ScaledClock(1.0)) as net:
            assert await net.wait_for_systems({1}, 2.0) == set()
            await asyncio.sleep(0.2)
            server.close()  # the instance is gone: reconnecting is refused from now on
            for _ in range(8):  # heartbeats and commands keep being sent towards it
                net.send(1, mavlink.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
                await asyncio.sleep(0.25)
            assert net.links[0].status.startswith("reconnecting")
    messages = [r.getMessage() for r in caplog.records]
    assert not any("socket.send() raised exception" in m for m in messages)
    lost = [m for m in messages if f"tcp://127.0.0.1:{port}" in m]
    assert len(lost) == 1 and "lost" in lost[0], messages


async def test_ids_nobody_reads_are_counted_and_logged_but_not_decoded() -> None:
    """issue 14: a subscriber names the ids it reads; ATTITUDE (which no one reads here) is
    skipped by header yet counts in the sequence, the byte counts and the frame log, and its
    subscriber hears that it came."""
    frames: list[tuple[int, str, bytes]] = []
    got: list[str] = []
    heard: list[int] = []
    async with MavlinkNetwork(["udpin://127.0.0.1:0"], ScaledClock(1.0),
                              frame_sink=lambda s, d, f, t: frames.append((s, d, f))) as net:
        peer = RawPeer(6, net.links[0].local_port)
        net.subscribe(6, lambda m, t: got.append(m.get_type()), {mavlink.MAVLINK_MSG_ID_SYS_STATUS},
                      on_frame=lambda msgid, t: heard.append(msgid))
        for _ in range(5):
            peer.heartbeat()
            peer.send(mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))
            peer.send(mavlink.MAVLink_sys_status_message(0, 0, 0, 500, 12000, -1, 80, 0, 0, 0, 0, 0, 0))
        peer.mav.seq += 2  # two frames really lost
        peer.heartbeat()
        await asyncio.sleep(0.2)
        stats = net.stats(6)
        decoded = net.decoded
    rx = [f for s, d, f in frames if d == "rx"]
    assert stats["rx_messages"] == 16 and stats["rx_lost"] == 2
    assert stats["rx_bytes"] == sum(len(f) for f in rx)
    assert sum(1 for f in rx if f[7] == mavlink.MAVLINK_MSG_ID_ATTITUDE) == 5  # logged, every one
    assert got == ["HEARTBEAT", "SYS_STATUS"] * 5 + ["HEARTBEAT"]  # HEARTBEAT: always, for discovery
    assert heard == [mavlink.MAVLINK_MSG_ID_ATTITUDE] * 5
    assert decoded == 11


async def test_a_skipped_frame_with_a_bad_checksum_is_a_parse_error_not_a_message() -> None:
    async with MavlinkNetwork(["udpin://127.0.0.1:0"], ScaledClock(1.0)) as net:
        peer = RawPeer(8, net.links[0].local_port)
        net.subscribe(8, lambda m, t: None, set())
        good = mavlink.MAVLink_attitude_message(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(peer.mav)
        bad = bytearray(good)
        bad[12] ^= 0xFF  # one payload byte flipped: the CRC no longer matches
        peer.sock.sendto(bytes(bad), peer.dest)
        peer.sock.sendto(good, peer.dest)
        await asyncio.sleep(0.2)
        assert net.stats(8)["rx_messages"] == 1
        assert net.parse_errors >= 1 and net.decoded == 0


def simple_messages() -> list[Any]:
    """Messages without arrays or strings (decode_frame's short path), with zero trailing
    fields that MAVLink 2 trims from the wire, and extension fields (GPS_RAW_INT)."""
    return [
        mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 129, 393216, 4, 3),
        mavlink.MAVLink_global_position_int_message(1234, 378600000, 1125900000, 790000, 10000, -150, 20, 0, 0),
        mavlink.MAVLink_global_position_int_message(0, 0, 0, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_sys_status_message(1, 2, 3, 500, 12000, -1, 80, 0, 0, 0, 0, 0, 0),
        mavlink.MAVLink_gps_raw_int_message(5, 3, 378600000, 1125900000, 790000, 90, 100, 10, 9000, 11,
                                            800000, 100, 200, 30, 40, 0),
        mavlink.MAVLink_extended_sys_state_message(0, 2),
        mavlink.MAVLink_command_ack_message(400, 0, 0, 0, 255, 190),
        mavlink.MAVLink_ekf_status_report_message(0x3FF, 0.1, 0.2, 0.3, 0.4, 0.5, 0.0),
    ]


@pytest.mark.parametrize("msg", simple_messages(), ids=lambda m: m.get_type())
def test_short_decode_path_gives_what_pymavlink_gives(msg: Any) -> None:
    from fleet.mavlink.link import decode_frame

    frame = bytes(msg.pack(mavlink.MAVLink(None, srcSystem=3, srcComponent=1)))
    ours = decode_frame(mavlink.MAVLink(None), frame, msg.get_msgId())
    theirs = mavlink.MAVLink(None).decode(bytearray(frame))
    assert type(ours) is type(theirs) and ours.to_dict() == theirs.to_dict()
    for getter in ("get_msgId", "get_srcSystem", "get_srcComponent", "get_seq", "get_type", "get_crc",
                   "get_msgbuf", "get_payload", "get_signed"):
        assert getattr(ours, getter)() == getattr(theirs, getter)(), getter
    corrupt = bytearray(frame)
    corrupt[-1] ^= 0x01
    with pytest.raises(mavlink.MAVError):
        decode_frame(mavlink.MAVLink(None), bytes(corrupt), msg.get_msgId())


@pytest.mark.parametrize("msg", simple_messages(), ids=lambda m: m.get_type())
def test_field_tuples_are_the_decoded_messages_fields_in_declaration_order(msg: Any) -> None:
    from fleet.mavlink.link import decode_fields, decode_frame

    mav = mavlink.MAVLink(None, srcSystem=3, srcComponent=1)
    for frame in (bytes(msg.pack(mav)), bytes(msg.pack(mav, force_mavlink1=True))):  # short path, pymavlink's
        fields = decode_fields(mavlink.MAVLink(None), frame, msg.get_msgId())
        decoded = decode_frame(mavlink.MAVLink(None), frame, msg.get_msgId())
        assert fields == tuple(getattr(decoded, name) for name in msg.fieldnames)
    corrupt = bytearray(msg.pack(mav))
    corrupt[-2] ^= 0x01
    with pytest.raises(mavlink.MAVError):
        decode_fields(mavlink.MAVLink(None), bytes(corrupt), msg.get_msgId())


@pytest.mark.parametrize("values", [
    (1234, 0.0, 0.0, 0.0, 1.5, -2.25, 0.3, 0.0, 0.0, 0.0, 1.0, 0.0, 0x09C7, 7, 1, mavlink.MAV_FRAME_LOCAL_NED),
    (0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0, 0, 0, 0),  # all zero: trimmed to one byte
    (0xFFFFFFFF, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, -3.1, 0.5, 0xFFFF, 255, 255, 0),  # trailing zero trimmed
])
async def test_a_packed_payload_goes_out_as_the_frame_pymavlinks_pack_makes(values: tuple[Any, ...]) -> None:
    """issue 14: setpoints are packed into their payload directly; the frame on the wire, its
    sequence number and the logged tx frame are those of the pymavlink message."""
    cls = mavlink.MAVLink_set_position_target_local_ned_message
    frames: list[tuple[int, str, bytes]] = []
    async with MavlinkNetwork(["udpin://127.0.0.1:0"], ScaledClock(1.0),
                              frame_sink=lambda s, d, f, t: frames.append((s, d, f))) as net:
        peer = RawPeer(7, net.links[0].local_port)
        peer.heartbeat()
        await asyncio.sleep(0.2)
        peer.received()  # our greeting HEARTBEAT
        reference = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        reference.seq = net.links[0]._tx.seq
        expected = [cls(*(values[cls.ordered_fieldnames.index(name)] for name in cls.fieldnames)).pack(reference)]
        reference.seq += 1
        expected.append(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(reference))
        net.send_payload(7, cls.id, cls.unpacker.pack(*values))
        net.send(7, mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))
        await asyncio.sleep(0.1)
        got = []
        while True:
            try:
                got.append(peer.sock.recv(65536))
            except BlockingIOError:
                break
        stats = net.stats(7)
    assert got == expected
    assert [f for s, d, f in frames if d == "tx"][-2:] == expected
    assert stats["tx_messages"] >= 3 and stats["tx_bytes"] >= sum(len(f) for f in expected)


async def test_datagrams_of_many_links_all_arrive_in_fewer_wake_ups_than_datagrams() -> None:
    """The network's poller reads every UDP link; a burst across sockets, all queued before the
    loop runs, is read in a wake-up or two (not one per datagram), none lost, each routed to
    its own system."""
    clock = ScaledClock(1.0)
    urls = ["udpin://127.0.0.1:0"] * 6
    async with MavlinkNetwork(urls, clock) as net:
        peers = [RawPeer(10 + i, link.local_port) for i, link in enumerate(net.links)]
        for p in peers:
            p.heartbeat()
        assert await net.wait_for_systems({p.mav.srcSystem for p in peers}, timeout_s=2.0) == set()
        got: dict[int, int] = {p.mav.srcSystem: 0 for p in peers}
        for sid in got:
            net.subscribe(sid, lambda m, t, sid=sid: got.__setitem__(sid, got[sid] + 1))
        wakeups_before = net.poller.wakeups
        for _ in range(50):
            for p in peers:
                p.send(mavlink.MAVLink_system_time_message(0, 0))
        await asyncio.sleep(0.3)
        assert got == {p.mav.srcSystem: 50 for p in peers}
        assert net.poller.wakeups - wakeups_before <= 10


async def test_the_poller_stays_on_its_window_timer_while_datagrams_keep_coming() -> None:
    """A steady stream is read window by window without the loop watching the epoll again
    each time (a reader removed and added per window cost ~90 µs in a mission's loop); once
    the stream stops the poller watches again, so a lone datagram later is read at once."""
    clock = ScaledClock(1.0)
    poller = DatagramPoller(clock, window_s=0.005)
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    a.setblocking(False)
    read: list[bytes] = []
    loop = asyncio.get_running_loop()
    watched = []
    add_reader = loop.add_reader

    def counting_add_reader(fd: Any, callback: Any, *args: Any) -> None:
        watched.append(fd)
        add_reader(fd, callback, *args)

    def stream() -> None:  # a datagram every ~1 ms for ~0.3 s, off the loop: ~60 windows
        for i in range(300):
            b.send(b"%d" % i)
            time.sleep(0.001)

    async def until(condition: Callable[[], bool]) -> None:
        deadline = time.monotonic() + 5.0
        while not condition():
            assert time.monotonic() < deadline
            await asyncio.sleep(0.001)

    loop.add_reader = counting_add_reader  # type: ignore[method-assign]
    try:
        poller.add(a.fileno(), lambda: read.append(a.recv(64)))
        sender = threading.Thread(target=stream)
        sender.start()
        await until(lambda: not sender.is_alive())
        await until(lambda: len(read) == 300)
        # The first watch, and one after each window that happened to end with none waiting.
        assert len(watched) <= 15
        await until(lambda: poller._watching)  # quiet: it watches again instead of a timer
        watches = len(watched)
        b.send(b"late")
        await until(lambda: read[-1] == b"late")
        assert len(watched) == watches
    finally:
        loop.add_reader = add_reader  # type: ignore[method-assign]
        poller.close()
        a.close()
        b.close()


async def test_a_reader_that_raises_does_not_stop_the_poller() -> None:
    clock = ScaledClock(1.0)
    poller = DatagramPoller(clock, window_s=0.001)
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    a.setblocking(False)
    read: list[bytes] = []

    def read_one() -> None:
        data = a.recv(64)
        read.append(data)
        if data == b"bad":
            raise ValueError("a reader's own bug")

    loop = asyncio.get_running_loop()
    errors: list[dict[str, Any]] = []
    loop.set_exception_handler(lambda _loop, context: errors.append(context))
    try:
        poller.add(a.fileno(), read_one)
        b.send(b"bad")
        await asyncio.sleep(0.05)
        b.send(b"good")
        await asyncio.sleep(0.05)
        assert read == [b"bad", b"good"]
        assert len(errors) == 1 and isinstance(errors[0]["exception"], ValueError)
    finally:
        loop.set_exception_handler(None)
        poller.close()
        a.close()
        b.close()


async def test_a_closed_link_leaves_the_networks_poller() -> None:
    clock = ScaledClock(1.0)
    net = MavlinkNetwork(["udpin://127.0.0.1:0", "udpin://127.0.0.1:0"], clock)
    async with net:
        assert len(net.poller.fds) == 2
        first = net.links[0]
        fd = first._sock.fileno()  # type: ignore[union-attr]
        await first.__aexit__(None, None, None)
        assert fd not in net.poller.fds and len(net.poller.fds) == 1
