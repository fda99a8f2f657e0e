"""The safety shield: geofence margin and separation on every setpoint."""

from __future__ import annotations

import numpy as np
import pytest

from fleet.mission.shield import (
    LateLoopEnvelope,
    ShieldConfig,
    braking_speed_mps,
    dot_xy,
    predict_peers,
    shield_setpoint,
    shield_setpoints,
    vehicle_limits,
)

CONFIG = ShieldConfig(field_size_m=200.0, safe_distance_m=5.0, brake_accel_mps2=4.0, geofence_margin_m=2.0,
                      response_time_s=0.0)
LAGGED = ShieldConfig(field_size_m=200.0, safe_distance_m=5.0, brake_accel_mps2=4.0)
NONE = np.zeros((0, 2))


def test_free_flight_passes_unchanged() -> None:
    r = shield_setpoint(np.array([100.0, 100.0]), np.array([10.0, 0.0]), NONE, NONE, False, CONFIG)
    assert r.velocity_xy_mps == (10.0, 0.0)
    assert r.intervention is None and not r.safety_flag


def test_braking_law() -> None:
    # without lag f(d) = √(2 a d): 12.5 m at 4 m/s² allows exactly 10 m/s
    assert braking_speed_mps(12.5, 4.0) == 10.0
    assert braking_speed_mps(-2.0, 4.0) == -4.0
    # with τ = 0.5 s: v τ + v²/2a = d is 8 m/s for d = 4 + 8 = 12 m
    assert braking_speed_mps(12.0, 4.0, 0.5) == pytest.approx(8.0)


def test_geofence_slows_towards_the_edge_and_pushes_back_from_outside() -> None:
    near = shield_setpoint(np.array([195.0, 100.0]), np.array([10.0, 3.0]), NONE, NONE, False, CONFIG)
    # 3 m to the margin at x = 198: at most √(2·4·3) ≈ 4.9 m/s towards it; y untouched
    assert near.velocity_xy_mps[0] == np.sqrt(24.0)
    assert near.velocity_xy_mps[1] == 3.0
    assert near.intervention == "geofence" and near.safety_flag
    outside = shield_setpoint(np.array([199.5, 100.0]), np.array([0.0, 0.0]), NONE, NONE, False, CONFIG)
    assert outside.velocity_xy_mps[0] < 0.0


def test_head_on_pair_stops_closing_before_d_safe() -> None:
    own, peer = np.array([100.0, 100.0]), np.array([[108.0, 100.0]])
    r = shield_setpoint(own, np.array([10.0, 0.0]), peer, np.array([[-10.0, 0.0]]), False, CONFIG)
    # gap to d_safe + margin is 2 m: closing allowed √(2·4·2) = 4 m/s; the peer alone closes at 10
    assert r.velocity_xy_mps[0] < 0.0 and r.intervention == "separation" and r.safety_flag
    # flying away is never limited
    away = shield_setpoint(own, np.array([-10.0, 0.0]), peer, np.zeros((1, 2)), False, CONFIG)
    assert away.velocity_xy_mps == (-10.0, 0.0) and away.intervention is None


def test_inside_d_safe_is_flagged_and_pushed_apart() -> None:
    r = shield_setpoint(np.array([100.0, 100.0]), np.zeros(2), np.array([[103.0, 100.0]]), np.zeros((1, 2)),
                        False, CONFIG)
    assert r.velocity_xy_mps[0] < 0.0 and r.safety_flag


def test_left_field_sets_the_flag_without_intervention() -> None:
    r = shield_setpoint(np.array([100.0, 100.0]), np.zeros(2), NONE, NONE, True, CONFIG)
    assert r.intervention is None and r.safety_flag


def closed_loop(config: ShieldConfig) -> tuple[float, float]:
    """(closest approach of the head-on pair, easternmost x of the third vehicle)."""
    # point masses tracking the setpoint through a first-order lag τ = 0.4 s under a 5 m/s² cap
    # (the mock autopilot's model), commanded at each other and at the east edge
    xy = np.array([[80.0, 100.0], [120.0, 100.0], [150.0, 30.0]])
    v = np.zeros((3, 2))
    desired = np.array([[10.0, 0.0], [-10.0, 0.0], [10.0, 0.0]])
    dt, a, tau = 0.02, 5.0, 0.4
    min_dist, max_x = np.inf, 0.0
    sp = np.zeros((3, 2))
    for i in range(1500):
        if i % 5 == 0:  # 10 Hz setpoints
            sp = np.array([shield_setpoint(xy[k], desired[k], np.delete(xy, k, 0), np.delete(v, k, 0), False,
                                           config).velocity_xy_mps for k in range(3)])
        dv = (sp - v) / tau * dt
        norm = np.linalg.norm(dv, axis=1, keepdims=True)
        v = v + dv * np.minimum(1.0, a * dt / np.maximum(norm, 1e-9))
        xy = xy + v * dt
        min_dist = min(min_dist, float(np.linalg.norm(xy[0] - xy[1])))
        max_x = max(max_x, float(xy[2, 0]))
    return min_dist, max_x


def test_closed_loop_with_autopilot_lag_keeps_d_safe_and_the_margin() -> None:
    min_dist, max_x = closed_loop(LAGGED)
    assert min_dist >= LAGGED.safe_distance_m
    # at most a quarter of the 2 m margin used up; ignoring the lag uses nearly all of it
    assert max_x <= LAGGED.field_size_m - 0.75 * LAGGED.geofence_margin_m
    assert closed_loop(CONFIG)[1] > CONFIG.field_size_m - 0.25 * CONFIG.geofence_margin_m


def test_braking_uses_the_vehicles_limits_link_latency_and_response() -> None:
    """item 9: ArduCopter brakes at WPNAV_ACCEL (2.5 m/s²), not the scenario's 4 m/s², and
    reacts after its own response plus the setpoint period and the link latency."""
    from fleet.mavlink.dialects import PX4, ArduPilot
    from sim.dynamics import IDEAL, preset

    limits = vehicle_limits(IDEAL, 4.0, 0.1, [ArduPilot(), ArduPilot()], link_latency_s=0.2)
    assert limits.brake_accel_mps2 == 2.5
    assert limits.response_time_s == pytest.approx(ArduPilot().velocity_response_s() + 0.1 + 0.2)
    # a fitted [dynamics] slower than the dialect's defaults wins, and the weakest vehicle sets a
    slow = vehicle_limits(preset("ardupilot"), 4.0, 0.1, [PX4(), ArduPilot()], link_latency_s=0.0)
    assert slow.brake_accel_mps2 == min(preset("ardupilot").accel_max_mps2, PX4().horizontal_accel_mps2())
    fitted = preset("ardupilot").dead_time_s + preset("ardupilot").time_constant_s
    assert slow.response_time_s >= max(fitted, ArduPilot().velocity_response_s()) + 0.1


def delayed_closed_loop(config: ShieldConfig, accel: float, dead_s: float, tau: float, latency_s: float,
                        ages_s: float) -> tuple[float, float]:
    """(closest approach, easternmost x) of point masses that get each setpoint `latency_s + dead_s`
    late, follow it through a lag τ under `accel`, and are seen `latency_s + ages_s` late."""
    xy = np.array([[80.0, 100.0], [120.0, 100.0], [150.0, 30.0]])
    v = np.zeros((3, 2))
    desired = np.array([[10.0, 0.0], [-10.0, 0.0], [10.0, 0.0]])
    dt = 0.02
    seen_lag = int(round((latency_s + ages_s) / dt))
    act_lag = int(round((latency_s + dead_s) / dt))
    history = [(xy.copy(), v.copy())] * (seen_lag + 1)
    pending = [np.zeros((3, 2))] * (act_lag + 1)
    min_dist, max_x = np.inf, 0.0
    for i in range(2000):
        if i % 5 == 0:
            seen_xy, seen_v = history[-1 - seen_lag]
            sp = np.array([shield_setpoint(seen_xy[k], desired[k], np.delete(seen_xy, k, 0), np.delete(seen_v, k, 0),
                                           False, config, position_age_s=latency_s + ages_s).velocity_xy_mps
                           for k in range(3)])
        pending.append(sp)
        target = pending[-1 - act_lag]
        dv = (target - v) / tau * dt
        norm = np.linalg.norm(dv, axis=1, keepdims=True)
        v = v + dv * np.minimum(1.0, accel * dt / np.maximum(norm, 1e-9))
        xy = xy + v * dt
        history.append((xy.copy(), v.copy()))
        min_dist = min(min_dist, float(np.linalg.norm(xy[0] - xy[1])))
        max_x = max(max_x, float(xy[2, 0]))
    return min_dist, max_x


def test_closed_loop_on_ardupilot_limits_with_latency_keeps_d_safe_and_the_field() -> None:
    """item 9: 2.5 m/s², 0.2 s dead time, τ 0.42 s, 200 ms each way, positions 50 ms old."""
    from fleet.mavlink.dialects import ArduPilot
    from sim.dynamics import IDEAL

    limits = vehicle_limits(IDEAL, 4.0, 0.1, [ArduPilot()], link_latency_s=0.2)
    config = ShieldConfig(field_size_m=200.0, safe_distance_m=5.0, brake_accel_mps2=limits.brake_accel_mps2,
                          response_time_s=limits.response_time_s)
    min_dist, max_x = delayed_closed_loop(config, 2.5, 0.2, 0.42, 0.2, 0.05)
    assert min_dist >= 5.0 and max_x <= 200.0
    # the scenario's 4 m/s² within 0.5 s, as before, does not hold on these limits
    naive = ShieldConfig(field_size_m=200.0, safe_distance_m=5.0, brake_accel_mps2=4.0)
    naive_dist, naive_x = delayed_closed_loop(naive, 2.5, 0.2, 0.42, 0.2, 0.0)
    assert naive_dist < 5.0 or naive_x > 200.0


def test_an_unheard_peer_is_a_growing_bubble_along_its_way_home() -> None:
    """item 16: a peer not heard for a while is not parked where it was last heard: it flies on
    until its autopilot's setpoint timeout, then (PX4) returns home, inside a growing bubble."""
    fresh = predict_peers(np.array([[100.0, 100.0]]), np.array([[10.0, 0.0]]), np.array([0.1]),
                          np.array([[0.0, 100.0]]), hold_s=1.0, returns_home=True, accel_mps2=2.5)
    assert fresh.xy_m[0] == pytest.approx([101.0, 100.0])
    assert fresh.radius_m[0] < 0.1
    lost = predict_peers(np.array([[100.0, 100.0]]), np.array([[10.0, 0.0]]), np.array([4.0]),
                         np.array([[0.0, 100.0]]), hold_s=1.0, returns_home=True, accel_mps2=2.5)
    # flew on for 1 s (braking at 2.5 m/s² does not end sooner than 10 m further), then anywhere home-wards
    assert lost.xy_m[0][0] > 105.0 and lost.to_xy_m[0] == pytest.approx([0.0, 100.0])
    assert lost.radius_m[0] > fresh.radius_m[0]
    # a vehicle 3 m beside that return path is inside the bubble: pushed away
    r = shield_setpoint(np.array([50.0, 103.0]), np.zeros(2), lost.xy_m, lost.velocity_mps, False, CONFIG,
                        peers_to_xy_m=lost.to_xy_m, peers_radius_m=lost.radius_m)
    assert r.velocity_xy_mps[1] > 0.0 and r.intervention == "separation"


def test_shield_setpoints_of_a_group_are_each_vehicles_own_against_the_others() -> None:
    """One pass over M vehicles (each one's own row left out of the peers) gives, bit for bit,
    what `shield_setpoint` gives each against the others alone: random crowds near the fence
    and in a scrum, with lost peers' bubbles along their way home."""
    rng = np.random.default_rng(7)
    seen: dict[str | None, int] = {}
    for trial in range(300):
        k = int(rng.integers(1, 20))
        spread = (-3.0, 203.0) if trial % 2 else (90.0, 110.0)
        xy = rng.uniform(*spread, (k, 2))
        velocity = rng.normal(0.0, 6.0, (k, 2))
        silent = rng.uniform(size=k) < 0.3
        peers = predict_peers(xy, velocity, np.where(silent, rng.uniform(1.0, 4.0, k), 0.05), rng.uniform(0.0, 200.0, (k, 2)),
                              1.0, rng.uniform(size=k) < 0.5, 3.0)
        desired = rng.normal(0.0, 8.0, (k, 2))
        left = rng.uniform(size=k) < 0.1
        age = rng.uniform(0.0, 0.3, k)
        # Members: a random subset in order, as a phase group is; one without a row of its own.
        members = np.sort(rng.permutation(k)[: rng.integers(1, k + 1)])
        rows = np.where(rng.uniform(size=len(members)) < 0.1, -1, members)
        group = shield_setpoints(xy[members], desired[members], peers, rows, left[members], LAGGED, age[members])
        for i, (m, row) in enumerate(zip(members, rows, strict=True)):
            def others(a: np.ndarray, row: int = int(row)) -> np.ndarray:
                return a if row < 0 else np.delete(a, row, 0)
            one = shield_setpoint(xy[m], desired[m], others(peers.xy_m), others(peers.velocity_mps), bool(left[m]),
                                  LAGGED, float(age[m]), others(peers.to_xy_m), others(peers.radius_m))
            assert one.velocity_xy_mps == tuple(group.velocity_xy_mps[i].tolist())
            assert (one.intervention, one.safety_flag) == (group.intervention[i], bool(group.safety_flag[i]))
            seen[one.intervention] = seen.get(one.intervention, 0) + 1
    assert min(seen.get(reason, 0) for reason in ("separation", "geofence", None)) > 50, seen


def test_late_loop_envelope_is_the_largest_recent_excess() -> None:
    """A setpoint holds until the next tick: the shield counts how much longer than δt the loop
    has lately left one in force, over the last window_s, and forgets it after."""
    envelope = LateLoopEnvelope(window_s=3.0)
    assert envelope.value(0.0) == 0.0
    envelope.observe(1.0, 0.002)
    envelope.observe(1.1, 0.35)   # a slot the loop woke 350 ms late for
    envelope.observe(1.2, -0.01)  # early is not negative lateness
    envelope.observe(2.0, 0.05)
    assert envelope.value(2.0) == 0.35
    assert envelope.value(4.0) == 0.35    # 1.1 is still within 3 s
    assert envelope.value(4.2) == 0.05    # the spike aged out; 2.0's excess is the largest left
    assert envelope.value(5.5) == 0.0


def test_a_late_loop_brakes_earlier_at_the_fence() -> None:
    """The envelope enters τ like a position's age: the same vehicle at the same distance from
    the fence is allowed less speed towards it while the loop runs late."""
    config = ShieldConfig(field_size_m=200.0, safe_distance_m=5.0, brake_accel_mps2=2.5, response_time_s=0.7)
    envelope = LateLoopEnvelope()
    envelope.observe(10.0, 0.4)
    def allowed(age_s: float) -> float:
        return shield_setpoint(np.array([100.0, 185.0]), np.array([0.0, 8.0]), NONE, NONE, False, config, age_s).velocity_xy_mps[1]

    assert allowed(0.2 + envelope.value(10.0)) < allowed(0.2) < 8.0


def test_dot_xy_is_the_sum_over_the_last_axis_to_the_bit() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(2, 100, 10, 2)) * np.array([1e-3, 1e3])
    assert np.array_equal(dot_xy(a, b).view(np.int64), (a * b).sum(-1).view(np.int64))
