"""Where a mock vehicle is on the Earth: field frame → NED → geodetic, flat-earth.

The mock simulates the world the fleet measures, so it does its own geodesy rather than
borrowing the fleet's: one misunderstanding of a frame then cannot pass on both sides.
A field a few hundred metres wide is far below the size where a local tangent plane on a
sphere of radius R = 6 378 137 m (WGS-84 equatorial) differs from the ellipsoid by more
than GPS noise.
"""

from __future__ import annotations

import math

from sim.scenario import Origin

EARTH_RADIUS_M = 6_378_137.0


def field_to_ned(x_m: float, y_m: float, bearing_deg: float) -> tuple[float, float]:
    """(north, east) of a field displacement (x, y); the field's +y axis points `bearing_deg`
    clockwise from true north and its +x axis 90° further clockwise."""
    b = math.radians(bearing_deg)
    north = y_m * math.cos(b) - x_m * math.sin(b)
    east = y_m * math.sin(b) + x_m * math.cos(b)
    return north, east


def field_heading_to_yaw(heading_rad: float, bearing_deg: float) -> float:
    """Compass yaw (rad, clockwise from north, in (−π, π]) of a field heading θ (from +x, CCW)."""
    north, east = field_to_ned(math.cos(heading_rad), math.sin(heading_rad), bearing_deg)
    return math.atan2(east, north)


def ned_to_geodetic(north_m: float, east_m: float, down_m: float, origin: Origin) -> tuple[float, float, float]:
    """(latitude°, longitude°, altitude m AMSL) of an NED offset from the field origin."""
    lat0 = math.radians(origin.latitude_deg)
    lat = origin.latitude_deg + math.degrees(north_m / EARTH_RADIUS_M)
    lon = origin.longitude_deg + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(lat0)))
    return lat, lon, origin.altitude_m - down_m
