"""Geodetic positions and local NED frames.

Every autopilot reports LOCAL_POSITION_NED relative to its own origin
(GPS_GLOBAL_ORIGIN). The ground station puts all vehicles in one common NED
frame by converting each origin to an offset from the common reference; the
simulator uses the same functions to publish GLOBAL_POSITION_INT, so the two
sides agree exactly.

The conversion is a tangent-plane approximation on the WGS-84 ellipsoid with
the radii of curvature at the reference latitude: error well under a
centimetre over a kilometre, which is the scale of a formation flight.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_A = 6378137.0  # WGS-84 semi-major axis, m
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)


@dataclass(frozen=True)
class Geodetic:
    """A point on the Earth: latitude and longitude in degrees, altitude in m AMSL."""

    lat: float
    lon: float
    alt: float

    @classmethod
    def from_mavlink(cls, lat_e7: int, lon_e7: int, alt_mm: int) -> Geodetic:
        """From MAVLink's integer fields (degE7, degE7, mm)."""
        return cls(lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3)

    def to_mavlink(self) -> tuple[int, int, int]:
        """To MAVLink's integer fields (degE7, degE7, mm)."""
        return round(self.lat * 1e7), round(self.lon * 1e7), round(self.alt * 1e3)


def _radii(lat_deg: float) -> tuple[float, float]:
    """Meridian and prime-vertical radii of curvature at a latitude, m."""
    s = math.sin(math.radians(lat_deg))
    w = 1.0 - _E2 * s * s
    return _A * (1.0 - _E2) / (w * math.sqrt(w)), _A / math.sqrt(w)


class TangentPlane:
    """The NED tangent plane at a reference point: its scale factors, for scalar conversions.

    ``geodetic(n, e, d)`` is ``geodetic_of`` for one point in plain float
    arithmetic (the simulator calls it for every GLOBAL_POSITION_INT it sends).
    """

    def __init__(self, reference: Geodetic) -> None:
        r_m, r_n = _radii(reference.lat)
        self.reference = reference
        self.north_radius = r_m + reference.alt  # m per rad of latitude
        self.east_radius = (r_n + reference.alt) * math.cos(math.radians(reference.lat))

    def geodetic(self, north: float, east: float, down: float) -> tuple[float, float, float]:
        """(lat deg, lon deg, alt m) of a NED point relative to the reference."""
        ref = self.reference
        return (
            ref.lat + math.degrees(north / self.north_radius),
            ref.lon + math.degrees(east / self.east_radius),
            ref.alt - down,
        )


def ned_of(reference: Geodetic, point: Geodetic) -> np.ndarray:
    """Position of ``point`` in the NED frame whose origin is ``reference``, m, shape (3,)."""
    r_m, r_n = _radii(reference.lat)
    north = math.radians(point.lat - reference.lat) * (r_m + reference.alt)
    dlon = (point.lon - reference.lon + 180.0) % 360.0 - 180.0
    east = math.radians(dlon) * (r_n + reference.alt) * math.cos(math.radians(reference.lat))
    return np.array([north, east, reference.alt - point.alt])


def geodetic_of(reference: Geodetic, ned: np.ndarray) -> np.ndarray:
    """Geodetic (lat deg, lon deg, alt m) of NED points relative to ``reference``.

    ``ned`` has shape (..., 3); the result has the same shape.
    """
    ned = np.asarray(ned, dtype=float)
    plane = TangentPlane(reference)
    out = np.empty_like(ned)
    out[..., 0] = reference.lat + np.degrees(ned[..., 0] / plane.north_radius)
    out[..., 1] = reference.lon + np.degrees(ned[..., 1] / plane.east_radius)
    out[..., 2] = reference.alt - ned[..., 2]
    return out
