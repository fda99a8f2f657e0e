"""Rotary-wing propulsion power and flight energy, paper Eq. 3–6 (Zeng et al. model).

P(v) = P0 (1 + 3v²/U_tip²) + P_i (√(1 + v⁴/(4 v0⁴)) − v²/(2 v0²))^½ + ½ d0 ρ s A v³   (Eq. 3)
E_k  = Σ_t P(v_k(t)) δt                                                             (Eq. 4)
E_total = Σ_k E_k                                                                   (Eq. 5)
Σ_{t'≤t} P(v_k(t')) δt ≤ E_max for every k and t                                     (Eq. 6)
"""

from __future__ import annotations

from typing import Any

from sim.arrays import as_array, namespace
from sim.scenario import Rotor

PAPER_ROTOR = Rotor(
    blade_profile_power_w=79.86,
    induced_power_w=88.63,
    tip_speed_mps=120.0,
    induced_velocity_mps=4.03,
    fuselage_drag_ratio=0.6,
    air_density_kgpm3=1.225,
    rotor_solidity=0.05,
    rotor_disc_area_m2=0.503,
)
"""The constants of SPEC §2, used when a caller passes no scenario's rotor."""


def propulsion_power(speed_mps: Any, rotor: Rotor = PAPER_ROTOR) -> Any:
    """P(v) in watts for horizontal speed v in m/s (Eq. 3)."""
    v = as_array(speed_mps)
    xp = namespace(v)
    v2 = v * v
    v0_2 = rotor.induced_velocity_mps**2
    blade = rotor.blade_profile_power_w * (1.0 + 3.0 * v2 / rotor.tip_speed_mps**2)
    induced = rotor.induced_power_w * xp.sqrt(xp.sqrt(1.0 + v2 * v2 / (4.0 * v0_2 * v0_2)) - v2 / (2.0 * v0_2))
    parasite = (
        0.5 * rotor.fuselage_drag_ratio * rotor.air_density_kgpm3 * rotor.rotor_solidity
        * rotor.rotor_disc_area_m2 * v2 * v
    )
    return blade + induced + parasite


def step_energy_j(speed_mps: Any, step_s: float, rotor: Rotor = PAPER_ROTOR) -> Any:
    """One slot's term P(v_k(t)) δt of Eq. 4, joules."""
    return propulsion_power(speed_mps, rotor) * step_s


def flight_energy_j(speeds_mps: Any, step_s: float, rotor: Rotor = PAPER_ROTOR) -> Any:
    """E_k = Σ_t P(v_k(t)) δt (Eq. 4) over the last axis of a speed history, joules."""
    return step_energy_j(speeds_mps, step_s, rotor).sum(-1)
