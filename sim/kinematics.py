"""Action → speed, heading, position (paper Sec. 3.2.2), and the safety controller (Sec. 3.3a).

Speed     v ← clip(v + a_v · a_max · δt, 0, v_max)
Heading   θ ← wrap(θ + a_θ · Δθ_max), Δθ_max = 1.2 rad by default
Position  p ← p + v (cos θ, sin θ) δt
Safety    C_k = 1 when UAV k's next position leaves [0, D]² (the controller clamps it to
          the field and sets its speed to 0) or when it ends the step closer than d_safe
          to another UAV (flagged and penalised; the policy must steer apart).
"""

from __future__ import annotations

import math
from typing import Any

from sim.arrays import eye_bool, namespace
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
    speed = xp.clip(speed_mps + action[..., 0] * (flight.max_accel_mps2 * step_s), 0.0, flight.max_speed_mps)
    heading = wrap_angle(heading_rad + action[..., 1] * flight.max_turn_rad)
    step = speed * step_s
    x = xy_m[..., 0] + step * xp.cos(heading)
    y = xy_m[..., 1] + step * xp.sin(heading)
    left_field = (x < 0.0) | (x > field_size_m) | (y < 0.0) | (y > field_size_m)
    xy = xp.stack([xp.clip(x, 0.0, field_size_m), xp.clip(y, 0.0, field_size_m)], -1)
    speed = speed * ~left_field
    return xy, speed, heading, left_field


def separation_conflict(xy_m: Any, safe_distance_m: float) -> Any:
    """[..., K] bool: UAV k is closer than d_safe to at least one other UAV."""
    delta = xy_m[..., :, None, :] - xy_m[..., None, :, :]
    dist_sq = (delta * delta).sum(-1)
    others = ~eye_bool(xy_m.shape[-2], xy_m)
    return ((dist_sq < safe_distance_m**2) & others).any(-1)


def safety_flag(left_field: Any, conflict: Any) -> Any:
    """C_k = left the field or too close to another UAV (Sec. 3.3a)."""
    return left_field | conflict
