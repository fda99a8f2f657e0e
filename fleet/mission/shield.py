"""The safety shield: every velocity setpoint passes a geofence and a separation filter.

Pure functions over the vehicles' measured field-frame positions and velocities; the mission
loop calls `shield_setpoints` once per phase group per tick (δt = 0.1 s), for every member at
once, between the policy and the autopilot; `shield_setpoint` is the same for one vehicle.

Both filters use the braking law: a vehicle that reacts to a new setpoint after a response time
τ and then decelerates at a may approach a boundary at distance d no faster than
f(d) = sign(d) · a (√(τ² + 2|d|/a) − τ), the speed v with v τ + v²/2a = |d|, so it can always
stop before it; where d < 0 (already inside the margin) f pushes it back out at the same rate.
a and τ are what the vehicle can really do (`vehicle_limits`): the weakest of the firmware's
acceleration limit as read from it (ArduCopter's GUIDED: WPNAV_ACCEL, default 2.5 m/s²) and
the scenario's `[dynamics]`, and τ = the vehicle's velocity response + one setpoint period + the link latency
up; the age of the position used (receipt age + latency down) and how much longer than δt the
loop has lately left a setpoint in force (`LateLoopEnvelope`: a late loop) are added per call.

- Geofence: the field [0, D]² shrunk by `geofence_margin_m`; per field axis the velocity is
  clipped to [−f(p − m), f(D − m − p)].
- Separation: towards every peer j, the closing speed (v − v_j)·r̂ is at most
  f(|r| − d_safe − separation_margin_m − ρ_j), with the peer's measured velocity taken as it is
  (a lost or uncooperative peer does not brake); the excess is removed along r̂. A peer is a
  capsule: the segment from its predicted position to where it may be heading (its home, for a
  peer that went silent and returns), widened by ρ_j, the uncertainty that grows with the age
  of what we heard (`predict_peers`); r is measured to the capsule's nearest point.

C_k (Sec. 3.3a), the flag the policy sees next tick, is 1 when the world model's own safety
controller would flag the step (the commanded next position leaves the field, or a peer is
closer than d_safe) or when the shield had to change the setpoint.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from fleet.mavlink.dialects import Autopilot
from fleet.records.records import ShieldAction
from sim.dynamics import Dynamics

LOST_PEER_RADIUS_MAX_M = 10.0
"""Cap on a silent peer's uncertainty bubble: beyond it the bubble would fence the others off
the field while the peer flies its predicted way (its path home stays reserved)."""


@dataclass(frozen=True)
class ShieldConfig:
    field_size_m: float
    """D: the field is [0, D]² in the field frame."""
    safe_distance_m: float
    """d_safe: minimum horizontal distance between two vehicles."""
    brake_accel_mps2: float
    """a of the braking law; the scenario's a_max."""
    geofence_margin_m: float = 2.0
    separation_margin_m: float = 1.0
    response_time_s: float = 0.5
    """τ: the autopilot's velocity response time (a first-order lag, 0.4 s for a typical
    multirotor and the mock) plus one setpoint period δt, during which nothing changes, plus
    the link latency up (`vehicle_limits`)."""


@dataclass(frozen=True)
class VehicleLimits:
    brake_accel_mps2: float
    response_time_s: float


def vehicle_limits(dynamics: Dynamics, scenario_accel_mps2: float, step_s: float, autopilots: Sequence[Autopilot],
                   link_latency_s: float, firmware_limits: Sequence[Mapping[str, float]] | None = None) -> VehicleLimits:
    """What the shield may count on: the weakest acceleration of the firmware's limits (each
    autopilot's `horizontal_accel_mps2` from `firmware_limits`, its parameters as read, one
    per autopilot; the defaults where not given) and of the scenario's `[dynamics]` (ideal:
    its a_max), and the slowest velocity response of either, plus one setpoint period and
    the link latency up."""
    read = list(firmware_limits) if firmware_limits is not None else [{} for _ in autopilots]
    firmware = [a.horizontal_accel_mps2(limits) for a, limits in zip(autopilots, read, strict=True)]
    accel = min([scenario_accel_mps2, dynamics.accel_max_mps2, *firmware])
    fitted = dynamics.dead_time_s + dynamics.lag_order * dynamics.time_constant_s
    response = max([fitted, *(a.velocity_response_s() for a in autopilots)])
    return VehicleLimits(accel, response + step_s + link_latency_s)


class LateLoopEnvelope:
    """How much longer than δt the loop has been leaving a setpoint in force, as the shield
    must count it. A setpoint holds until the vehicle's next tick; on a loaded machine (or
    under --speedup, where a real millisecond is several simulated ones) that is late, or whole
    slots later when the loop skips the ones it woke too late for. The next interval is not
    known when the setpoint is chosen; its envelope is: the largest excess over δt of the
    intervals between a group's ticks over the last `window_s` (a monotonic deque, O(1) per
    tick), added to the braking law's τ. A few milliseconds on an idle machine."""

    def __init__(self, window_s: float = 3.0) -> None:
        self.window_s = window_s
        self._seen: deque[tuple[float, float]] = deque()  # (time, excess), excess decreasing

    def observe(self, now: float, excess_s: float) -> None:
        """A tick at `now`, `excess_s` after the previous setpoint's δt ran out."""
        excess_s = max(excess_s, 0.0)
        while self._seen and self._seen[-1][1] <= excess_s:
            self._seen.pop()
        self._seen.append((now, excess_s))
        self._expire(now)

    def value(self, now: float) -> float:
        """The largest excess within the window (0 before any tick)."""
        self._expire(now)
        return self._seen[0][1] if self._seen else 0.0

    def _expire(self, now: float) -> None:
        while self._seen and self._seen[0][0] < now - self.window_s:
            self._seen.popleft()


@dataclass(frozen=True)
class PeerPrediction:
    """Where peers may be now: capsules from `xy_m` to `to_xy_m`, widened by `radius_m`."""

    xy_m: np.ndarray
    to_xy_m: np.ndarray
    velocity_mps: np.ndarray
    radius_m: np.ndarray


def predict_peers(xy_m: np.ndarray, velocity_mps: np.ndarray, age_s: np.ndarray, home_xy_m: np.ndarray,
                  hold_s: np.ndarray | float, returns_home: np.ndarray | bool, accel_mps2: float) -> PeerPrediction:
    """Peers as last heard ([M, 2] positions and velocities, [M] ages), moved on to now.

    A peer flies its last setpoint for up to `hold_s` (the autopilot's setpoint timeout), so
    it is extrapolated along its velocity that long; a peer silent for longer then brakes at
    `accel_mps2` and, when its autopilot returns on setpoint loss (`returns_home`, per peer
    like `hold_s`), may be anywhere between that stop and its home: the capsule reserves the
    whole way. The
    uncertainty ρ = ½ a age² (what an unknown acceleration can do), capped at
    LOST_PEER_RADIUS_MAX_M.
    """
    xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    v = np.asarray(velocity_mps, dtype=np.float64).reshape(-1, 2)
    age = np.maximum(np.asarray(age_s, dtype=np.float64).reshape(-1), 0.0)
    hold = np.broadcast_to(np.asarray(hold_s, dtype=np.float64), age.shape)
    coasting = np.minimum(age, hold)[:, None]
    ahead = xy + v * coasting
    silent = age > hold
    speed = np.sqrt(dot_xy(v, v))
    braking = np.where(silent, speed / (2.0 * accel_mps2), 0.0)[:, None]
    ahead = ahead + v * braking
    home = np.asarray(home_xy_m, dtype=np.float64).reshape(-1, 2)
    returning = silent & np.broadcast_to(np.asarray(returns_home, dtype=bool), age.shape)
    to_xy = np.where(returning[:, None], home, ahead)
    velocity = np.where(silent[:, None], 0.0, v)
    radius = np.minimum(0.5 * accel_mps2 * age * age, LOST_PEER_RADIUS_MAX_M)
    return PeerPrediction(ahead, to_xy, velocity, radius)


@dataclass(frozen=True)
class ShieldResult:
    velocity_xy_mps: tuple[float, float]
    """The safe field-frame velocity setpoint."""
    intervention: ShieldAction | None
    """'separation' or 'geofence' when the shield changed the setpoint (separation wins when both)."""
    safety_flag: bool
    """C_k for the policy's next observation."""


@dataclass(frozen=True)
class ShieldResults:
    """`ShieldResult` for M vehicles at once."""

    velocity_xy_mps: np.ndarray
    """[M, 2] safe field-frame velocity setpoints."""
    intervention: list[ShieldAction | None]
    safety_flag: np.ndarray
    """[M] bool, C_k for each vehicle's next observation."""


def braking_speed_mps(distance_m: np.ndarray | float, brake_accel_mps2: float,
                      response_time_s: np.ndarray | float = 0.0) -> np.ndarray:
    """f(d) = sign(d) a (√(τ² + 2|d|/a) − τ): the fastest approach that still stops within d."""
    d = np.asarray(distance_m, dtype=np.float64)
    a, tau = brake_accel_mps2, response_time_s
    return np.sign(d) * a * (np.sqrt(tau * tau + 2.0 * np.abs(d) / a) - tau)


def geofence_velocity(xy_m: np.ndarray, velocity_xy_mps: np.ndarray, config: ShieldConfig,
                      response_time_s: np.ndarray | float | None = None) -> np.ndarray:
    """Clip field-frame velocities ([..., 2], τ per vehicle [...]) per axis so that each
    vehicle can stop inside the margin box."""
    low = config.geofence_margin_m
    high = config.field_size_m - config.geofence_margin_m
    tau = np.asarray(config.response_time_s if response_time_s is None else response_time_s, dtype=np.float64)[..., None]
    # Both bounds in one call of the braking law: [..., 4] = (to the high edges, to the low ones).
    limits = braking_speed_mps(np.concatenate([high - xy_m, xy_m - low], -1), config.brake_accel_mps2, tau)
    return np.minimum(np.maximum(velocity_xy_mps, -limits[..., 2:]), limits[..., :2])


def dot_xy(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a · b over a last axis of two (x, y): what `(a * b).sum(-1)` gives, to the bit, in a
    quarter of its time (numpy's reduction over an axis of two costs a loop set-up per pair,
    which at a hundred peers was a tenth of the shield)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def nearest_on_segments(xy_m: np.ndarray, start_m: np.ndarray, end_m: np.ndarray) -> np.ndarray:
    """The point of each segment [start, end] ([P, 2] each) nearest to each of `xy_m` [..., 2]:
    [P, ..., 2] (peers first, so that sums over peers run in their order)."""
    along = end_m - start_m
    length2 = dot_xy(along, along)
    shape = (len(start_m),) + (1,) * (np.ndim(xy_m) - 1)
    along_b, start_b = along.reshape(shape + (2,)), start_m.reshape(shape + (2,))
    t = np.clip(dot_xy(xy_m - start_b, along_b) / np.maximum(length2, 1e-12).reshape(shape), 0.0, 1.0)
    return start_b + t[..., None] * along_b


@dataclass(frozen=True)
class _PeerGeometry:
    """Each vehicle's offset to each peer's capsule ([P, M, 2], the peer's nearest point
    minus the vehicle) and which pairs count (a vehicle is not its own peer)."""

    offset_m: np.ndarray
    counts: np.ndarray
    """[P, M] bool."""


def _peer_geometry(xy_m: np.ndarray, peers_xy_m: np.ndarray, peers_to_xy_m: np.ndarray | None,
                   own_rows: np.ndarray | None) -> _PeerGeometry:
    nearest = (peers_xy_m[:, None, :] if peers_to_xy_m is None
               else nearest_on_segments(xy_m, peers_xy_m, peers_to_xy_m))
    counts = np.ones((len(peers_xy_m), len(xy_m)), dtype=bool)
    if own_rows is not None:
        counts &= np.arange(len(peers_xy_m))[:, None] != np.asarray(own_rows)[None, :]
    return _PeerGeometry(nearest - xy_m[None, :, :], counts)


def _separate(velocity_xy_mps: np.ndarray, peers_velocity_mps: np.ndarray, geometry: _PeerGeometry,
              config: ShieldConfig, tau: np.ndarray, peers_radius_m: np.ndarray | None) -> np.ndarray:
    """`separation_velocity` for M vehicles ([M, 2], τ [M]) against P peers."""
    if geometry.offset_m.shape[0] == 0:
        return velocity_xy_mps
    offset = geometry.offset_m
    dist = np.sqrt(dot_xy(offset, offset))  # [P, M]
    # Coincident positions have no direction; push apart along +x so the result is deterministic.
    unit = np.where(dist[..., None] > 1e-9, offset / np.maximum(dist, 1e-9)[..., None], np.array([1.0, 0.0]))
    closing = dot_xy(velocity_xy_mps[None, :, :] - peers_velocity_mps[:, None, :], unit)
    gap = dist - config.safe_distance_m - config.separation_margin_m
    if peers_radius_m is not None:
        gap = gap - peers_radius_m[:, None]
    allowed = braking_speed_mps(gap, config.brake_accel_mps2, tau[None, :])
    excess = np.where(geometry.counts, np.maximum(closing - allowed, 0.0), 0.0)
    # Summed over the peers axis first, one peer after another as for a single vehicle.
    return velocity_xy_mps - (excess[..., None] * unit).sum(0)


def separation_velocity(
    xy_m: np.ndarray, velocity_xy_mps: np.ndarray, peers_xy_m: np.ndarray, peers_velocity_mps: np.ndarray,
    config: ShieldConfig, response_time_s: float | None = None, peers_to_xy_m: np.ndarray | None = None,
    peers_radius_m: np.ndarray | None = None,
) -> np.ndarray:
    """Remove, along the line to each peer, the closing speed beyond what the braking law allows.

    peers_xy [P, 2] and peers_velocity [P, 2] (measured or predicted); a peer is the capsule
    from peers_xy to peers_to_xy widened by peers_radius [P] (default: the point itself);
    returns the adjusted velocity [2].
    """
    tau = np.array([config.response_time_s if response_time_s is None else response_time_s])
    own = np.asarray(xy_m, dtype=np.float64).reshape(1, 2)
    geometry = _peer_geometry(own, np.asarray(peers_xy_m, dtype=np.float64).reshape(-1, 2), peers_to_xy_m, None)
    return _separate(np.asarray(velocity_xy_mps, dtype=np.float64).reshape(1, 2),
                     np.asarray(peers_velocity_mps, dtype=np.float64).reshape(-1, 2), geometry, config, tau,
                     peers_radius_m)[0]


def shield_setpoints(
    xy_m: np.ndarray,
    velocity_xy_mps: np.ndarray,
    peers: PeerPrediction,
    own_rows: np.ndarray | None,
    left_field: np.ndarray,
    config: ShieldConfig,
    position_age_s: np.ndarray | float = 0.0,
) -> ShieldResults:
    """The safe setpoints of M vehicles (xy, desired velocity [M, 2]) against the peers'
    prediction [P], why the shield changed each and C_k: `shield_setpoint` for each of them.

    `own_rows` [M] is each vehicle's own row in `peers` (−1 where it has none), left out of
    its peers; `left_field` [M] and `position_age_s` [M] as for `shield_setpoint`.
    """
    xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
    desired = np.asarray(velocity_xy_mps, dtype=np.float64).reshape(-1, 2)
    peers_xy = np.asarray(peers.xy_m, dtype=np.float64).reshape(-1, 2)
    peers_v = np.asarray(peers.velocity_mps, dtype=np.float64).reshape(-1, 2)
    tau = config.response_time_s + np.maximum(np.asarray(position_age_s, dtype=np.float64), 0.0) + np.zeros(len(xy))
    geometry = _peer_geometry(xy, peers_xy, peers.to_xy_m, own_rows)
    separated = _separate(desired, peers_v, geometry, config, tau, peers.radius_m)
    fenced = geofence_velocity(xy, separated, config, tau)
    moved_apart = np.abs(separated - desired).max(-1) > 1e-6
    fenced_in = np.abs(fenced - separated).max(-1) > 1e-6
    intervention: list[ShieldAction | None] = [
        "separation" if s else "geofence" if g else None for s, g in zip(moved_apart.tolist(), fenced_in.tolist(), strict=True)
    ]
    # sim.kinematics.separation_conflict's test for these vehicles' rows only: all K² pairs
    # would cost O(K²) per tick at a hundred vehicles.
    offset = geometry.offset_m
    conflict = ((dot_xy(offset, offset) < config.safe_distance_m**2) & geometry.counts).any(0)
    flag = np.asarray(left_field, dtype=bool).reshape(-1) | conflict | moved_apart | fenced_in
    bad = ~np.isfinite(fenced).all(-1)
    if bad.any():
        i = int(bad.argmax())
        raise ValueError(f"shield produced a non-finite setpoint from velocity {desired[i]} at {xy[i]}")
    return ShieldResults(fenced, intervention, flag)


def shield_setpoint(
    xy_m: np.ndarray,
    velocity_xy_mps: np.ndarray,
    peers_xy_m: np.ndarray,
    peers_velocity_mps: np.ndarray,
    left_field: bool,
    config: ShieldConfig,
    position_age_s: float = 0.0,
    peers_to_xy_m: np.ndarray | None = None,
    peers_radius_m: np.ndarray | None = None,
) -> ShieldResult:
    """The safe setpoint for one vehicle, why the shield changed it, and C_k.

    `left_field` is the world model's verdict on the policy's commanded next position
    (`sim.kinematics.advance`); positions and velocities are measured, field frame (peers
    as `predict_peers` moved them on); `position_age_s`, how old the own position is, adds
    to the response time: the vehicle is that much further along than it was seen.
    """
    peers_xy = np.asarray(peers_xy_m, dtype=np.float64).reshape(-1, 2)
    peers = PeerPrediction(peers_xy, peers_xy if peers_to_xy_m is None else np.asarray(peers_to_xy_m, dtype=np.float64),
                           np.asarray(peers_velocity_mps, dtype=np.float64).reshape(-1, 2),
                           np.zeros(len(peers_xy)) if peers_radius_m is None else np.asarray(peers_radius_m, dtype=np.float64))
    result = shield_setpoints(np.asarray(xy_m).reshape(1, 2), np.asarray(velocity_xy_mps).reshape(1, 2), peers, None,
                              np.array([left_field]), config, position_age_s)
    vx, vy = result.velocity_xy_mps[0].tolist()
    return ShieldResult((vx, vy), result.intervention[0], bool(result.safety_flag[0]))
