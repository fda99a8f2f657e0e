"""PX4 versus ArduPilot: one small strategy object per dialect, chosen from HEARTBEAT.autopilot.

Everything that differs between the two autopilots lives here: how a flight mode is encoded
in HEARTBEAT.custom_mode and in DO_SET_MODE, when a vehicle may be armed, what NAV_TAKEOFF's
param7 means, how offboard control is entered, which commands hold / land / return, and which
telemetry streams must be requested, where a vehicle falls back to when setpoints stop, and
the firmware's default horizontal limits the safety shield brakes with. `fleet.mavlink.vehicle`
and `fleet.mission` ask; they never test the dialect themselves.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink


class UnknownAutopilotError(ValueError):
    """HEARTBEAT.autopilot names a dialect we do not fly, or a mode name is unknown."""


@dataclass(frozen=True)
class ModeRequest:
    """DO_SET_MODE (176) parameters: param1 base mode, param2 custom mode, param3 sub mode."""

    base_mode: int
    custom_mode: int
    custom_sub_mode: int = 0


@dataclass(frozen=True)
class CommandRequest:
    """One COMMAND_LONG: the command and its seven parameters (NaN where "unset / current")."""

    command: int
    params: tuple[float, float, float, float, float, float, float]


def _unset_params() -> tuple[float, float, float, float, float, float, float]:
    # MAVLink: a NaN latitude/longitude/altitude means "here"; 0 would be a real place.
    return (0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan)


def _mode_command(mode: ModeRequest) -> CommandRequest:
    return CommandRequest(mavlink.MAV_CMD_DO_SET_MODE,
                          (mode.base_mode, mode.custom_mode, mode.custom_sub_mode, 0.0, 0.0, 0.0, 0.0))


@dataclass(frozen=True)
class Telemetry:
    """What a dialect's arming check needs to know about the vehicle, as last heard."""

    sensors_present: int | None
    sensors_health: int | None
    has_global_position: bool
    has_home: bool
    gps_fix_type: int
    ekf_flags: int | None
    prearm_text: str | None
    """The most recent `PreArm:` STATUSTEXT, if any."""


# Telemetry rates the mission sets, message id → Hz: GLOBAL_POSITION_INT fast enough that a
# 10 Hz tick always sees a position at most 50 ms old; the streams the fleet never reads
# (local NED, attitude, VFR_HUD, ALTITUDE) down to 1 Hz, since parsing is most of the
# fleet's CPU per vehicle.
BASE_STREAMS_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 20.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 1.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 1.0,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: 1.0,
}


class Autopilot(Protocol):
    """What `fleet.mavlink.vehicle` asks a dialect; `PX4` and `ArduPilot` answer it."""

    name: str
    """'px4' or 'ardupilot', as `--autopilot` names it."""
    PARAM_ENCODING: str
    """How PARAM_VALUE's float carries an integer: 'bytewise' (its bits) or 'c_cast' (its value)."""
    LIMIT_PARAMS: dict[str, tuple[float, str]]
    """The firmware's own motion limits to read before take-off: parameter name → (factor to
    SI, the unit after it)."""
    SPEED_LIMIT_PARAM: str
    """The parameter that caps the horizontal speed of velocity setpoints (one of LIMIT_PARAMS)."""
    SPEED_LIMIT_FOLLOWERS: tuple[str, ...]
    """Parameters, in the speed limit's own unit, that the firmware itself lowers to a lowered
    speed limit (and never raises again)."""

    def decode_mode(self, base_mode: int, custom_mode: int) -> str:
        """The mode name of a HEARTBEAT's base and custom mode; 'UNKNOWN(n)' for a number the
        dialect has no name for. Raises nothing: telemetry must never stop on an odd mode."""

    def mode_request(self, mode: str) -> ModeRequest:
        """DO_SET_MODE parameters for a mode name; raises UnknownAutopilotError."""

    def custom_mode(self, mode: str) -> int:
        """HEARTBEAT.custom_mode for a mode name (the inverse of `decode_mode`); raises
        UnknownAutopilotError."""

    def streams_hz(self) -> dict[int, float]:
        """The telemetry rates to request, message id → Hz."""

    def not_armable_reason(self, telemetry: Telemetry) -> str | None:
        """None when the autopilot reports itself armable, else why not."""

    def mode_before_arming(self) -> str | None:
        """The mode to set before arming, or None to arm in the current one."""

    def hold_before_arming(self, mode: str) -> bool:
        """Whether a disarmed vehicle in `mode` must be put in `hold_mode()` before it can arm."""

    def takeoff_uses_home(self) -> bool:
        """Whether NAV_TAKEOFF's param7 depends on home (then it must be the home set at arming)."""

    def takeoff_param7(self, home_amsl_m: float, altitude_above_home_m: float) -> float:
        """NAV_TAKEOFF's param7 for a climb to the altitude above home."""

    def offboard_mode(self) -> str:
        """The mode velocity setpoints fly in."""

    def offboard_prestream_s(self) -> float:
        """How long setpoints must stream before the offboard mode is accepted."""

    def hold_mode(self) -> str:
        """The mode that holds position."""

    def setpoint_loss_modes(self) -> tuple[str, ...]:
        """The modes the autopilot falls back to by itself when velocity setpoints stop (a
        link hiccup): the mission may put a vehicle found in one back under velocity control."""

    def setpoint_timeout_s(self) -> float:
        """How long the vehicle flies its last velocity setpoint before it reacts to their loss."""

    def returns_home_on_setpoint_loss(self) -> bool:
        """Whether it flies home after a setpoint loss (else it stops where it is)."""

    def horizontal_accel_mps2(self, limits: Mapping[str, float] | None = None) -> float:
        """The horizontal acceleration limit under velocity control: from the firmware's
        `limits` as read (`read_firmware_limits`, SI) where one governs it, else its default."""

    def velocity_response_s(self) -> float:
        """Dead time plus lag of the firmware's velocity response (its defaults, fitted on SITL)."""

    def land_request(self) -> CommandRequest:
        """The command that lands where the vehicle is."""

    def rtl_request(self) -> CommandRequest:
        """The command that returns to launch."""


class PX4(Autopilot):
    """PX4 (autopilot 12): custom_mode = main << 16 | sub << 24 (SPEC §5)."""

    name = "px4"
    MAIN = {"MANUAL": 1, "ALTCTL": 2, "POSCTL": 3, "AUTO": 4, "ACRO": 5, "OFFBOARD": 6, "STABILIZED": 7}
    AUTO_SUB = {"READY": 1, "TAKEOFF": 2, "LOITER": 3, "MISSION": 4, "RTL": 5, "LAND": 6}
    PREARM_CHECK_BIT = 0x10000000
    GPS_BIT = mavlink.MAV_SYS_STATUS_SENSOR_GPS
    PARAM_ENCODING = "bytewise"
    LIMIT_PARAMS = {
        # Offboard velocity setpoints reach mc_pos_control as trajectory setpoints unshaped
        # (src/modules/mc_pos_control/MulticopterPositionControl.cpp): speed is capped by
        # MPC_XY_VEL_MAX; the velocity loop's acceleration is gain × error
        # (PositionControl/PositionControl.cpp, MPC_XY_VEL_P_ACC) within the tilt limit MPC_TILTMAX_AIR.
        "MPC_XY_VEL_MAX": (1.0, "m/s"), "MPC_XY_VEL_P_ACC": (1.0, "1/s"), "MPC_TILTMAX_AIR": (1.0, "°"),
        # Auto modes (the RTL and land we fall back on) are shaped by GotoControl / the flight
        # tasks of src/modules/flight_mode_manager with these.
        "MPC_ACC_HOR": (1.0, "m/s²"), "MPC_ACC_HOR_MAX": (1.0, "m/s²"), "MPC_JERK_AUTO": (1.0, "m/s³"),
        "MPC_JERK_MAX": (1.0, "m/s³"), "RTL_RETURN_ALT": (1.0, "m"),
    }
    SPEED_LIMIT_PARAM = "MPC_XY_VEL_MAX"
    # MulticopterPositionControl::parameters_update sets and commits these to MPC_XY_VEL_MAX
    # when they exceed it ("Cruise speed has been constrained by max speed").
    SPEED_LIMIT_FOLLOWERS = ("MPC_XY_CRUISE", "MPC_VEL_MANUAL")

    def decode_mode(self, base_mode: int, custom_mode: int) -> str:
        """'OFFBOARD', 'AUTO.LOITER', …; 'UNKNOWN(n)' for a number we have no name for.
        Raises nothing: telemetry must never stop on an odd mode."""
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return "UNKNOWN(0)"
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        main_name = next((k for k, v in self.MAIN.items() if v == main), None)
        if main_name is None:
            return f"UNKNOWN({custom_mode})"
        if main_name == "AUTO":
            sub_name = next((k for k, v in self.AUTO_SUB.items() if v == sub), str(sub))
            return f"AUTO.{sub_name}"
        return main_name

    def mode_request(self, mode: str) -> ModeRequest:
        """DO_SET_MODE parameters for 'OFFBOARD', 'AUTO.LOITER', …; raises UnknownAutopilotError."""
        main_name, _, sub_name = mode.upper().partition(".")
        if main_name not in self.MAIN or (sub_name and (main_name != "AUTO" or sub_name not in self.AUTO_SUB)):
            raise UnknownAutopilotError(f"PX4 has no flight mode {mode!r}")
        return ModeRequest(
            mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, self.MAIN[main_name], self.AUTO_SUB.get(sub_name, 0)
        )

    def custom_mode(self, mode: str) -> int:
        """HEARTBEAT.custom_mode for a mode name (the inverse of `decode_mode`); raises
        UnknownAutopilotError for a name PX4 does not have."""
        r = self.mode_request(mode)
        return r.custom_mode << 16 | r.custom_sub_mode << 24

    def streams_hz(self) -> dict[int, float]:
        """PX4 streams most telemetry unasked; we still set the rates the loop relies on
        (SET_MESSAGE_INTERVAL, message id → Hz). Raises nothing."""
        return dict(BASE_STREAMS_HZ)

    def not_armable_reason(self, t: Telemetry) -> str | None:
        """None when PX4 reports itself armable: GPS present and healthy in SYS_STATUS, the
        pre-arm check bit healthy, a global position and a home position."""
        if t.sensors_present is None or t.sensors_health is None:
            return "no SYS_STATUS yet"
        if not (t.sensors_present & self.GPS_BIT and t.sensors_health & self.GPS_BIT):
            return "GPS not healthy in SYS_STATUS"
        # PX4 sets the pre-arm bit in the health field only, never in "present" (MAVSDK reads
        # armable from the health bit alone, as PX4's `mavlink_messages.cpp` SYS_STATUS intends).
        if not t.sensors_health & self.PREARM_CHECK_BIT:
            return "pre-arm checks failing (SYS_STATUS)" + (f": {t.prearm_text}" if t.prearm_text else "")
        if not t.has_global_position:
            return "no global position estimate"
        if not t.has_home:
            return "home position not set"
        return None

    def mode_before_arming(self) -> str | None:
        """PX4 arms in its current (hold) mode; NAV_TAKEOFF switches to AUTO.TAKEOFF."""
        return None

    def hold_before_arming(self, mode: str) -> bool:
        """After a disarm PX4 returns to the mode the user last intended (commander's
        `UserModeIntention::onDisarm`), e.g. OFFBOARD, which cannot arm without a setpoint
        stream; RTL and LAND prevent arming (`ModeUtil/mode_requirements.cpp`)."""
        return mode in ("OFFBOARD", "AUTO.RTL", "AUTO.LAND")

    def takeoff_uses_home(self) -> bool:
        """PX4's param7 is AMSL, computed from home, and PX4 sets a new home at arming."""
        return True

    def takeoff_param7(self, home_amsl_m: float, altitude_above_home_m: float) -> float:
        """PX4's NAV_TAKEOFF param7 is an altitude above mean sea level."""
        return home_amsl_m + altitude_above_home_m

    def offboard_mode(self) -> str:
        """The mode velocity setpoints fly in: OFFBOARD. Raises nothing."""
        return "OFFBOARD"

    def offboard_prestream_s(self) -> float:
        """PX4 refuses OFFBOARD until setpoints have streamed (> 2 Hz) for about a second."""
        return 1.0

    def hold_mode(self) -> str:
        """Hold position: AUTO.LOITER. Raises nothing."""
        return "AUTO.LOITER"

    def setpoint_loss_modes(self) -> tuple[str, ...]:
        """Offboard loss: COM_OBL_RC_ACT with no RC ends in RTL by default (commander's
        failsafe, `failsafe/failsafe.cpp`), Hold or Land when configured so."""
        return ("AUTO.RTL", "AUTO.LOITER", "AUTO.LAND")

    def setpoint_timeout_s(self) -> float:
        """COM_OF_LOSS_T's default."""
        return 1.0

    def returns_home_on_setpoint_loss(self) -> bool:
        """RTL, by default."""
        return True

    def horizontal_accel_mps2(self, limits: Mapping[str, float] | None = None) -> float:
        """3 m/s² (MPC_ACC_HOR's default, below MPC_ACC_HOR_MAX's 5), whatever was read: no
        parameter bounds the acceleration of offboard velocity setpoints. They reach the
        position controller unshaped (MulticopterPositionControl.cpp), whose velocity loop
        accelerates at MPC_XY_VEL_P_ACC × the error up to the tilt limit MPC_TILTMAX_AIR
        (g·tan 45° ≈ 9.8 m/s² by default): a step is never held to MPC_ACC_HOR. Braking as hard
        as the tilt allows is what the vehicle can do, not what it will do against a
        moderate error, so the shield keeps the conservative figure of PX4's own auto modes."""
        return 3.0

    def velocity_response_s(self) -> float:
        """A first-order lag of about 0.4 s (the multirotor's velocity loop, no dead time)."""
        return 0.4

    def land_request(self) -> CommandRequest:
        """NAV_LAND (21) here (latitude, longitude, altitude NaN); PX4 switches to AUTO.LAND."""
        return CommandRequest(mavlink.MAV_CMD_NAV_LAND, _unset_params())

    def rtl_request(self) -> CommandRequest:
        """NAV_RETURN_TO_LAUNCH (20), its unused parameters NaN as MAVSDK sends them. Raises nothing."""
        return CommandRequest(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, _unset_params())


class ArduPilot(Autopilot):
    """ArduPilot Copter (autopilot 3): custom_mode is the mode number itself."""

    name = "ardupilot"
    PARAM_ENCODING = "c_cast"
    LIMIT_PARAMS = {
        # GUIDED velocity targets (ArduCopter/mode_guided.cpp, pva_control_start) run through
        # AC_PosControl (libraries/AC_AttitudeControl/AC_PosControl.cpp) with AC_WPNav's
        # default speed and acceleration (libraries/AC_WPNav/AC_WPNav.cpp); all in cm, cm/s, cm/s².
        "WPNAV_SPEED": (0.01, "m/s"), "WPNAV_ACCEL": (0.01, "m/s²"), "WPNAV_SPEED_UP": (0.01, "m/s"),
        "WPNAV_SPEED_DN": (0.01, "m/s"), "WPNAV_ACCEL_Z": (0.01, "m/s²"), "RTL_ALT": (0.01, "m"),
    }
    SPEED_LIMIT_PARAM = "WPNAV_SPEED"
    SPEED_LIMIT_FOLLOWERS: tuple[str, ...] = ()
    MODES = {"STABILIZE": 0, "ACRO": 1, "ALT_HOLD": 2, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6,
             "CIRCLE": 7, "LAND": 9, "BRAKE": 17, "SMART_RTL": 21}
    # EKF_STATUS_REPORT flags that must all be set before ArduPilot will arm in GUIDED.
    EKF_REQUIRED = (
        mavlink.EKF_ATTITUDE | mavlink.EKF_VELOCITY_HORIZ | mavlink.EKF_VELOCITY_VERT
        | mavlink.EKF_POS_HORIZ_ABS | mavlink.EKF_POS_VERT_ABS
    )

    def decode_mode(self, base_mode: int, custom_mode: int) -> str:
        """'GUIDED', 'LOITER', …; 'UNKNOWN(n)' for others. Raises nothing."""
        return next((k for k, v in self.MODES.items() if v == custom_mode), f"UNKNOWN({custom_mode})")

    def mode_request(self, mode: str) -> ModeRequest:
        """DO_SET_MODE parameters for 'GUIDED', 'LAND', …; raises UnknownAutopilotError."""
        number = self.MODES.get(mode.upper())
        if number is None:
            raise UnknownAutopilotError(f"ArduPilot Copter has no flight mode {mode!r}")
        return ModeRequest(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number)

    def custom_mode(self, mode: str) -> int:
        """HEARTBEAT.custom_mode for a mode name; raises UnknownAutopilotError."""
        return self.mode_request(mode).custom_mode

    def streams_hz(self) -> dict[int, float]:
        """ArduPilot sends little unasked: request everything, plus its EKF report, but not
        ALTITUDE, which ArduCopter has no stream for (GCS_Common.cpp's ap_message map; SITL
        answers "DENIED (No ap_message for mavlink id (141))")."""
        streams = dict(BASE_STREAMS_HZ)
        streams[mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT] = 2.0
        del streams[mavlink.MAVLINK_MSG_ID_ALTITUDE]
        return streams

    def not_armable_reason(self, t: Telemetry) -> str | None:
        """None when the EKF reports attitude, velocity and absolute position, the GPS has a
        3-D fix and home is set; otherwise the reason, with the last `PreArm:` text if any."""
        suffix = f" ({t.prearm_text})" if t.prearm_text else ""
        if t.ekf_flags is None:
            return "no EKF_STATUS_REPORT yet" + suffix
        if t.ekf_flags & self.EKF_REQUIRED != self.EKF_REQUIRED:
            return f"EKF not ready (flags 0x{t.ekf_flags:x})" + suffix
        if t.gps_fix_type < 3:
            return "no 3-D GPS fix" + suffix
        if not t.has_home:
            return "home position not set" + suffix
        return None

    def mode_before_arming(self) -> str | None:
        """ArduPilot takes off only from GUIDED, so the mode is set before arming."""
        return "GUIDED"

    def hold_before_arming(self, mode: str) -> bool:
        """Never: `mode_before_arming` (GUIDED) is set from any mode."""
        return False

    def takeoff_uses_home(self) -> bool:
        """ArduPilot's param7 is relative to home already."""
        return False

    def takeoff_param7(self, home_amsl_m: float, altitude_above_home_m: float) -> float:
        """ArduPilot's NAV_TAKEOFF param7 is metres above home. Send it promptly after
        arming: ArduPilot disarms after about 10 s on the ground."""
        return altitude_above_home_m

    def offboard_mode(self) -> str:
        """The mode velocity targets fly in: GUIDED. Raises nothing."""
        return "GUIDED"

    def offboard_prestream_s(self) -> float:
        """GUIDED accepts velocity targets at once (and drops them after GUID_TIMEOUT, 3 s)."""
        return 0.0

    def hold_mode(self) -> str:
        """Hold position: LOITER (needs a position estimate, which preflight ensured). Raises nothing."""
        return "LOITER"

    def setpoint_loss_modes(self) -> tuple[str, ...]:
        """GUIDED itself only stops after GUID_TIMEOUT (`mode_guided.cpp`); LOITER and BRAKE are
        where an operator or a companion's failsafe puts a vehicle that lost its targets."""
        return ("LOITER", "BRAKE")

    def setpoint_timeout_s(self) -> float:
        """GUID_TIMEOUT's default."""
        return 3.0

    def returns_home_on_setpoint_loss(self) -> bool:
        """GUIDED stops and holds where it is (the GCS failsafe is off by default)."""
        return False

    def horizontal_accel_mps2(self, limits: Mapping[str, float] | None = None) -> float:
        """WPNAV_ACCEL as read (default 2.5 m/s²), which GUIDED velocity control is limited to
        (`libraries/AC_WPNav/AC_WPNav.cpp`, `ArduCopter/mode_guided.cpp`)."""
        return (limits or {}).get("WPNAV_ACCEL", 2.5)

    def velocity_response_s(self) -> float:
        """0.2 s dead time plus a 0.42 s lag, the `ardupilot` response fitted on SITL logs."""
        return 0.62

    def land_request(self) -> CommandRequest:
        """ArduPilot lands by mode change (LAND) through DO_SET_MODE."""
        return _mode_command(self.mode_request("LAND"))

    def rtl_request(self) -> CommandRequest:
        """ArduPilot returns by mode change (RTL) through DO_SET_MODE. Raises nothing."""
        return _mode_command(self.mode_request("RTL"))


def autopilot_for(heartbeat_autopilot: int, choice: str = "auto") -> Autopilot:
    """The strategy for a vehicle: from HEARTBEAT.autopilot when `choice` is 'auto', else the
    named one ('px4' or 'ardupilot'). Raises UnknownAutopilotError for other autopilots."""
    if choice == "px4":
        return PX4()
    if choice == "ardupilot":
        return ArduPilot()
    if choice != "auto":
        raise UnknownAutopilotError(f"unknown autopilot choice {choice!r} (auto, px4 or ardupilot)")
    if heartbeat_autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return PX4()
    if heartbeat_autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        return ArduPilot()
    raise UnknownAutopilotError(
        f"HEARTBEAT.autopilot = {heartbeat_autopilot}: only PX4 (12) and ArduPilot (3) are supported"
    )
