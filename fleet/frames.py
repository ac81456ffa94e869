"""Geodetic <-> venue frame (ENU metres around a geodetic origin), exact on the WGS-84 ellipsoid.

Every vehicle reports GLOBAL_POSITION_INT (lat/lon in degE7, alt in mm AMSL); planning happens in
one venue frame, x east, y north, z up, in metres from the venue origin. LOCAL_POSITION_NED is not
used: each vehicle's local frame has its own EKF origin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import pymap3d


@dataclass(frozen=True)
class GeoPoint:
    """A geodetic position: degrees and metres above mean sea level (AMSL)."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float


@dataclass(frozen=True)
class EnuPoint:
    """A position in the venue frame: metres east, north and up of the venue origin."""

    east_m: float
    north_m: float
    up_m: float

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.east_m, self.north_m, self.up_m)


def geodetic_to_enu(p: GeoPoint, origin: GeoPoint) -> EnuPoint:
    """Exact WGS-84 geodetic -> ENU around ``origin`` (pymap3d)."""
    e, n, u = pymap3d.geodetic2enu(
        p.lat_deg, p.lon_deg, p.alt_amsl_m, origin.lat_deg, origin.lon_deg, origin.alt_amsl_m
    )
    return EnuPoint(float(e), float(n), float(u))


def enu_to_geodetic(p: EnuPoint, origin: GeoPoint) -> GeoPoint:
    """Exact ENU around ``origin`` -> WGS-84 geodetic (pymap3d)."""
    lat, lon, alt = pymap3d.enu2geodetic(
        p.east_m, p.north_m, p.up_m, origin.lat_deg, origin.lon_deg, origin.alt_amsl_m
    )
    return GeoPoint(float(lat), float(lon), float(alt))


# plausibility limits for positions heard over the air
MAX_ABS_ALT_M = 20_000.0


def implausible_geo_field(
    lat_deg: float, lon_deg: float, alt_amsl_m: float
) -> tuple[str, str] | None:
    """``None`` when a reported position is usable, else (the field at fault: ``lat``, ``lon`` or
    ``alt``, the reason naming it)."""
    for name, v in (("lat", lat_deg), ("lon", lon_deg), ("alt", alt_amsl_m)):
        if not math.isfinite(v):
            return name, f"{name} is not finite"
    if not -90.0 <= lat_deg <= 90.0:
        return "lat", f"lat {lat_deg:.7f} out of [-90, 90]"
    if not -180.0 <= lon_deg <= 180.0:
        return "lon", f"lon {lon_deg:.7f} out of [-180, 180]"
    if abs(alt_amsl_m) > MAX_ABS_ALT_M:
        return "alt", f"alt {alt_amsl_m:.1f} m beyond +/-{MAX_ABS_ALT_M:.0f} m"
    if lat_deg == 0.0 and lon_deg == 0.0:
        return "lat", "lat/lon are both 0 (no fix)"
    return None


def plausible_geo(lat_deg: float, lon_deg: float, alt_amsl_m: float) -> str | None:
    """``None`` when a reported position is usable, else the reason (names the field)."""
    bad = implausible_geo_field(lat_deg, lon_deg, alt_amsl_m)
    return None if bad is None else bad[1]
