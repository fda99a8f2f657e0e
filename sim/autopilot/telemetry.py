"""What the vehicle tells a ground station: one builder per streamed message, and their rates.

Each builder turns the vehicle's state at clock time `now` into one MAVLink message
(HEARTBEAT, SYS_STATUS, BATTERY_STATUS, GPS_RAW_INT, ATTITUDE, ..., AUTOPILOT_VERSION).
`Streams` holds which messages stream at what interval: PX4 streams its defaults from boot
(`src/modules/mavlink/mavlink_main.cpp`) and changes one on SET_MESSAGE_INTERVAL
(`src/modules/mavlink/mavlink_receiver.cpp`); ArduPilot sends only HEARTBEAT until a client
asks, by REQUEST_DATA_STREAM or SET_MESSAGE_INTERVAL (`libraries/GCS_MAVLink/GCS_Common.cpp`).
The defaults per autopilot are the personality's. `FOREIGN_BUILDERS` make the payloads of
ids pymavlink's dialect lacks (CURRENT_EVENT_SEQUENCE, CURRENT_MODE), which PX4 streams too.
Altitudes and positions are the estimate's (`MockVehicle.estimated_ned`); the pre-arm bit is
reported where each firmware reports it (`Personality.prearm_bit_present`), and ArduPilot's
EKF_STATUS_REPORT shows the flags of an EKF still on a constant position until it is ready.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim.autopilot.motion import Vec3, pack_voltage_v, tilt_from_accel
from sim.autopilot.personality import Personality

if TYPE_CHECKING:
    from sim.autopilot.vehicle import MockVehicle

_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
)
_EKF_READY_FLAGS = (
    mavlink.EKF_ATTITUDE
    | mavlink.EKF_VELOCITY_HORIZ
    | mavlink.EKF_VELOCITY_VERT
    | mavlink.EKF_POS_HORIZ_REL
    | mavlink.EKF_POS_HORIZ_ABS
    | mavlink.EKF_POS_VERT_ABS
    | mavlink.EKF_PRED_POS_HORIZ_REL
    | mavlink.EKF_PRED_POS_HORIZ_ABS
)
_EKF_STARTING_FLAGS = (
    mavlink.EKF_ATTITUDE
    | mavlink.EKF_VELOCITY_HORIZ
    | mavlink.EKF_VELOCITY_VERT
    | mavlink.EKF_POS_VERT_ABS
    | mavlink.EKF_CONST_POS_MODE
)
"""0xa7: what ArduCopter SITL reports before its EKF uses GPS (issue 10, item 10)."""
CURRENT_EVENT_SEQUENCE_CRC_EXTRA = 106
CURRENT_MODE_CRC_EXTRA = 193


def time_boot_ms(v: MockVehicle, now: float) -> int:
    return int((now - v.boot_s) * 1000.0) & 0xFFFFFFFF


def time_boot_ns(v: MockVehicle, now: float) -> int:
    return int((now - v.boot_s) * 1e9)


def heartbeat(v: MockVehicle, now: float) -> Any:
    if v.armed:
        state = mavlink.MAV_STATE_ACTIVE
    elif now - v.boot_s < v.personality.estimator_ready_s:
        state = mavlink.MAV_STATE_BOOT
    else:
        state = mavlink.MAV_STATE_STANDBY
    return v.encoder.heartbeat_encode(
        mavlink.MAV_TYPE_QUADROTOR,
        v.personality.autopilot_id,
        v.personality.base_mode(v.mode, v.armed),
        v.personality.custom_mode(v.mode),
        state,
    )


def _sensor_bits(v: MockVehicle, now: float) -> tuple[int, int, int]:
    """SYS_STATUS (present, enabled, health). PX4 puts the pre-arm bit in health only, set while
    it may arm; ArduPilot in present, in enabled while disarmed, in health while its checks pass."""
    prearm = mavlink.MAV_SYS_STATUS_PREARM_CHECK
    present = enabled = health = _SENSORS
    if v.personality.prearm_bit_present:
        present |= prearm
        if not v.armed:
            enabled |= prearm
    if not v.armed and v.arming_problem(now) is None:
        health |= prearm
    if not v.gps_ok(now):
        health &= ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
    if v.battery <= v.flight.battery_levels[0].fraction:
        health &= ~mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    return present, enabled, health


def _comm_drops(v: MockVehicle) -> tuple[int, int]:
    dropped = sum(sum(link.reader.drops.values()) for link in v.links)
    total = dropped + v.counters["rx_messages"]
    return (int(10000 * dropped / total) if total else 0), min(dropped, 0xFFFF)


def sys_status(v: MockVehicle, now: float) -> Any:
    fraction = v.battery
    voltage = pack_voltage_v(fraction)
    drop_rate, errors = _comm_drops(v)
    return v.encoder.sys_status_encode(
        *_sensor_bits(v, now), 250, int(voltage * 1000), int(v.power_w / voltage * 100),
        int(round(fraction * 100)), drop_rate, errors, 0, 0, 0, 0,
    )


def battery_status(v: MockVehicle, now: float) -> Any:
    fraction = v.battery
    voltage = pack_voltage_v(fraction)
    levels = v.flight.battery_levels
    if fraction <= levels[-1].fraction:
        charge = mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL
    elif fraction <= levels[0].fraction:
        charge = mavlink.MAV_BATTERY_CHARGE_STATE_LOW
    else:
        charge = mavlink.MAV_BATTERY_CHARGE_STATE_OK
    time_left = int(v.energy_max_j * fraction / v.power_w) if v.power_w > 0 else 0
    return v.encoder.battery_status_encode(
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 0x7FFF,
        [int(voltage * 1000)] + [0xFFFF] * 9, int(v.power_w / voltage * 100),
        int(v.capacity_mah * (1.0 - fraction)), int(v.energy_used_j / 100.0), int(round(fraction * 100)),
        time_left, charge,
    )


def gps_raw_int(v: MockVehicle, now: float) -> Any:
    lat, lon, alt = v.estimated_geodetic(now)
    vn, ve, _ = v.velocity_ground_ned
    speed = math.hypot(vn, ve)
    cog = int(math.degrees(math.atan2(ve, vn)) % 360.0 * 100) if speed > 0.2 else 0xFFFF
    if not v.gps_ok(now):
        return v.encoder.gps_raw_int_encode(time_boot_ns(v, now) // 1000, mavlink.GPS_FIX_TYPE_NO_GPS, 0, 0, 0, 0xFFFF, 0xFFFF, 0, 0xFFFF, 0)
    return v.encoder.gps_raw_int_encode(
        time_boot_ns(v, now) // 1000, mavlink.GPS_FIX_TYPE_3D_FIX, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
        80, 120, int(speed * 100), cog, 12,
    )


def attitude(v: MockVehicle, now: float) -> Any:
    roll, pitch = tilt_from_accel(v.accel_ned, v.yaw_rad)
    return v.encoder.attitude_encode(time_boot_ms(v, now), roll, pitch, v.yaw_rad, 0.0, 0.0, v.yaw_rate_radps)


def _quaternion(v: MockVehicle) -> list[float]:
    roll, pitch = tilt_from_accel(v.accel_ned, v.yaw_rad)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(v.yaw_rad / 2), math.sin(v.yaw_rad / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy]


def attitude_quaternion(v: MockVehicle, now: float) -> Any:
    return v.encoder.attitude_quaternion_encode(time_boot_ms(v, now), *_quaternion(v), 0.0, 0.0, v.yaw_rate_radps)


def local_position_ned(v: MockVehicle, now: float) -> Any:
    return v.encoder.local_position_ned_encode(time_boot_ms(v, now), *v.estimated_ned(now), *v.velocity_ground_ned)


def global_position_int(v: MockVehicle, now: float) -> Any:
    lat, lon, alt = v.estimated_geodetic(now)
    vn, ve, vd = v.velocity_ground_ned
    return v.encoder.global_position_int_encode(
        time_boot_ms(v, now), int(lat * 1e7), int(lon * 1e7), int(alt * 1000), int(v.height_above_home_m(now) * 1000),
        int(vn * 100), int(ve * 100), int(vd * 100), int(math.degrees(v.yaw_rad) % 360.0 * 100) % 36000,
    )


def extended_sys_state(v: MockVehicle, now: float) -> Any:
    return v.encoder.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, v.landed_state())


def home_position(v: MockVehicle, now: float) -> Any:
    return v.encoder.home_position_encode(
        int(v.home_lat_deg * 1e7), int(v.home_lon_deg * 1e7), int(v.home_alt_m * 1000),
        *v.home_ned, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, time_boot_ns(v, now) // 1000,
    )


def altitude(v: MockVehicle, now: float) -> Any:
    height = v.height_above_home_m(now)
    alt = v.home_alt_m + height
    return v.encoder.altitude_encode(time_boot_ns(v, now) // 1000, alt, alt, v.estimated_ned(now)[2], height, height, v.height_m)


def vfr_hud(v: MockVehicle, now: float) -> Any:
    vn, ve, vd = v.velocity_ground_ned
    airspeed = math.hypot(v.velocity_air_ned[0], v.velocity_air_ned[1])
    throttle = 50 if v.armed and not v.on_ground else 0
    return v.encoder.vfr_hud_encode(
        airspeed, math.hypot(vn, ve), int(math.degrees(v.yaw_rad) % 360.0), throttle, v.estimated_geodetic(now)[2], -vd,
    )


def ekf_status_report(v: MockVehicle, now: float) -> Any:
    flags = _EKF_READY_FLAGS if v.estimator_ready(now) else _EKF_STARTING_FLAGS
    variance = 0.1 if v.estimator_ready(now) else 1.0
    return v.encoder.ekf_status_report_encode(flags, variance, variance, variance, 0.05, 0.0)


def autopilot_version(v: MockVehicle, now: float) -> Any:
    return v.encoder.autopilot_version_encode(
        v.personality.capabilities, v.personality.flight_sw_version, 0, 0, 0,
        [0] * 8, [0] * 8, [0] * 8, 0, 0, 0xA9F1_0000 + v.system_id,
    )


# --- the rest of PX4 SITL's API-port stream set (`personality.SITL_API_PORT_RATES_HZ`): what a client
# on 14540 receives and, unless it stops them, must parse or skip. Plausible values from the
# same state, no sensor noise.

def _static_pressure_hpa(altitude_m: float) -> float:
    """Isothermal barometric formula, 8434.5 m scale height: what a barometer at that AMSL altitude reads."""
    return 1013.25 * math.exp(-altitude_m / 8434.5)


def highres_imu(v: MockVehicle, now: float) -> Any:
    an, ae, ad = v.accel_ned
    alt = v.estimated_geodetic(now)[2]
    return v.encoder.highres_imu_encode(
        time_boot_ns(v, now) // 1000, an, ae, ad - 9.80665, 0.0, 0.0, v.yaw_rate_radps, 0.21, 0.0, 0.42,
        _static_pressure_hpa(alt), 0.0, alt, 25.0, 0x1FFF,
    )


def odometry(v: MockVehicle, now: float) -> Any:
    vn, ve, vd = v.velocity_ground_ned
    unknown_covariance = [math.nan] * 21  # the message's "unknown" (its first element NaN)
    return v.encoder.odometry_encode(
        time_boot_ns(v, now) // 1000, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_FRD,
        *v.estimated_ned(now), _quaternion(v), vn, ve, vd, 0.0, 0.0, v.yaw_rate_radps,
        unknown_covariance, unknown_covariance, 0,
        mavlink.MAV_ESTIMATOR_TYPE_VIO, 100,
    )


def timesync(v: MockVehicle, now: float) -> Any:
    """A TIMESYNC request (tc1 = 0), as PX4 sends one every 100 ms; `commands.on_timesync` answers the client's."""
    return v.encoder.timesync_encode(0, time_boot_ns(v, now))


def distance_sensor(v: MockVehicle, now: float) -> Any:
    return v.encoder.distance_sensor_encode(
        time_boot_ms(v, now), 10, 5000, int(min(max(v.height_m, 0.1), 50.0) * 100),
        mavlink.MAV_DISTANCE_SENSOR_LASER, 0, mavlink.MAV_SENSOR_ROTATION_PITCH_270, 0,
    )


def attitude_target(v: MockVehicle, now: float) -> Any:
    return v.encoder.attitude_target_encode(time_boot_ms(v, now), 0, _quaternion(v), 0.0, 0.0, 0.0,
                                            0.5 if v.armed and not v.on_ground else 0.0)


def _target_velocity(v: MockVehicle) -> Vec3:
    sp = v.setpoint
    return sp.velocity_ned if sp is not None and sp.velocity_ned is not None else v.velocity_ground_ned


def position_target_local_ned(v: MockVehicle, now: float) -> Any:
    return v.encoder.position_target_local_ned_encode(
        time_boot_ms(v, now), mavlink.MAV_FRAME_LOCAL_NED, 0, *v.estimated_ned(now), *_target_velocity(v),
        0.0, 0.0, 0.0, v.yaw_rad, 0.0,
    )


def position_target_global_int(v: MockVehicle, now: float) -> Any:
    lat, lon, alt = v.estimated_geodetic(now)
    return v.encoder.position_target_global_int_encode(
        time_boot_ms(v, now), mavlink.MAV_FRAME_GLOBAL_INT, 0, int(lat * 1e7), int(lon * 1e7), alt,
        *_target_velocity(v), 0.0, 0.0, 0.0, v.yaw_rad, 0.0,
    )


def servo_output_raw(v: MockVehicle, now: float) -> Any:
    pwm = 1500 if v.armed and not v.on_ground else (1100 if v.armed else 900)
    return v.encoder.servo_output_raw_encode(time_boot_ns(v, now) // 1000 & 0xFFFFFFFF, 0,
                                             pwm, pwm, pwm, pwm, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)


def estimator_status(v: MockVehicle, now: float) -> Any:
    return v.encoder.estimator_status_encode(
        time_boot_ns(v, now) // 1000, 0x3FF if v.estimator_ready(now) else 0x07, 0.1, 0.1, 0.1, 0.1, 0.0, 0.0, 0.5, 0.8,
    )


def vibration(v: MockVehicle, now: float) -> Any:
    return v.encoder.vibration_encode(time_boot_ns(v, now) // 1000, 0.01, 0.01, 0.01, 0, 0, 0)


def scaled_pressure(v: MockVehicle, now: float) -> Any:
    alt = v.estimated_geodetic(now)[2]
    return v.encoder.scaled_pressure_encode(time_boot_ms(v, now), _static_pressure_hpa(alt), 0.0, 2500, 0)


def system_time(v: MockVehicle, now: float) -> Any:
    return v.encoder.system_time_encode(0, time_boot_ms(v, now))


def mission_current(v: MockVehicle, now: float) -> Any:
    return v.encoder.mission_current_encode(0, 0, mavlink.MISSION_STATE_NO_MISSION, 0)


BUILDERS: dict[int, Callable[[MockVehicle, float], Any]] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: heartbeat,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: sys_status,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: battery_status,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: gps_raw_int,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: attitude,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: attitude_quaternion,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position_ned,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position_int,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: home_position,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: altitude,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: vfr_hud,
    mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT: ekf_status_report,
    mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version,
    mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: highres_imu,
    mavlink.MAVLINK_MSG_ID_ODOMETRY: odometry,
    mavlink.MAVLINK_MSG_ID_TIMESYNC: timesync,
    mavlink.MAVLINK_MSG_ID_DISTANCE_SENSOR: distance_sensor,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: attitude_target,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: position_target_local_ned,
    mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT: position_target_global_int,
    mavlink.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: servo_output_raw,
    mavlink.MAVLINK_MSG_ID_ESTIMATOR_STATUS: estimator_status,
    mavlink.MAVLINK_MSG_ID_VIBRATION: vibration,
    mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE: scaled_pressure,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: system_time,
    mavlink.MAVLINK_MSG_ID_MISSION_CURRENT: mission_current,
}
"""Message id → builder: what the vehicle can stream or send when asked (REQUEST_MESSAGE)."""


def current_event_sequence(v: MockVehicle, now: float) -> tuple[int, bytes]:
    """CURRENT_EVENT_SEQUENCE (411): the sequence of the newest EVENT, no flags."""
    return CURRENT_EVENT_SEQUENCE_CRC_EXTRA, struct.pack("<HB", (v.event_sequence - 1) % 65536, 0)


def current_mode(v: MockVehicle, now: float) -> tuple[int, bytes]:
    """CURRENT_MODE (436): the custom mode and the one the user intends, no standard mode."""
    mode = v.personality.custom_mode(v.mode)
    return CURRENT_MODE_CRC_EXTRA, struct.pack("<IIB", mode, mode, 0)


FOREIGN_BUILDERS: dict[int, Callable[[MockVehicle, float], tuple[int, bytes]]] = {
    411: current_event_sequence,
    436: current_mode,
}
"""Message id → (CRC extra, payload) for the streamed ids the dialect lacks (`Personality.foreign_rates_hz`)."""

_FIXED_RATE = (mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
"""HEARTBEAT is always 1 Hz; AUTOPILOT_VERSION is only sent when asked."""


class Streams:
    """Which messages stream at what interval (clock seconds) and when each is next due."""

    def __init__(self, personality: Personality, now: float) -> None:
        # The foreign ids are streams too: interval 0 restores their rate like any other's.
        self._default_rates_hz = {**personality.default_rates_hz(), **personality.foreign_rates_hz}
        self._intervals_s: dict[int, float] = {mid: 1.0 / hz for mid, hz in self._default_rates_hz.items()}
        self._intervals_s[mavlink.MAVLINK_MSG_ID_HEARTBEAT] = 1.0
        self._due_s: dict[int, float] = {mid: now for mid in self._intervals_s}

    def due(self, now: float) -> list[int]:
        """The messages to send now, each scheduled on to its next time."""
        due_now = []
        for mid, interval in self._intervals_s.items():
            due = self._due_s.get(mid, now)
            if now >= due:
                # One message per tick at most: a tick's jitter is caught up on the next ticks,
                # but a stream more than an interval behind restarts rather than bursts.
                self._due_s[mid] = due + interval if due + interval > now - interval else now + interval
                due_now.append(mid)
        return due_now

    def start(self, mid: int, interval_s: float, now: float) -> None:
        """Stream `mid` every `interval_s`, the first one now."""
        self._intervals_s[mid] = interval_s
        self._due_s[mid] = now

    def stop(self, mid: int) -> None:
        self._intervals_s.pop(mid, None)

    def set_message_interval(self, mid: int, interval_us: float, now: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL: < 0 stops, 0 restores the default, > 0 sets the
        interval in µs; False when `mid` is not a message whose rate a client may choose."""
        if mid not in BUILDERS and mid not in FOREIGN_BUILDERS or mid in _FIXED_RATE:
            return False
        if interval_us < 0:
            self.stop(mid)
        elif interval_us == 0:
            default_hz = self._default_rates_hz.get(mid)
            if default_hz is None:
                self.stop(mid)
            else:
                self._intervals_s[mid] = 1.0 / default_hz
        else:
            self.start(mid, interval_us * 1e-6, now)
        return True
