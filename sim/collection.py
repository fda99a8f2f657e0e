"""The data ledger: what each UAV takes from each sensor in one slot (Eq. 7–11 applied).

ΔD_kn = min(R_kn δt, remaining_n), and a sensor's total taken by all UAVs never exceeds what
it holds: when the UAVs serving sensor n ask for more than it has left, the remainder is
split among them in proportion to their rates.

Multiple access:
- parallel (default): every link gets the full bandwidth B, as the paper's Objective 1
  sums R_kn over k and n;
- shared: a UAV's B is split equally among the sensors it serves in that slot (usable link
  and data left).
"""

from __future__ import annotations

from typing import Any

from sim.arrays import namespace, sum_over_agents
from sim.channel import link_usable_sq, shannon_rate_bps_sq
from sim.scenario import Radio


def pair_distance_sq_m2(uav_xy_m: Any, sensor_xy_m: Any, altitude_m: float) -> Any:
    """d²_kn = (x_k − x_n)² + (y_k − y_n)² + H², shape [..., K, N]."""
    # x and y apart, and in place: this is the env's hottest loop ([E, K, N] elements), where
    # a reduction over a trailing axis of 2 or a fresh array per operation costs more than
    # the arithmetic itself.
    dx = uav_xy_m[..., :, None, 0] - sensor_xy_m[:, 0]
    dy = uav_xy_m[..., :, None, 1] - sensor_xy_m[:, 1]
    dx *= dx
    dy *= dy
    dx += dy
    dx += altitude_m * altitude_m
    return dx


def served_rates_bps(distance_sq_m2: Any, remaining_bits: Any, radio: Radio) -> Any:
    """R_kn of every UAV–sensor pair being served this slot, from d²_kn; [..., K, N] bit/s.

    A pair is served when its link is usable and the sensor still holds data; with `shared`
    access each UAV's bandwidth is divided among the sensors it serves.
    """
    xp = namespace(distance_sq_m2)
    rate = shannon_rate_bps_sq(distance_sq_m2, radio)
    # Masks as multiplications, not `where`: d² ≥ H² > 0 keeps every rate finite, and on
    # torch CPU a multiply is several times cheaper than a select over [E, K, N].
    usable = link_usable_sq(distance_sq_m2, radio) * 1.0
    rate *= usable
    rate *= (remaining_bits > 0.0)[..., None, :] * 1.0
    if radio.multiple_access == "shared":
        serving = rate > 0.0
        rate = rate / xp.clip(serving.sum(-1)[..., None] * 1.0, 1.0, None)
    return rate


def link_rates_bps(uav_xy_m: Any, sensor_xy_m: Any, remaining_bits: Any, radio: Radio) -> Any:
    """R_kn being served this slot for UAVs at `uav_xy_m` [..., K, 2]; [..., K, N] bit/s."""
    return served_rates_bps(pair_distance_sq_m2(uav_xy_m, sensor_xy_m, radio.altitude_m), remaining_bits, radio)


def collect(rate_bps: Any, remaining_bits: Any, step_s: float) -> tuple[Any, Any]:
    """One slot of the ledger. Returns (ΔD_kn [..., K, N], remaining after the slot [..., N]).

    Never takes more than a sensor holds; an emptied sensor's remainder is exactly 0.
    """
    xp = namespace(rate_bps)
    demand = rate_bps * step_s
    asked = sum_over_agents(demand)
    # min(1, remaining / asked): 1 where the sensor has enough (or nobody asks), else the
    # share of what is left; written without `where`, which is slow on torch CPU.
    scale = xp.clip(remaining_bits / xp.clip(asked, 1e-30, None), None, 1.0)
    delta = demand * scale[..., None, :]
    remaining = xp.clip(remaining_bits - asked, 0.0, None)
    return delta, remaining


NO_SENSOR_LEFT_M2 = 1e30
"""What `nearest_unserviced_sq` reports when no sensor is left: farther than any field."""


def nearest_unserviced_sq(distance_sq_m2: Any, unserviced: Any) -> Any:
    """Squared distance from each UAV to its nearest sensor in `unserviced` ([..., N] bool),
    from d²_kn [..., K, N]; [..., K], NO_SENSOR_LEFT_M2 where none is left. Squared (and
    3-D: H² is a constant offset), since the guidance reward only compares distances."""
    xp = namespace(distance_sq_m2)
    served_away = (~unserviced) * NO_SENSOR_LEFT_M2
    return xp.amin(distance_sq_m2 + served_away[..., None, :], -1)
