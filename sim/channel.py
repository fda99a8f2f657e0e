"""Air-to-ground channel, paper Eq. 7–11 (modified Friis with vegetation loss, Shannon rate).

Path loss   PL = 20 log10(d) + 20 log10(f) + 20 log10(4π/c) + L_veg        [dB]   (Eq. 7)
Received    P_rx = P_tx − PL                                              [dBm]  (Eq. 8)
Usable      P_rx ≥ P_th                                                           (Eq. 9)
SNR         10^((P_rx − 30)/10) / σ²,  σ² = 10^((N_dBm − 30)/10) W                (Eq. 10)
Rate        R = B log2(1 + SNR) when usable, else 0                      [bit/s] (Eq. 11)

Since P_rx is affine in 10 log10(d²), SNR = κ / d² with κ = 10^((P_tx − PL₁ − N_dBm)/10), PL₁
the loss at 1 m. `link_rate_bps` uses that closed form (one division per link instead of two
logarithms and a power), which is exact algebra, not an approximation; the tests check it
against the dB chain above.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from sim.arrays import as_array, namespace
from sim.scenario import Radio

SPEED_OF_LIGHT_MPS = 299_792_458.0


def path_loss_db(distance_m: Any, radio: Radio) -> Any:
    """PL(d) of Eq. 7, d the 3-D distance in metres."""
    d = as_array(distance_m)
    xp = namespace(d)
    return 20.0 * xp.log10(d) + _loss_at_1m_db(radio)


def received_power_dbm(distance_m: Any, radio: Radio) -> Any:
    """P_rx = P_tx − PL (Eq. 8)."""
    return radio.tx_power_dbm - path_loss_db(distance_m, radio)


def _loss_at_1m_db(radio: Radio) -> float:
    return (
        20.0 * math.log10(radio.carrier_hz)
        + 20.0 * math.log10(4.0 * math.pi / SPEED_OF_LIGHT_MPS)
        + radio.vegetation_loss_db
    )


def snr_at_1m(radio: Radio) -> float:
    """κ: the linear SNR at 1 m, so that SNR(d) = κ / d² (Eq. 8 and 10 combined)."""
    return 10.0 ** ((radio.tx_power_dbm - _loss_at_1m_db(radio) - radio.noise_dbm) / 10.0)


def max_link_distance_m(radio: Radio) -> float:
    """Largest 3-D distance with P_rx ≥ P_th (Eq. 9 solved for d)."""
    return 10.0 ** ((radio.tx_power_dbm - radio.rx_threshold_dbm - _loss_at_1m_db(radio)) / 20.0)


def max_link_horizontal_m(radio: Radio) -> float:
    """Communication range on the ground: √(d_max² − H²), 0 if H itself is out of range."""
    d_max = max_link_distance_m(radio)
    return math.sqrt(max(d_max**2 - radio.altitude_m**2, 0.0))


def shannon_rate_bps_sq(distance_sq_m2: Any, radio: Radio) -> Any:
    """B log2(1 + κ/d²) of Eq. 11 from the squared 3-D distance, ignoring the threshold."""
    ratio = snr_at_1m(radio) / as_array(distance_sq_m2)
    if isinstance(ratio, torch.Tensor):  # in place: this runs on the batched env's [E, K, N]
        return ratio.add_(1.0).log2_().mul_(radio.bandwidth_hz)
    return radio.bandwidth_hz * np.log2(1.0 + ratio)


def link_usable_sq(distance_sq_m2: Any, radio: Radio) -> Any:
    """P_rx ≥ P_th (Eq. 9), from the squared 3-D distance."""
    return as_array(distance_sq_m2) <= max_link_distance_m(radio) ** 2


def link_rate_bps_sq(distance_sq_m2: Any, radio: Radio) -> Any:
    """R(d) of Eq. 11 from the squared 3-D distance d² (0 where the link is unusable)."""
    d2 = as_array(distance_sq_m2)
    return namespace(d2).where(link_usable_sq(d2, radio), shannon_rate_bps_sq(d2, radio), 0.0)


def link_rate_bps(distance_m: Any, radio: Radio) -> Any:
    """R(d) = B log2(1 + SNR) if P_rx ≥ P_th else 0, bit/s, d the 3-D distance (Eq. 7–11)."""
    d = as_array(distance_m)
    return link_rate_bps_sq(d * d, radio)


def overhead_rate_bps(radio: Radio) -> float:
    """Rate with the UAV directly above the sensor (d = H)."""
    return float(link_rate_bps(radio.altitude_m, radio))
