"""Derived figures of a scenario, as `agrifleet scenario check` prints them."""

from __future__ import annotations

import math

from sim.channel import max_link_distance_m, max_link_horizontal_m, overhead_rate_bps
from sim.energy import propulsion_power
from sim.scenario import BITS_PER_MB, Scenario


def scenario_figures(scenario: Scenario) -> dict[str, float | int | str]:
    """The numbers a field engineer checks before flying a layout."""
    rate = overhead_rate_bps(scenario.radio)
    volume = float(scenario.sensor_volume_bits.max())
    hover_w = float(propulsion_power(0.0, scenario.rotor))
    return {
        "name": scenario.name,
        "field_size_m": scenario.field_size_m,
        "sensors": scenario.num_sensors,
        "uavs": scenario.num_uavs,
        "max_steps": scenario.max_steps,
        "comm_range_3d_m": max_link_distance_m(scenario.radio),
        "comm_range_horizontal_m": max_link_horizontal_m(scenario.radio),
        "overhead_rate_mbps": rate / 1e6,
        "overhead_steps_to_empty": math.ceil(volume / (rate * scenario.step_s)) if rate > 0 else -1,
        "total_data_mb": scenario.total_bits / BITS_PER_MB,
        "obs_dim": scenario.obs_dim,
        "hover_power_w": hover_w,
        "hover_endurance_s": scenario.flight.energy_max_j / hover_w,
        "multiple_access": scenario.radio.multiple_access,
    }


def scenario_report(scenario: Scenario) -> str:
    f = scenario_figures(scenario)
    where = scenario.path or "<string>"
    return "\n".join(
        [
            f"{f['name']} ({where}): OK",
            f"  field                 {f['field_size_m']:g} m x {f['field_size_m']:g} m, "
            f"{f['sensors']} sensors, {f['uavs']} UAVs, T_max {f['max_steps']} steps",
            f"  communication range   {f['comm_range_horizontal_m']:.1f} m horizontal "
            f"({f['comm_range_3d_m']:.1f} m 3-D) at H = {scenario.radio.altitude_m:g} m",
            f"  rate directly overhead {f['overhead_rate_mbps']:.2f} Mbit/s "
            f"({f['overhead_steps_to_empty']} steps to empty one sensor)",
            f"  total data            {f['total_data_mb']:g} MB ({f['multiple_access']} access)",
            f"  observation size      {f['obs_dim']} values per UAV (5 + 3N)",
            f"  hover power           {f['hover_power_w']:.2f} W, endurance {f['hover_endurance_s']:.0f} s on E_max",
        ]
    )
