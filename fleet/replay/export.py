"""Exports of a flight log: one CSV per channel, and the raw MAVLink as a standard .tlog.

A .tlog (MAVProxy, QGroundControl, pymavlink's `mavutil.mavlink_connection`) is every frame
as it crossed the link, each prefixed with its time as an 8-byte big-endian count of
microseconds since the Unix epoch; both directions of every vehicle go into the one file in
time order, as a ground station's own telemetry log holds them.
"""

from __future__ import annotations

import csv
import json
import struct
from pathlib import Path
from typing import Any

# ardupilotmega: common plus ArduPilot's own messages (EKF_STATUS_REPORT 193, …); a superset, so PX4
# logs name their frames the same.
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from fleet.log.channels import MAVLINK_ENCODING
from fleet.replay.read import LogContents, LogReadError

MAVLINK1_MAGIC = 0xFE
MAVLINK2_MAGIC = 0xFD


def _flatten(value: Any, prefix: str, row: dict[str, Any]) -> None:
    if isinstance(value, dict):
        for key, item in value.items():
            _flatten(item, f"{prefix}.{key}" if prefix else str(key), row)
    elif isinstance(value, list) and all(not isinstance(v, (dict, list)) for v in value):
        for i, item in enumerate(value):
            row[f"{prefix}.{i}"] = item
    elif isinstance(value, list):
        row[prefix] = json.dumps(value)
    else:
        row[prefix] = value


def mavlink_header(frame: bytes) -> dict[str, Any]:
    """Message id, name, sequence and source of one raw frame (v1 or v2), without decoding it."""
    if len(frame) >= 10 and frame[0] == MAVLINK2_MAGIC:
        seq, sysid, compid = frame[4], frame[5], frame[6]
        msgid = frame[7] | frame[8] << 8 | frame[9] << 16
    elif len(frame) >= 6 and frame[0] == MAVLINK1_MAGIC:
        seq, sysid, compid, msgid = frame[2], frame[3], frame[4], frame[5]
    else:
        return {"msgid": None, "name": "UNKNOWN", "seq": None, "sysid": None, "compid": None}
    message_type = mavlink2.mavlink_map.get(msgid)
    name = message_type.msgname if message_type is not None else f"MSG_{msgid}"
    return {"msgid": msgid, "name": name, "seq": seq, "sysid": sysid, "compid": compid}


def _csv_name(topic: str) -> str:
    return topic.strip("/").replace("/", "_") + ".csv"


def export_csv(contents: LogContents, directory: str | Path) -> list[Path]:
    """One CSV per channel (rows in log order); returns the files written."""
    directory = Path(directory)
    rows_by_topic: dict[str, list[dict[str, Any]]] = {c.topic: [] for c in contents.channels.values()}
    for message in contents.messages:
        row: dict[str, Any] = {"log_time_ns": message.log_time_ns, "publish_time_ns": message.publish_time_ns}
        if message.encoding == MAVLINK_ENCODING:
            row.update(mavlink_header(message.data))
            row["length"] = len(message.data)
            row["frame_hex"] = message.data.hex()
        else:
            _flatten(json.loads(message.data), "", row)
        rows_by_topic.setdefault(message.topic, []).append(row)
    try:
        directory.mkdir(parents=True, exist_ok=True)
        written = []
        for topic, rows in rows_by_topic.items():
            columns: dict[str, None] = {}
            for row in rows:
                columns.update(dict.fromkeys(row))
            path = directory / _csv_name(topic)
            with open(path, "w", newline="") as stream:
                writer = csv.DictWriter(stream, fieldnames=list(columns) or ["log_time_ns", "publish_time_ns"])
                writer.writeheader()
                writer.writerows(rows)
            written.append(path)
    except OSError as exc:
        raise LogReadError(f"cannot write CSV files into {directory}: {exc.strerror or exc}") from None
    return written


def export_tlog(contents: LogContents, path: str | Path) -> int:
    """Every logged MAVLink frame into a .tlog in log-time order; returns the frame count.
    Raises LogReadError, writing nothing, when the log holds no frames."""
    path = Path(path)
    frames = sorted(contents.frames, key=lambda f: f.log_time_ns)
    if not frames:
        raise LogReadError("the log holds no MAVLink frames, so there is no .tlog to write (a flight "
                           "with --backend mavsdk logs none: MAVSDK owns the link and hands over no frames)")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, "wb") as stream:
            for frame in frames:
                stream.write(struct.pack(">Q", frame.log_time_ns // 1000))
                stream.write(frame.data)
    except OSError as exc:
        raise LogReadError(f"cannot write {path}: {exc.strerror or exc}") from None
    return len(frames)


HEARTBEAT_MSGID = 0
SETPOINT_MSGID = 84
"""SET_POSITION_TARGET_LOCAL_NED: the velocity setpoint the mission streams."""
HEARTBEAT_GAP_S = 1.5
"""Autopilots send HEARTBEAT at 1 Hz; a longer silence than this is a missed beat."""


def mavlink_statistics(contents: LogContents) -> dict[str, dict[str, Any]]:
    """Per vehicle, from the logged frames (mission clock): frames and bytes each way,
    HEARTBEATs received and their gaps, the setpoint rate achieved, the message mix."""
    stats: dict[str, dict[str, Any]] = {}
    beats: dict[int, list[float]] = {}
    setpoints: dict[int, list[float]] = {}
    for frame in contents.frames:
        entry = stats.setdefault(str(frame.vehicle), {"frames_rx": 0, "frames_tx": 0, "bytes_rx": 0, "bytes_tx": 0,
                                                      "messages_rx": {}})
        entry[f"frames_{frame.direction}"] += 1
        entry[f"bytes_{frame.direction}"] += len(frame.data)
        header = mavlink_header(frame.data)
        if frame.direction == "rx":
            entry["messages_rx"][header["name"]] = entry["messages_rx"].get(header["name"], 0) + 1
            if header["msgid"] == HEARTBEAT_MSGID:
                beats.setdefault(frame.vehicle, []).append(frame.time_s)
        elif header["msgid"] == SETPOINT_MSGID:
            setpoints.setdefault(frame.vehicle, []).append(frame.time_s)
    for key, entry in stats.items():
        times = sorted(beats.get(int(key), []))
        gaps = [b - a for a, b in zip(times, times[1:])]
        entry["heartbeats"] = len(times)
        entry["heartbeat_gaps"] = sum(1 for g in gaps if g > HEARTBEAT_GAP_S)
        entry["max_heartbeat_gap_s"] = max(gaps, default=0.0)
        sent = sorted(setpoints.get(int(key), []))
        span = sent[-1] - sent[0] if len(sent) > 1 else 0.0
        entry["setpoints_sent"] = len(sent)
        entry["setpoint_rate_hz"] = (len(sent) - 1) / span if span > 0.0 else 0.0
    return stats


def format_mavlink_statistics(stats: dict[str, dict[str, Any]]) -> str:
    lines = ["MAVLink (from the logged frames):"]
    for key, s in sorted(stats.items(), key=lambda item: int(item[0])):
        mix = ", ".join(f"{name} {count}" for name, count in sorted(s["messages_rx"].items(), key=lambda i: -i[1])[:5])
        lines += [
            f"  UAV {key}: rx {s['frames_rx']} frames / {s['bytes_rx']} B, tx {s['frames_tx']} frames / {s['bytes_tx']} B; "
            f"{s['heartbeats']} HEARTBEATs, {s['heartbeat_gaps']} gaps > {HEARTBEAT_GAP_S:g} s "
            f"(longest {s['max_heartbeat_gap_s']:.2f} s); setpoints {s['setpoints_sent']} at {s['setpoint_rate_hz']:.1f} Hz",
            f"    received: {mix or 'nothing'}",
        ]
    if not stats:
        lines.append("  no frames logged")
    return "\n".join(lines)
