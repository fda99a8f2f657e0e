"""Action → speed, heading, position (paper Sec. 3.2.2), and the safety controller (Sec. 3.3a).

Speed     v ← clip(v + a_v · a_max · δt, 0, v_max)
Heading   θ ← wrap(θ + a_θ · Δθ_max), Δθ_max = 1.2 rad by default
Position  p ← p + v (cos θ, sin θ) δt
Safety    C_k = 1 when UAV k's next position leaves [0, D]² (the controller clamps it to
          the field and sets its speed to 0) or when it ends the step closer than d_safe
          to another UAV (flagged and penalised; the policy must steer apart).

With a vehicle response model (`sim.dynamics`) other than the ideal one, v and θ are the
commanded speed and heading and the position follows the flown velocity instead
(`advance_responding`).
"""

from __future__ import annotations

import math
from typing import Any

from sim.arrays import eye_bool, namespace
from sim.dynamics import Dynamics, SampledDynamics, VehicleState, respond, stop
from sim.scenario import Flight


def wrap_angle(theta_rad: Any) -> Any:
    """Wrap radians to (-π, π]."""
    xp = namespace(theta_rad)
    return theta_rad - 2.0 * math.pi * xp.ceil((theta_rad - math.pi) / (2.0 * math.pi))


def advance(
    xy_m: Any, speed_mps: Any, heading_rad: Any, action: Any, flight: Flight, step_s: float, field_size_m: float
) -> tuple[Any, Any, Any, Any]:
    """One step of the kinematics plus the boundary part of the safety controller.

    Shapes: xy [..., K, 2], speed and heading [..., K], action [..., K, 2] in [-1, 1].
    Returns (xy, speed, heading, left_field): positions clamped to the field, speed 0 where
    the unclamped next position left it, and that boolean.
    """
    xp = namespace(xy_m)
    speed, heading = command(speed_mps, heading_rad, action, flight, step_s)
    step = speed * step_s
    x = xy_m[..., 0] + step * xp.cos(heading)
    y = xy_m[..., 1] + step * xp.sin(heading)
    xy, left_field = keep_inside(x, y, field_size_m)
    speed = speed * ~left_field
    return xy, speed, heading, left_field


def advance_responding(
    xy_m: Any, speed_mps: Any, heading_rad: Any, vehicle: VehicleState, action: Any, flight: Flight,
    dynamics: Dynamics | SampledDynamics, step_s: float, field_size_m: float,
) -> tuple[Any, Any, Any, VehicleState, Any]:
    """`advance` for a vehicle that flies the commanded velocity through `sim.dynamics`.

    The commanded speed and heading integrate the action exactly as in `advance` (they are
    what the policy observes, as in `fleet.mission.controller`); the position moves with the
    flown velocity w. On a boundary hit the commanded speed and the vehicle stop.
    Returns (xy, commanded speed, heading, vehicle state, left_field).
    """
    xp = namespace(xy_m)
    speed, heading = command(speed_mps, heading_rad, action, flight, step_s)
    vehicle = respond(vehicle, xp.stack([speed * xp.cos(heading), speed * xp.sin(heading)], -1), dynamics, step_s)
    x = xy_m[..., 0] + vehicle.velocity_mps[..., 0] * step_s
    y = xy_m[..., 1] + vehicle.velocity_mps[..., 1] * step_s
    xy, left_field = keep_inside(x, y, field_size_m)
    return xy, speed * ~left_field, heading, stop(vehicle, left_field), left_field


def command(speed_mps: Any, heading_rad: Any, action: Any, flight: Flight, step_s: float) -> tuple[Any, Any]:
    """The commanded speed and heading after action a_k (the integrator of Sec. 3.2.2)."""
    xp = namespace(speed_mps)
    speed = xp.clip(speed_mps + action[..., 0] * (flight.max_accel_mps2 * step_s), 0.0, flight.max_speed_mps)
    return speed, wrap_angle(heading_rad + action[..., 1] * flight.max_turn_rad)


def keep_inside(x: Any, y: Any, field_size_m: float) -> tuple[Any, Any]:
    """Positions clamped to [0, D]² ([..., K, 2]) and whether the unclamped one left it."""
    xp = namespace(x)
    left_field = (x < 0.0) | (x > field_size_m) | (y < 0.0) | (y > field_size_m)
    return xp.stack([xp.clip(x, 0.0, field_size_m), xp.clip(y, 0.0, field_size_m)], -1), left_field


def separation_conflict(xy_m: Any, safe_distance_m: float) -> Any:
    """[..., K] bool: UAV k is closer than d_safe to at least one other UAV."""
    delta = xy_m[..., :, None, :] - xy_m[..., None, :, :]
    dist_sq = (delta * delta).sum(-1)
    others = ~eye_bool(xy_m.shape[-2], xy_m)
    return ((dist_sq < safe_distance_m**2) & others).any(-1)


def safety_flag(left_field: Any, conflict: Any) -> Any:
    """C_k = left the field or too close to another UAV (Sec. 3.3a)."""
    return left_field | conflict
