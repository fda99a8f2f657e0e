"""The local observation o_k of Eq. 13 and its normalisation for the networks.

o_k = [x_k, y_k, v_k, θ_k, C_k, x_1, y_1, D_k1, …, x_N, y_N, D_kN]  (5 + 3N values), where
D_kn is what UAV k itself has collected from sensor n. Normalised: positions / D, speed /
v_max, heading / π, data / the sensor's volume; C_k is 0 or 1.
"""

from __future__ import annotations

import math
from typing import Any

from sim.arrays import empty


def observe(
    uav_xy_m: Any,
    speed_mps: Any,
    heading_rad: Any,
    safety_flag: Any,
    collected_kn_bits: Any,
    sensor_xy_m: Any,
    sensor_volume_bits: Any,
    field_size_m: float,
    max_speed_mps: float,
) -> Any:
    """Normalised o_k for every UAV, [..., K, 5 + 3N].

    uav_xy [..., K, 2], speed/heading/flag [..., K], collected [..., K, N]; the sensor arrays
    [N, 2] and [N] are in the same array library (and device) as the state.
    """
    n = sensor_xy_m.shape[0]
    obs = empty(tuple(collected_kn_bits.shape[:-1]) + (5 + 3 * n,), uav_xy_m)
    obs[..., 0] = uav_xy_m[..., 0] / field_size_m
    obs[..., 1] = uav_xy_m[..., 1] / field_size_m
    obs[..., 2] = speed_mps / max_speed_mps
    obs[..., 3] = heading_rad / math.pi
    obs[..., 4] = safety_flag
    obs[..., 5::3] = sensor_xy_m[:, 0] / field_size_m
    obs[..., 6::3] = sensor_xy_m[:, 1] / field_size_m
    obs[..., 7::3] = collected_kn_bits / sensor_volume_bits
    return obs
