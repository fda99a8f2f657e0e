"""`agrifleet fly`: start mocks (or open real links), fly one mission, print the summary.

Context managers nest so that Ctrl-C and errors close things in order: the vehicles' links
first, then MQTT, then the flight log, then the in-process mocks. The first Ctrl-C commands
every vehicle to hold, then land, and waits for the landing; a second one quits at once.
The pure-simulation figures of the same policy are printed beside the flight's.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import datetime as dt
import json
import math
import random
import signal
import socket
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from fleet.cli import args as cli_args
from fleet.cli.args import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, UsageError

if TYPE_CHECKING:  # the verb's options are built on every `agrifleet` start: keep that light
    import numpy as np

    from fleet.mavlink.geo import FieldFrame
    from fleet.mission.config import MissionConfig
    from fleet.mission.manager import Mission, MissionResult
    from sim.clock import ScaledClock
    from sim.scenario import Scenario


def add_fly_arguments(fly: argparse.ArgumentParser) -> None:
    """The options of `agrifleet fly` (main.py adds the subparser and calls this)."""
    fly.add_argument("scenario", metavar="SCENARIO", help="scenario TOML file")
    fly.add_argument("--policy", default="default", help="checkpoint path, shipped name, 'default', 'planner' or 'planner-tuned'")
    where = fly.add_mutually_exclusive_group()
    where.add_argument("--mock", action="store_true", help="fly the scenario's K in-process mock autopilots (default)")
    where.add_argument("--connect", nargs="+", metavar="URL", default=None,
                       help="MAVLink URLs: udpin://0.0.0.0:14550, udpout://h:p, tcp://h:p, serial:///dev/ttyUSB0:57600")
    where.add_argument("--sitl", choices=["px4", "ardupilot"], default=None,
                       help="start K instances of your firmware build (--firmware) as `agrifleet sitl` does, fly, stop them")
    fly.add_argument("--firmware", default=None, metavar="PATH", help="--sitl: PX4's build/px4_sitl_default or the arducopter binary")
    fly.add_argument("--autopilot", choices=["auto", "px4", "ardupilot"], default=None,
                     help="mock personality (default px4) / dialect check with --connect (default auto)")
    fly.add_argument("--backend", choices=["pymavlink", "mavsdk"], default="pymavlink",
                     help="MAVLink client library the mission flies through (default pymavlink)")
    fly.add_argument("--mqtt", metavar="URL", default=None, help="publish on MQTT, e.g. mqtt://127.0.0.1:1883")
    fly.add_argument("--mqtt-prefix", type=cli_args.mqtt_prefix, metavar="PREFIX", default="fleet",
                     help="MQTT topic prefix (default fleet)")
    log = fly.add_mutually_exclusive_group()
    log.add_argument("--log", type=cli_args.output_file, metavar="FILE", default=None, help="MCAP flight log (default runs/fly-SCENARIO-TIME.mcap)")
    log.add_argument("--no-log", action="store_true", help="write no flight log")
    fly.add_argument("--foxglove", nargs="?", const=cli_args.FOXGLOVE_DEFAULT, type=cli_args.foxglove_address,
                     metavar="[HOST:]PORT", default=None,
                     help="serve the flight log's channels live to the Foxglove app (default 127.0.0.1:8765; "
                          "binds to loopback unless HOST names another interface, e.g. 0.0.0.0, which opens "
                          "it to the network: your explicit choice; port 0 takes a free one)")
    fly.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    fly.add_argument("--speedup", type=cli_args.speedup, default=1.0, metavar="X", help="mocks only: run mocks and loops X times faster")
    fly.add_argument("--plot", type=cli_args.output_file, metavar="FILE", default=None, help="write the flown trajectory map (PNG)")
    fly.add_argument("--map", nargs="+", metavar="SYSID=uavK", default=None, help="match system ids to scenario UAVs")
    fly.add_argument("--base-port", type=cli_args.udp_port, default=None, help="mocks: first UDP port (default: free ports)")
    fly.add_argument("--landing", choices=["rtl", "land"], default="rtl", help="at the end: return to launch or land in place")
    fly.add_argument("--preflight-timeout", type=_seconds, default=None, metavar="S",
                     help="how long preflight waits for every vehicle's checks (default 60 s: ArduCopter's "
                          "EKF needs about 42 s after boot)")
    fly.add_argument("--link-latency", type=_seconds, default=None, metavar="S",
                     help="one-way link latency the safety shield allows for (default 0.1 s)")
    fly.add_argument("--no-set-limits", action="store_true",
                     help="leave the autopilots' horizontal speed limit (MPC_XY_VEL_MAX, WPNAV_SPEED) as it is "
                          "instead of setting it to the scenario's v_max for the flight")
    fly.add_argument("--trim-streams", action="store_true",
                     help="stop every autopilot stream the mission does not read (PX4 SITL: ~220 → ~35 frames/s "
                          "per vehicle): less CPU and link load for large fleets; the log keeps fewer raw frames")
    fly.add_argument("--real", action="store_true", help="required with --connect: these are real aircraft")
    fly.add_argument("--yes", action="store_true", help="skip the typed confirmation of --real")


def _seconds(text: str) -> float:
    """A finite duration ≥ 0 in seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0.0):
        raise argparse.ArgumentTypeError(f"must be a finite number of seconds ≥ 0, got {text}")
    return value


def mission_config(args: argparse.Namespace) -> MissionConfig:
    """The mission's thresholds from `fly`'s options (defaults where an option is not given)."""
    from fleet.mission.config import MissionConfig

    config = MissionConfig(landing=args.landing, set_speed_limits=not args.no_set_limits, trim_streams=args.trim_streams)
    if args.preflight_timeout is not None:
        config = dataclasses.replace(config, preflight_timeout_s=args.preflight_timeout)
    if args.link_latency is not None:
        config = dataclasses.replace(config, link_latency_s=args.link_latency)
    return config


def parse_system_map(items: list[str] | None, num_uavs: int) -> dict[int, int] | None:
    """`--map 5=uav0 7=1` → {5: 0, 7: 1}, completed with the default k+1 → k for the others."""
    if not items:
        return None
    mapping: dict[int, int] = {}
    for item in items:
        sysid, eq, uav = item.partition("=")
        uav = uav.strip().removeprefix("uav")
        if not eq or not sysid.strip().isdigit() or not uav.isdigit():
            raise UsageError(f"--map {item!r}: expected SYSID=uavK, e.g. 5=uav0")
        sid, k = int(sysid), int(uav)
        if not 1 <= sid <= 254:
            raise UsageError(f"--map {item!r}: system id must be 1..254")
        if not 0 <= k < num_uavs:
            raise UsageError(f"--map {item!r}: the scenario has uav0..uav{num_uavs - 1}")
        if k in mapping.values() or sid in mapping:
            raise UsageError(f"--map {item!r}: system id or UAV mapped twice")
        mapping[sid] = k
    for k in range(num_uavs):
        if k not in mapping.values():
            if k + 1 in mapping:
                raise UsageError(f"--map leaves uav{k} unmapped and its default system id {k + 1} is taken")
            mapping[k + 1] = k
    return mapping


def event_loop_factory(kind: str = "auto") -> Any:
    """uvloop's event loop factory when installed (`pip install agrifleet[fast]`; "auto") or
    asked for ("uvloop"), else None: asyncio's own (as "asyncio")."""
    if kind == "asyncio":
        return None
    try:
        import uvloop
    except ImportError:
        if kind == "uvloop":
            raise
        return None
    return uvloop.new_event_loop


PORT_POOL = range(20000, 32768)
"""Where `free_base_port` looks: below every common ephemeral range (Linux 32768–60999,
macOS and Windows 49152–65535), so no socket the kernel numbers itself (a mock's udpout
socket, an MQTT client) can take a port between the check and the caller's own bind; an
ephemeral base once lost a fresh-clone test run to "Address already in use"."""


def free_base_port(count: int, host: str = "127.0.0.1", stride: int = 1, tcp: bool = False) -> int:
    """A base port whose base + stride·i (i < count) are all free UDP (or TCP) ports, checked
    by binding them: the mocks' UDP ports, or SITL-style TCP ports 10 apart. Drawn at random
    from `PORT_POOL`, so concurrent runs seldom try the same ones."""
    if stride * (count - 1) >= len(PORT_POOL):
        raise OSError(f"{count} ports {stride} apart do not fit in ports {PORT_POOL.start}–{PORT_POOL.stop - 1}")
    kind = socket.SOCK_STREAM if tcp else socket.SOCK_DGRAM
    draw = random.SystemRandom()
    for _ in range(50):
        base = draw.randrange(PORT_POOL.start, PORT_POOL.stop - stride * (count - 1))
        socks = []
        try:
            for i in range(count):
                s = socket.socket(socket.AF_INET, kind)
                socks.append(s)
                s.bind((host, base + stride * i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError(f"no {count} free {'TCP' if tcp else 'UDP'} ports {stride} apart on {host}")


def default_log_path(scenario: Scenario) -> Path:
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"fly-{scenario.name}-{stamp}.mcap"


def _confirm_real(args: argparse.Namespace, scenario: Scenario) -> bool:
    if args.yes:
        return True
    print(f"About to ARM AND FLY {scenario.num_uavs} REAL vehicles over {', '.join(args.connect)} "
          f"for scenario {scenario.name} (origin {scenario.origin.latitude_deg:.6f}, "
          f"{scenario.origin.longitude_deg:.6f}).", file=sys.stderr)
    try:
        answer = input("Type 'fly' to confirm: ")
    except EOFError:
        return False
    return answer.strip() == "fly"


def cli_main(args: argparse.Namespace) -> int:
    from fleet.mavlink.link import parse_link_url
    from fleet.mqtt.protocol import parse_mqtt_url
    from sim.scenario import load_scenario, with_dynamics

    # --dynamics reaches the mocks, the policy's choice (`--policy default`) and the simulated figures.
    scenario = with_dynamics(load_scenario(args.scenario), args.dynamics)
    system_ids = parse_system_map(args.map, scenario.num_uavs)
    # Checked here, not when the publisher opens: by then mocks and the log are running.
    if args.mqtt is not None:
        parse_mqtt_url(args.mqtt)
    if args.foxglove is not None and args.no_log:
        raise UsageError("--foxglove serves what the flight log writes: drop --no-log")
    if args.trim_streams and args.backend == "mavsdk":
        raise UsageError("--trim-streams is for the pymavlink backend: MAVSDK's plugins read streams the mission does not")
    real = args.connect is not None
    if real:
        for url in args.connect:
            parse_link_url(url)
        if not args.real:
            raise UsageError("--connect flies real aircraft: add --real (and confirm, or --yes)")
        if args.speedup != 1.0:
            raise UsageError("--speedup is for mocks only: a real link always runs at 1x")
    if not real and args.base_port is not None and args.base_port + scenario.num_uavs - 1 > 65535:
        raise UsageError(f"--base-port {args.base_port}: {scenario.num_uavs} mocks need ports up to "
                         f"{args.base_port + scenario.num_uavs - 1}, past 65535")
    if args.sitl is not None:
        _check_sitl_options(args)
    if real and not _confirm_real(args, scenario):
        print("not confirmed; nothing armed", file=sys.stderr)
        return EXIT_BAD_INPUT

    import torch

    from policies.checkpoint import load_policy

    # One actor row per tick is far too small to share across threads; extra threads only
    # add scheduling jitter to the 10 Hz loops.
    torch.set_num_threads(1)

    policy = load_policy(args.policy, scenario)
    try:
        with asyncio.Runner(loop_factory=event_loop_factory()) as runner:
            return runner.run(_fly(args, scenario, policy, system_ids))
    except asyncio.CancelledError:
        # The second Ctrl-C cancels the mission task; the exit stack has closed links and log.
        print("interrupted again: quit without waiting for the landing; check that every vehicle is down",
              file=sys.stderr)
        return EXIT_INTERRUPTED


async def _fly(args: argparse.Namespace, scenario: Scenario, policy: Any, system_ids: dict[int, int] | None) -> int:
    from fleet.cli import entry_points
    from fleet.mavlink.geo import FieldFrame
    from fleet.mavlink.link import LinkError, udpin_urls
    from fleet.log.flight_log import FlightLog
    from fleet.records.records import vehicle_name
    from fleet.mission.manager import Mission, MissionError
    from fleet.mission.preflight import PreflightError
    from fleet.mqtt.client import MqttTelemetry
    from fleet.mavlink.vehicle import CommandError, DiscoveryError
    from policies.checkpoint import policy_identity
    from sim.clock import ScaledClock

    real = args.connect is not None
    clock = ScaledClock(1.0 if real else args.speedup)
    autopilot = args.autopilot or ("auto" if real else "px4")
    if not real and autopilot == "auto":
        autopilot = "px4"  # a mock needs a personality; "auto" means the default one
    config = mission_config(args)
    names = [vehicle_name(k) for k in range(scenario.num_uavs)]
    log_path = None if args.no_log else Path(args.log) if args.log else default_log_path(scenario)
    frame = FieldFrame(scenario.origin)

    async with contextlib.AsyncExitStack() as stack:
        try:
            if real:
                urls = list(args.connect)
            elif args.sitl is not None:
                urls = await _start_sitl(stack, args, scenario)
                autopilot = args.sitl
            else:
                mock_fleet = entry_points.load(entry_points.MOCKS, "mavlink")
                base = args.base_port or free_base_port(scenario.num_uavs)
                await stack.enter_async_context(mock_fleet(scenario, autopilot=autopilot, base_port=base, clock=clock))
                urls = udpin_urls("127.0.0.1", base, scenario.num_uavs)
                autopilot = "auto"
            log = None
            if log_path is not None:
                log_path.parent.mkdir(parents=True, exist_ok=True)
                log = await stack.enter_async_context(
                    FlightLog(log_path, scenario, policy_identity(policy), [sys.argv[0], *sys.argv[1:]],
                              foxglove=args.foxglove))
                if log.foxglove_url is not None:
                    print(f"foxglove: {log.foxglove_url}", file=sys.stderr, flush=True)
            mqtt = await stack.enter_async_context(MqttTelemetry(args.mqtt, prefix=args.mqtt_prefix, vehicles=names))
            sink = None if log is None else mavlink_sink(log, system_ids or {k + 1: k for k in range(scenario.num_uavs)})

            fleet = await stack.enter_async_context(open_fleet(args.backend, urls, frame, clock, autopilot, sink))
            mission = Mission(scenario, policy, fleet, clock, config, system_ids, log=log, mqtt=mqtt,
                              echo=_print_event)
            result = await _run_interruptible(mission)
            report = fly_report(scenario, policy, result, log_path)
            if log is not None:
                # The log's only summary (the mission writes none): what --json prints, as replay --json.
                log.summary(report)
        except (DiscoveryError, PreflightError, MissionError, LinkError, CommandError, OSError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return EXIT_FAILED
    _report(args, scenario, policy, result, report, log_path)
    if result.interrupted:
        return EXIT_INTERRUPTED
    return EXIT_OK if result.summary.completion_steps is not None and not result.summary.lost_vehicles else EXIT_FAILED


def _check_sitl_options(args: argparse.Namespace) -> None:
    from fleet.cli.sitl import find_firmware

    find_firmware(args.sitl, args.firmware)
    if args.speedup != 1.0:
        raise UsageError("--speedup is for mocks only: fly --sitl runs the firmware and the mission at 1x")
    if args.autopilot not in (None, "auto", args.sitl):
        raise UsageError(f"--autopilot {args.autopilot} contradicts --sitl {args.sitl}")


async def _start_sitl(stack: contextlib.AsyncExitStack, args: argparse.Namespace, scenario: Scenario) -> list[str]:
    """`--sitl`: start the firmware (stopped when the stack closes, after the links), report an
    instance that exits early, and return the URLs to connect to."""
    from fleet.cli import sitl

    instances = sitl.plan_instances(sitl.find_firmware(args.sitl, args.firmware), scenario,
                                    sitl.new_run_dir(scenario, args.sitl))
    firmware = stack.enter_context(sitl.SitlFleet(instances))
    print(sitl.describe(instances), file=sys.stderr, flush=True)
    await asyncio.to_thread(sitl.wait_for_tcp, firmware, sitl.TCP_OPEN_TIMEOUT_S)

    async def report_exits() -> None:
        while True:
            for message in firmware.newly_exited():
                print(f"error: {message}", file=sys.stderr, flush=True)
            await asyncio.sleep(0.5)

    stack.callback(asyncio.create_task(report_exits()).cancel)
    return firmware.urls


def mavlink_sink(log: Any, to_uav: dict[int, int]) -> Any:
    """Raw frames of the mission's vehicles into the log, by UAV index (others are not ours)."""
    def sink(system_id: int, direction: str, raw: bytes, time_s: float) -> None:
        k = to_uav.get(system_id)
        if k is not None:
            log.mavlink(k, direction, raw, time_s)

    return sink


def _print_event(event: Any) -> None:
    who = f"uav{event.vehicle} " if event.vehicle is not None else ""
    print(f"[{event.time_s:8.2f} s] {who}{event.kind}: {event.message}", file=sys.stderr, flush=True)


def open_fleet(backend: str, urls: list[str], frame: FieldFrame, clock: ScaledClock, autopilot: str, sink: Any) -> Any:
    """The `Fleet` over `urls` through `backend` ('pymavlink' or 'mavsdk'; MAVSDK logs no raw
    frames, so `sink` is for pymavlink only); `fly` and `benchmarks/fleet_loop.py` share it."""
    if backend == "mavsdk":
        from fleet.mavlink.mavsdk_backend import MavsdkFleet

        return MavsdkFleet(urls, frame, clock, autopilot)
    from fleet.mavlink.vehicle import MavlinkFleet

    return MavlinkFleet(urls, frame, clock, autopilot, frame_sink=sink)


async def _run_interruptible(mission: Mission) -> MissionResult:
    """Run the mission; the first SIGINT lands everything, a second one cancels."""
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    presses = 0

    def on_sigint() -> None:
        nonlocal presses
        presses += 1
        if presses == 1:
            print("\ninterrupt: every vehicle holds, then lands (Ctrl-C again to quit at once)", file=sys.stderr)
            mission.interrupt()
        elif task is not None:
            task.cancel()

    with contextlib.suppress(NotImplementedError, RuntimeError):
        loop.add_signal_handler(signal.SIGINT, on_sigint)
    try:
        return await mission.run()
    finally:
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.remove_signal_handler(signal.SIGINT)


def flown_tracks(result: MissionResult, num_uavs: int) -> list[np.ndarray]:
    """Measured field positions per UAV, in tick order."""
    import numpy as np

    tracks: list[list[tuple[float, float]]] = [[] for _ in range(num_uavs)]
    for tick in result.ticks:
        tracks[tick.vehicle].append(tick.xy_m)
    return [np.asarray(t, dtype=np.float64).reshape(-1, 2) for t in tracks]


def fly_report(scenario: Scenario, policy: Any, result: MissionResult, log_path: Path | None) -> dict[str, Any]:
    """The object `fly --json` prints: the mission summary, the same policy's figures in pure
    simulation, the log's path and whether the operator interrupted."""
    from policies.evaluate import evaluate

    simulated = evaluate(scenario, policy, episodes=1).to_json()
    return {**result.summary.to_json(), "simulation": simulated, "log": str(log_path) if log_path else None,
            "interrupted": result.interrupted}


def _report(args: argparse.Namespace, scenario: Scenario, policy: Any, result: MissionResult,
            report: dict[str, Any], log_path: Path | None) -> None:
    simulated = report["simulation"]
    summary = result.summary.to_json()
    if args.plot:
        from policies.plots import save_trajectory_plot

        save_trajectory_plot(scenario, flown_tracks(result, scenario.num_uavs), args.plot,
                             f"{scenario.name}: {getattr(policy, 'name', 'policy')} flown over MAVLink")
    if args.json:
        print(json.dumps(report, default=float))
        return
    print(result.summary.format())
    print(sim_to_flight_gap(summary, simulated))
    if log_path is not None:
        print(f"log: {log_path}")
    if args.plot:
        print(f"plot: {args.plot}")


def sim_to_flight_gap(flight: dict[str, Any], simulated: dict[str, Any]) -> str:
    """Two lines: the same figures for the flight and for the policy in pure simulation."""
    def row(label: str, rate: float, steps: Any, energy: list[float], safety: Any) -> str:
        steps_text = f"{steps} steps" if steps is not None else "incomplete"
        return (f"  {label:<10} collection {rate * 100.0:6.1f} %, completion {steps_text:>10}, "
                f"energy {sum(energy):6.1f} kJ, safety {safety}")

    shield = flight.get("shield_interventions", {})
    return "\n".join([
        "sim-to-flight gap (same policy):",
        row("flight", flight["collection_rate"], flight["completion_steps"], flight["energy_kj"],
            f"{shield.get('total', 0)} shield interventions"),
        row("simulation", simulated["collection_rate"], simulated["completion_steps"], simulated["energy_kj"],
            f"{simulated['safety_events']} safety events"),
    ])
