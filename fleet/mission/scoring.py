"""Scoring a flight with the world model: the data ledger and the energy integral, one tick at a time.

The mission loop and `agrifleet replay --rescore` both score through `MissionLedger`, so the
live figures and a re-scoring with the unchanged scenario are one computation and agree
exactly. Each vehicle tick is scored on its own, in the order the ticks happen (the order the
log records them): collection from the measured position with `sim.collection`, energy from
the measured speed with `sim.energy`, with the slot length δt of the scenario.

`score_many` scores several ticks in one call (a phase group of the mission loop, in order of
k) with exactly the numbers of one `score` after another: the ticks share the sensors, so
each sees what the ones before it left. It takes the rates of all of them at once and the
running remainder as a left fold (`np.subtract.accumulate`, the very subtractions one after
another would make); only where a sensor empties part-way does it start again from the
next tick, since an empty sensor serves no one after it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from sim.collection import pair_distance_sq_m2, served_rates_bps
from sim.energy import step_energy_j
from sim.scenario import Scenario


@dataclass(frozen=True)
class TickScore:
    """What one vehicle tick adds to the mission's figures."""

    step_bits: tuple[float, ...]
    """ΔD_kn this tick, per sensor (Eq. 7–11 through the ledger)."""
    total_bits: float
    """Σ_n D_kn so far for this vehicle."""
    energy_j: float
    """E_k so far for this vehicle (Eq. 4)."""


class MissionLedger:
    """The remaining data per sensor and each vehicle's collected data and energy so far."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._sensor_xy_m = np.asarray(scenario.sensor_xy_m, dtype=np.float64)
        self.remaining_bits = np.asarray(scenario.sensor_volume_bits, dtype=np.float64).copy()
        self.collected_bits = np.zeros(scenario.num_uavs, dtype=np.float64)
        self.collected_kn = np.zeros((scenario.num_uavs, scenario.num_sensors), dtype=np.float64)
        """D_kn: what UAV k has taken from sensor n (the observation's third block, Eq. 13)."""
        self.energy_j = np.zeros(scenario.num_uavs, dtype=np.float64)

    @property
    def complete(self) -> bool:
        """Every sensor is empty."""
        return bool((self.remaining_bits <= 0.0).all())

    @property
    def collected_fraction(self) -> float:
        return 1.0 - float(self.remaining_bits.sum()) / self.scenario.total_bits

    def score(self, vehicle: int, xy_m: Sequence[float], speed_mps: float) -> TickScore:
        """Score one tick of UAV `vehicle` at measured field position `xy_m` and speed.

        ΔD_kn = min(R_kn δt, remaining_n) for this UAV alone (Eq. 7–11 via
        `sim.collection`); E_k += P(v) δt (Eq. 3–4 via `sim.energy`).
        """
        return self.score_many([vehicle], np.asarray(xy_m, dtype=np.float64).reshape(1, 2), [speed_mps])[0]

    def score_many(self, vehicles: Sequence[int] | np.ndarray, xy_m: np.ndarray, speed_mps: Sequence[float] | np.ndarray) -> list[TickScore]:
        """Score one tick of each of `vehicles` (distinct; xy [M, 2], speed [M]), in that order:
        the same numbers as `score` called for each in turn."""
        ks = [int(k) for k in vehicles]
        if ks and not 0 <= min(ks) <= max(ks) < self.scenario.num_uavs:
            bad = next(k for k in ks if not 0 <= k < self.scenario.num_uavs)
            raise ValueError(f"vehicle {bad} is not a UAV of scenario {self.scenario.name!r} "
                             f"(it has {self.scenario.num_uavs})")
        if len(set(ks)) != len(ks):
            raise ValueError(f"score_many scores each vehicle once per call, got {ks}")
        step_s = self.scenario.step_s
        d2 = pair_distance_sq_m2(np.asarray(xy_m, dtype=np.float64).reshape(-1, 2), self._sensor_xy_m,
                                 self.scenario.radio.altitude_m)
        delta = np.empty_like(d2)
        start = 0
        while start < len(ks):
            done, self.remaining_bits = self._collect_until_a_sensor_empties(d2[start:], delta[start:], step_s)
            start += done
        # Each vehicle once: one addition per element, as `score` one after another.
        self.collected_kn[ks] += delta
        self.collected_bits[ks] += delta.sum(-1)
        self.energy_j[ks] += step_energy_j(np.asarray(speed_mps, dtype=np.float64).reshape(-1), step_s,
                                           self.scenario.rotor)
        totals, energies = self.collected_bits[ks].tolist(), self.energy_j[ks].tolist()
        return [TickScore(tuple(row), total, energy)
                for row, total, energy in zip(delta.tolist(), totals, energies, strict=True)]

    def _collect_until_a_sensor_empties(self, d2: np.ndarray, delta: np.ndarray, step_s: float) -> tuple[int, np.ndarray]:
        """ΔD_kn into `delta` for the leading ticks of d²_kn [M, N] that see the sensors served
        as the first one does; returns how many, and the remaining after them.

        One tick alone (`sim.collection.collect` with K = 1): demand = R δt, ΔD = demand ·
        min(1, remaining / demand), remaining ← max(remaining − demand, 0). Which sensors serve
        (remaining > 0) is the only way the remaining enters R, so the rates hold until a
        sensor empties; the tick that empties it is the last of the run.
        """
        remaining = self.remaining_bits
        demand = served_rates_bps(d2, remaining, self.scenario.radio) * step_s
        before = np.subtract.accumulate(np.concatenate([remaining[None, :], demand]), axis=0)  # [M + 1, N]
        emptied = np.flatnonzero(((before[1:] <= 0.0) & (remaining > 0.0)).any(-1))
        count = int(emptied[0]) + 1 if len(emptied) else len(demand)
        # min(1, remaining / max(demand, 1e-30)) and max(·, 0): `collect`'s clips, as ufuncs.
        delta[:count] = demand[:count] * np.minimum(before[:count] / np.maximum(demand[:count], 1e-30), 1.0)
        return count, np.maximum(before[count], 0.0)

    def remaining(self) -> tuple[float, ...]:
        return tuple(self.remaining_bits.tolist())
