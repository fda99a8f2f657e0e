"""`agrifleet mock SCENARIO ...`: run K mock autopilots and print one status line per vehicle.

The options are declared in `fleet/cli/main.py` (the parser stays import-light); this module turns
them into `Faults` and the fleet's transport (UDP as PX4 SITL, or `--tcp` as ArduPilot SITL,
`--open-after` late), runs the fleet until Ctrl-C and prints its state about once a second.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
from typing import Any, TextIO

from sim.clock import ScaledClock
from sim.autopilot.faults import FaultError, Faults
from sim.autopilot.server import TCP_PORT_STRIDE, MockFleet
from sim.scenario import load_scenario, with_dynamics

STATUS_PERIOD_S = 1.0
UDP_BASE_PORT, TCP_BASE_PORT = 14540, 5760
"""PX4 SITL's API-client port and ArduPilot SITL's SERIAL0."""


class OptionError(argparse.ArgumentTypeError):
    """A command-line value that cannot be used; the message names the option."""


def _numbers(text: str, count: int, option: str) -> tuple[float, ...]:
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != count or not all(math.isfinite(v) for v in values):
        raise OptionError(f"{option}: expected {count} comma-separated numbers, got {text!r}")
    return values


def faults_from_options(
    loss_pct: float = 0.0,
    latency_ms: float = 0.0,
    cut_at: float | None = None,
    restore_at: float | None = None,
    gps_loss_at: float | None = None,
    wind: str | None = None,
    drain: float = 1.0,
    option_prefix: str = "--",
) -> Faults:
    """Faults from CLI-style values; OptionError names the option that is wrong."""
    if restore_at is not None and cut_at is None:
        raise OptionError(f"{option_prefix}restore-at needs {option_prefix}cut-at")
    wind_ne = (0.0, 0.0) if wind is None else _numbers(wind, 2, f"{option_prefix}wind")
    if not 0.0 <= loss_pct <= 100.0:
        raise OptionError(f"{option_prefix}loss: must be a percentage 0..100, got {loss_pct:g}")
    try:
        return Faults(
            packet_loss=loss_pct / 100.0,
            latency_s=latency_ms / 1000.0,
            link_cut_s=None if cut_at is None else (cut_at, restore_at),
            gps_loss_s=gps_loss_at,
            wind_ne_mps=(wind_ne[0], wind_ne[1]),
            battery_drain_factor=drain,
        )
    except FaultError as exc:
        # Say it in the terms the user typed: option names and units, not Faults' fields.
        option, rule, given = {
            "latency_s": ("latency-ms", "must be finite and >= 0 ms", latency_ms),
            "link_cut_s": ("restore-at", "must come after --cut-at", restore_at),
            "gps_loss_s": ("gps-loss-at", "must be a finite time in seconds", gps_loss_at),
            "wind_ne_mps": ("wind", "must be two finite numbers N,E in m/s", wind),
            "battery_drain_factor": ("drain", "must be a finite factor > 0", drain),
        }.get(exc.field, ("fault options", str(exc), ""))
        raise OptionError(f"{option_prefix}{option}: {rule}, got {given!r}") from None


_VEHICLE_FAULT_KEYS = {
    "loss": ("loss_pct", float),
    "latency-ms": ("latency_ms", float),
    "cut-at": ("cut_at", float),
    "restore-at": ("restore_at", float),
    "gps-loss-at": ("gps_loss_at", float),
    "wind": ("wind", str),
    "drain": ("drain", float),
}


def vehicle_fault(text: str, base: dict[str, Any], num_vehicles: int) -> tuple[int, Faults]:
    """`I:key=value[:key=value...]` (keys as the global options) → (vehicle index, Faults)."""
    head, _, rest = text.partition(":")
    try:
        index = int(head)
    except ValueError:
        raise OptionError(f"--vehicle-fault {text!r}: must start with a vehicle index, e.g. 1:loss=20") from None
    if not 0 <= index < num_vehicles:
        raise OptionError(f"--vehicle-fault {text!r}: vehicle {index} does not exist (0..{num_vehicles - 1})")
    values = dict(base)
    for item in filter(None, rest.split(":")):
        key, eq, value = item.partition("=")
        if not eq or key not in _VEHICLE_FAULT_KEYS:
            raise OptionError(f"--vehicle-fault {text!r}: {item!r} is not key=value with key one of {', '.join(_VEHICLE_FAULT_KEYS)}")
        name, kind = _VEHICLE_FAULT_KEYS[key]
        try:
            values[name] = kind(value)
        except ValueError:
            raise OptionError(f"--vehicle-fault {text!r}: {key} must be a number, got {value!r}") from None
    return index, faults_from_options(**values, option_prefix=f"--vehicle-fault {index}:")


def parse_host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise OptionError(f"--gcs: expected HOST:PORT, got {text!r}")
    return host, int(port)


def status_line(snapshot: dict[str, Any]) -> str:
    """One vehicle's state in one line: mode, arming, position, height, battery, link counts."""
    n, e, _ = snapshot["position_ned_m"]
    links = snapshot["links"]
    rx = sum(link.get("rx", 0) for link in links)
    tx = sum(link.get("tx", 0) for link in links)
    lost = sum(link.get("rx_lost", 0) + link.get("tx_lost", 0) + link.get("rx_cut", 0) + link.get("tx_cut", 0) for link in links)
    dropped = sum(snapshot["drops"].values())
    return (
        f"#{snapshot['system_id']:<3d} {snapshot['mode']:<13s} {'ARMED   ' if snapshot['armed'] else 'disarmed'} "
        f"{snapshot['landed_state']:<9s} N {n:7.1f} E {e:7.1f} h {snapshot['height_m']:5.1f} m  "
        f"batt {100 * snapshot['battery_fraction']:5.1f}% {snapshot['battery_voltage_v']:5.2f} V  "
        f"gps {'3D ' if snapshot['gps_fix'] else 'NO '} rx {rx} tx {tx} faulted {lost} dropped {dropped}"
    )


async def _serve(mocks: MockFleet, out: TextIO) -> None:
    async with mocks:
        first, last = mocks.port_of(0), mocks.port_of(len(mocks.vehicles) - 1)
        where = (f"serving TCP on {mocks.host}:{first}..{last} every {TCP_PORT_STRIDE}"
                 f"{f' from t = {mocks.open_after_s:g} s' if mocks.open_after_s else ''}"
                 if mocks.tcp else f"sending to {mocks.host}:{first}..{last}")
        print(
            f"{len(mocks.vehicles)} {mocks.personality.name} mock(s) {where}"
            f"{f' and {mocks.gcs[0]}:{mocks.gcs[1]}' if mocks.gcs else ''} at {mocks.clock.speedup:g}x; Ctrl-C stops",
            file=out,
            flush=True,
        )
        while True:
            await asyncio.sleep(STATUS_PERIOD_S)
            print(f"t = {mocks.clock.now():8.1f} s", file=out)
            for vehicle in mocks.vehicles:
                print("  " + status_line(vehicle.snapshot()), file=out)
            out.flush()


def cli_main(args: argparse.Namespace) -> int:
    scenario = with_dynamics(load_scenario(args.scenario), args.dynamics)
    count = scenario.num_uavs if args.vehicles is None else args.vehicles
    if not 1 <= count <= 250:
        raise OptionError(f"--vehicles: must be 1..250, got {count}")
    base_port = args.base_port if args.base_port is not None else TCP_BASE_PORT if args.tcp else UDP_BASE_PORT
    last_port = base_port + (TCP_PORT_STRIDE if args.tcp else 1) * (count - 1)
    if last_port > 65535:
        raise OptionError(f"--base-port {base_port}: {count} mocks need ports up to {last_port}, past 65535")
    if args.first_vehicle < 0:
        raise OptionError(f"--first-vehicle: must be a vehicle index >= 0, got {args.first_vehicle}")
    if args.open_after and not args.tcp:
        raise OptionError("--open-after is for --tcp: a UDP mock has no port to open")
    if not (math.isfinite(args.open_after) and args.open_after >= 0.0):
        raise OptionError(f"--open-after: must be seconds >= 0, got {args.open_after:g}")
    if args.ekf_startup_s is not None and not (math.isfinite(args.ekf_startup_s) and args.ekf_startup_s >= 0.0):
        raise OptionError(f"--ekf-startup-s: must be seconds >= 0, got {args.ekf_startup_s:g}")
    if args.streams == "sitl" and args.autopilot != "px4":
        raise OptionError(f"--streams sitl is PX4's stream set; {args.autopilot} streams only what a client asks for")
    base = {
        "loss_pct": args.loss, "latency_ms": args.latency_ms, "cut_at": args.cut_at,
        "restore_at": args.restore_at, "gps_loss_at": args.gps_loss_at, "wind": args.wind, "drain": args.drain,
    }
    common = faults_from_options(**base)
    faults = {i: common for i in range(count)}
    for text in args.vehicle_fault or []:
        index, fault = vehicle_fault(text, base, count)
        faults[index] = fault
    gcs = parse_host_port(args.gcs) if args.gcs else None
    mocks = MockFleet(
        scenario, autopilot=args.autopilot, num_vehicles=count, base_port=base_port,
        gcs=gcs, clock=ScaledClock(args.speedup), faults=faults,
        tcp=args.tcp, open_after_s=args.open_after, ekf_startup_s=args.ekf_startup_s,
        first_vehicle=args.first_vehicle, stream_profile=args.streams,
    )
    try:
        asyncio.run(_serve(mocks, sys.stdout))
    except KeyboardInterrupt:
        print("stopped", file=sys.stderr)
    except OSError as exc:
        print(f"error: cannot open {'TCP' if args.tcp else 'UDP'} sockets on {base_port}: {exc}", file=sys.stderr)
        return 1
    return 0


__all__ = ["cli_main", "faults_from_options", "status_line", "vehicle_fault"]
