"""The fleet's policy ticks as computation, no I/O: telemetry in, safe velocity setpoints out.

The mission loop (`fleet.mission.manager`) measures, calls `FleetController.decide` for a
phase group of vehicles at once (one observation array, one policy call, one kinematics
step and one shield pass for all of them) and sends.

Commanded versus measured speed and heading: the action increments the *commanded* speed
and heading (the integrator state of Sec. 3.2.2, as the env does), and the observation
carries the measured field position with that commanded speed and heading. A measured course
is undefined at hover and lags a 1.2 rad turn by many ticks, so feeding it back would make
the policy see a different vehicle than the one it was trained on; the position error the
autopilot leaves is what closes the loop. When the shield changes a setpoint, the commanded
speed and heading become those of the safe setpoint, just as the env's safety controller
zeroes the speed on a boundary hit. Energy and collection, by contrast, are scored from the
measured speed and position (`fleet.mission.scoring`), and D_kn, the observation's third
block, is the ledger's own (`MissionLedger.collected_kn`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from fleet.mavlink.geo import FieldFrame
from fleet.mission.shield import PeerPrediction, ShieldConfig, shield_setpoints
from fleet.records.records import ShieldAction
from policies.base import Policy
from sim.kinematics import advance
from sim.observation import observe
from sim.scenario import Scenario

ALTITUDE_GAIN_PER_S = 0.8
"""Vertical velocity per metre of height error: the setpoint also holds H (velocity-only
setpoints would let the height drift)."""
MAX_CLIMB_MPS = 1.0


@dataclass(frozen=True)
class Decisions:
    """One decision for each of M vehicles (row i: `agents[i]`), not yet committed."""

    agents: np.ndarray
    """[M] UAV indices k."""
    observation: np.ndarray
    """[M, 5 + 3N] o_k as fed to the policy."""
    action: np.ndarray
    """[M, 2] (a_v, a_θ), clipped to [-1, 1]."""
    speed_mps: np.ndarray
    """[M] the commanded v after this tick: the policy's, or that of the shield's setpoint."""
    heading_rad: np.ndarray
    """[M] field heading of the safe setpoint: the commanded θ, or that of the shield's setpoint."""
    setpoint_ned_mps: list[tuple[float, float, float]]
    shield: list[ShieldAction | None]
    safety_flag: np.ndarray
    """[M] bool, C_k for the next observation."""


class FleetController:
    """The policy-side state of every UAV, as arrays over k: commanded speed v, heading θ and
    the flag C_k."""

    def __init__(self, scenario: Scenario, policy: Policy, frame: FieldFrame, shield: ShieldConfig) -> None:
        self.scenario = scenario
        self.policy = policy
        self.frame = frame
        self.shield = shield
        self.speed_mps = np.zeros(scenario.num_uavs, dtype=np.float64)
        self.heading_rad = np.asarray(scenario.uav_start_heading_rad, dtype=np.float64).copy()
        self.safety_flag = np.zeros(scenario.num_uavs, dtype=bool)
        self._sensor_xy = np.asarray(scenario.sensor_xy_m, dtype=np.float64)
        self._volume = np.asarray(scenario.sensor_volume_bits, dtype=np.float64)

    def observation(self, agents: np.ndarray, xy_m: np.ndarray, collected_kn_bits: np.ndarray) -> np.ndarray:
        """o_k of Eq. 13, normalised, [M, 5 + 3N]: from the measured positions [M, 2], the
        commanded v, θ and the flag of `agents` [M], and their D_kn [M, N]."""
        s = self.scenario
        return observe(
            np.asarray(xy_m, dtype=np.float64).reshape(-1, 2), self.speed_mps[agents], self.heading_rad[agents],
            self.safety_flag[agents], collected_kn_bits, self._sensor_xy, self._volume,
            s.field_size_m, s.flight.max_speed_mps,
        )

    def decide(
        self,
        agents: np.ndarray,
        xy_m: np.ndarray,
        relative_altitude_m: Sequence[float],
        remaining_bits: np.ndarray,
        collected_kn_bits: np.ndarray,
        peers: PeerPrediction,
        own_rows: np.ndarray | None = None,
        position_age_s: np.ndarray | float = 0.0,
    ) -> Decisions:
        """Observations → deterministic actions (one policy call) → (v, θ) via `sim.kinematics`
        → shield → NED, for the distinct vehicles `agents` [M] at measured xy [M, 2].

        `peers` are where all vehicles may be now, `own_rows` [M] each one's own row there
        (−1: none; left out of its peers); `position_age_s` [M] how old `xy_m` is.

        Does not commit: call `commit(decisions)` once the setpoints are actually sent.
        """
        s = self.scenario
        ks = np.asarray(agents, dtype=np.int64).reshape(-1)
        xy = np.asarray(xy_m, dtype=np.float64).reshape(-1, 2)
        obs = self.observation(ks, xy, collected_kn_bits)
        # float32 as the networks take it; rounded by numpy (the same rounding), which is cheaper than torch's conversion.
        raw = self.policy.act_agents(ks.tolist(), torch.from_numpy(obs.astype(np.float32)),
                                     torch.from_numpy(np.asarray(remaining_bits, dtype=np.float32)))
        action = np.clip(torch.as_tensor(raw).detach().cpu().numpy().astype(np.float64).reshape(len(ks), 2), -1.0, 1.0)
        bad = ~np.isfinite(action).all(-1)
        if bad.any():
            i = int(bad.argmax())
            raise ValueError(f"policy {getattr(self.policy, 'name', '?')} gave a non-finite action {action[i]} "
                             f"for uav{int(ks[i])}")
        _, speed, heading, left = advance(xy, self.speed_mps[ks], self.heading_rad[ks], action, s.flight, s.step_s,
                                          s.field_size_m)
        # cos and sin per vehicle from `math`, as for one vehicle alone (numpy's may differ in the last bit).
        theta = heading.tolist()
        desired = np.stack([speed * np.array([math.cos(t) for t in theta]), speed * np.array([math.sin(t) for t in theta])], -1)
        result = shield_setpoints(xy, desired, peers, own_rows, left, self.shield, position_age_s)
        new_speed, new_heading = speed.copy(), heading.copy()
        setpoints = []
        for i, ((vx, vy), changed, altitude) in enumerate(zip(result.velocity_xy_mps.tolist(), result.intervention,
                                                             relative_altitude_m, strict=True)):
            if changed is not None:
                new_speed[i], new_heading[i] = _speed_heading(vx, vy, float(heading[i]))
            v_north, v_east = self.frame.field_velocity_to_ned(vx, vy)
            setpoints.append((v_north, v_east, altitude_hold_down_mps(altitude, s.radio.altitude_m)))
        return Decisions(ks, obs, action, new_speed, new_heading, setpoints, result.intervention, result.safety_flag)

    def commit(self, decisions: Decisions) -> None:
        """The decisions were sent: advance v, θ and C_k of their vehicles for the next tick."""
        ks = decisions.agents
        self.speed_mps[ks] = decisions.speed_mps
        self.heading_rad[ks] = decisions.heading_rad
        self.safety_flag[ks] = decisions.safety_flag


def _speed_heading(vx: float, vy: float, fallback_heading: float) -> tuple[float, float]:
    speed = math.hypot(vx, vy)
    return speed, math.atan2(vy, vx) if speed > 1e-6 else fallback_heading


def altitude_hold_down_mps(relative_altitude_m: float, target_m: float) -> float:
    """NED down velocity that brings the vehicle back to H (0 when the height is unknown)."""
    if not math.isfinite(relative_altitude_m):
        return 0.0
    return max(-MAX_CLIMB_MPS, min(MAX_CLIMB_MPS, ALTITUDE_GAIN_PER_S * (relative_altitude_m - target_m)))
