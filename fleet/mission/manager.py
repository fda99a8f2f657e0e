"""The mission: discover, preflight, arm, take off, 10 Hz policy loops over phase groups of vehicles, land.

    async with MavlinkFleet(urls, frame, clock) as fleet:
        result = await Mission(scenario, policy, fleet, clock, MissionConfig()).run()

1. Discover the scenario's UAVs by system id (default: system id k+1 is uav k), and read every
   vehicle's own motion limits (`read_firmware_limits`, all vehicles at once): one `limits`
   event each, and the shield brakes with the acceleration the firmware will really allow.
2. Preflight every vehicle (`fleet.mission.preflight`: heartbeat, 3-D fix, battery, home,
   inside the field, the autopilot's own estimator check); if any check fails, nothing is armed.
3. Set each autopilot's horizontal speed limit to the scenario's v_max (`_set_speed_limits`;
   restored once landed, `MissionConfig.set_speed_limits`), arm, take off to H, enter
   offboard (PX4) / GUIDED (ArduPilot), hover until all are ready.
4. The vehicles, in order of k, form G phase groups of consecutive k (G = K up to
   MAX_PHASE_GROUPS vehicles, else groups of up to VEHICLES_PER_GROUP); one asyncio task per
   group ticks on absolute deadlines t0 + phase_g + s·δt. A group's
   tick checks each member (lost, operator override, autopilot mode, stalled, frozen), scores
   every member's tick from its measured position and speed (`fleet.mission.scoring`, in order
   of k), then makes one batched decision for the members that fly the policy: their
   observations as one array, one policy call, one kinematics step, one shield pass against
   the peer snapshot (`fleet.mission.controller`), and sends each its
   SET_POSITION_TARGET_LOCAL_NED. With K ≤ MAX_PHASE_GROUPS every vehicle is its own group.
   A monitor task at the end of each slot snapshots the ledger, marks silent vehicles lost
   and ends the mission when the data is in, at T_max, on low energy, on abort or on Ctrl-C.
5. Return (RTL, or land in place) and wait for the landing; summarise from the records, which
   `fleet.mission.recorder` has handed to the log and MQTT as they happened.

Safety: a vehicle silent for 2 s is lost (its peers go on, keeping clear of where it may be:
`fleet.mission.shield.predict_peers`); a tick whose decision comes later than one slot re-sends
the last safe setpoint ('stale'), and slots a late loop skipped are scored as that setpoint held;
a tick that starts more than 0.5 s late sends zero velocity ('stalled'), and so does a vehicle
whose position has stopped arriving while its HEARTBEAT goes on ('frozen'); Ctrl-C holds then
lands every vehicle (during discovery or preflight it just ends the mission, interrupted).

Launch looks before it retries: an arm counts once HEARTBEAT shows it, a take-off once the
vehicle climbs (a refused repeat of an effect already achieved is success), a vehicle that
disarmed on the ground is armed again; PX4 is put in hold first where it cannot arm, and
its take-off target is computed from the home it sets at arming.

The groups' loops are phase-shifted across the slot (LOOP_PHASE_SPREAD: group g, whose first
vehicle is k, at 0.8 δt · k / K) so that they do not all wake at the same instant; every loop
still ticks at exactly δt. The fallbacks above are per vehicle; 'stalled' and 'stale' come
from the group's timing (its tick started late, its one decision overran), so they apply to
all the group's members that tick.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import itertools
import math
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field
from typing import Any, Literal, TypeVar

import numpy as np

from fleet.mavlink.geo import FieldFrame
from fleet.mavlink.vehicle import CommandError, Fleet, ParamValue, Vehicle, VehicleState, read_firmware_limits
from fleet.mission.config import MissionConfig
from fleet.mission.controller import Decisions, FleetController, altitude_hold_down_mps
from fleet.mission.preflight import PreflightError, preflight_failures
from fleet.mission.recorder import Recorder
from fleet.mission.scoring import MissionLedger, TickScore
from fleet.mission.shield import LateLoopEnvelope, PeerPrediction, ShieldConfig, predict_peers, vehicle_limits
from fleet.records.records import (
    LoopFallback,
    MissionEvent,
    SensorSnapshot,
    ShieldAction,
    VehicleTick,
    vehicle_name,
)
from fleet.records.summary import MissionSummary, summarize
from policies.base import Policy
from sim.clock import ScaledClock
from sim.scenario import Scenario

T = TypeVar("T")

HOVER_SPEED_MPS = 0.3
"""Below this the nose keeps its last yaw rather than following a near-zero velocity."""
LOOP_PHASE_SPREAD = 0.8
"""A phase group whose first vehicle is k ticks at phase 0.8 δt · k / K within each slot, so
the groups share the slot instead of all waking at once; the monitor snapshots the ledger
after all of them."""
MAX_PHASE_GROUPS = 10
"""At most this many phase groups, whatever K; with K ≤ MAX_PHASE_GROUPS every vehicle is its
own group (every shipped scenario, K ≤ 6, ticks as a loop per vehicle did)."""
VEHICLES_PER_GROUP = 30
"""Past MAX_PHASE_GROUPS vehicles, groups of up to this many, so G = ⌈K / 30⌉ (at most 10). A
group's tick has a fixed cost besides its members' share: the numpy calls of one observation,
policy, kinematics and shield pass, the peer snapshot, the ledger. Measured in the loop at 100
vehicles (thread CPU time per tick): ≈ 1.4 ms fixed plus ≈ 0.12 ms per member, so ten groups
of 10 spent 14 % of a core on the fixed part, four of 25 spend 6 %. A group of 30 holds the
event loop ≈ 5 ms, a quarter of the 20 ms between four groups' deadlines."""
MONITOR_PHASE = 0.9
GC_FREEZE_EVERY_STEPS = 10
"""The monitor freezes the loop's surviving objects every this many slots (`_freeze_young_survivors`)."""
PEER_SNAPSHOT_S = 0.01
"""Oldest peer snapshot the shield uses (mission seconds): a 0.1 m error at 10 m/s, well
under the GLOBAL_POSITION_INT period itself."""


class MissionError(RuntimeError):
    """The mission could not start or continue (launch failed); the message says who and why."""


@dataclass
class MissionResult:
    summary: MissionSummary
    ticks: list[VehicleTick]
    snapshots: list[SensorSnapshot]
    events: list[MissionEvent]
    link_stats: dict[int, dict[str, Any]]
    interrupted: bool = False


@dataclass
class _Slot:
    """One vehicle during the mission."""

    k: int
    vehicle: Vehicle
    lost: bool = False
    override: str | None = None
    """An operator command (hold, land, rtl) that took the vehicle out of the policy loop."""
    last_setpoint: tuple[float, float, float] = (0.0, 0.0, 0.0)
    last_yaw_rad: float = 0.0
    """NED yaw of the last setpoint; before the first, the vehicle's own (hover keeps it)."""
    frozen: bool = False
    """Its position stopped arriving: holding until a fresh one."""
    hover: asyncio.Task[None] | None = field(default=None, repr=False)
    resume: asyncio.Task[None] | None = field(default=None, repr=False)
    resumes: int = 0
    mode_check_after_s: float = 0.0


@dataclass(frozen=True)
class _PeerConstants:
    """What the peer snapshot takes from each slot (in slot order) that stays put during the
    loop: its state object, k, home (start) position and its autopilot's setpoint-loss
    behaviour (`predict_peers`)."""

    states: list[VehicleState]
    ks: list[int]
    home_xy_m: np.ndarray
    hold_s: np.ndarray
    returns_home: np.ndarray

    @staticmethod
    def of(slots: list[_Slot], scenario: Scenario) -> _PeerConstants:
        ks = [slot.k for slot in slots]
        return _PeerConstants(
            [slot.vehicle.state for slot in slots], ks,
            np.asarray(scenario.uav_start_xy_m, dtype=np.float64)[ks].reshape(-1, 2),
            np.array([slot.vehicle.autopilot.setpoint_timeout_s() for slot in slots], dtype=np.float64),
            np.array([slot.vehicle.autopilot.returns_home_on_setpoint_loss() for slot in slots], dtype=bool),
        )


class Mission:
    """One mission over an open `Fleet`; `run()` flies it and returns the records and summary."""

    def __init__(
        self,
        scenario: Scenario,
        policy: Policy,
        fleet: Fleet,
        clock: ScaledClock,
        config: MissionConfig = MissionConfig(),
        system_ids: dict[int, int] | None = None,
        log: Any = None,
        mqtt: Any = None,
        echo: Callable[[MissionEvent], None] | None = None,
    ) -> None:
        """`system_ids` maps system id → UAV index (default k + 1 → k); `echo` sees every
        event as it happens (the CLI prints them)."""
        self.scenario = scenario
        self.policy = policy
        self.fleet = fleet
        self.clock = clock
        self.config = config
        self.system_ids = system_ids or {k + 1: k for k in range(scenario.num_uavs)}
        uavs = sorted(self.system_ids.values())
        if uavs != list(range(scenario.num_uavs)):
            raise MissionError(
                f"system id map {self.system_ids} must name each of the scenario's {scenario.num_uavs} UAVs once"
            )
        self.frame = FieldFrame(scenario.origin)
        self.recorder = Recorder(clock, log, mqtt, echo)
        self.mqtt = mqtt
        self.ledger = MissionLedger(scenario)
        self.shield = ShieldConfig(
            field_size_m=scenario.field_size_m, safe_distance_m=scenario.flight.safe_distance_m,
            brake_accel_mps2=scenario.flight.max_accel_mps2, geofence_margin_m=config.geofence_margin_m,
        )
        self.slots: list[_Slot] = []
        self.controller = FleetController(scenario, policy, self.frame, self.shield)
        self._snapshot: tuple[float, PeerPrediction, dict[int, int]] | None = None
        self._peer_constants: _PeerConstants | None = None
        self._late_loop = LateLoopEnvelope()
        self._last_tick_s: dict[int, float] = {}  # per phase group (its first k): when it last ticked
        self._stop = asyncio.Event()
        self._stop_reason: tuple[str, str] | None = None
        self._interrupted = False
        self._landing_style: Literal["return", "hold-land"] = "return"

    # --- control from outside ----------------------------------------------------------

    def interrupt(self) -> None:
        """Ctrl-C: end the loops; every vehicle is commanded to hold, then land."""
        self._interrupted = True
        self._end("interrupted", "interrupted by the operator (Ctrl-C): hold, then land", "hold-land")

    def _end(self, kind: str, message: str, style: Literal["return", "hold-land"] = "return") -> None:
        if self._stop_reason is None:
            self._stop_reason = (kind, message)
            self._landing_style = style
            self.recorder.event(kind, message, level="info" if kind == "complete" else "warning")
        self._stop.set()

    # --- the mission ---------------------------------------------------------------------

    async def run(self) -> MissionResult:
        """Fly the whole mission. Raises DiscoveryError, PreflightError (nothing armed) or
        MissionError (launch failed; vehicles already in the air are landed first)."""
        names = {sid: vehicle_name(k) for sid, k in self.system_ids.items()}
        self.recorder.event("discover", f"waiting for {', '.join(f'{n} (system id {s})' for s, n in names.items())}")
        vehicles = await self._unless_stopped(self.fleet.discover(names, self.config.discovery_timeout_s))
        if vehicles is None:
            return self._result()
        read = await self._unless_stopped(_read_all_limits(list(vehicles.values())))
        if read is None:
            return self._result()
        for sid, (values, missing) in zip(vehicles, read, strict=True):
            self._report_limits(self.system_ids[sid], vehicles[sid], values, missing)
        limits = vehicle_limits(self.scenario.dynamics, self.scenario.flight.max_accel_mps2, self.scenario.step_s,
                                [v.autopilot for v in vehicles.values()], self.config.link_latency_s,
                                [values for values, _ in read])
        self.shield = dataclasses.replace(self.shield, brake_accel_mps2=limits.brake_accel_mps2,
                                          response_time_s=limits.response_time_s)
        self.recorder.event("shield", f"brakes at {limits.brake_accel_mps2:g} m/s² after "
                            f"{limits.response_time_s:.2f} s (vehicle response, δt, link latency)")
        for sid, vehicle in vehicles.items():
            k = self.system_ids[sid]
            heading = float(self.scenario.uav_start_heading_rad[k])
            self.slots.append(_Slot(k, vehicle, last_yaw_rad=self.frame.heading_to_yaw_rad(heading)))
            self.recorder.event("connected", f"system id {sid}, {vehicle.autopilot.name}", k)
            self.recorder.status(k, "online")
        self.slots.sort(key=lambda slot: slot.k)
        self.controller.shield = self.shield  # the brake the firmware's limits gave, above
        self._warm_up_policy()
        command_task = asyncio.create_task(self._serve_commands(), name="mqtt-commands")
        try:
            await self._preflight()
            if self._stop.is_set():
                return self._result()
            saved = await self._set_speed_limits() if self.config.set_speed_limits else {}
            try:
                try:
                    flying = await self._launch_unless_stopped()
                except MissionError as exc:
                    self._end("aborted", f"launch failed: {exc}", "hold-land")
                    await self._land()
                    raise
                if flying:
                    await self._fly()
                await self._land()
            finally:
                await self._restore_params(saved)
        finally:
            await _cancel(command_task)
            for slot in self.slots:
                await _cancel(slot.hover)
                await _cancel(slot.resume)
        return self._result()

    def _report_limits(self, k: int, vehicle: Vehicle, values: dict[str, float], missing: list[str]) -> None:
        """One `limits` event: the firmware's motion limits as read, with units, and the names
        it did not answer."""
        units = vehicle.autopilot.LIMIT_PARAMS
        said = ", ".join(f"{name} {value:g} {units[name][1]}" for name, value in values.items())
        message = f"firmware limits: {said or 'none answered'}"
        if missing:
            message += f"; not answered: {', '.join(missing)}"
        self.recorder.event("limits", message, k, "warning" if missing else "info",
                            values={name: [value, units[name][1]] for name, value in values.items()},
                            missing=missing)

    async def _set_speed_limits(self) -> dict[int, dict[str, ParamValue]]:
        """Every autopilot's horizontal speed limit set to the scenario's v_max, all vehicles at
        once; returns, per vehicle, the values read before (to restore after landing).

        Only the speed limit. PX4's offboard velocity setpoints reach mc_pos_control unshaped
        (MulticopterPositionControl.cpp): MPC_XY_VEL_MAX caps their speed, and no MPC_ACC_HOR /
        MPC_JERK parameter governs their acceleration (the velocity loop's gain and the tilt
        limit do), so there is no acceleration limit to set. ArduCopter's GUIDED flies with
        WPNAV_SPEED and WPNAV_ACCEL (mode_guided.cpp, AC_WPNav.cpp); raising WPNAV_ACCEL to
        the scenario's a_max would make the aircraft fly harder than its owner tuned it: that
        is the user's decision, and the shield brakes with whatever WPNAV_ACCEL says. PX4
        lowers MPC_XY_CRUISE and MPC_VEL_MANUAL to a lowered MPC_XY_VEL_MAX by itself (the
        dialect's SPEED_LIMIT_FOLLOWERS), so those are read first and restored too."""
        saved = await asyncio.gather(*(self._set_speed_limit(slot) for slot in self.slots))
        return {slot.k: values for slot, values in zip(self.slots, saved, strict=True) if values}

    async def _set_speed_limit(self, slot: _Slot) -> dict[str, ParamValue]:
        v, ap = slot.vehicle, slot.vehicle.autopilot
        name = ap.SPEED_LIMIT_PARAM
        to_si, unit = ap.LIMIT_PARAMS[name]
        v_max = self.scenario.flight.max_speed_mps
        before: dict[str, ParamValue] = {}
        try:
            before[name] = await v.read_param(name)
            for follower in ap.SPEED_LIMIT_FOLLOWERS:
                with contextlib.suppress(CommandError):  # a firmware without it has nothing to restore
                    value = await v.read_param(follower)
                    if float(value) > v_max / to_si:  # only a higher one is lowered with the limit
                        before[follower] = value
            await v.set_param(name, v_max / to_si)
        except CommandError as exc:
            self.recorder.event("limits", f"{name} not set: {exc}", slot.k, "warning")
            return {}
        self.recorder.event("limits", f"{name} set to {v_max:g} {unit} (the scenario's v_max; was "
                            f"{float(before[name]) * to_si:g} {unit})", slot.k, param=name,
                            value=float(v_max / to_si), was=before[name])
        return before

    async def _restore_params(self, saved: dict[int, dict[str, ParamValue]]) -> None:
        """Put back what `_set_speed_limits` changed, on every vehicle that is down (disarmed):
        one still in the air keeps the limit it flies with."""
        async def one(slot: _Slot, values: dict[str, ParamValue]) -> None:
            if slot.vehicle.state.armed:
                self.recorder.event("limits", f"{', '.join(values)} not restored: still armed", slot.k, "warning")
                return
            for name, value in values.items():  # the speed limit first: PX4 would lower its followers again
                try:
                    await slot.vehicle.set_param(name, value)
                except CommandError as exc:
                    self.recorder.event("limits", f"{name} not restored: {exc}", slot.k, "warning")
                    continue
                to_si, unit = slot.vehicle.autopilot.LIMIT_PARAMS.get(name, (1.0, ""))
                self.recorder.event("limits", f"{name} restored to {float(value) * to_si:g} {unit}".rstrip(), slot.k,
                                    param=name, value=value, restored=True)

        slots = {slot.k: slot for slot in self.slots}
        await asyncio.gather(*(one(slots[k], values) for k, values in saved.items()))

    def _warm_up_policy(self) -> None:
        """One throw-away decision per phase group before take-off: a network's first call is
        many times slower than the rest, and the first ticks must not overrun."""
        remaining = np.asarray(self.scenario.sensor_volume_bits, dtype=np.float64)
        nobody = PeerPrediction(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        for group in self._groups():
            ks = np.array([slot.k for slot in group])
            self.controller.decide(ks, self.scenario.uav_start_xy_m[ks], [self.scenario.radio.altitude_m] * len(ks),
                                   remaining, np.zeros((len(ks), self.scenario.num_sensors)), nobody)
        self.policy.reset()

    async def _preflight(self) -> None:
        refused = await asyncio.gather(*(slot.vehicle.request_streams(self.config.trim_streams) for slot in self.slots))
        for slot, messages in zip(self.slots, refused, strict=True):
            for message in messages:
                self.recorder.event("streams", message, slot.k, "warning")
        start = self.clock.now()
        timeout = self.config.preflight_timeout_s
        said: dict[tuple[int, str], float] = {}
        holds: dict[int, tuple[float, asyncio.Task[None]]] = {}
        try:
            while True:
                now = self.clock.now()
                self._leave_unarmable_modes(holds, now)
                failures = [(slot, check, detail) for slot in self.slots
                            for check, detail in preflight_failures(slot.vehicle, self.scenario, self.config, now)]
                if not failures or now >= start + timeout or self._stop.is_set():
                    break
                self._say_waiting(failures, said, now - start)
                await self.clock.sleep(0.2)
        finally:
            await _cancel(*(task for _, task in holds.values()))
        if self._stop.is_set():
            return
        if failures:
            for slot, check, detail in failures:
                self.recorder.event("preflight", f"{check} failed: {detail}", slot.k, "error",
                                    check=check)
            raise PreflightError([(slot.vehicle.name, check, detail) for slot, check, detail in failures])
        for slot in self.slots:
            self.recorder.event("preflight", "all checks passed", slot.k)

    def _say_waiting(self, failures: list[tuple[_Slot, str, str]], said: dict[tuple[int, str], float],
                     elapsed_s: float) -> None:
        """One line per vehicle and check while preflight waits: when it starts failing, again
        every `preflight_reminder_s`, and once when it passes."""
        failing = {(slot.k, check): detail for slot, check, detail in failures}
        for key, detail in failing.items():
            if elapsed_s - said.get(key, -math.inf) >= self.config.preflight_reminder_s:
                said[key] = elapsed_s
                self.recorder.event("preflight", f"waiting for {key[1]}: {detail} "
                                    f"({elapsed_s:.0f} s of {self.config.preflight_timeout_s:g} s)",
                                    key[0], check=key[1], waiting=True)
        for key in [key for key in said if key not in failing]:
            del said[key]
            self.recorder.event("preflight", f"{key[1]} ok", key[0], check=key[1])

    def _leave_unarmable_modes(self, holds: dict[int, tuple[float, asyncio.Task[None]]], now: float) -> None:
        """A vehicle that sits in a mode it cannot arm in (PX4 back in OFFBOARD after its last
        disarm) reports itself not armable: put it in hold, at most every few seconds."""
        for slot in self.slots:
            v = slot.vehicle
            asked = holds.get(slot.k)
            if not v.autopilot.hold_before_arming(v.state.mode) or (
                    asked is not None and (not asked[1].done() or now - asked[0] < 5.0)):
                continue
            self.recorder.event("mode", f"{v.state.mode} cannot arm: {v.autopilot.hold_mode()} first", slot.k)
            holds[slot.k] = (now, asyncio.create_task(self._hold_reporting(slot)))

    async def _hold_reporting(self, slot: _Slot) -> None:
        try:
            await slot.vehicle.hold()
        except CommandError as exc:
            self.recorder.event("mode", str(exc), slot.k, "warning")

    async def _unless_stopped(self, work: Coroutine[Any, Any, T]) -> T | None:
        """Await `work`; an interrupt or abort meanwhile cancels it (None)."""
        task = asyncio.create_task(work)
        stopped = asyncio.create_task(self._stop.wait())
        await asyncio.wait({task, stopped}, return_when=asyncio.FIRST_COMPLETED)
        await _cancel(stopped)
        if not task.done():
            await _cancel(task)
            return None
        return task.result()  # re-raises its failure

    async def _launch_unless_stopped(self) -> bool:
        """Launch every vehicle; an interrupt or abort meanwhile cuts the launch short
        (False: land whatever is in the air)."""
        launched = await self._unless_stopped(self._launch())
        return launched is not None and not self._stop.is_set()

    async def _launch(self) -> bool:
        results = await asyncio.gather(*(self._launch_one(slot) for slot in self.slots), return_exceptions=True)
        errors = [r for r in results if isinstance(r, BaseException)]
        if errors:
            for slot, result in zip(self.slots, results, strict=True):
                if isinstance(result, BaseException):
                    self.recorder.event("launch", str(result), slot.k, "error")
            raise MissionError("; ".join(str(e) for e in errors)) from errors[0]
        return True

    async def _wait_for(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        """Poll `condition` (mission seconds, with a wall-clock floor as for silence) until it holds."""
        start, real_start = self.clock.now(), asyncio.get_running_loop().time()
        while not condition():
            if self.clock.now() - start >= timeout_s and asyncio.get_running_loop().time() - real_start >= 0.3:
                return False
            await self.clock.sleep(0.05)
        return True

    def _climbing(self, v: Vehicle) -> bool:
        s = v.state
        return s.armed and (s.landed_state in ("in_air", "taking_off") or s.relative_altitude_m > 0.5)

    async def _arm(self, slot: _Slot) -> None:
        """Arm, confirmed by HEARTBEAT; PX4 first leaves a mode it cannot arm in; then, where
        the take-off target depends on home, wait for the home the autopilot set at arming."""
        v, config = slot.vehicle, self.config
        if v.autopilot.hold_before_arming(v.state.mode):
            self.recorder.event("mode", f"{v.state.mode} cannot arm: {v.autopilot.hold_mode()} first", slot.k)
            await v.hold()
        try:
            await v.arm()
        except CommandError:
            if not await self._wait_for(lambda: v.state.armed, config.arm_confirm_s):
                raise
        if not await self._wait_for(lambda: v.state.armed, config.arm_confirm_s):
            raise CommandError(v.name, "arm", f"accepted, but HEARTBEAT still shows it disarmed after "
                                              f"{config.arm_confirm_s:g} s")
        self.recorder.event("armed", "armed", slot.k)
        if v.autopilot.takeoff_uses_home():
            # The ACK and the armed HEARTBEAT came after any HOME_POSITION sent before the arm:
            # the next one is the new home (until it comes, take-off uses the current altitude).
            v.state.home = None
            if not await self._wait_for(lambda: v.state.home is not None, config.fresh_home_s):
                self.recorder.event("takeoff", f"no HOME_POSITION since arming after {config.fresh_home_s:g} s: "
                                    "target from the current altitude", slot.k, "warning")

    async def _take_off(self, slot: _Slot) -> None:
        """NAV_TAKEOFF and the climb; a refusal while the vehicle is already climbing (the first
        try's ACK was lost) is success."""
        v, altitude, timeout = slot.vehicle, self.scenario.radio.altitude_m, self.config.takeoff_timeout_s
        try:
            await v.takeoff(altitude, timeout)
        except CommandError as exc:
            if not self._climbing(v):
                raise
            self.recorder.event("takeoff", f"{exc.reason}, but it is climbing ({v.state.landed_state}, "
                                f"{v.state.relative_altitude_m:.1f} m): taken as accepted", slot.k, "warning")
            if not await self._wait_for(lambda: v.state.relative_altitude_m >= 0.9 * altitude, timeout):
                raise CommandError(v.name, "takeoff", f"still at {v.state.relative_altitude_m:.1f} m after "
                                                      f"{timeout:g} s (target {altitude:g} m)") from None

    async def _launch_one(self, slot: _Slot) -> None:
        v, attempts = slot.vehicle, self.config.launch_attempts
        for attempt in range(attempts):
            try:
                if not self._climbing(v):
                    await self._arm(slot)
                await self._take_off(slot)
                break
            except CommandError as exc:
                if attempt == attempts - 1:
                    raise
                # Look before trying again: HEARTBEAT and EXTENDED_SYS_STATE say what happened.
                await self.clock.sleep(1.0)
                s = v.state
                self.recorder.event("launch", f"{exc}; now {'armed' if s.armed else 'disarmed'}, {s.landed_state}, "
                                    f"{s.relative_altitude_m:.1f} m: trying again", slot.k, "warning")
        self.recorder.event("takeoff", f"took off, at {v.state.relative_altitude_m:.1f} m", slot.k)
        if math.isfinite(v.state.yaw_rad):
            slot.last_yaw_rad = v.state.yaw_rad
        # The setpoints that enter velocity control face where the vehicle faces now.
        v.send_velocity_ned(0.0, 0.0, 0.0, slot.last_yaw_rad)
        await v.start_offboard()
        slot.hover = asyncio.create_task(self._hover(slot), name=f"hover {v.name}")
        self.recorder.event("mode", f"{v.autopilot.offboard_mode()} (velocity control)", slot.k,
                            mode=v.autopilot.offboard_mode())

    async def _hover(self, slot: _Slot) -> None:
        """Zero-velocity setpoints at 10 Hz until the loop starts (PX4 leaves OFFBOARD after
        1 s without setpoints; ArduPilot stops GUIDED velocity after 3 s)."""
        while True:
            self._send_hover(slot)
            await self.clock.sleep(self.scenario.step_s)

    def _send_hover(self, slot: _Slot, hold_height: bool = True) -> None:
        """Zero horizontal velocity at the last yaw; the height kept at H unless it is not
        known afresh (`hold_height` False: zero vertical velocity too)."""
        v_down = altitude_hold_down_mps(slot.vehicle.state.relative_altitude_m,
                                        self.scenario.radio.altitude_m) if hold_height else 0.0
        slot.vehicle.send_velocity_ned(0.0, 0.0, v_down, slot.last_yaw_rad)
        slot.last_setpoint = (0.0, 0.0, v_down)

    async def _fly(self) -> None:
        step_s = self.scenario.step_s
        _freeze_garbage_collector()
        t0 = self.clock.now() + step_s
        self.recorder.event("mission", f"policy loop started ({self.policy.name}), δt = {step_s:g} s")
        tasks = [asyncio.create_task(self._group_loop(group, t0), name=f"loop {group[0].vehicle.name}…{group[-1].vehicle.name}")
                 for group in self._groups()]
        monitor = asyncio.create_task(self._monitor(t0), name="mission-monitor")
        try:
            await self._stop.wait()
        finally:
            await _cancel(*tasks, monitor)
            gc.unfreeze()

    def _groups(self) -> list[list[_Slot]]:
        """The slots (in order of k) cut into the phase groups of `phase_group_bounds`."""
        return [self.slots[a:b] for a, b in itertools.pairwise(phase_group_bounds(len(self.slots)))]

    def _phase(self, group: list[_Slot]) -> float:
        """0.8 δt · k / K for the group's first vehicle k: a vehicle alone keeps its own phase."""
        return LOOP_PHASE_SPREAD * self.scenario.step_s * group[0].k / max(len(self.slots), 1)

    async def _group_loop(self, group: list[_Slot], t0: float) -> None:
        step_s = self.scenario.step_s
        base = t0 + self._phase(group)
        step = 0
        await self.clock.sleep_until(base)
        for slot in group:
            await _cancel(slot.hover)
            slot.hover = None
            slot.mode_check_after_s = self.clock.now() + 1.5
        while members := [slot for slot in group if not slot.lost and slot.override is None]:
            deadline = base + step * step_s
            await self.clock.sleep_until(deadline)
            ticking = []
            for slot in members:
                if slot.lost or slot.override is not None:
                    continue
                self._check_mode(slot)
                if slot.override is None:
                    ticking.append(slot)
            if not ticking:
                return
            self._tick(ticking, step, deadline)
            # Absolute deadlines: the next slot is the next one still in the future. The ones
            # passed meanwhile are scored as the last setpoint held (the autopilot kept it).
            behind = math.floor((self.clock.now() - base) / step_s)
            for skipped in range(step + 1, behind + 1):
                self._skipped_tick(ticking, skipped, base + skipped * step_s)
            step = max(step + 1, behind + 1)

    def _check_mode(self, slot: _Slot) -> None:
        """A vehicle out of velocity control that we did not command: the autopilot's failsafe.
        Hold (setpoint loss) is resumed a few times; any other mode (RTL, LAND: battery or
        link failsafes) takes the vehicle out of the loop."""
        v, now = slot.vehicle, self.clock.now()
        if now < slot.mode_check_after_s or (slot.resume is not None and not slot.resume.done()):
            return
        expected = v.autopilot.offboard_mode()
        if v.state.mode == expected:
            return
        battery = v.state.battery_pct
        energy_left = not (math.isfinite(battery) and battery <= self.config.low_battery_pct)
        if (v.state.mode in v.autopilot.setpoint_loss_modes() and energy_left
                and slot.resumes < self.config.max_offboard_resumes):
            slot.resumes += 1
            self.recorder.event("failsafe", f"autopilot switched to {v.state.mode}; resuming {expected} "
                                f"({slot.resumes}/{self.config.max_offboard_resumes})", slot.k, "warning")
            slot.resume = asyncio.create_task(self._resume(slot), name=f"resume {v.name}")
            return
        self.recorder.event("failsafe", f"autopilot switched to {v.state.mode}; left out of the policy loop",
                            slot.k, "warning")
        slot.override = f"failsafe {v.state.mode}"

    async def _resume(self, slot: _Slot) -> None:
        try:
            await slot.vehicle.start_offboard()
        except CommandError as exc:
            self.recorder.event("failsafe", str(exc), slot.k, "warning")
        slot.mode_check_after_s = self.clock.now() + 1.5

    def _fleet_snapshot(self) -> tuple[PeerPrediction, dict[int, int]]:
        """Where every vehicle may be now, as arrays (the measured positions moved on by their
        age: a silent one flies on, then stops or returns home, in a growing bubble), and each
        vehicle's row; rebuilt at most every PEER_SNAPSHOT_S, since the groups tick in a burst
        across the slot. The shield leaves each vehicle's own row out of its peers.

        Each group tick needs one, so a rebuild is one pass over the states; what does not
        change during the loop (homes, setpoint timeouts, return-on-loss) is gathered once."""
        now = self.clock.now()
        if self._snapshot is not None and now - self._snapshot[0] <= PEER_SNAPSHOT_S:
            return self._snapshot[1], self._snapshot[2]
        if self._peer_constants is None:
            self._peer_constants = _PeerConstants.of(self.slots, self.scenario)
        c = self._peer_constants
        states = c.states
        known = [i for i, s in enumerate(states) if s.has_position]
        row_of_k = {c.ks[i]: row for row, i in enumerate(known)}
        rows = np.array([(*states[i].xy_m, *states[i].velocity_xy_mps, states[i].position_time_s) for i in known],
                        dtype=np.float64).reshape(-1, 5)
        peers = predict_peers(rows[:, 0:2], rows[:, 2:4], now - rows[:, 4] + self.config.link_latency_s,
                              c.home_xy_m[known], c.hold_s[known], c.returns_home[known], self.shield.brake_accel_mps2)
        self._snapshot = (now, peers, row_of_k)
        return peers, row_of_k

    def _position_frozen(self, slot: _Slot, now: float) -> bool:
        """Whether the vehicle's position is too old to fly on; says so when that changes."""
        age = now - slot.vehicle.state.position_time_s
        # The wall-clock floor keeps a scheduling hiccup under --speedup from looking like a freeze.
        frozen = age > self.config.position_timeout_s and self.clock.real_seconds(age) > 0.3
        if frozen and not slot.frozen:
            self.recorder.event("position", f"no GLOBAL_POSITION_INT for {age:.1f} s (HEARTBEAT goes on): "
                                "holding (zero velocity) until a fresh one", slot.k, "warning")
        elif slot.frozen and not frozen:
            self.recorder.event("position", "GLOBAL_POSITION_INT fresh again: resuming the policy", slot.k)
        slot.frozen = frozen
        return frozen

    def _tick(self, group: list[_Slot], step: int, deadline: float) -> None:
        """One tick of a group's members (in order of k): score each, then the fallbacks per
        vehicle (stalled, frozen), one batched decision for the rest, send, record."""
        now = self.clock.now()
        lateness_s = max(now - deadline, 0.0)
        previous = self._last_tick_s.get(group[0].k)
        if previous is not None:
            self._late_loop.observe(now, now - previous - self.scenario.step_s)
        self._last_tick_s[group[0].k] = now
        xy, collected, scores, observation = self._score(group)
        action = np.zeros((len(group), 2))
        # What each record says: 'stalled' for all where the tick started too late for a decision.
        outcome: list[tuple[ShieldAction | LoopFallback | None, bool]] = [("stalled", True)] * len(group)
        if lateness_s > self.config.stall_after_s:
            for slot in group:
                self._send_hover(slot)
        else:
            flying = []
            for i, slot in enumerate(group):
                if self._position_frozen(slot, now):
                    self._send_hover(slot, hold_height=False)
                    outcome[i] = ("frozen", True)
                else:
                    flying.append(i)
            if flying:
                decisions = self._decide([group[i] for i in flying], xy[flying], collected[flying], now)
                observation[flying], action[flying] = decisions.observation, decisions.action
                overran = self.clock.now() - now > self.scenario.step_s
                for row, i in enumerate(flying):
                    outcome[i] = self._send_decision(group[i], decisions, row, overran)
                if not overran:
                    self.controller.commit(decisions)
        for i, slot in enumerate(group):
            self._record(slot, step, now, lateness_s, scores[i], observation[i], action[i], *outcome[i])

    def _score(self, group: list[_Slot]) -> tuple[np.ndarray, np.ndarray, list[TickScore], np.ndarray]:
        """Score the members' ticks at their measured states (in order of k): their positions
        [M, 2], D_kn after this tick [M, N], the scores, and the observations that follow."""
        states = [slot.vehicle.state for slot in group]
        ks = np.array([slot.k for slot in group])
        xy = np.array([s.xy_m for s in states], dtype=np.float64).reshape(-1, 2)
        scores = self.ledger.score_many(ks, xy, [s.speed_mps for s in states])
        collected = self.ledger.collected_kn[ks]
        return xy, collected, scores, self.controller.observation(ks, xy, collected)

    def _decide(self, members: list[_Slot], xy: np.ndarray, collected_kn: np.ndarray, now: float) -> Decisions:
        """One decision for `members` against the peer snapshot (each one's own row left out)."""
        peers, index = self._fleet_snapshot()
        states = [slot.vehicle.state for slot in members]
        # The shield's τ per member: the position's age, and how late the loop has been running.
        ages = np.array([now - s.position_time_s for s in states]) + (self.config.link_latency_s + self._late_loop.value(now))
        return self.controller.decide(np.array([slot.k for slot in members]), xy,
                                      [s.relative_altitude_m for s in states], self.ledger.remaining_bits,
                                      collected_kn, peers, np.array([index.get(slot.k, -1) for slot in members]), ages)

    def _send_decision(self, slot: _Slot, decisions: Decisions, row: int,
                       overran: bool) -> tuple[ShieldAction | LoopFallback | None, bool]:
        """Send one member's setpoint, or, where the decision overran its slot and is stale, the
        last safe setpoint again; what the record says about it."""
        if overran:
            slot.vehicle.send_velocity_ned(*slot.last_setpoint, slot.last_yaw_rad)
            return "stale", True
        setpoint = decisions.setpoint_ned_mps[row]
        vn, ve, _ = setpoint
        moving = math.hypot(vn, ve) > HOVER_SPEED_MPS
        yaw = self.frame.heading_to_yaw_rad(float(decisions.heading_rad[row])) if moving else slot.last_yaw_rad
        slot.vehicle.send_velocity_ned(*setpoint, yaw)
        slot.last_setpoint, slot.last_yaw_rad = setpoint, yaw
        return decisions.shield[row], bool(decisions.safety_flag[row])

    def _skipped_tick(self, group: list[_Slot], step: int, deadline: float) -> None:
        """A slot the loop woke too late for: each member scored at its measured state, as the
        last setpoint held ('stale'), so that energy and collection are not under-counted."""
        now = self.clock.now()
        _, _, scores, observation = self._score(group)
        for i, slot in enumerate(group):
            self._record(slot, step, now, max(now - deadline, 0.0), scores[i], observation[i], (0.0, 0.0), "stale", True)

    def _record(self, slot: _Slot, step: int, now: float, lateness_s: float, score: TickScore, observation: np.ndarray,
                action: np.ndarray | tuple[float, float], shield: ShieldAction | LoopFallback | None, flag: bool) -> None:
        s = slot.vehicle.state
        x, y = s.xy_m
        a_v, a_theta = action
        tick = VehicleTick(
            vehicle=slot.k, system_id=slot.vehicle.system_id, step=step, time_s=now, lateness_ms=lateness_s * 1000.0,
            xy_m=(float(x), float(y)), altitude_m=float(s.relative_altitude_m),
            velocity_ned_mps=tuple(float(v) for v in s.velocity_ned_mps),  # type: ignore[arg-type]
            speed_mps=float(s.speed_mps), heading_rad=float(s.course_rad), battery_pct=float(s.battery_pct),
            mode=s.mode, mode_id=int(s.mode_id), observation=tuple(np.asarray(observation, dtype=np.float64).tolist()),
            action=(float(a_v), float(a_theta)), setpoint_ned_mps=slot.last_setpoint, shield=shield,
            safety_flag=bool(flag), collected_step_bits=score.step_bits, collected_total_bits=score.total_bits,
            energy_j=score.energy_j,
        )
        self.recorder.tick(tick, publish=step % self.config.telemetry_every_ticks == 0)

    async def _monitor(self, t0: float) -> None:
        step_s = self.scenario.step_s
        step = 0
        while True:
            await self.clock.sleep_until(t0 + (step + MONITOR_PHASE) * step_s)
            now = self.clock.now()
            self.recorder.snapshot(SensorSnapshot(step, now, self.ledger.remaining()))
            self._check_lost(now)
            if step % self.config.progress_every_steps == 0 and self.mqtt is not None:
                self.mqtt.mission_progress({
                    "step": step, "time_s": now, "collected_fraction": self.ledger.collected_fraction,
                    "lost": [slot.k for slot in self.slots if slot.lost],
                })
            self._check_end(step)
            if self._stop.is_set():
                return
            if step % GC_FREEZE_EVERY_STEPS == 0:
                _freeze_young_survivors()
            step = max(step + 1, math.floor((self.clock.now() - t0) / step_s))

    def _check_lost(self, now: float) -> None:
        for slot in self.slots:
            if slot.lost:
                continue
            silent = now - slot.vehicle.state.last_heard_s
            # The wall-clock floor keeps a scheduling hiccup under --speedup from looking like silence.
            if silent > self.config.lost_after_s and self.clock.real_seconds(silent) > 0.3:
                slot.lost = True
                self.recorder.event("lost", f"silent for {silent:.1f} s, marked lost",
                                    slot.k, "warning")
                self.recorder.status(slot.k, "lost")

    def _check_end(self, step: int) -> None:
        if self.ledger.complete:
            self._end("complete", f"all data collected at step {step}")
        elif step + 1 >= self.scenario.max_steps:
            self._end("timeout", f"T_max = {self.scenario.max_steps} steps reached")
        elif all(slot.lost or slot.override for slot in self.slots):
            self._end("stopped", "no vehicle left in the policy loop")
        else:
            e_max = self.scenario.flight.energy_max_j
            for slot in self.slots:
                battery = slot.vehicle.state.battery_pct
                if self.ledger.energy_j[slot.k] >= e_max:
                    self._end("energy", f"{slot.vehicle.name}: energy E_max = {e_max / 1000:g} kJ reached")
                elif math.isfinite(battery) and battery <= self.config.low_battery_pct and not slot.lost:
                    self._end("energy", f"{slot.vehicle.name}: battery {battery:.0f} % ≤ {self.config.low_battery_pct:g} %")

    async def _land(self) -> None:
        """Every vehicle in the air returns (or holds, then lands) and is waited for."""
        await asyncio.gather(*(self._land_one(slot) for slot in self.slots))

    async def _land_one(self, slot: _Slot) -> None:
        v = slot.vehicle
        await _cancel(slot.hover)
        await _cancel(slot.resume)
        if not v.state.armed and not slot.lost:
            return
        try:
            if self._landing_style == "hold-land":
                with contextlib.suppress(CommandError):
                    await v.hold()
                await v.land()
                action = "land"
            elif self.config.landing == "rtl":
                await v.rtl()
                action = "return to launch"
            else:
                await v.land()
                action = "land"
        except CommandError as exc:
            self.recorder.event("landing", str(exc), slot.k, "error" if not slot.lost else "warning")
            if slot.lost:
                return
            with contextlib.suppress(CommandError):
                await v.land()
            action = "land"
        self.recorder.event("landing", action, slot.k)
        if slot.lost:
            return
        if await v.wait_landed(self.config.land_timeout_s):
            self.recorder.event("landed", "landed", slot.k)
            self.recorder.status(slot.k, "offline")
        else:
            self.recorder.event("landing", f"not landed after {self.config.land_timeout_s:g} s",
                                slot.k, "error")

    async def _serve_commands(self) -> None:
        if self.mqtt is None or not getattr(self.mqtt, "enabled", False):
            return
        async for command in self.mqtt.commands():
            ok, message = await self._operator_command(command.action, command.vehicle)
            await self.mqtt.reply(command, ok, message)

    async def _operator_command(self, action: str, vehicle: str | None) -> tuple[bool, str]:
        """hold | land | rtl for one vehicle (by name) or all; abort ends the mission."""
        if action == "abort":
            self._end("abort", "aborted by the operator (MQTT): hold, then land", "hold-land")
            return True, "aborting: every vehicle holds, then lands"
        targets = [s for s in self.slots if vehicle in (None, "all", s.vehicle.name)]
        if not targets:
            return False, f"no vehicle named {vehicle!r}"
        async def one(slot: _Slot) -> str | None:
            slot.override = action
            await _cancel(slot.hover)
            try:
                await {"hold": slot.vehicle.hold, "land": slot.vehicle.land, "rtl": slot.vehicle.rtl}[action]()
            except CommandError as exc:
                return str(exc)
            self.recorder.event("operator", f"{action} (operator command)", slot.k)
            return None

        # All at once: one vehicle's retries must not hold the others' command back.
        errors = [e for e in await asyncio.gather(*(one(slot) for slot in targets)) if e is not None]
        if errors:
            return False, "; ".join(errors)
        return True, f"{action}: {', '.join(s.vehicle.name for s in targets)}"

    def _result(self) -> MissionResult:
        link = {slot.k: self.fleet.link_stats(slot.vehicle.system_id) for slot in self.slots}
        r = self.recorder
        summary = summarize(self.scenario, r.ticks, r.snapshots, r.events, link)
        return MissionResult(summary, r.ticks, r.snapshots, r.events, link, self._interrupted)


async def _read_all_limits(vehicles: list[Vehicle]) -> list[tuple[dict[str, float], list[str]]]:
    """Every vehicle's firmware limits, all vehicles at once (a name a firmware lacks costs
    its read timeout, once per vehicle, not once per fleet)."""
    return list(await asyncio.gather(*(read_firmware_limits(v) for v in vehicles)))


def phase_group_bounds(vehicles: int) -> list[int]:
    """Where K vehicles (in order of k) are cut into G runs of consecutive k, as even as they
    go: [0, …, K], G + 1 bounds. G = K up to MAX_PHASE_GROUPS vehicles (each its own group),
    else ⌈K / VEHICLES_PER_GROUP⌉, at most MAX_PHASE_GROUPS."""
    if vehicles <= 0:
        return [0]
    count = vehicles if vehicles <= MAX_PHASE_GROUPS else min(MAX_PHASE_GROUPS, -(-vehicles // VEHICLES_PER_GROUP))
    return [vehicles * g // count for g in range(count + 1)]


def _freeze_garbage_collector() -> None:
    """Leave every object made so far out of later collections (`gc.freeze`, undone by
    `gc.unfreeze` when the loop ends). The policy loop is the real-time part: a full
    collection walks every tracked object, the hundreds of thousands torch and numpy made at
    import among them, and held the event loop for ~150 ms at 100 vehicles, a tick of every
    group late. No collection first: in a large process one takes ~0.3 s, which under
    `--speedup 8` is over 2 mission seconds of silence from every vehicle as the loop starts
    (seen in the test suite's process: all marked lost). The garbage it would have freed is
    kept until the loop ends."""
    gc.freeze()


def _freeze_young_survivors() -> None:
    """Collect the young generations, then freeze what survived: the loop's records, which
    live until the summary. Without this they pile up in the oldest generation, whose full
    collections come each time it grows by a quarter and walk all of it: at 300 vehicles
    (3,000 records a second) three in 15 s, the longest 122 ms, and in a long mission seconds.
    Cheap (the young generations hold at most a second's objects); a reference cycle of the
    last second's garbage is kept until the loop ends (`gc.unfreeze`)."""
    gc.collect(1)
    gc.freeze()


async def _cancel(*tasks: asyncio.Task[Any] | None) -> None:
    """Cancel `tasks` and wait until every one has finished; a cancellation of the caller
    itself (the operator's second Ctrl-C) arriving meanwhile is passed on afterwards, not
    swallowed with the tasks' own."""
    pending = [t for t in tasks if t is not None and not t.done()]
    for task in pending:
        task.cancel()
    caller_cancelled = False
    for task in pending:
        while not task.done():
            try:
                await asyncio.wait({task})
            except asyncio.CancelledError:
                caller_cancelled = True  # finish the clean-up first, then pass it on
    failures = [exc for t in pending if not t.cancelled() and (exc := t.exception()) is not None]
    if caller_cancelled:
        raise asyncio.CancelledError
    if failures:
        raise failures[0]
