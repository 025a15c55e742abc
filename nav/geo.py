"""Geodesy: WGS84 geodetic <-> local NED at a chosen origin, and map CRS <-> WGS84.

Heights are metres above the WGS84 ellipsoid (no geoid model). This is the only module that
calls pymap3d/pyproj, so frame conventions live in one place.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numpy as np
import pymap3d
from pyproj import CRS, Transformer

from orthonav.nav.errors import ConfigError, MapError
from orthonav.nav.validate import finite

WGS84 = "EPSG:4326"


@dataclass(frozen=True)
class LocalFrame:
    """A local NED tangent frame at a geodetic origin (deg, deg, m above the ellipsoid)."""

    lat0_deg: float
    lon0_deg: float
    h0_m: float = 0.0

    def __post_init__(self) -> None:
        lat = finite(self.lat0_deg, "origin.lat_deg", ConfigError)
        lon = finite(self.lon0_deg, "origin.lon_deg", ConfigError)
        finite(self.h0_m, "origin.height_m", ConfigError)
        if not -90.0 < lat < 90.0:
            raise ConfigError(f"origin.lat_deg: expected a latitude in (-90, 90), got {lat}")
        if not -180.0 <= lon <= 360.0:
            raise ConfigError(f"origin.lon_deg: expected a longitude in [-180, 360], got {lon}")

    def geodetic_to_ned(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        """(..., 3) NED metres of geodetic points."""
        n, e, d = pymap3d.geodetic2ned(
            np.asarray(lat_deg, dtype=np.float64),
            np.asarray(lon_deg, dtype=np.float64),
            np.asarray(h_m, dtype=np.float64),
            self.lat0_deg,
            self.lon0_deg,
            self.h0_m,
        )
        return np.stack(np.broadcast_arrays(n, e, d), axis=-1)

    @cached_property
    def origin_ecef_m(self) -> np.ndarray:
        """ECEF (WGS84) position of the origin, metres."""
        return np.array(pymap3d.geodetic2ecef(self.lat0_deg, self.lon0_deg, self.h0_m), dtype=np.float64)

    @cached_property
    def ecef_to_ned_rotation(self) -> np.ndarray:
        """3x3 C with v_ned = C @ v_ecef (axes of this frame; constant, so simulators can map
        ECEF states into the frame with one matrix product instead of a geodetic round trip)."""
        return ecef_to_ned_rotation(self.lat0_deg, self.lon0_deg)

    def ecef_to_ned(self, p_ecef_m) -> np.ndarray:
        """(..., 3) NED metres of ECEF points (the same map as `geodetic_to_ned`)."""
        return (np.asarray(p_ecef_m, dtype=np.float64) - self.origin_ecef_m) @ self.ecef_to_ned_rotation.T

    def ned_to_geodetic(self, ned) -> np.ndarray:
        """(..., 3) latitude deg, longitude deg, height m of NED points."""
        ned = np.asarray(ned, dtype=np.float64)
        lat, lon, h = pymap3d.ned2geodetic(ned[..., 0], ned[..., 1], ned[..., 2], self.lat0_deg, self.lon0_deg, self.h0_m)
        return np.stack(np.broadcast_arrays(lat, lon, h), axis=-1)


# ArduPilot's Location arithmetic (AP_Common/Location.cpp): metres per 1e-7 degree of latitude
ARDUPILOT_SCALING_M_PER_E7 = 0.011131884502145034


@dataclass(frozen=True)
class FlatEarthFrame(LocalFrame):
    """The local frame as ArduPilot computes it: a sphere's degree length
    (`ARDUPILOT_SCALING_M_PER_E7` per 1e-7°) scaled in longitude by the cosine of the mean
    latitude, and heights as the origin's height minus down. ArduPilot SITL turns the NED
    positions an external physics sends into latitude/longitude this way; mapping our GPS_INPUT
    and its reports through the same arithmetic keeps ArduPilot's world and ours one and the
    same (WGS84's tangent plane differs from it by ~0.2 %: 1 m at 500 m from home). `h0_m` is
    whatever height the autopilot takes for home (SITL: MSL)."""

    def _lon_scale(self, lat_deg) -> np.ndarray:
        return np.maximum(np.cos(np.radians(lat_deg)), 0.01)

    def geodetic_to_ned(self, lat_deg, lon_deg, h_m) -> np.ndarray:
        lat = np.asarray(lat_deg, dtype=np.float64)
        lon = np.asarray(lon_deg, dtype=np.float64)
        k = ARDUPILOT_SCALING_M_PER_E7 * 1e7
        n = (lat - self.lat0_deg) * k
        dlon = (lon - self.lon0_deg + 180.0) % 360.0 - 180.0
        e = dlon * k * self._lon_scale((lat + self.lat0_deg) / 2.0)
        d = self.h0_m - np.asarray(h_m, dtype=np.float64)
        return np.stack(np.broadcast_arrays(n, e, d), axis=-1)

    def ned_to_geodetic(self, ned) -> np.ndarray:
        ned = np.asarray(ned, dtype=np.float64)
        k = ARDUPILOT_SCALING_M_PER_E7 * 1e7
        dlat = ned[..., 0] / k
        lon = self.lon0_deg + ned[..., 1] / (k * self._lon_scale(self.lat0_deg + dlat / 2.0))
        lon = (lon + 180.0) % 360.0 - 180.0
        return np.stack(np.broadcast_arrays(self.lat0_deg + dlat, lon, self.h0_m - ned[..., 2]), axis=-1)

    def ecef_to_ned(self, p_ecef_m) -> np.ndarray:
        raise NotImplementedError("FlatEarthFrame has no ECEF mapping: it is ArduPilot's flat-earth arithmetic")


def ecef_to_ned_rotation(lat_deg: float, lon_deg: float) -> np.ndarray:
    """3x3 C with v_ned = C @ v_ecef for the NED axes at a geodetic (not geocentric) latitude
    and longitude in degrees (scalar math: it runs once per simulator step)."""
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    sl, cl, so, co = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
    return np.array([[-sl * co, -sl * so, cl], [-so, co, 0.0], [-cl * co, -cl * so, -sl]])


def ned_to_ecef_quat(lat_deg: float, lon_deg: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of the rotation NED -> ECEF at a geodetic latitude/longitude
    (deg), i.e. of `ecef_to_ned_rotation(lat, lon).T`, as 4 floats: Rz(lon) · Ry(-lat - 90°)."""
    half_lon = math.radians(lon_deg) * 0.5
    half_y = -(math.radians(lat_deg) * 0.5 + math.pi / 4)
    cz, sz, cy, sy = math.cos(half_lon), math.sin(half_lon), math.cos(half_y), math.sin(half_y)
    return (cz * cy, -sz * sy, cz * sy, sz * cy)


@lru_cache(maxsize=32)
def _transformer(src: str, dst: str) -> Transformer:
    return Transformer.from_crs(CRS.from_user_input(src), CRS.from_user_input(dst), always_xy=True)


def crs_to_wgs84(crs_wkt: str, x, y) -> tuple[np.ndarray, np.ndarray]:
    """Projected (x, y) in `crs_wkt` -> (lat_deg, lon_deg)."""
    try:
        lon, lat = _transformer(crs_wkt, WGS84).transform(np.asarray(x, float), np.asarray(y, float))
    except Exception as exc:  # pyproj raises several types
        raise MapError(f"cannot transform from CRS {crs_wkt[:60]!r} to WGS84: {exc}") from exc
    return np.asarray(lat), np.asarray(lon)


def wgs84_to_crs(crs_wkt: str, lat_deg, lon_deg) -> tuple[np.ndarray, np.ndarray]:
    """(lat_deg, lon_deg) -> projected (x, y) in `crs_wkt`."""
    try:
        x, y = _transformer(WGS84, crs_wkt).transform(np.asarray(lon_deg, float), np.asarray(lat_deg, float))
    except Exception as exc:
        raise MapError(f"cannot transform from WGS84 to CRS {crs_wkt[:60]!r}: {exc}") from exc
    return np.asarray(x), np.asarray(y)
