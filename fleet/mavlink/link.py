"""MAVLink connections from URLs, routed by system id; our GCS heartbeat; raw frames to a sink.

One `MavlinkLink` is one connection (`udpin://0.0.0.0:14550`, `udpout://host:port`,
`tcp://host:port`, `serial:///dev/ttyUSB0:57600`) and may carry several system ids; a
`MavlinkNetwork` owns the links of a mission, learns which link (and, for udpin, which sender
address) reaches each system id, and hands every decoded message to the subscriber of its
system id. A vehicle appears when its first HEARTBEAT arrives. The link layer knows nothing of
missions: it parses, routes, counts and sends.

Everything runs on the asyncio loop (datagram endpoints, streams, `add_reader` for serial); no
call blocks. Framing is our own and per sender address, so interleaved datagrams of several
vehicles never corrupt each other's frames, and a bad frame is counted and skipped. Every
frame's header counts in its sender's sequence, whether or not the pinned pymavlink dialect
knows its id (PX4 sends EVENT, CURRENT_MODE, … that it does not). Only the ids a subscriber
reads are decoded (`DecodeSet`; HEARTBEAT always, for discovery); the other known ids have
their checksum checked and are counted, logged and skipped by header, so a vehicle streaming
at PX4's default rates costs the decode of what the mission uses, not of everything it sends.
Messages without arrays or strings are decoded by a shorter path than pymavlink's generic
`decode` that gives the same message object (`decode_frame`), and the ids a subscriber takes
as field tuples (`subscribe(..., on_fields=...)`) by the same path without the object
(`decode_fields`). The UDP sockets of a network are read together (`DatagramPoller`): one
epoll of theirs is watched by the event loop; each wake-up reads one datagram from every
socket that has one, again until none has, then lets the next ones gather for
RECEIVE_WINDOW_S before it looks again, so a busy fleet costs one loop turn per window
instead of one per datagram. A datagram that is one whole frame is accepted without the
frame scan. `send_payload` sends a message packed
into its payload by the caller (the setpoints), as `send` would frame it. A TCP link connects in the background, retrying until the vehicle
accepts, and reconnects after a drop; each outage is one logged line.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import select
import socket
import struct
from collections.abc import Callable, Container, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal
from urllib.parse import urlsplit

from pymavlink.dialects.v20 import ardupilotmega as mavlink

try:  # pymavlink's own fast path (a dependency of ours): its class wrapper costs more than the CRC
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pragma: no cover - only without the fastcrc dependency
    _mcrf4xx = None  # type: ignore[assignment]

from sim.clock import ScaledClock

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190
HEARTBEAT_PERIOD_S = 1.0
UDP_RECEIVE_BUFFER_BYTES = 4 * 1024 * 1024
UDP_DATAGRAM_BYTES = 65536
"""Receive buffer per read: a datagram may carry several frames (a router's), never more."""
UDP_READS_PER_WAKE = 64
"""Datagrams read from one socket per wake-up at most, so that one flooded socket cannot
starve the policy loops; the rest wait for the next window."""
RECEIVE_WINDOW_S = 0.005
"""Mission seconds the UDP sockets gather datagrams after a wake-up before the loop watches
them again. At 100 vehicles (~4,500 datagrams/s) the loop woke about 1,350 times a second,
most wake-ups for one datagram and each followed by a failed read; a window makes that at
most 200, each reading whatever came meanwhile. The cost is up to 5 ms more age on a
datagram that arrives during a window (0.05 m at 10 m/s, inside the shield's link-latency
margin); one arriving after a quiet window is read at once."""
TCP_RETRY_S = 0.5
"""Wall seconds between attempts to reach a TCP vehicle that is not (or no longer) accepting."""
TCP_STABLE_S = 5.0
"""A TCP connection that lasted this long (wall seconds) ends an outage: its loss is a new one.
Shorter ones (an instance that accepts and exits, again and again) are the same outage."""
MAVLINK1_MAGIC = 0xFE
MAVLINK2_MAGIC = 0xFD
MAVLINK2_SIGNED = 0x01
"""incompat_flags bit: a 13-byte signature follows the checksum."""

_V2_HEADER = struct.Struct("<BBBBBBBHB")
"""A MAVLink 2 header as pymavlink packs it: magic, length, flags, seq, system, component, id."""
_CRC = struct.Struct("<H")

_log = logging.getLogger(__name__)

Scheme = Literal["udpin", "udpout", "tcp", "serial"]
FrameSink = Callable[[int, str, bytes, float], None]
"""(system id, 'rx' | 'tx', raw frame, mission time) for every frame in or out."""
MessageHandler = Callable[[Any, float], None]
"""(decoded pymavlink message, mission time of arrival)."""
FrameHandler = Callable[[int, float], None]
"""(message id, mission time) of a frame of a known id its subscriber does not decode."""
FieldsHandler = Callable[[tuple[Any, ...], float], None]
"""(a flat message's fields in declaration order, mission time of arrival): no message object."""
KNOWN_IDS: Container[int] = mavlink.mavlink_map
"""Every id the pinned dialect can decode (and checksum: it knows their CRC extra)."""
DISCOVERY_IDS = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT})
"""What a system without a subscriber needs decoded: its HEARTBEAT makes it a vehicle."""


MAX_FOREIGN_IDS = 64
"""How many unknown message ids a system's stats remember."""


class LinkError(RuntimeError):
    """A MAVLink connection cannot be opened or has failed; the message names the URL."""


class LinkUrlError(ValueError):
    """A connection URL is malformed; the message names the URL and what is wrong."""


@dataclass(frozen=True)
class LinkAddress:
    """A parsed connection URL."""

    url: str
    scheme: Scheme
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0


def parse_link_url(url: str) -> LinkAddress:
    """`udpin://0.0.0.0:14550`, `udpout://host:port`, `tcp://host:port`, `serial:///dev/tty:57600`.

    pymavlink's `udpin:0.0.0.0:14550` spelling (no slashes) is accepted too.
    Raises LinkUrlError naming the URL.
    """
    text = url.strip()
    scheme, sep, rest = text.partition(":")
    if not sep:
        raise LinkUrlError(f"connection URL {url!r}: expected scheme://address (udpin, udpout, tcp or serial)")
    scheme = scheme.lower()
    rest = rest[2:] if rest.startswith("//") else rest
    if scheme == "serial":
        device, colon, baud = rest.rpartition(":")
        if not colon or not device:
            raise LinkUrlError(f"connection URL {url!r}: serial needs serial:///dev/DEVICE:BAUD")
        if not baud.isdigit() or int(baud) <= 0:
            raise LinkUrlError(f"connection URL {url!r}: baud rate {baud!r} is not a positive integer")
        return LinkAddress(url, "serial", device=device, baud=int(baud))
    if scheme not in ("udpin", "udpout", "tcp"):
        raise LinkUrlError(f"connection URL {url!r}: unknown scheme {scheme!r} (use udpin, udpout, tcp or serial)")
    parts = urlsplit(f"//{rest}")
    try:
        port = parts.port
    except ValueError:
        raise LinkUrlError(f"connection URL {url!r}: port is not a number in 0..65535") from None
    host = parts.hostname or ""
    if port is None or not host:
        raise LinkUrlError(f"connection URL {url!r}: expected {scheme}://HOST:PORT")
    if scheme != "udpin" and port == 0:
        raise LinkUrlError(f"connection URL {url!r}: {scheme} needs a non-zero port")
    return LinkAddress(url, scheme, host=host, port=port)  # type: ignore[arg-type]


@dataclass
class SystemStats:
    """Counters for one system id on one link."""

    rx_messages: int = 0
    rx_bytes: int = 0
    tx_messages: int = 0
    tx_bytes: int = 0
    rx_lost: int = 0
    """Frames missing from the sender's sequence numbers (per component)."""
    foreign_ids: set[int] = field(default_factory=set)
    """Ids of the frames heard that the dialect does not know (PX4's CURRENT_MODE, EVENT, …):
    streams a client may still stop (`MavlinkVehicle.request_streams(trim=True)`)."""
    _last_seq: dict[int, int] = field(default_factory=dict, repr=False)

    def count_rx(self, component: int, seq: int, size: int) -> None:
        self.rx_messages += 1
        self.rx_bytes += size
        last = self._last_seq.get(component)
        if last is not None:
            gap = (seq - last - 1) % 256
            if gap < 128:  # larger "gaps" are reordering or a restart, not loss
                self.rx_lost += gap
        self._last_seq[component] = seq

    def to_json(self) -> dict[str, float]:
        expected = self.rx_messages + self.rx_lost
        return {
            "rx_messages": self.rx_messages,
            "rx_bytes": self.rx_bytes,
            "tx_messages": self.tx_messages,
            "tx_bytes": self.tx_bytes,
            "rx_lost": self.rx_lost,
            "rx_loss_pct": 100.0 * self.rx_lost / expected if expected else 0.0,
        }


@dataclass
class DecodeSet:
    """Which message ids a link decodes, per sender system id (the rest are skipped by header).

    `default` holds for systems not in `of_system`: every known id for a link on its own,
    `DISCOVERY_IDS` under a `MavlinkNetwork` until a subscriber says what it reads.
    """

    default: Container[int] = field(default_factory=lambda: KNOWN_IDS)
    of_system: dict[int, Container[int]] = field(default_factory=dict)
    flat: dict[int, FieldsHandler] = field(default_factory=dict)
    """`flat_key(system, msgid)` → the handler that takes that system's messages of that id as
    field tuples (`decode_fields`): the ids a subscriber reads most often, without building a
    pymavlink object per frame."""
    skipped: dict[int, FrameHandler] = field(default_factory=dict)
    """System id → the handler of its frames of known ids that are not decoded (id, time)."""


def flat_key(system: int, msgid: int) -> int:
    """One int per (system id, message id) for `DecodeSet.flat`: a dict lookup, no tuple per frame."""
    return system << 24 | msgid


_Plan = tuple[Any, struct.Struct, bytes, tuple[int, ...] | None]
"""(message class, payload unpacker, CRC extra byte, wire → field order or None if the same)."""


def _plan(msgid: int) -> _Plan | None:
    """How to decode `msgid` without pymavlink's generic path; None for messages with arrays or
    strings (their fields need splitting and NUL-stripping: pymavlink's `decode` does it)."""
    msgtype = mavlink.mavlink_map[msgid]
    if any(msgtype.array_lengths):
        return None
    order = tuple(msgtype.orders)
    return (msgtype, msgtype.unpacker, bytes((msgtype.crc_extra,)),
            None if order == tuple(range(len(order))) else order)


_PLANS: dict[int, _Plan | None] = {msgid: _plan(msgid) for msgid in mavlink.mavlink_map}
_CRC_EXTRAS: dict[int, bytes] = {msgid: bytes((msgtype.crc_extra,)) for msgid, msgtype in mavlink.mavlink_map.items()}
"""Each known id's CRC extra as the byte the checksum takes (built once, not once per frame)."""


def crc16(data: bytes) -> int:
    """CRC-16/MCRF4XX (X.25) of `data` from the initial 0xFFFF, as MAVLink frames carry it."""
    return _mcrf4xx(data, 0xFFFF) if _mcrf4xx is not None else mavlink.x25crc(data).crc


def frame_crc_ok(frame: bytes, msgid: int) -> bool:
    """Whether a whole frame of a known id carries its right CRC-16/MCRF4XX (X.25) checksum: over
    the header after the magic byte, the payload and the id's CRC extra (MAVLink 2 spec, "CRC")."""
    end = len(frame) - (2 + (13 if frame[0] == MAVLINK2_MAGIC and frame[2] & MAVLINK2_SIGNED else 0))
    return crc16(frame[1:end] + _CRC_EXTRAS[msgid]) == frame[end] | frame[end + 1] << 8


def _short_path(frame: bytes, msgid: int) -> _Plan | None:
    """The plan of a frame that can be decoded by one `struct.unpack`: an unsigned MAVLink 2
    frame of a message without arrays or strings; None for every other frame."""
    plan = _PLANS[msgid]
    if plan is None or frame[0] != MAVLINK2_MAGIC or frame[2] & MAVLINK2_SIGNED:
        return None
    return plan


def _wire_fields(frame: bytes, msgid: int, unpacker: struct.Struct, extra: bytes) -> tuple[Any, ...]:
    """The payload's fields in wire order after checking the checksum; raises MAVError on a bad one."""
    end = len(frame) - 2
    if crc16(frame[1:end] + extra) != frame[end] | frame[end + 1] << 8:
        raise mavlink.MAVError(f"invalid MAVLink CRC in msgID {msgid}")
    payload = frame[10:end]
    missing = unpacker.size - len(payload)
    if missing:
        payload = payload + bytes(missing) if missing > 0 else payload[:unpacker.size]
    return unpacker.unpack(payload)


def decode_frame(decoder: Any, frame: bytes, msgid: int) -> Any:
    """One whole frame of a known id as pymavlink's message object; raises on a bad checksum.

    Unsigned MAVLink 2 messages without arrays or strings go the short way: checksum, the
    payload padded with the zeros MAVLink 2 trims from its end, one `struct.unpack`, the fields
    reordered from wire order (largest type first) to declaration order, and the same private
    fields pymavlink's `MAVLink.decode` sets (`_header`, `_msgbuf`, `_payload`, `_crc`,
    `_signed`). Everything else is `decoder.decode` itself.
    """
    plan = _short_path(frame, msgid)
    if plan is None:
        return decoder.decode(bytearray(frame))
    msgtype, unpacker, extra, order = plan
    fields = _wire_fields(frame, msgid, unpacker, extra)
    msg = msgtype(*fields) if order is None else msgtype(*[fields[i] for i in order])
    end = len(frame) - 2
    msgbuf = bytearray(frame)
    msg._signed = False
    msg._msgbuf = msgbuf
    msg._payload = msgbuf[6:end]  # sic: pymavlink's own offset, kept so both paths agree
    msg._crc = frame[end] | frame[end + 1] << 8
    msg._header = mavlink.MAVLink_header(msgid, frame[2], frame[3], frame[1], frame[4], frame[5], frame[6])
    return msg


def decode_fields(decoder: Any, frame: bytes, msgid: int) -> tuple[Any, ...]:
    """One whole frame of a flat message (no arrays or strings) as its fields in declaration
    order, the values `decode_frame`'s message carries; raises on a bad checksum. The short
    path builds no message object, header or buffer copy; signed and MAVLink 1 frames go
    through pymavlink's decode."""
    plan = _short_path(frame, msgid)
    if plan is None:
        msg = decoder.decode(bytearray(frame))
        return tuple(getattr(msg, name) for name in msg.fieldnames)
    _, unpacker, extra, order = plan
    fields = _wire_fields(frame, msgid, unpacker, extra)
    return fields if order is None else tuple([fields[i] for i in order])


def is_flat(msgid: int) -> bool:
    """Whether `msgid` is a known message without arrays or strings (one `decode_fields` takes)."""
    return _PLANS.get(msgid) is not None


class DatagramPoller:
    """Several UDP sockets behind one epoll, read together on the event loop.

    `add(fd, read_one)` registers a socket and the call that reads one datagram from it. The
    loop watches the epoll; a wake-up calls `read_one` for every socket with a datagram
    waiting, and again (at most UDP_READS_PER_WAKE times) until none has one: no read that
    finds the socket empty, since epoll says which have data. Then the poller stops watching
    for `window_s` mission seconds, so that the datagrams of a busy fleet are read in one
    turn of the loop per window rather than one turn each. At the window's end it looks
    once: datagrams waiting are read at once and the next window begins, still without
    watching (a busy fleet costs one timer per window, not a reader removed and added again:
    ~12 µs hot, ~90 µs measured in a mission's loop); only a window that ends with nothing
    waiting watches again. Asyncio only: created and used on the running loop.
    """

    def __init__(self, clock: ScaledClock, window_s: float = RECEIVE_WINDOW_S) -> None:
        self.clock = clock
        self.window_s = window_s
        self._epoll = select.epoll()
        self._readers: dict[int, Callable[[], None]] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._watching = False
        self._resume: asyncio.TimerHandle | None = None
        self.wakeups = 0
        """Turns of the loop so far that read datagrams (each one pass or more over the sockets with data)."""

    def add(self, fd: int, read_one: Callable[[], None]) -> None:
        if self._loop is None:
            self._loop = asyncio.get_running_loop()
        self._readers[fd] = read_one
        self._epoll.register(fd, select.EPOLLIN)
        if not self._watching and self._resume is None:
            self._watch()

    @property
    def fds(self) -> frozenset[int]:
        """The sockets read now."""
        return frozenset(self._readers)

    def remove(self, fd: int) -> None:
        """Stop reading `fd` (before it is closed: the number may be reused)."""
        if self._readers.pop(fd, None) is not None:
            with contextlib.suppress(OSError, ValueError):
                self._epoll.unregister(fd)

    def close(self) -> None:
        if self._resume is not None:
            self._resume.cancel()
            self._resume = None
        if self._watching and self._loop is not None:
            with contextlib.suppress(Exception):
                self._loop.remove_reader(self._epoll.fileno())
        self._watching = False
        self._readers.clear()
        self._epoll.close()

    def _watch(self) -> None:
        self._resume = None
        if self._epoll.closed or self._loop is None:
            return
        self._loop.add_reader(self._epoll.fileno(), self._drain)
        self._watching = True

    def _window_ended(self) -> None:
        """Read what came during the window, or watch again if nothing did."""
        self._resume = None
        if self._epoll.closed or self._loop is None:
            return
        if self._epoll.poll(0):
            self._drain()
        else:
            self._watch()

    def _drain(self) -> None:
        assert self._loop is not None
        self.wakeups += 1
        poll, readers = self._epoll.poll, self._readers
        try:
            for _ in range(UDP_READS_PER_WAKE):
                ready = poll(0)
                if not ready:
                    break
                for fd, _ in ready:
                    read_one = readers.get(fd)
                    if read_one is not None:
                        read_one()
        finally:
            # Whatever a reader raised, reading must go on: look again after the window.
            if self._watching:
                self._loop.remove_reader(self._epoll.fileno())
                self._watching = False
            self._resume = self._loop.call_later(self.clock.real_seconds(self.window_s), self._window_ended)


class MavlinkLink:
    """One MAVLink connection; an async context manager that owns its socket or device.

    `on_message(msg, time)` is called for every decoded message (those `decode` names for its
    sender), `decode.skipped[system](msgid, time)` for every other frame of a known id; `send(msg,
    system_id)` packs one message as our GCS (system 255) and sends it towards that system (for
    udpin, to the address its packets last came from).
    """

    def __init__(
        self,
        url: str,
        clock: ScaledClock,
        on_message: MessageHandler,
        frame_sink: FrameSink | None = None,
        decode: DecodeSet | None = None,
        poller: DatagramPoller | None = None,
    ) -> None:
        self.address = parse_link_url(url)
        self.clock = clock
        self._on_message = on_message
        self._frame_sink = frame_sink
        self.decode = decode if decode is not None else DecodeSet()
        self._tx = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
        self._decoder = mavlink.MAVLink(None)
        self._pending: dict[Any, bytearray] = {}
        """Per sender address, the bytes of a frame not yet complete (streams only)."""
        self._peer_of_system: dict[int, Any] = {}
        self.stats: dict[int, SystemStats] = {}
        self.parse_errors = 0
        self.decoded = 0
        """Frames decoded into messages (the others of known ids were skipped by header)."""
        self.tx_dropped = 0
        """UDP datagrams the kernel would not take (send buffer full): UDP's own loss."""
        self._sock: socket.socket | None = None
        self._rx_buffer = bytearray(UDP_DATAGRAM_BYTES)
        self._rx_view = memoryview(self._rx_buffer)
        self._poller = poller
        """Reads the UDP socket with the network's others; a link on its own has its own."""
        self._own_poller = False
        self._writer: asyncio.StreamWriter | None = None
        self._reader_task: asyncio.Task[None] | None = None
        self._serial: Any = None
        self.closed = False
        self.status = "open"
        """'open', or for TCP 'connected', 'connecting (why)' or 'reconnecting (why)'."""
        self._datagrams = self.address.scheme in ("udpin", "udpout")

    @property
    def url(self) -> str:
        return self.address.url

    @property
    def local_port(self) -> int:
        """The bound port (useful with udpin://…:0)."""
        if self._sock is not None:
            return int(self._sock.getsockname()[1])
        return self.address.port

    @property
    def systems(self) -> list[int]:
        """System ids heard on this link so far."""
        return sorted(self._peer_of_system)

    async def __aenter__(self) -> MavlinkLink:
        loop = asyncio.get_running_loop()
        a = self.address
        try:
            if a.scheme == "udpin":
                sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._sock = sock
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RECEIVE_BUFFER_BYTES)
                sock.bind((a.host, a.port))
            elif a.scheme == "udpout":
                family, kind, proto, _, where = (await loop.getaddrinfo(a.host, a.port, type=socket.SOCK_DGRAM))[0]
                sock = self._sock = socket.socket(family, kind, proto)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RECEIVE_BUFFER_BYTES)
                sock.connect(where)
            elif a.scheme == "tcp":
                self.status = "connecting"
                self._reader_task = asyncio.create_task(self._keep_tcp(), name=f"mavlink-tcp {a.url}")
            else:
                self._open_serial(loop)
            if self._sock is not None:
                self._sock.setblocking(False)
                if self._poller is None:
                    self._poller, self._own_poller = DatagramPoller(self.clock), True
                self._poller.add(self._sock.fileno(), self._read_datagram)
        except OSError as exc:
            if self._sock is not None:
                self._sock.close()
            raise LinkError(f"cannot open MAVLink connection {a.url}: {exc.strerror or exc}") from None
        return self

    def _read_datagram(self) -> None:
        """One datagram from the socket (the poller calls this when it has one), into one
        reused buffer, no 64 KiB buffer per datagram."""
        try:
            size, peer = self._sock.recvfrom_into(self._rx_buffer)  # type: ignore[union-attr]
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            # ICMP port-unreachable from a peer that went away (udpout): the silence
            # watchdog handles it.
            return
        data = bytes(self._rx_view[:size])
        # One whole frame per datagram is how autopilots send: accepted without the scan.
        # Anything else, or a frame refused, goes the general way (which finds the same).
        if not (size > 11 and size == _whole_frame_size(data) and self._accept(data, peer, self.clock.now())):
            self._receive(data, peer)

    def _open_serial(self, loop: asyncio.AbstractEventLoop) -> None:
        import serial  # pyserial, a pymavlink dependency; imported only for serial links

        try:
            self._serial = serial.Serial(self.address.device, self.address.baud, timeout=0, write_timeout=0)
        except serial.SerialException as exc:
            raise LinkError(f"cannot open MAVLink connection {self.address.url}: {exc}") from None
        loop.add_reader(self._serial.fileno(), self._read_serial)

    def _read_serial(self) -> None:
        try:
            data = self._serial.read(4096)
        except OSError:
            return
        if data:
            self._receive(data, "serial")

    async def _keep_tcp(self) -> None:
        """Connect (retrying while refused: an instance that has not opened its port yet), read
        until the vehicle goes, then reconnect. One warning per outage, none per attempt; sends
        meanwhile are dropped, so nothing is written into a dead socket."""
        url = self.url
        loop = asyncio.get_running_loop()
        said = False
        while True:
            try:
                reader, writer = await asyncio.open_connection(self.address.host, self.address.port)
            except OSError as exc:
                reason = exc.strerror or str(exc)
                self.status = f"{'reconnecting' if said else 'connecting'} ({reason})"
                if not said:
                    _log.warning("%s: %s; retrying until it accepts", url, reason)
                    said = True
                await asyncio.sleep(TCP_RETRY_S)
                continue
            self._pending.pop("tcp", None)
            self._writer, self.status = writer, "connected"
            connected_at = loop.time()
            try:
                while data := await reader.read(65536):
                    self._receive(data, "tcp")
                reason = "closed by the vehicle"
            except OSError as exc:  # ConnectionResetError from an instance that exited
                reason = exc.strerror or str(exc)
            self._writer = None
            writer.close()
            self.status = f"reconnecting ({reason})"
            if not said or loop.time() - connected_at >= TCP_STABLE_S:
                _log.warning("%s: connection lost (%s); reconnecting", url, reason)
                said = True
            await asyncio.sleep(TCP_RETRY_S)

    async def __aexit__(self, *exc: object) -> None:
        self.closed = True
        if self._sock is not None:
            if self._poller is not None:
                self._poller.remove(self._sock.fileno())
                if self._own_poller:
                    self._poller.close()
            self._sock.close()
        if self._reader_task is not None:
            self._reader_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._reader_task
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(OSError):
                await self._writer.wait_closed()
        if self._serial is not None:
            with contextlib.suppress(Exception):
                asyncio.get_running_loop().remove_reader(self._serial.fileno())
            self._serial.close()

    def _receive(self, data: bytes, peer: Any) -> None:
        if self._datagrams:
            # A datagram carries whole frames: a leftover tail is a truncated or bogus frame,
            # and keeping it would swallow the start of the next datagram.
            if self._scan(data, peer) < len(data):
                self.parse_errors += 1
            return
        pending = self._pending.pop(peer, None)
        buf = data if pending is None else bytes(pending + data)
        i = self._scan(buf, peer)
        if i < len(buf):
            self._pending[peer] = bytearray(buf[i:])

    def _scan(self, buf: bytes, peer: Any) -> int:
        """Accept every whole frame in `buf`; the index of the first byte not consumed (a frame
        still incomplete), len(buf) when all were. Bytes between frames count as parse errors."""
        now = self.clock.now()
        accept = self._accept
        i, n = 0, len(buf)
        while i < n:
            start = i if buf[i] == MAVLINK2_MAGIC or buf[i] == MAVLINK1_MAGIC else _next_magic(buf, i)
            if start < 0:
                self.parse_errors += 1
                return n
            if start > i:
                self.parse_errors += 1  # bytes between frames
            size = _frame_size(buf, start)
            if size is None or start + size > n:
                return start
            if accept(buf if size == n else buf[start:start + size], peer, now):
                i = start + size
            else:  # a false start (a magic byte inside garbage): rescan just after it
                self.parse_errors += 1
                i = start + 1
        return n

    def _accept(self, frame: bytes, peer: Any, now: float) -> bool:
        """Count, log and route one whole frame; False when a known id fails its checksum.

        Decoded only when the sender's subscriber reads the id (`self.decode`): as field
        tuples where it takes them so (`DecodeSet.flat`), else as messages; the others of
        known ids are checksummed, counted and logged all the same."""
        if frame[0] == MAVLINK2_MAGIC:
            msgid, seq, system, component = frame[7] | frame[8] << 8 | frame[9] << 16, frame[4], frame[5], frame[6]
        else:
            msgid, seq, system, component = frame[5], frame[2], frame[3], frame[4]
        if system == GCS_SYSTEM_ID:
            return True
        decode = self.decode
        flat = decode.flat.get(system << 24 | msgid)  # flat_key, inline: this runs for every frame
        known = flat is not None or msgid in KNOWN_IDS
        msg = fields = None
        if flat is not None:
            try:
                fields = decode_fields(self._decoder, frame, msgid)
            except Exception:  # a corrupt frame must never stop the link
                return False
        elif known:
            if msgid in decode.of_system.get(system, decode.default):
                try:
                    msg = decode_frame(self._decoder, frame, msgid)
                except Exception:
                    return False
            elif not frame_crc_ok(frame, msgid):
                return False
        # Unknown ids cannot have their checksum checked (no CRC extra), but their sequence
        # numbers are the sender's like any other: without them every one would count as lost.
        stats = self.stats.get(system)
        if stats is None:
            stats = self.stats[system] = SystemStats()
        stats.count_rx(component, seq, len(frame))
        if self._frame_sink is not None:
            self._frame_sink(system, "rx", frame, now)
        if fields is not None:
            self._peer_of_system[system] = peer
            self.decoded += 1
            flat(fields, now)  # type: ignore[misc]
        elif msg is not None:
            self._peer_of_system[system] = peer
            self.decoded += 1
            self._on_message(msg, now)
        elif known:
            self._peer_of_system[system] = peer
            skipped = decode.skipped.get(system)
            if skipped is not None:
                skipped(msgid, now)
        elif len(stats.foreign_ids) < MAX_FOREIGN_IDS:  # bounded: garbage can look like any id
            stats.foreign_ids.add(msgid)
        return True

    def send(self, msg: Any, system_id: int | None = None) -> None:
        """Pack `msg` as the GCS and send it towards `system_id` (None: every peer of the link).

        Never blocks: a UDP datagram, a buffered stream write or a non-blocking serial write.
        Sending before a udpin link has heard the system is a no-op (no address yet).
        """
        if self.closed:
            return
        frame = msg.pack(self._tx)
        self._tx.seq = (self._tx.seq + 1) % 256
        self._send_frame(frame, system_id)

    def send_payload(self, msgid: int, payload: bytes, system_id: int | None = None) -> None:
        """`send` for a message already packed into its payload (wire order, as its class's
        `unpacker` packs it): the frame `msg.pack` would make, in the same sequence, without
        building a pymavlink message per send (a setpoint per vehicle per tick)."""
        if self.closed:
            return
        tx = self._tx
        body = payload.rstrip(b"\0") or payload[:1]  # MAVLink 2 trims trailing zeros, as pymavlink's pack
        header = _V2_HEADER.pack(MAVLINK2_MAGIC, len(body), 0, 0, tx.seq, tx.srcSystem, tx.srcComponent,
                                 msgid & 0xFFFF, msgid >> 16)
        crc = crc16(header[1:] + body + _CRC_EXTRAS[msgid])
        tx.seq = (tx.seq + 1) % 256
        self._send_frame(header + body + _CRC.pack(crc), system_id)

    def _send_frame(self, frame: bytes, system_id: int | None) -> None:
        scheme = self.address.scheme
        if system_id and scheme == "udpin":
            # One system on a udpin link (every setpoint): what the general case below does
            # for it, without the target list and set.
            peer = self._peer_of_system.get(system_id)
            if peer is not None:
                self._send_datagram(frame, peer)
                self._count_tx(system_id, frame, self.clock.now())
            return
        targets = [system_id] if system_id is not None else (self.systems or [0])
        if scheme == "udpin":
            peers = {self._peer_of_system[s] for s in targets if s in self._peer_of_system}
            for peer in peers:
                self._send_datagram(frame, peer)
        elif scheme == "udpout":
            self._send_datagram(frame, None)
        elif self._writer is not None:
            if not self._writer.transport.is_closing():
                self._writer.write(frame)
        elif self._serial is not None:
            with contextlib.suppress(Exception):
                self._serial.write(frame)
        now = self.clock.now()
        for system in targets:
            if system and (system in self._peer_of_system or scheme != "udpin"):
                self._count_tx(system, frame, now)

    def _count_tx(self, system: int, frame: bytes, now: float) -> None:
        """A frame sent to `system`: its counters, and the log."""
        stats = self.stats.get(system)
        if stats is None:
            stats = self.stats[system] = SystemStats()
        stats.tx_messages += 1
        stats.tx_bytes += len(frame)
        if self._frame_sink is not None:
            self._frame_sink(system, "tx", frame, now)

    def _send_datagram(self, frame: bytes, peer: Any) -> None:
        """One datagram to `peer` (None: the connected udpout peer); a full send buffer drops
        it (counted), a peer that went away (ICMP refused) is the silence watchdog's business."""
        sock = self._sock
        if sock is None:
            return
        try:
            if peer is None:
                sock.send(frame)
            else:
                sock.sendto(frame, peer)
        except (BlockingIOError, InterruptedError):
            self.tx_dropped += 1
        except OSError:
            pass

    def send_heartbeat(self) -> None:
        """Our GCS HEARTBEAT (type GCS, autopilot INVALID) to every peer of the link."""
        msg = gcs_heartbeat()
        if self.address.scheme == "udpin":
            for system in self.systems:
                self.send(msg, system)
        else:
            self.send(msg, None)


NewSystemHandler = Callable[[int, Any], None]
"""(system id, its first HEARTBEAT from an autopilot component)."""


class MavlinkNetwork:
    """The links of one mission, routing by system id; sends our heartbeat at 1 Hz.

    `subscribe(system_id, handler, message_ids, on_frame)` receives the messages of that
    system whose ids it names (all, when None), decoded, and the id and time of every other
    frame of a known id; `on_new_system` is called once per system id on its first autopilot
    HEARTBEAT (not from GCSs or from components that are not autopilots).
    """

    def __init__(
        self,
        urls: list[str],
        clock: ScaledClock,
        frame_sink: FrameSink | None = None,
        on_new_system: NewSystemHandler | None = None,
    ) -> None:
        if not urls:
            raise LinkUrlError("no connection URL given")
        self.clock = clock
        self.decode = DecodeSet(default=DISCOVERY_IDS)
        """Shared by the links: what each system's subscriber reads, HEARTBEAT for the rest."""
        self.poller = DatagramPoller(clock)
        """Reads every UDP link's socket (one wake-up per window for the whole fleet)."""
        self.links = [MavlinkLink(url, clock, self._route, frame_sink, self.decode, self.poller)
                      for url in urls]
        self._link_of_system: dict[int, MavlinkLink] = {}
        self._handlers: dict[int, MessageHandler] = {}
        self._heartbeats: dict[int, Any] = {}
        self._on_new_system = on_new_system
        self._new_system = asyncio.Event()
        self._stack = contextlib.AsyncExitStack()
        self._heartbeat_task: asyncio.Task[None] | None = None

    async def __aenter__(self) -> MavlinkNetwork:
        await self._stack.__aenter__()
        try:
            for link in self.links:
                await self._stack.enter_async_context(link)
        except BaseException:
            await self._stack.aclose()
            raise
        self._heartbeat_task = asyncio.create_task(self._send_heartbeats(), name="gcs-heartbeat")
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._heartbeat_task is not None:
            self._heartbeat_task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._heartbeat_task
        try:
            await self._stack.aclose()
        finally:
            self.poller.close()

    async def _send_heartbeats(self) -> None:
        next_beat = self.clock.now()
        while True:
            for link in self.links:
                link.send_heartbeat()
            next_beat += HEARTBEAT_PERIOD_S
            await self.clock.sleep_until(next_beat)

    def _route(self, msg: Any, now: float) -> None:
        system = msg.get_srcSystem()
        if system not in self._heartbeats and msg.get_type() == "HEARTBEAT" and _is_autopilot(msg):
            self._heartbeats[system] = msg
            link = self._link_of_system[system] = self._link_for(system)
            link.send(gcs_heartbeat(), system)  # greet at once rather than at the next 1 Hz beat
            self._new_system.set()
            if self._on_new_system is not None:
                self._on_new_system(system, msg)
        handler = self._handlers.get(system)
        if handler is not None:
            handler(msg, now)

    def _link_for(self, system: int) -> MavlinkLink:
        for link in self.links:
            if system in link.systems:
                return link
        raise LinkError(f"system {system} routed but heard on no link")

    @property
    def systems(self) -> dict[int, Any]:
        """System id → its first autopilot HEARTBEAT, for every vehicle heard so far."""
        return dict(self._heartbeats)

    def subscribe(self, system_id: int, handler: MessageHandler, message_ids: Iterable[int] | None = None,
                  on_frame: FrameHandler | None = None, on_fields: Mapping[int, FieldsHandler] | None = None) -> None:
        """`handler` gets the system's messages of `message_ids` decoded (every known id when
        None); `on_fields` (message id → handler) the messages of flat ids as field tuples
        instead (`decode_fields`; never HEARTBEAT, which discovery reads as a message);
        `on_frame` the id and time of its other frames of known ids, undecoded. One
        subscriber per system: a second replaces the first."""
        fields = dict(on_fields or {})
        bad = [i for i in fields if not is_flat(i) or i in DISCOVERY_IDS]
        if bad:
            raise ValueError(f"message ids {bad} cannot be taken as field tuples (not flat, or HEARTBEAT)")
        self._handlers[system_id] = handler
        if on_frame is None:
            self.decode.skipped.pop(system_id, None)
        else:
            self.decode.skipped[system_id] = on_frame
        self.decode.of_system[system_id] = (
            KNOWN_IDS if message_ids is None else DISCOVERY_IDS | {i for i in message_ids if i in KNOWN_IDS})
        flat = self.decode.flat
        for key in [key for key in flat if key >> 24 == system_id]:
            del flat[key]
        flat.update((flat_key(system_id, msgid), take) for msgid, take in fields.items())

    @property
    def decoded(self) -> int:
        """Frames decoded so far, over all links (`stats` counts every frame)."""
        return sum(link.decoded for link in self.links)

    def send(self, system_id: int, msg: Any) -> None:
        """Send to one system over the link it was heard on (no-op before it was heard)."""
        link = self._link_of_system.get(system_id)
        if link is not None:
            link.send(msg, system_id)

    def send_payload(self, system_id: int, msgid: int, payload: bytes) -> None:
        """`send` of a message packed into its payload (`MavlinkLink.send_payload`)."""
        link = self._link_of_system.get(system_id)
        if link is not None:
            link.send_payload(msgid, payload, system_id)

    async def wait_for_systems(self, system_ids: set[int], timeout_s: float) -> set[int]:
        """Wait (mission seconds) until every id in `system_ids` has sent a HEARTBEAT;
        returns the ids still missing at the deadline (empty when all arrived)."""
        deadline = self.clock.now() + timeout_s
        while True:
            missing = system_ids - set(self._heartbeats)
            remaining = deadline - self.clock.now()
            if not missing or remaining <= 0:
                return missing
            self._new_system.clear()
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(self._new_system.wait(), self.clock.real_seconds(remaining))

    def stats(self, system_id: int) -> dict[str, float]:
        """Link counters of one system (summed over the links that carried it)."""
        total = SystemStats()
        for link in self.links:
            s = link.stats.get(system_id)
            if s is not None:
                total.rx_messages += s.rx_messages
                total.rx_bytes += s.rx_bytes
                total.tx_messages += s.tx_messages
                total.tx_bytes += s.tx_bytes
                total.rx_lost += s.rx_lost
        return total.to_json()

    def foreign_ids(self, system_id: int) -> set[int]:
        """Ids the dialect does not know that this system's frames carried (`SystemStats.foreign_ids`)."""
        return set().union(*(link.stats[system_id].foreign_ids for link in self.links if system_id in link.stats))

    @property
    def parse_errors(self) -> int:
        return sum(link.parse_errors for link in self.links)


def _next_magic(buf: bytes | bytearray, start: int) -> int:
    """Index of the first MAVLink 1 or 2 start byte at or after `start`; -1 if none."""
    hits = [i for i in (buf.find(MAVLINK2_MAGIC, start), buf.find(MAVLINK1_MAGIC, start)) if i >= 0]
    return min(hits, default=-1)


def _whole_frame_size(frame: bytes) -> int:
    """The length a datagram that starts with a frame header would have if it held exactly
    that frame; -1 when it does not start with a magic byte."""
    if frame[0] == MAVLINK2_MAGIC:
        return 12 + frame[1] + (13 if frame[2] & MAVLINK2_SIGNED else 0)
    return 8 + frame[1] if frame[0] == MAVLINK1_MAGIC else -1


def _frame_size(buf: bytes | bytearray, start: int) -> int | None:
    """Length of the frame starting at `start` from its header; None while the header is incomplete."""
    if buf[start] == MAVLINK2_MAGIC:
        if len(buf) - start < 3:
            return None
        return 10 + buf[start + 1] + 2 + (13 if buf[start + 2] & MAVLINK2_SIGNED else 0)
    if len(buf) - start < 2:
        return None
    return 6 + buf[start + 1] + 2


def gcs_heartbeat() -> Any:
    """Our HEARTBEAT: type GCS, autopilot INVALID, MAVLink 2."""
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                             mavlink.MAV_STATE_ACTIVE, 3)


def _is_autopilot(heartbeat: Any) -> bool:
    return heartbeat.type != mavlink.MAV_TYPE_GCS and heartbeat.autopilot != mavlink.MAV_AUTOPILOT_INVALID


def udpin_urls(host: str, base_port: int, count: int) -> list[str]:
    """One udpin URL per vehicle on ports base..base+count-1 (the PX4 SITL convention)."""
    return [f"udpin://{host}:{base_port + i}" for i in range(count)]
