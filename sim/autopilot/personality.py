"""PX4 and ArduPilot Copter as the mock presents them: ids, mode numbers, parameters, rates.

Everything that differs between the two autopilots lives here, as data and small methods;
the vehicle's parts (`vehicle`, `commands`, `physics`, `telemetry`) ask their personality,
and test its `name` only where a firmware's answer differs in wording or condition (arming
and takeoff refusals in `commands`, ArduPilot's GUIDED entry in `vehicle`).

The horizontal acceleration limit each firmware applies to offboard/guided velocity targets,
exposed as the parameter it really reads:
- PX4: a SET_POSITION_TARGET_LOCAL_NED becomes a trajectory_setpoint that
  `src/modules/mc_pos_control/MulticopterPositionControl.cpp` feeds straight into its
  position/velocity controller: speed capped by MPC_XY_VEL_MAX, thrust tilt by
  MPC_TILTMAX_AIR (default 45°, so |a_xy| <= g·tan 45°). The MPC_ACC_HOR family (MPC_ACC_HOR
  3 m/s², MPC_ACC_HOR_MAX 5 m/s², MPC_JERK_MAX) shapes PX4's own flight tasks
  (`src/modules/flight_mode_manager/tasks/`), not offboard setpoints; the mock exposes them
  with their defaults and applies them to nothing it flies offboard.
- ArduPilot: GUIDED velocity control runs the position controller with WPNAV_ACCEL
  (default 250 cm/s², `libraries/AC_WPNav/AC_WPNav.cpp`) as its acceleration limit
  (`ArduCopter/mode_guided.cpp`, velocity_control_start).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.autopilot.params import INT8, INT16, INT32, REAL32, ParamEncoding, ParamSpec, ParamStore
from sim.scenario import Scenario

Behaviour = Literal["idle", "hold", "velocity", "takeoff", "land", "rtl"]
"""What the vehicle does in a mode; each personality maps its mode names onto these."""

FailsafeAction = Literal["warn", "hold", "rtl", "land"]

GRAVITY_MPS2 = 9.80665

AutopilotName = Literal["px4", "ardupilot"]

NOMINAL_CELL_COUNT = 4
"""A 4S LiPo: 4.2 V a cell full, 3.5 V empty, linear in the charge left (a mock's battery)."""
CELL_FULL_V = 4.2
CELL_EMPTY_V = 3.5

POLICY_SPEED_MARGIN = 1.2
"""The autopilot's own horizontal speed limit is this much above the policy's v_max, so the
autopilot never clips a setpoint the policy may legally ask for."""


def battery_capacity_mah(energy_max_j: float) -> float:
    """Charge that holds E_max at the nominal pack voltage (mid-charge), in mAh."""
    nominal_v = NOMINAL_CELL_COUNT * 0.5 * (CELL_FULL_V + CELL_EMPTY_V)
    return energy_max_j / nominal_v / 3.6


@dataclass(frozen=True)
class BatteryLevel:
    """Below `fraction` of E_max left, do `action` and say `label`."""

    fraction: float
    action: FailsafeAction
    label: str


@dataclass(frozen=True)
class FlightParams:
    """The parameters the vehicle model reads, in SI units, as they stand right now."""

    horizontal_speed_mps: float
    horizontal_accel_mps2: float
    """The firmware's limit on offboard/guided velocity control (see the module docstring)."""
    takeoff_speed_mps: float
    up_speed_mps: float
    down_speed_mps: float
    land_speed_mps: float
    cruise_speed_mps: float
    rtl_height_m: float
    takeoff_default_m: float
    setpoint_timeout_s: float
    """PX4: COM_OF_LOSS_T (then leave offboard); ArduPilot: GUID_TIMEOUT (then stop)."""
    setpoint_loss_action: FailsafeAction | None
    """What PX4 does after COM_OF_LOSS_T; None: ArduPilot only stops, staying in GUIDED.
    COM_OBL_RC_ACT 0-2 (Position, Altitude, Manual) need RC, which a mock never has, so PX4's
    failsafe falls through to the RC-loss action NAV_RCL_ACT (default 2, Return)
    (`src/modules/commander/failsafe/failsafe.cpp`, fromOffboardLossActParam)."""
    land_disarm_s: float
    preflight_disarm_s: float
    battery_levels: tuple[BatteryLevel, ...]


StreamProfile = Literal["default", "sitl"]
"""Which streams a mock PX4 sends from boot: its own modest set, or PX4 SITL's full one."""

SITL_API_PORT_RATES_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: 50.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink.MAVLINK_MSG_ID_ODOMETRY: 30.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 50.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 100.0,
    mavlink.MAVLINK_MSG_ID_TIMESYNC: 10.0,
    mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR: 10.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: 10.0,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: 10.0,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: 10.0,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: 10.0,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: 10.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 10.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE: 1.0,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: 1.0,
    mavlink.MAVLINK_MSG_ID_VIBRATION: 0.5,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
}
"""What PX4 SITL streams to a client on its API port (14540 + i, a `mavlink start -m onboard`
link: `src/modules/mavlink/mavlink_main.cpp`, configure_streams_to_default, MAVLINK_MODE_ONBOARD),
message id → Hz. The rates the fleet does not set are the ones counted on the wire in
`../shared/data/sitl/px4-sih-matrs-3uav.mcap` (uav0's raw frames: ~220 per second, 5× the
mock's default set); the ones it sets (GLOBAL_POSITION_INT, ATTITUDE, ...) are the onboard
defaults it then lowers."""


@dataclass(frozen=True)
class Personality:
    name: AutopilotName
    autopilot_id: int
    modes: dict[str, tuple[int, Behaviour]]
    """Mode name → (HEARTBEAT custom_mode, behaviour)."""
    boot_mode: str
    hold_mode: str
    velocity_mode: str
    takeoff_mode: str
    """The mode a NAV_TAKEOFF switches to (ArduPilot climbs inside GUIDED)."""
    land_mode: str
    rtl_mode: str
    armable_modes: frozenset[str]
    param_encoding: ParamEncoding
    capabilities: int
    estimator_ready_s: float
    """Seconds after boot before the estimator has a position (arming refused, EKF flags not
    ready until then). ArduCopter SITL's EKF3 needs ~42 s (`libraries/AP_NavEKF3`: GPS checks,
    then the switch to GPS aiding); the default here is modest for tests, and
    `MockFleet(ekf_startup_s=...)` / `agrifleet mock --ekf-startup-s` set it."""
    streams_on_request: bool
    """ArduPilot sends nothing but HEARTBEAT until a client asks for message rates."""
    flight_sw_version: int
    accel_param: str
    """The parameter that sets `FlightParams.horizontal_accel_mps2` (module docstring)."""
    disarm_returns_to_intended_mode: bool
    """PX4: a disarm switches to the last mode the user chose that does not prevent arming
    and is not a takeoff (`src/modules/commander/UserModeIntention.cpp`, onDisarm); ArduPilot
    stays in the mode it landed in (RTL, LAND, BRAKE: `ArduCopter/motors.cpp` changes no mode)."""
    arming_prevented_modes: frozenset[str]
    """Modes the user may choose that do not become the mode after disarm (PX4's
    modePreventsArming: RTL and LAND)."""
    prearm_bit_present: bool
    """ArduPilot sets MAV_SYS_STATUS_PREARM_CHECK in present, enabled (disarmed) and health
    (`libraries/GCS_MAVLink/GCS_Common.cpp`); PX4 in health only (`src/modules/commander/
    HealthAndArmingChecks/HealthAndArmingChecks.cpp`)."""
    chunks_statustext: bool
    """PX4 splits a text longer than 50 characters into STATUSTEXTs of one `id` numbered by
    `chunk_seq` (`src/modules/mavlink/streams/STATUSTEXT.hpp`); this mock's ArduPilot cuts it."""
    foreign_rates_hz: dict[int, float]
    """Frames of ids pymavlink's ardupilotmega dialect does not know, message id → rate."""
    stream_profile: StreamProfile = "default"
    """What a PX4 streams from boot (`default_rates_hz`); ArduPilot streams only on request."""

    def custom_mode(self, mode: str) -> int:
        return self.modes[mode][0]

    def behaviour(self, mode: str) -> Behaviour:
        return self.modes[mode][1]

    def mode_from_custom(self, custom_mode: int) -> str | None:
        for name, (number, _) in self.modes.items():
            if number == custom_mode:
                return name
        return None

    def mode_from_do_set_mode(self, param2: float, param3: float) -> str | None:
        """DO_SET_MODE: PX4 sends (main, sub) in param2/param3, ArduPilot the mode number in param2."""
        if not (math.isfinite(param2) and math.isfinite(param3)):
            return None
        if self.name == "px4":
            return self.mode_from_custom(px4_custom_mode(int(param2), int(param3)))
        return self.mode_from_custom(int(param2))

    def takeoff_height_m(self, param7: float, home_alt_amsl_m: float, default_height_m: float) -> float:
        """NAV_TAKEOFF target height above home. PX4: param7 is AMSL, NaN means the
        MIS_TAKEOFF_ALT parameter; ArduPilot: param7 is already above home."""
        if self.name == "px4":
            return default_height_m if math.isnan(param7) else param7 - home_alt_amsl_m
        return param7

    def base_mode(self, mode: str, armed: bool) -> int:
        flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self.behaviour(mode) != "idle":
            flags |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.name == "px4" and mode.startswith("AUTO"):
            flags |= mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        if armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def param_specs(self, scenario: Scenario) -> list[ParamSpec]:
        v_max = scenario.flight.max_speed_mps * POLICY_SPEED_MARGIN
        capacity = battery_capacity_mah(scenario.flight.energy_max_j)
        if self.name == "px4":
            return [
                ParamSpec("MIS_TAKEOFF_ALT", REAL32, 2.5),
                ParamSpec("COM_OF_LOSS_T", REAL32, 1.0),
                ParamSpec("COM_OBL_RC_ACT", INT32, 0),
                ParamSpec("NAV_RCL_ACT", INT32, 2),
                ParamSpec("COM_DISARM_LAND", REAL32, 2.0),
                ParamSpec("COM_DISARM_PRFLT", REAL32, 10.0),
                ParamSpec("COM_LOW_BAT_ACT", INT32, 3),
                ParamSpec("BAT_LOW_THR", REAL32, 0.15),
                ParamSpec("BAT_CRIT_THR", REAL32, 0.07),
                ParamSpec("MPC_XY_VEL_MAX", REAL32, v_max),
                ParamSpec("MPC_TILTMAX_AIR", REAL32, 45.0),
                ParamSpec("MPC_ACC_HOR", REAL32, 3.0),
                ParamSpec("MPC_ACC_HOR_MAX", REAL32, 5.0),
                ParamSpec("MPC_XY_VEL_P_ACC", REAL32, 1.8),
                ParamSpec("MPC_JERK_AUTO", REAL32, 4.0),
                ParamSpec("MPC_JERK_MAX", REAL32, 8.0),
                ParamSpec("MPC_XY_CRUISE", REAL32, min(5.0, v_max)),
                ParamSpec("MPC_VEL_MANUAL", REAL32, min(10.0, v_max)),
                ParamSpec("MPC_TKO_SPEED", REAL32, 1.5),
                ParamSpec("MPC_Z_VEL_MAX_UP", REAL32, 3.0),
                ParamSpec("MPC_Z_VEL_MAX_DN", REAL32, 1.5),
                ParamSpec("MPC_LAND_SPEED", REAL32, 0.7),
                ParamSpec("RTL_RETURN_ALT", REAL32, 30.0),
                ParamSpec("MAV_SYS_ID", INT32, 1),
            ]
        return [
            ParamSpec("SYSID_THISMAV", INT16, 1),
            ParamSpec("GUID_TIMEOUT", REAL32, 3.0),
            ParamSpec("WPNAV_SPEED", REAL32, v_max * 100.0),
            ParamSpec("WPNAV_SPEED_UP", REAL32, 250.0),
            ParamSpec("WPNAV_SPEED_DN", REAL32, 150.0),
            ParamSpec("WPNAV_ACCEL", REAL32, 250.0),
            ParamSpec("WPNAV_ACCEL_Z", REAL32, 100.0),
            ParamSpec("RTL_SPEED", REAL32, 500.0),
            ParamSpec("LAND_SPEED", INT16, 50),
            ParamSpec("RTL_ALT", INT32, 1500),
            ParamSpec("DISARM_DELAY", INT8, 10),
            ParamSpec("BATT_CAPACITY", INT32, round(capacity)),
            ParamSpec("BATT_LOW_MAH", REAL32, round(0.15 * capacity)),
            ParamSpec("BATT_CRT_MAH", REAL32, round(0.07 * capacity)),
            ParamSpec("BATT_FS_LOW_ACT", INT8, 2),
            ParamSpec("BATT_FS_CRT_ACT", INT8, 1),
        ]

    def flight_params(self, params: ParamStore) -> FlightParams:
        if self.name == "px4":
            rc_loss_actions: dict[int, FailsafeAction] = {1: "hold", 2: "rtl", 3: "land"}
            offboard_loss_actions: dict[int, FailsafeAction] = {3: "rtl", 4: "land", 5: "hold"}
            rc_loss = rc_loss_actions.get(int(params["NAV_RCL_ACT"]), "warn")
            loss_action = offboard_loss_actions.get(int(params["COM_OBL_RC_ACT"]), rc_loss)
            battery_actions: dict[int, FailsafeAction] = {2: "land", 3: "rtl"}
            critical = battery_actions.get(int(params["COM_LOW_BAT_ACT"]), "warn")
            return FlightParams(
                horizontal_speed_mps=params["MPC_XY_VEL_MAX"],
                horizontal_accel_mps2=GRAVITY_MPS2 * math.tan(math.radians(min(params["MPC_TILTMAX_AIR"], 89.0))),
                takeoff_speed_mps=params["MPC_TKO_SPEED"],
                up_speed_mps=params["MPC_Z_VEL_MAX_UP"],
                down_speed_mps=params["MPC_Z_VEL_MAX_DN"],
                land_speed_mps=params["MPC_LAND_SPEED"],
                cruise_speed_mps=params["MPC_XY_CRUISE"],
                rtl_height_m=params["RTL_RETURN_ALT"],
                takeoff_default_m=params["MIS_TAKEOFF_ALT"],
                setpoint_timeout_s=params["COM_OF_LOSS_T"],
                setpoint_loss_action=loss_action,
                land_disarm_s=params["COM_DISARM_LAND"],
                preflight_disarm_s=params["COM_DISARM_PRFLT"],
                battery_levels=(
                    BatteryLevel(params["BAT_LOW_THR"], "warn", "Low battery level! Return advised"),
                    BatteryLevel(params["BAT_CRIT_THR"], critical, "Critical battery level!"),
                ),
            )
        capacity = params["BATT_CAPACITY"]
        actions: dict[int, FailsafeAction] = {1: "land", 2: "rtl"}
        return FlightParams(
            horizontal_speed_mps=params["WPNAV_SPEED"] / 100.0,
            horizontal_accel_mps2=params["WPNAV_ACCEL"] / 100.0,
            takeoff_speed_mps=params["WPNAV_SPEED_UP"] / 100.0,
            up_speed_mps=params["WPNAV_SPEED_UP"] / 100.0,
            down_speed_mps=params["WPNAV_SPEED_DN"] / 100.0,
            land_speed_mps=params["LAND_SPEED"] / 100.0,
            cruise_speed_mps=params["RTL_SPEED"] / 100.0,
            rtl_height_m=params["RTL_ALT"] / 100.0,
            takeoff_default_m=2.5,
            setpoint_timeout_s=params["GUID_TIMEOUT"],
            setpoint_loss_action=None,
            land_disarm_s=1.0,
            preflight_disarm_s=params["DISARM_DELAY"],
            battery_levels=(
                BatteryLevel(params["BATT_LOW_MAH"] / capacity, actions.get(int(params["BATT_FS_LOW_ACT"]), "warn"), "Battery 1 is low"),
                BatteryLevel(params["BATT_CRT_MAH"] / capacity, actions.get(int(params["BATT_FS_CRT_ACT"]), "warn"), "Battery 1 is critical"),
            ),
        )

    def default_rates_hz(self) -> dict[int, float]:
        """Message id → rate a vehicle streams from boot (HEARTBEAT is always 1 Hz): the
        mock's modest set, or with `stream_profile` 'sitl' everything PX4 SITL streams on its
        API port (`SITL_API_PORT_RATES_HZ`; the mock sends a stream at most once per 20 ms tick)."""
        if self.streams_on_request:
            return {}
        if self.stream_profile == "sitl":
            return dict(SITL_API_PORT_RATES_HZ)
        return {
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: 2.0,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: 20.0,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 30.0,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
            mavlink.MAVLINK_MSG_ID_ALTITUDE: 10.0,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: 4.0,
        }

    def stream_messages(self, stream_id: int) -> list[int]:
        """REQUEST_DATA_STREAM groups (ArduPilot's), as message ids."""
        groups = {
            mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: [
                mavlink.MAVLINK_MSG_ID_SYS_STATUS,
                mavlink.MAVLINK_MSG_ID_GPS_RAW_INT,
                mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
            ],
            mavlink.MAV_DATA_STREAM_POSITION: [
                mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            ],
            mavlink.MAV_DATA_STREAM_EXTRA1: [mavlink.MAVLINK_MSG_ID_ATTITUDE],
            mavlink.MAV_DATA_STREAM_EXTRA2: [mavlink.MAVLINK_MSG_ID_VFR_HUD],
            mavlink.MAV_DATA_STREAM_EXTRA3: [
                mavlink.MAVLINK_MSG_ID_BATTERY_STATUS,
                mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
            ],
        }
        if stream_id == mavlink.MAV_DATA_STREAM_ALL:
            return [m for ids in groups.values() for m in ids]
        return groups.get(stream_id, [])


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4's HEARTBEAT custom_mode: main mode in bits 16–23, sub mode in bits 24–31."""
    return (main & 0xFF) << 16 | (sub & 0xFF) << 24


_COMMON_CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
)

PX4 = Personality(
    name="px4",
    autopilot_id=mavlink.MAV_AUTOPILOT_PX4,
    modes={
        "MANUAL": (px4_custom_mode(1), "idle"),
        "ALTCTL": (px4_custom_mode(2), "idle"),
        "POSCTL": (px4_custom_mode(3), "idle"),
        "AUTO.TAKEOFF": (px4_custom_mode(4, 2), "takeoff"),
        "AUTO.LOITER": (px4_custom_mode(4, 3), "hold"),
        "AUTO.MISSION": (px4_custom_mode(4, 4), "idle"),
        "AUTO.RTL": (px4_custom_mode(4, 5), "rtl"),
        "AUTO.LAND": (px4_custom_mode(4, 6), "land"),
        "OFFBOARD": (px4_custom_mode(6), "velocity"),
        "STABILIZED": (px4_custom_mode(7), "idle"),
    },
    boot_mode="AUTO.LOITER",
    hold_mode="AUTO.LOITER",
    velocity_mode="OFFBOARD",
    takeoff_mode="AUTO.TAKEOFF",
    land_mode="AUTO.LAND",
    rtl_mode="AUTO.RTL",
    armable_modes=frozenset({"AUTO.LOITER", "AUTO.TAKEOFF", "OFFBOARD"}),
    param_encoding="bytewise",
    capabilities=_COMMON_CAPABILITIES | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE,
    estimator_ready_s=0.0,
    streams_on_request=False,
    flight_sw_version=(1 << 24) | (15 << 16) | (0 << 8) | 0xFF,
    accel_param="MPC_TILTMAX_AIR",
    disarm_returns_to_intended_mode=True,
    arming_prevented_modes=frozenset({"AUTO.RTL", "AUTO.LAND"}),
    prearm_bit_present=False,
    chunks_statustext=True,
    # PX4 SITL's API link carries EVENT (410), CURRENT_EVENT_SEQUENCE (411), CURRENT_MODE (436)
    # and more that pymavlink 2.4's dialects lack: ~10 % of its frames (issue 10, item 7).
    # These rates give the mock's default streams the same share; EVENTs also follow texts.
    foreign_rates_hz={411: 6.0, 436: 6.0},
)

ARDUPILOT = Personality(
    name="ardupilot",
    autopilot_id=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes={
        "STABILIZE": (0, "idle"),
        "GUIDED": (4, "velocity"),
        "LOITER": (5, "hold"),
        "RTL": (6, "rtl"),
        "LAND": (9, "land"),
        "BRAKE": (17, "hold"),
    },
    boot_mode="STABILIZE",
    hold_mode="LOITER",
    velocity_mode="GUIDED",
    takeoff_mode="GUIDED",
    land_mode="LAND",
    rtl_mode="RTL",
    armable_modes=frozenset({"STABILIZE", "GUIDED", "LOITER"}),
    param_encoding="c_cast",
    capabilities=_COMMON_CAPABILITIES
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST,
    estimator_ready_s=5.0,
    streams_on_request=True,
    flight_sw_version=(4 << 24) | (5 << 16) | (7 << 8) | 0xFF,
    accel_param="WPNAV_ACCEL",
    disarm_returns_to_intended_mode=False,
    arming_prevented_modes=frozenset(),
    prearm_bit_present=True,
    chunks_statustext=False,
    foreign_rates_hz={},
)


def personality(name: str) -> Personality:
    try:
        return {"px4": PX4, "ardupilot": ARDUPILOT}[name]
    except KeyError:
        raise ValueError(f"autopilot must be 'px4' or 'ardupilot', got {name!r}") from None
