"""`agrifleet sitl`: start the scenario's K instances of a real autopilot firmware in
software-in-the-loop, print the `--connect` URLs, and stop them all on Ctrl-C.

The firmware is a build the user already has; agrifleet never downloads or builds one.
- PX4 (`build/px4_sitl_default`): `bin/px4 -i k -d -w DIR ETC` with its built-in SIH
  quadrotor (`PX4_SYS_AUTOSTART=10040`, `PX4_SIM_MODEL=sihsim_quadx`). `px4-rc.simulator`
  turns `PX4_HOME_LAT/LON/ALT` into SIH's `SIH_LOC_*` start point, `rcS` sets
  `MAV_SYS_ID = k + 1`, and `px4-rc.mavlink` sends the API link to 127.0.0.1:14540+k.
- ArduCopter (`arducopter`): `--model + --speedup X --instance k --home LAT,LON,ALT,HDG
  --defaults copter.parm --sysid k+1 -w` (`libraries/AP_HAL_SITL/SITL_cmdline.cpp`); SERIAL0
  listens on TCP 5760 + 10·k. `--sysid` rather than a parameter file because the firmware
  maps it to its own parameter name (SYSID_THISMAV, MAV_SYSID on the 4.7 line).

Each vehicle starts at its UAV's start position, made geodetic through the scenario's
`[origin]` by `FieldFrame`, the same geodesy the fleet flies with. Each instance runs in
its own working directory (PX4 rootfs, ArduPilot eeprom) with its output streamed to one
log file under `runs/sitl-*/`, in its own process group so that a Ctrl-C at the terminal
reaches agrifleet alone, which then lands (`fly --sitl`) before it stops the firmware.
`fly --sitl` reuses `plan_instances` and `SitlFleet`.
"""

from __future__ import annotations

import argparse
import datetime as dt
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Self

from fleet.cli.args import EXIT_FAILED, EXIT_OK, UsageError

if TYPE_CHECKING:
    from sim.scenario import Scenario

AUTOPILOTS = ("px4", "ardupilot")

PX4_AIRFRAME = "10040"
PX4_SIM_MODEL = "sihsim_quadx"
PX4_API_PORT = 14540
"""`px4-rc.mavlink`: instance k's onboard (API) link sends to 127.0.0.1:14540+k."""
ARDUPILOT_BASE_PORT = 5760
"""`SITL_cmdline.cpp`: SERIAL0 listens on TCP 5760 + 10·instance."""
ARDUPILOT_FRAME = "+"
COPTER_PARM = Path("Tools/autotest/default_params/copter.parm")
"""The defaults `sim_vehicle.py` gives a copter (`Tools/autotest/pysim/vehicleinfo.py`)."""

PX4_BUILD_HINT = "build PX4 with `make px4_sitl_default` in a PX4-Autopilot checkout (PX4's own instructions)"
ARDUPILOT_BUILD_HINT = ("build ArduCopter SITL with `./waf configure --board sitl && ./waf copter` in an "
                        "ardupilot checkout (ArduPilot's own instructions)")

STOP_GRACE_S = 5.0
"""How long each stop signal (SIGINT, then SIGTERM) gets before the next, then SIGKILL."""
LOG_TAIL_LINES = 15
TCP_OPEN_TIMEOUT_S = 60.0
"""`fly --sitl`: how long ArduPilot instances get to open SERIAL0 (boot takes seconds)."""


class FirmwareError(UsageError):
    """`--firmware` is missing or is not the build `--autopilot` needs; says what was expected."""


class SitlError(OSError):
    """The instances could not be started (a port in use, a binary the system will not run)."""


@dataclass(frozen=True)
class Instance:
    """One firmware process to start: its command line, environment and where it lives."""

    index: int
    """0-based instance number k; flies the scenario's uav k."""
    system_id: int
    argv: list[str]
    env: dict[str, str]
    """The variables this instance sets on top of agrifleet's environment."""
    cwd: Path
    log_path: Path
    url: str
    """What `fly --connect` opens for this vehicle (a client on 127.0.0.1)."""
    home: tuple[float, float, float]
    """(latitude °, longitude °, altitude m AMSL) of the UAV's start position."""
    drop_env_prefix: str = ""
    """Inherited variables with this prefix are removed (a stray PX4_SIMULATOR=gz would
    change the simulator)."""

    @property
    def name(self) -> str:
        return f"uav{self.index}"


def _homes(scenario: Scenario) -> list[tuple[float, float, float, float]]:
    """(lat, lon, alt, yaw °) of each UAV's start position and start heading."""
    from fleet.mavlink.geo import FieldFrame

    frame = FieldFrame(scenario.origin)
    homes = []
    for (x, y), heading in zip(scenario.uav_start_xy_m, scenario.uav_start_heading_rad, strict=True):
        lat, lon = frame.field_to_geodetic(float(x), float(y))
        yaw_deg = math.degrees(frame.heading_to_yaw_rad(float(heading))) % 360.0
        homes.append((lat, lon, scenario.origin.altitude_m, yaw_deg))
    return homes


@dataclass(frozen=True)
class Firmware:
    """A checked `--firmware`: PX4's build folder, or the arducopter binary and its copter.parm."""

    autopilot: str
    path: Path
    defaults: Path | None = None


def find_firmware(autopilot: str, firmware: str | None) -> Firmware:
    """The build `--firmware` names for `--autopilot`, or FirmwareError saying what was expected."""
    if autopilot not in AUTOPILOTS:
        raise UsageError(f"--autopilot {autopilot!r}: expected px4 or ardupilot")
    hint = PX4_BUILD_HINT if autopilot == "px4" else ARDUPILOT_BUILD_HINT
    if not firmware:
        raise FirmwareError(f"--firmware PATH is required with {autopilot}: {hint}")
    path = Path(firmware).expanduser()
    if autopilot == "px4":
        return Firmware(autopilot, _find_px4_build(path).absolute())
    binary, defaults = _find_arducopter(path)
    return Firmware(autopilot, binary.absolute(), defaults)


def _find_px4_build(path: Path) -> Path:
    """The `build/px4_sitl_default` folder `path` names (itself, or a checkout holding it)."""
    for build in (path, path / "build" / "px4_sitl_default"):
        if _is_executable(build / "bin" / "px4"):
            if not (build / "etc" / "init.d-posix" / "rcS").is_file():
                raise FirmwareError(f"--firmware {path}: {build} has bin/px4 but no etc/init.d-posix/rcS; "
                                    f"{PX4_BUILD_HINT}")
            airframes = build / "etc" / "init.d-posix" / "airframes"
            if not (airframes / f"{PX4_AIRFRAME}_{PX4_SIM_MODEL}").is_file():
                raise FirmwareError(f"--firmware {path}: no SIH quadrotor airframe {PX4_AIRFRAME}_{PX4_SIM_MODEL} "
                                    f"in {airframes} (PX4 1.14 or later has it); {PX4_BUILD_HINT}")
            return build
    raise FirmwareError(f"--firmware {path}: no bin/px4 under {path}: {PX4_BUILD_HINT}")


def _find_arducopter(path: Path) -> tuple[Path, Path]:
    """The `arducopter` binary `path` names (itself, or a checkout holding build/sitl/bin/arducopter)
    and the checkout's copter.parm."""
    for binary in (path, path / "build" / "sitl" / "bin" / "arducopter"):
        if _is_executable(binary):
            for root in binary.resolve().parents:
                if (root / COPTER_PARM).is_file():
                    return binary, root / COPTER_PARM
            raise FirmwareError(f"--firmware {path}: no {COPTER_PARM} in a folder above {binary} (the ardupilot "
                                f"checkout it was built in); {ARDUPILOT_BUILD_HINT}")
    raise FirmwareError(f"--firmware {path}: no arducopter binary at {path}: {ARDUPILOT_BUILD_HINT}")


def _is_executable(path: Path) -> bool:
    return path.is_file() and os.access(path, os.X_OK)


def plan_instances(firmware: Firmware, scenario: Scenario, run_dir: Path, speedup: float = 1.0) -> list[Instance]:
    """The K instances to start for `scenario`, one per UAV, living under `run_dir`."""
    run_dir = run_dir.absolute()
    instances = []
    for k, (lat, lon, alt, yaw) in enumerate(_homes(scenario)):
        cwd, log_path = run_dir / f"uav{k}", run_dir / f"uav{k}.log"
        if firmware.autopilot == "px4":
            env = {"PX4_SYS_AUTOSTART": PX4_AIRFRAME, "PX4_SIM_MODEL": PX4_SIM_MODEL,
                   "PX4_HOME_LAT": f"{lat:.8f}", "PX4_HOME_LON": f"{lon:.8f}", "PX4_HOME_ALT": f"{alt:.2f}"}
            if speedup != 1.0:
                env["PX4_SIM_SPEED_FACTOR"] = f"{speedup:g}"
            # -d: no interactive pxh shell (stdin is not a terminal); ETC last, as px4's main wants.
            argv = [str(firmware.path / "bin" / "px4"), "-i", str(k), "-d", "-w", str(cwd), str(firmware.path / "etc")]
            instances.append(Instance(k, k + 1, argv, env, cwd, log_path,
                                      f"udpin://127.0.0.1:{PX4_API_PORT + k}", (lat, lon, alt), "PX4_"))
        else:
            argv = [str(firmware.path), "--model", ARDUPILOT_FRAME, "--speedup", f"{speedup:g}",
                    "--instance", str(k), "--home", f"{lat:.8f},{lon:.8f},{alt:.2f},{yaw:.1f}",
                    "--defaults", str(firmware.defaults), "--sysid", str(k + 1), "-w"]
            instances.append(Instance(k, k + 1, argv, {}, cwd, log_path,
                                      f"tcp://127.0.0.1:{ARDUPILOT_BASE_PORT + 10 * k}", (lat, lon, alt)))
    return instances


def new_run_dir(scenario: Scenario, autopilot: str, root: Path = Path("runs")) -> Path:
    """A fresh `runs/sitl-SCENARIO-AUTOPILOT-TIME` folder (suffixed when that second is taken)."""
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    root.mkdir(parents=True, exist_ok=True)
    for n in range(1, 1000):
        path = root / (f"sitl-{scenario.name}-{autopilot}-{stamp}" + (f"-{n}" if n > 1 else ""))
        try:
            path.mkdir()
        except FileExistsError:
            continue
        return path
    raise SitlError(f"no free run folder under {root}")


def log_tail(path: Path, lines: int = LOG_TAIL_LINES) -> list[str]:
    """The last `lines` lines of a log file (empty if it cannot be read)."""
    try:
        with path.open("r", encoding="utf-8", errors="replace") as f:
            return [line.rstrip("\n") for line in deque(f, maxlen=lines)]
    except OSError:
        return []


def _exit_text(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"status {code}"


@dataclass
class SitlFleet:
    """The running instances: started on enter, stopped (SIGINT, SIGTERM, SIGKILL to each
    process group) on exit, and asked with `newly_exited` which ones died on their own."""

    instances: list[Instance]
    grace_s: float = STOP_GRACE_S
    processes: list[subprocess.Popen[bytes]] = field(default_factory=list, init=False)
    _reported: set[int] = field(default_factory=set, init=False)

    @property
    def urls(self) -> list[str]:
        return [instance.url for instance in self.instances]

    def __enter__(self) -> Self:
        _check_client_ports(self.instances)
        try:
            for instance in self.instances:
                self.processes.append(_start(instance))
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def newly_exited(self) -> list[str]:
        """One message per instance that exited since the last call, with its log's last lines."""
        messages = []
        for instance, process in zip(self.instances, self.processes):
            code = process.poll()
            if code is None or instance.index in self._reported:
                continue
            self._reported.add(instance.index)
            tail = "\n".join(f"    {line}" for line in log_tail(instance.log_path)) or "    (empty)"
            messages.append(f"{instance.name} (system id {instance.system_id}, {instance.url}) exited early "
                            f"with {_exit_text(code)}; last lines of {instance.log_path}:\n{tail}")
        return messages

    def all_exited(self) -> bool:
        return all(process.poll() is not None for process in self.processes)

    def stop(self) -> None:
        """Stop every instance still running: SIGINT, then SIGTERM, then SIGKILL, `grace_s` apart
        (a Ctrl-C while waiting goes straight to SIGKILL)."""
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                running = [p for p in self.processes if p.poll() is None]
                if not running:
                    break
                for process in running:
                    _signal_group(process, sig)
                deadline = time.monotonic() + self.grace_s
                for process in running:
                    try:
                        process.wait(timeout=max(0.0, deadline - time.monotonic()))
                    except subprocess.TimeoutExpired:
                        pass
        except KeyboardInterrupt:
            pass
        for process in self.processes:
            # Also whatever the firmware started in its group (PX4's rcS shell and px4-* clients).
            _signal_group(process, signal.SIGKILL)
            process.wait()


def _start(instance: Instance) -> subprocess.Popen[bytes]:
    instance.cwd.mkdir(parents=True, exist_ok=True)
    env = {k: v for k, v in os.environ.items()
           if not (instance.drop_env_prefix and k.startswith(instance.drop_env_prefix))}
    env.update(instance.env)
    with instance.log_path.open("wb") as log:
        try:
            return subprocess.Popen(instance.argv, cwd=instance.cwd, env=env, stdin=subprocess.DEVNULL,
                                    stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        except OSError as exc:
            raise SitlError(f"{instance.name}: cannot run {instance.argv[0]}: {exc.strerror or exc}") from None


def _signal_group(process: subprocess.Popen[bytes], sig: signal.Signals) -> None:
    try:
        os.killpg(process.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _check_client_ports(instances: list[Instance]) -> None:
    """PX4 sends to a UDP port the client binds: one already taken (a mock, another fly)
    would take the vehicle's packets, so say so before starting anything."""
    for instance in instances:
        if not instance.url.startswith("udpin://"):
            continue
        port = int(instance.url.rsplit(":", 1)[1])
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError as exc:
                raise SitlError(f"{instance.name}: UDP port {port}, where PX4 instance {instance.index} sends, "
                                f"is in use ({exc.strerror or exc}): stop what holds it") from None


def wait_for_tcp(fleet: SitlFleet, timeout_s: float, out: IO[str] = sys.stderr) -> None:
    """Wait until every TCP instance accepts a connection (ArduPilot opens SERIAL0 a moment
    after start), reporting instances that exit meanwhile; a probe connection is closed at once."""
    deadline = time.monotonic() + timeout_s
    for instance, process in zip(fleet.instances, fleet.processes):
        if not instance.url.startswith("tcp://"):
            continue
        host, port = instance.url.removeprefix("tcp://").rsplit(":", 1)
        while process.poll() is None and time.monotonic() < deadline:
            try:
                with socket.create_connection((host, int(port)), timeout=1.0):
                    break
            except OSError:
                time.sleep(0.2)
        for message in fleet.newly_exited():
            print(f"error: {message}", file=out, flush=True)


def describe(instances: list[Instance]) -> str:
    """One line per instance (system id, home, URL, log), then the `--connect` URLs."""
    rows = [f"{i.name}: system id {i.system_id}, home {i.home[0]:.7f}, {i.home[1]:.7f}, {i.home[2]:.1f} m, "
            f"{i.url}, log {i.log_path}" for i in instances]
    rows.append(f"--connect {' '.join(i.url for i in instances)}")
    return "\n".join(rows)


def cli_main(args: argparse.Namespace) -> int:
    from sim.scenario import load_scenario

    scenario = load_scenario(args.scenario)
    firmware = find_firmware(args.autopilot, args.firmware)
    instances = plan_instances(firmware, scenario, new_run_dir(scenario, args.autopilot), args.speedup)
    status = EXIT_OK
    try:
        with SitlFleet(instances) as fleet:
            print(describe(instances), flush=True)
            print(f"{len(instances)} {args.autopilot} SITL instances running; Ctrl-C stops them", file=sys.stderr,
                  flush=True)
            while not fleet.all_exited():
                for message in fleet.newly_exited():
                    status = EXIT_FAILED  # first: a Ctrl-C right after the line must not lose it
                    print(f"error: {message}", file=sys.stderr, flush=True)
                time.sleep(0.2)
            for message in fleet.newly_exited():
                print(f"error: {message}", file=sys.stderr, flush=True)
            print("error: every instance has exited", file=sys.stderr)
            return EXIT_FAILED
    except KeyboardInterrupt:
        print("stopped", file=sys.stderr)
    except SitlError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    return status
