"""The classical plan: stations, a min-max split among UAVs, Held–Karp tours, and the
closed-loop rule that flies them.

How the plan exploits the physics (SPEC §2):
- The link reaches ≈ 55.7 m horizontally and, with `parallel` access, a UAV collects from
  every sensor in range at once at a rate that falls only from ≈ 23.6 to ≈ 16.6 Mbit/s
  across that range. So instead of a waypoint per sensor the planner groups sensors into
  *stations* (`geometry.cluster_sensors`): a hover point within `radius` of each
  of its sensors. Holding there empties them all in about the time one sensor takes.
- Cost of a UAV serving a set of stations, in steps of δt: the Held–Karp optimal open path
  from its start over the station centres (`tour.held_karp_path`), each leg costed
  rest to rest with a_max and v_max (`geometry.travel_steps`), plus each station's
  dwell: its largest volume over the rate at its farthest sensor. Stations are split among
  UAVs by `tour.min_max_partition` (the mission lasts as long as its slowest UAV).
- The cost model cannot see what a UAV collects on the way in or from a neighbour's
  station, so the station radius is chosen by measurement: the plan for every candidate
  radius is flown through the world model (`sim.env.transition`, the env's own step) and
  the one that completes first (without separation conflicts, where one exists) is kept.

How the policy flies it (`PlanFollower`), deciding afresh from the observation every tick
so that lag, noise or other UAVs' work never leave it following a stale schedule:
- its current station is the first of its tour with a non-empty sensor (sensors emptied by
  anyone are skipped); it holds at the centre of the smallest circle around that station's
  still non-empty sensors, so as sensors empty it closes in on the rest (higher rate);
- with its own tour done it helps: it goes to the station of the nearest non-empty sensor;
- a helper holds off the station's point by 2 d_safe on a per-UAV bearing 2πk/K, so it
  keeps clear of the owner and of other helpers there;
- a tuned plan (`policies.planner.tune`) shifts each station's hold point, lets its owner
  move on while each member still holds up to a leave share of its data, and shifts each
  helper's offset; an untuned plan has none of the three and flies as above. (A UAV's action may depend only on
  its own observation and the ledger, so separation is arranged by the plan, not by
  watching the others; candidate plans with conflicts in the world model lose to clean
  ones.)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from policies.planner.geometry import (
    cluster_sensors,
    smallest_enclosing_circle,
    travel_steps,
)
from policies.planner.steer import steer
from policies.planner.tour import (
    held_karp_order,
    held_karp_path,
    held_karp_table,
    min_max_partition,
)
from sim.channel import link_rate_bps, max_link_horizontal_m
from sim.env import initial_state, transition
from sim.scenario import Scenario

POSITION_MARGIN_M = 4.0
"""Range kept in reserve for position error when sizing stations."""

RADIUS_FRACTIONS = (1.0, 0.9, 0.8, 0.65, 0.5)
"""Candidate station radii, as fractions of the largest one that keeps every link usable.
(Radius 0, a station per sensor, is the textbook travelling-salesman-with-dwell plan; flown
in the world model it lost on every shipped scenario, e.g. 203 vs 195 steps on
benchmark-10mb, and missed T_max on benchmark-50mb, so it is not a candidate.)"""

MAX_STATIONS_PER_UAV = 5
"""Candidates with more stations than this per UAV are not planned: the partition search
grows fast with them, and with the range this wide they only ever add travel."""

FULL_TABLE_MAX_STATIONS = 12
"""Up to this many stations, one Held–Karp table per UAV over all of them is built (2^S rows)."""

FIELD_MARGIN_M = 1.0
"""Hold points stay this far inside the field, clear of the boundary safety flag."""


@dataclass(frozen=True)
class Station:
    """A hover point serving `sensors`, all within `radius_m` of `centre_xy_m`."""

    sensors: tuple[int, ...]
    centre_xy_m: tuple[float, float]
    radius_m: float


@dataclass(frozen=True)
class Plan:
    """Which UAV serves which stations, in which order, and what the cost model expected."""

    station_radius_m: float
    stations: tuple[Station, ...]
    tours: tuple[tuple[int, ...], ...]
    """Per UAV, indices into `stations` in visit order."""
    estimated_steps: tuple[int, ...]
    """Per UAV, the cost model's steps for its tour (travel + dwell, no help from others)."""
    simulated_steps: int | None = None
    """Completion steps when this plan was flown through the world model (None: did not finish)."""
    hold_offsets_m: tuple[tuple[float, float], ...] = ()
    """Per station, the owner's hold point relative to its sensors' circle centre (empty: none;
    set by `policies.planner.tune`, like the two fields below)."""
    leave_fractions: tuple[float, ...] = ()
    """Per station, the owner moves on once every member holds at most this fraction of its
    volume V_n (empty: once all are empty); what is left comes in on the way out or from helpers."""
    helper_shifts_m: tuple[tuple[float, float], ...] = ()
    """Per UAV, added to its helper offset (`helper_offsets_m`) when it helps (empty: none)."""

    @property
    def tuned(self) -> bool:
        """Whether `policies.planner.tune` set any of the three fields above."""
        return bool(self.hold_offsets_m or self.leave_fractions or self.helper_shifts_m)

    @property
    def assignment(self) -> tuple[tuple[int, ...], ...]:
        """Per UAV, its sensors in visit order; every sensor appears exactly once."""
        return tuple(tuple(n for s in tour for n in self.stations[s].sensors) for tour in self.tours)


def helper_offsets_m(scenario: Scenario) -> np.ndarray:
    """[K, 2] shift of UAV k's hold point when it helps at a station it does not own.

    Owners hold at the station's point itself; helper k holds on a ring of radius
    ρ = 2 d_safe at angle 2πk/K, so a helper is 2 d_safe from the owner and two helpers are
    2ρ sin(π/K) ≥ 2 d_safe (K ≤ 6) apart.
    """
    k = scenario.num_uavs
    radius = 2.0 * scenario.flight.safe_distance_m
    angle = 2.0 * math.pi * np.arange(k) / k + math.pi / 4.0
    return radius * np.stack([np.cos(angle), np.sin(angle)], -1)


def max_station_radius_m(scenario: Scenario) -> float:
    """Largest station radius whose farthest sensor stays in range despite position error."""
    return max(max_link_horizontal_m(scenario.radio) - POSITION_MARGIN_M, 0.0)


def dwell_steps(station: Station, scenario: Scenario) -> int:
    """Steps holding at a station to empty it alone: max volume over the worst link's rate."""
    rate = float(link_rate_bps(math.hypot(station.radius_m, scenario.radio.altitude_m), scenario.radio))
    volume = float(scenario.sensor_volume_bits[list(station.sensors)].max())
    return math.ceil(volume / (max(rate, 1.0) * scenario.step_s))


def build_stations(scenario: Scenario, radius_m: float) -> tuple[Station, ...]:
    stations = []
    for members in cluster_sensors(scenario.sensor_xy_m, radius_m):
        circle = smallest_enclosing_circle(scenario.sensor_xy_m[list(members)])
        stations.append(Station(members, circle.centre_xy_m, circle.radius_m))
    return tuple(stations)


def plan_for_stations(scenario: Scenario, stations: tuple[Station, ...], radius_m: float) -> Plan:
    """Min-max split of the stations among the UAVs, each UAV's order by Held–Karp.

    A UAV's cost for a set of stations is its Held–Karp travel from its start plus their
    dwell. Up to `FULL_TABLE_MAX_STATIONS` stations one table per UAV prices every subset
    at once (the DP over subsets computes them all anyway); beyond, each subset asked for
    gets its own DP.
    """
    count = len(stations)
    centres = np.array([s.centre_xy_m for s in stations])
    flight, dt = scenario.flight, scenario.step_s
    leg = np.array([[travel_steps(float(np.linalg.norm(a - b)), flight, dt) for b in centres] for a in centres])
    start = np.array(
        [[travel_steps(float(np.linalg.norm(p - c)), flight, dt) for c in centres] for p in scenario.uav_start_xy_m]
    )
    dwell = np.array([dwell_steps(s, scenario) for s in stations], dtype=np.float64)
    tables = [held_karp_table(start[k], leg) for k in range(scenario.num_uavs)] if count <= FULL_TABLE_MAX_STATIONS else None

    def tour(k: int, items: frozenset[int]) -> tuple[float, tuple[int, ...]]:
        idx = sorted(items)
        if tables is not None:
            travel, order = held_karp_order(*tables[k], sum(1 << i for i in idx))
        else:
            travel, local = held_karp_path(start[k, idx], leg[np.ix_(idx, idx)])
            order = tuple(idx[i] for i in local)
        return travel + float(dwell[idx].sum()), order

    cost_table = None
    if tables is not None:
        masks = np.arange(1 << count)
        members = (masks[:, None] >> np.arange(count)) & 1
        travel = np.stack([np.where(masks == 0, 0.0, best.min(-1)) for best, _ in tables])
        cost_table = travel + members @ dwell
    groups = min_max_partition(count, scenario.num_uavs, lambda k, items: tour(k, items)[0], cost_table)
    tours, costs = [], []
    for k, items in enumerate(groups):
        cost, order = tour(k, items) if items else (0.0, ())
        tours.append(order)
        costs.append(int(cost))
    return Plan(radius_m, stations, tuple(tours), tuple(costs))


@dataclass
class PlanFollower:
    """The closed-loop decision of one plan: hold points and actions from UAVs' own states
    and the ledger, for any set of UAVs at once. Holds no episode state; `_circle_centres`
    only memoises geometry.

    What depends on the ledger alone (which stations still hold data, and their hold
    points) is worked out once per call as one mask over the [S, N] station membership;
    what is left per UAV is a walk along its own tour of a few stations and `steer`."""

    scenario: Scenario
    plan: Plan
    _offsets: np.ndarray = field(init=False, repr=False)
    _station_of: np.ndarray = field(init=False, repr=False)
    _members: np.ndarray = field(init=False, repr=False)
    """[S, N] bool: sensor n belongs to station s."""
    _hold_offsets: np.ndarray = field(init=False, repr=False)
    """[S, 2] the owner's shift of each station's hold point."""
    _leave_bits: np.ndarray = field(init=False, repr=False)
    """[S, N] bits a member may still hold when the owner counts its station as done."""
    _circle_centres: dict[tuple[int, ...], np.ndarray] = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self) -> None:
        n, stations, plan = self.scenario.num_sensors, self.plan.stations, self.plan
        self._offsets = helper_offsets_m(self.scenario)
        if plan.helper_shifts_m:
            self._offsets = self._offsets + np.array(plan.helper_shifts_m, dtype=np.float64).reshape(-1, 2)
        self._station_of = np.empty(n, dtype=np.int64)
        self._members = np.zeros((len(stations), n), dtype=bool)
        for s, station in enumerate(stations):
            self._station_of[list(station.sensors)] = s
            self._members[s, list(station.sensors)] = True
        self._hold_offsets = (np.array(plan.hold_offsets_m, dtype=np.float64).reshape(-1, 2) if plan.hold_offsets_m
                              else np.zeros((len(stations), 2)))
        leave = np.array(plan.leave_fractions, dtype=np.float64) if plan.leave_fractions else np.zeros(len(stations))
        self._leave_bits = leave[:, None] * self.scenario.sensor_volume_bits[None, :]

    def _centre(self, sensors: tuple[int, ...]) -> np.ndarray:
        if sensors not in self._circle_centres:
            circle = smallest_enclosing_circle(self.scenario.sensor_xy_m[list(sensors)])
            self._circle_centres[sensors] = np.array(circle.centre_xy_m)
        return self._circle_centres[sensors]

    def targets_xy_m(self, agents: Sequence[int], xy_m: np.ndarray, remaining_bits: np.ndarray) -> list[np.ndarray | None]:
        """Where each of UAVs `agents` (at xy [M, 2]) should be now; None once every sensor
        is empty (hover)."""
        open_sensors = remaining_bits > 0.0
        is_open = open_sensors.tolist()
        # A station is its owner's until every member is down to its leave share (0: empty).
        station_open = (self._members & (remaining_bits[None, :] > self._leave_bits)).any(-1).tolist()
        stations = [next((s for s in self.plan.tours[agent] if station_open[s]), -1) for agent in agents]
        helpers = [i for i, s in enumerate(stations) if s < 0]
        open_idx = np.flatnonzero(open_sensors)
        if helpers and len(open_idx) == 0:
            helpers = []  # every sensor is empty: nothing to help with
        if helpers:
            # With its own tour done a UAV helps at the station of its nearest non-empty sensor.
            gaps = np.linalg.norm(self.scenario.sensor_xy_m[open_idx][None, :, :] - xy_m[helpers][:, None, :], axis=-1)
            for i, nearest in zip(helpers, open_idx[gaps.argmin(-1)].tolist(), strict=True):
                stations[i] = int(self._station_of[nearest])
        rows = [i for i, s in enumerate(stations) if s >= 0]
        if not rows:
            return [None] * len(stations)
        # The centre of the smallest circle around each station's non-empty sensors (helpers
        # shifted by their offset, owners by the station's), kept inside the field.
        centres = {s: self._centre(tuple(n for n in self.plan.stations[s].sensors if is_open[n]))
                   for s in {stations[i] for i in rows}}
        helping = set(helpers)
        shift = np.where(np.array([i in helping for i in rows])[:, None], self._offsets[[agents[i] for i in rows]],
                         self._hold_offsets[[stations[i] for i in rows]])
        size = self.scenario.field_size_m
        points = np.clip(np.array([centres[stations[i]] for i in rows]) + shift, FIELD_MARGIN_M, size - FIELD_MARGIN_M)
        targets: list[np.ndarray | None] = [None] * len(stations)
        for row, i in enumerate(rows):
            targets[i] = points[row]
        return targets

    def target_xy_m(self, agent: int, xy_m: np.ndarray, remaining_bits: np.ndarray) -> np.ndarray | None:
        """Where UAV `agent` should be now; None once every sensor is empty (hover)."""
        return self.targets_xy_m([agent], np.asarray(xy_m, dtype=np.float64).reshape(1, 2), remaining_bits)[0]

    def actions(self, agents: Sequence[int], xy_m: np.ndarray, speed_mps: np.ndarray, heading_rad: np.ndarray,
                remaining_bits: np.ndarray) -> np.ndarray:
        """[M, 2] actions of UAVs `agents` from their xy [M, 2], v and θ [M]: steer to the
        target, or brake to a hover where they are once there is none."""
        flight, step_s = self.scenario.flight, self.scenario.step_s
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        here = xy.tolist()
        targets = self.targets_xy_m(agents, xy, remaining_bits)
        return np.array([steer(x, y, v, theta, *(p if t is None else t.tolist()), flight, step_s)
                         for (x, y), p, v, theta, t in zip(here, here, np.asarray(speed_mps).tolist(),
                                                          np.asarray(heading_rad).tolist(), targets, strict=True)],
                        dtype=np.float64).reshape(-1, 2)


@dataclass(frozen=True)
class SimulatedRun:
    completed: bool
    steps: int
    collected_fraction: float
    safety_events: int


def simulate_plan(scenario: Scenario, plan: Plan) -> SimulatedRun:
    """Fly `plan` through the world model (numpy, one copy) up to T_max, exact observations."""
    follower = PlanFollower(scenario, plan)
    state = initial_state(scenario, np.zeros(()))
    sensor_xy = scenario.sensor_xy_m
    agents = range(scenario.num_uavs)
    for _ in range(scenario.max_steps):
        action = follower.actions(agents, state.xy_m, state.speed_mps, state.heading_rad, state.remaining_bits)
        result = transition(state, action, scenario, sensor_xy)
        state = result.state
        if bool(result.terminated):
            break
    completed = bool((state.remaining_bits <= 0.0).all())
    fraction = 1.0 - float(state.remaining_bits.sum()) / scenario.total_bits
    return SimulatedRun(completed, int(state.steps), fraction, int(state.safety_events.sum()))


def run_key(run: SimulatedRun) -> tuple[float, float, float, float]:
    """How flown plans rank (`make_plan`, `policies.planner.tune`), lower first: one that
    completes, then one free of separation conflicts, then the fewest steps, then the most data."""
    return (0.0 if run.completed else 1.0, float(run.safety_events > 0), float(run.steps), -run.collected_fraction)


def make_plan(scenario: Scenario) -> Plan:
    """The plan for `scenario`: every candidate station radius planned and flown in the
    world model, the best kept: one that completes, then one free of separation conflicts,
    then the fewest steps (or, if none completes, the most data)."""
    r_max = max_station_radius_m(scenario)
    best: tuple[tuple[float, float, float, float], Plan] | None = None
    seen: set[tuple[Station, ...]] = set()
    for fraction in RADIUS_FRACTIONS:
        radius = fraction * r_max
        stations = build_stations(scenario, radius)
        # The widest radius (fewest stations) is always planned, so a sparse field still gets one.
        too_many = best is not None and len(stations) > MAX_STATIONS_PER_UAV * scenario.num_uavs
        if stations in seen or too_many:
            continue
        seen.add(stations)
        plan = plan_for_stations(scenario, stations, radius)
        run = simulate_plan(scenario, plan)
        key = run_key(run)
        if best is None or key < best[0]:
            best = (key, replace(plan, simulated_steps=run.steps if run.completed else None))
    assert best is not None
    return best[1]


__all__ = ["Plan", "PlanFollower", "SimulatedRun", "Station", "make_plan", "plan_for_stations", "run_key", "simulate_plan"]
