"""Go-to-point steering: a target point → an action a = (a_v, a_θ) ∈ [-1, 1]².

The inverse of `sim.kinematics.advance`, which turns first (θ ← θ + a_θ Δθ_max), then sets
v ← clip(v + a_v a_max δt, 0, v_max), then moves v δt along θ:

- a_θ = g wrap(bearing − θ) / Δθ_max, clipped: turn a fraction g of the heading error;
- the wanted speed is the largest that can still stop at the target braking at
  `BRAKE_FRACTION` · a_max (v = √(2 a d)), at most v_max and at most d/δt (never overshoot
  in one step), and scaled by cos of the heading error left after this step's turn, so a
  UAV facing away turns before it accelerates;
- a_v = g (v_wanted − v) / (a_max δt), clipped.

Why g = 0.28 and not the dead-beat g = 1: a real vehicle applies a command late. Each loop
is an integrator, x ← x − g x(t − d) for a delay of d steps, which is stable only for
g < 2 sin(π / (2(2d + 1))): 2 with no delay, 1 for one step, 0.62 for two, 0.45 for
three, 0.35 for four, 0.29 for five. At g = 0.28 the policy completed benchmark-10mb,
-50mb and medium with actions applied up to 0.4 s late (at 0.35 it circled its hold points
at 0.4 s), and loses a step or two to the dead-beat law when nothing is late.

Braking below a_max leaves margin for a real vehicle whose measured state lags the
commands; inside `HOLD_RADIUS_M` the UAV simply brakes to a hover, so a few metres of
position noise do not make it chase its own measurement error at speed.
"""

from __future__ import annotations

import math

from sim.kinematics import wrap_angle
from sim.scenario import Flight

BRAKE_FRACTION = 0.7
HOLD_RADIUS_M = 1.0
HEADING_GAIN = 0.28
SPEED_GAIN = 0.28


def steer(x_m: float, y_m: float, speed_mps: float, heading_rad: float, target_x_m: float, target_y_m: float,
          flight: Flight, step_s: float) -> tuple[float, float]:
    """Action (a_v, a_θ) that flies one UAV at (x, y) towards the target and stops over it.

    Plain floats and `math`: a batched caller runs it per UAV, where numpy's per-call cost
    would be most of the work (and its atan2 and hypot differ from `math`'s in the last bit)."""
    dx = target_x_m - x_m
    dy = target_y_m - y_m
    distance = math.hypot(dx, dy)
    if distance <= HOLD_RADIUS_M:
        wanted, turn = 0.0, 0.0
    else:
        error = float(wrap_angle(math.atan2(dy, dx) - heading_rad))
        turn = _clip_unit(HEADING_GAIN * error / flight.max_turn_rad)
        left_after_turn = error - turn * flight.max_turn_rad
        stop_speed = math.sqrt(2.0 * BRAKE_FRACTION * flight.max_accel_mps2 * (distance - HOLD_RADIUS_M))
        wanted = min(flight.max_speed_mps, stop_speed, distance / step_s)
        wanted *= max(math.cos(left_after_turn), 0.0)
    throttle = _clip_unit(SPEED_GAIN * (wanted - speed_mps) / (flight.max_accel_mps2 * step_s))
    return throttle, turn


def _clip_unit(value: float) -> float:
    return min(max(value, -1.0), 1.0)
