"""The thresholds and timeouts of one mission (`MissionConfig`); times are mission seconds."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class MissionConfig:
    """Thresholds and timeouts of one mission; times are mission seconds."""

    min_battery_pct: float = 50.0
    """Preflight: no vehicle takes off with less."""
    low_battery_pct: float = 15.0
    """In flight: a vehicle at or below this ends the mission (return and land)."""
    discovery_timeout_s: float = 20.0
    preflight_timeout_s: float = 60.0
    """How long preflight waits for every check to pass: ArduCopter's EKF needs about 42 s
    after boot before it reports a position (`fly --preflight-timeout`)."""
    preflight_reminder_s: float = 10.0
    """While preflight waits, each failing check is said once, and again this often."""
    takeoff_timeout_s: float = 40.0
    arm_confirm_s: float = 5.0
    """How long an accepted arm may take to show in HEARTBEAT before it is sent again."""
    fresh_home_s: float = 3.0
    """How long to wait for the HOME_POSITION a PX4 sets at arming (else: the current altitude)."""
    launch_attempts: int = 3
    """Arm-and-take-off rounds per vehicle, each starting from what the vehicle shows."""
    link_latency_s: float = 0.1
    """One-way link latency the shield allows for, on setpoints and on positions (`fly
    --link-latency`)."""
    position_timeout_s: float = 1.0
    """A vehicle whose GLOBAL_POSITION_INT is older than this holds (zero velocity) until a
    fresh one arrives: 20 messages at the 20 Hz the mission requests."""
    lost_after_s: float = 2.0
    stall_after_s: float = 0.5
    landing: Literal["rtl", "land"] = "rtl"
    land_timeout_s: float = 240.0
    telemetry_every_ticks: int = 4
    """MQTT telemetry every n-th tick: 2.5 Hz at δt = 0.1 s, above SPEC §6's 2 Hz; each
    publish costs ~0.2 ms of CPU, the largest share of the loop after the policy."""
    progress_every_steps: int = 10
    geofence_margin_m: float = 2.0
    trim_streams: bool = False
    """Stop every autopilot stream the mission does not read (`MavlinkVehicle.request_streams`):
    less to receive and parse per vehicle (PX4 SITL: ~220 → ~35 frames/s), at the price of
    those messages in the flight log's raw frames."""
    set_speed_limits: bool = True
    """Set each autopilot's horizontal speed limit to the scenario's v_max before take-off and
    restore it after landing (`fly --no-set-limits` leaves the firmware's parameters alone)."""
    max_offboard_resumes: int = 3
    """How often a vehicle that fell back to hold (offboard/guided setpoint loss, e.g. a link
    hiccup) is put back under velocity control before it is left out of the loop."""
