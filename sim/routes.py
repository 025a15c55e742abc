"""Routes: waypoint lists and loiter patterns, checked against the map they fly over.

A `Route` is what a user writes: waypoints in local north/east metres (or WGS84 lat/lon),
each with a height either above the ground (`height_agl_m`) or above the WGS84 ellipsoid
(`height_ellipsoid_m`), open or closed (a loop). `racetrack` and `lawnmower` build closed
routes with their turns sampled as arcs, so a fixed-wing can loiter over a 1 km map for as
long as a scenario lasts. `Route.path(map)` resolves the heights against the map's terrain and
returns the `FlightPath` (NED polyline) the autopilot follows; `Route.validate(map, margin)`
refuses any waypoint or leg that comes closer than `margin` to the map's edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from orthonav.nav.errors import ConfigError
from orthonav.nav.geo import LocalFrame
from orthonav.nav.orthomap import OrthoMap
from orthonav.nav.validate import as_vector, finite, positive

HEIGHT_REFS = ("agl", "ellipsoid")
_ARC_STEP_RAD = math.radians(5.0)  # arcs are sampled every 5° (≤ 10 m at 110 m radius)
_TERRAIN_STEP_M = 20.0  # over a DEM, AGL paths get a vertex at least this often


@dataclass(frozen=True)
class Route:
    """Waypoints in the scenario's local frame. `heights_m[i]` is above the ground under
    waypoint i when `height_ref == "agl"`, above the WGS84 ellipsoid when "ellipsoid".
    `min_radius_m` is the tightest turn the route itself draws (its arcs; inf if it has none)."""

    points_ne: np.ndarray
    heights_m: np.ndarray
    height_ref: str
    closed: bool = False
    name: str = "route"
    min_radius_m: float = math.inf

    def __post_init__(self) -> None:
        pts = _as_float_array(self.points_ne, f"route {self.name!r}.points_ne")
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ConfigError(f"route {self.name!r}.points_ne: expected at least 2 (north, east) pairs, got shape {pts.shape}")
        for i, p in enumerate(pts):
            as_vector(p, 2, f"route {self.name!r}.points_ne[{i}]", ConfigError)
        h = _as_float_array(self.heights_m, f"route {self.name!r}.heights_m")
        if h.ndim == 0:
            h = np.full(len(pts), float(h))
        if h.shape != (len(pts),):
            raise ConfigError(f"route {self.name!r}.heights_m: expected one height per waypoint ({len(pts)}), got shape {h.shape}")
        for i, v in enumerate(h):
            finite(v, f"route {self.name!r}.heights_m[{i}]", ConfigError)
        if self.height_ref not in HEIGHT_REFS:
            raise ConfigError(f"route {self.name!r}.height_ref: expected one of {HEIGHT_REFS}, got {self.height_ref!r}")
        if self.height_ref == "agl" and np.any(h <= 0):
            i = int(np.argmax(h <= 0))
            raise ConfigError(f"route {self.name!r}.heights_m[{i}]: a height above ground must be > 0, got {h[i]}")
        ring = np.vstack([pts, pts[:1]]) if self.closed else pts
        steps = np.linalg.norm(np.diff(ring, axis=0), axis=1)
        if np.any(steps < 1e-6):
            i = int(np.argmax(steps < 1e-6))
            raise ConfigError(
                f"route {self.name!r}: waypoints {i} and {(i + 1) % len(pts)} coincide at {pts[i].tolist()}"
            )
        object.__setattr__(self, "points_ne", pts)
        object.__setattr__(self, "heights_m", h)
        object.__setattr__(self, "closed", bool(self.closed))

    # -- construction ------------------------------------------------------------------------
    @classmethod
    def from_ne(
        cls,
        points_ne,
        *,
        height_agl_m=None,
        height_ellipsoid_m=None,
        closed: bool = False,
        name: str = "route",
    ) -> Route:
        """Waypoints in local north/east metres; exactly one of the two heights (a number for
        all waypoints, or one per waypoint)."""
        heights, ref = _pick_height(height_agl_m, height_ellipsoid_m, name)
        return cls(points_ne, heights, ref, closed, name)

    @classmethod
    def from_latlon(
        cls,
        latlon_deg,
        frame: LocalFrame,
        *,
        height_agl_m=None,
        height_ellipsoid_m=None,
        closed: bool = False,
        name: str = "route",
    ) -> Route:
        """Waypoints as WGS84 (lat, lon) degrees, converted into `frame` (e.g. the map's)."""
        ll = _as_float_array(latlon_deg, f"route {name!r}.latlon_deg")
        if ll.ndim != 2 or ll.shape[1] != 2:
            raise ConfigError(f"route {name!r}.latlon_deg: expected (lat, lon) pairs, got shape {ll.shape}")
        for i, p in enumerate(ll):
            as_vector(p, 2, f"route {name!r}.latlon_deg[{i}]", ConfigError)
            if not -90.0 < p[0] < 90.0:
                raise ConfigError(f"route {name!r}.latlon_deg[{i}]: latitude {p[0]} outside (-90, 90)")
        ned = frame.geodetic_to_ned(ll[:, 0], ll[:, 1], np.full(len(ll), frame.h0_m))
        return cls.from_ne(ned[:, :2], height_agl_m=height_agl_m, height_ellipsoid_m=height_ellipsoid_m, closed=closed, name=name)

    # -- geometry ----------------------------------------------------------------------------
    def _legs(self) -> list[tuple[int, int]]:
        n = len(self.points_ne)
        legs = [(i, i + 1) for i in range(n - 1)]
        if self.closed:
            legs.append((n - 1, 0))
        return legs

    def validate(self, ortho_map: OrthoMap, margin_m: float = 0.0) -> None:
        """Raise ConfigError naming the first waypoint that is off `ortho_map`, or the first
        leg that comes closer than `margin_m` to the map's edge (the room a fixed-wing needs to
        turn: its turn radius; a multirotor's cross-track tolerance).

        The map's outline is convex, so a straight leg between on-map waypoints cannot leave
        it, and its closest approach to the edge is at one of its ends (the distance to each
        edge is affine along the leg): what a leg can do is run along the edge inside the
        margin, which is reported with the leg's waypoints and that closest point."""
        margin = finite(margin_m, "route margin_m", ConfigError)
        n0, n1, e0, e1 = ortho_map.bounds_ne
        where = f"map {ortho_map.name!r} (north {n0:.0f}..{n1:.0f} m, east {e0:.0f}..{e1:.0f} m)"
        inside = distance_inside(ortho_map, self.points_ne)
        for i, d in enumerate(inside):
            if d < 0:
                n, e = self.points_ne[i]
                raise ConfigError(
                    f"route {self.name!r}: waypoint {i} (north {n:.1f} m, east {e:.1f} m) is {-d:.1f} m outside {where}"
                )
        for i, j in self._legs():
            k = i if inside[i] <= inside[j] else j
            if inside[k] < margin:
                n, e = self.points_ne[k]
                raise ConfigError(
                    f"route {self.name!r}: the leg from waypoint {i} to waypoint {j} passes within {inside[k]:.1f} m "
                    f"of the edge of {where} at waypoint {k} (north {n:.1f} m, east {e:.1f} m); "
                    f"it must stay {margin:.1f} m inside (the turn margin)"
                )

    def path(self, ortho_map: OrthoMap, margin_m: float = 0.0) -> FlightPath:
        """Validate against `ortho_map` and resolve heights into the NED polyline to fly: AGL
        heights over the map's terrain under each waypoint, and over a DEM also at vertices
        inserted every 20 m, so the path follows the ground between waypoints."""
        self.validate(ortho_map, margin_m)
        pts = self.points_ne
        if self.height_ref == "agl" and ortho_map.has_dem:
            pts, _ = _densify(pts, self.heights_m, self.closed, _TERRAIN_STEP_M)
        if self.height_ref == "agl":
            heights = self.heights_m
            if len(pts) != len(self.points_ne):
                _, heights = _densify(self.points_ne, self.heights_m, self.closed, _TERRAIN_STEP_M)
            ground_down = np.asarray(ortho_map.ground_down(pts[:, 0], pts[:, 1]), dtype=np.float64)
            down = ground_down - heights
        else:
            down = ortho_map.frame.h0_m - self.heights_m
        return FlightPath(np.c_[pts, down], self.closed, self.name)


def _densify(points: np.ndarray, heights: np.ndarray, closed: bool, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Insert vertices so no leg is longer than `step` (heights interpolated), so that an AGL
    path over a DEM follows the terrain between waypoints, not just at them."""
    ring_p = np.vstack([points, points[:1]]) if closed else points
    ring_h = np.r_[heights, heights[:1]] if closed else heights
    out_p, out_h = [points[:1]], [heights[:1]]
    for k in range(len(ring_p) - 1):
        n = max(1, int(math.ceil(np.linalg.norm(ring_p[k + 1] - ring_p[k]) / step)))
        u = np.arange(1, n + 1) / n
        out_p.append(ring_p[k] + u[:, None] * (ring_p[k + 1] - ring_p[k]))
        out_h.append(ring_h[k] + u * (ring_h[k + 1] - ring_h[k]))
    p, h = np.vstack(out_p), np.concatenate(out_h)
    return (p[:-1], h[:-1]) if closed else (p, h)


def _as_float_array(value, what: str) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"{what}: expected numbers, got {value!r}") from None


def _pick_height(agl, ellipsoid, name: str):
    if (agl is None) == (ellipsoid is None):
        raise ConfigError(f"route {name!r}: give exactly one of height_agl_m or height_ellipsoid_m")
    return (agl, "agl") if agl is not None else (ellipsoid, "ellipsoid")


def distance_inside(ortho_map: OrthoMap, points_ne) -> np.ndarray:
    """Signed distance (m) of (N, 2) north/east points from the map's edge: positive inside,
    negative outside (the map's outline, a convex quadrilateral in north/east)."""
    points = np.atleast_2d(np.asarray(points_ne, dtype=np.float64))
    c = ortho_map.corners_ne
    centroid = c.mean(axis=0)
    out = np.full(len(points), np.inf)
    for k in range(len(c)):
        a, b = c[k], c[(k + 1) % len(c)]
        edge = b - a
        normal = np.array([-edge[1], edge[0]]) / np.linalg.norm(edge)
        if np.dot(centroid - a, normal) < 0:
            normal = -normal
        out = np.minimum(out, (points - a) @ normal)
    return out


# -- patterns --------------------------------------------------------------------------------
def _frame_axes(heading_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit (north, east) vectors along `heading_rad` and to its right."""
    return np.array([math.cos(heading_rad), math.sin(heading_rad)]), np.array([-math.sin(heading_rad), math.cos(heading_rad)])


def _arc(center: np.ndarray, radius: float, start_angle: float, sweep: float) -> np.ndarray:
    """Points on an arc (angles from north, clockwise positive), excluding the start point."""
    k = max(2, int(math.ceil(abs(sweep) / _ARC_STEP_RAD)))
    a = start_angle + sweep * np.arange(1, k + 1) / k
    return center + radius * np.c_[np.cos(a), np.sin(a)]


def _pattern_inputs(name: str, center_ne, heading_rad, **positives) -> tuple[np.ndarray, float, dict]:
    c = as_vector(center_ne, 2, f"{name}.center_ne", ConfigError)
    h = finite(heading_rad, f"{name}.heading_rad", ConfigError)
    vals = {k: positive(v, f"{name}.{k}", ConfigError) for k, v in positives.items()}
    return c, h, vals


def racetrack(
    center_ne,
    length_m: float,
    turn_radius_m: float,
    heading_rad: float = 0.0,
    *,
    height_agl_m=None,
    height_ellipsoid_m=None,
    name: str = "racetrack",
) -> Route:
    """A closed, clockwise racetrack: two straights of `length_m` along `heading_rad` (rad from
    north), joined by semicircles of `turn_radius_m` (total width 2·radius), centred at
    `center_ne`. It starts at the beginning of the first straight."""
    c, h, v = _pattern_inputs(name, center_ne, heading_rad, length_m=length_m, turn_radius_m=turn_radius_m)
    fwd, right = _frame_axes(h)
    half, r = v["length_m"] / 2.0, v["turn_radius_m"]
    start = c - half * fwd - r * right
    end = c + half * fwd - r * right
    pts = [start, end]
    # clockwise (right) turn around the far end, then back down the other straight
    pts += list(_arc(c + half * fwd, r, h - math.pi / 2, math.pi))
    pts.append(c - half * fwd + r * right)
    pts += list(_arc(c - half * fwd, r, h + math.pi / 2, math.pi))[:-1]  # last point == start
    heights, ref = _pick_height(height_agl_m, height_ellipsoid_m, name)
    return Route(np.array(pts), heights, ref, closed=True, name=name, min_radius_m=r)


def lawnmower(
    center_ne,
    width_m: float,
    length_m: float,
    spacing_m: float,
    heading_rad: float = 0.0,
    *,
    height_agl_m=None,
    height_ellipsoid_m=None,
    name: str = "lawnmower",
) -> Route:
    """A closed survey pattern over a `width_m` x `length_m` rectangle centred at `center_ne`:
    the largest even number of legs of `length_m` along `heading_rad`, `spacing_m` apart, that
    fits in `width_m`, joined by semicircle U-turns of radius spacing/2 (they bulge spacing/2
    beyond the rectangle's ends), then a transit back spacing/2 beyond the start edge, entered
    and left by quarter turns of the same radius, so the loop has no sharp corner."""
    c, h, v = _pattern_inputs(name, center_ne, heading_rad, width_m=width_m, length_m=length_m, spacing_m=spacing_m)
    spacing = v["spacing_m"]
    n_legs = int(v["width_m"] // spacing) + 1
    n_legs -= n_legs % 2  # even (the last leg ends on the start side, so the loop closes), within width_m
    if n_legs < 2:
        raise ConfigError(f"{name}.spacing_m: {spacing} m leaves fewer than two legs in width {v['width_m']} m")
    fwd, right = _frame_axes(h)
    r, half = spacing / 2.0, v["length_m"] / 2.0
    offsets = (np.arange(n_legs) - (n_legs - 1) / 2.0) * spacing
    pts: list[np.ndarray] = []
    for k, off in enumerate(offsets):
        direction = 1.0 if k % 2 == 0 else -1.0
        a = c + off * right - direction * half * fwd
        b = c + off * right + direction * half * fwd
        pts += [a, b]
        if k + 1 < n_legs:  # U-turn onto the next leg (alternately right and left turns)
            centre = b + r * right
            start_angle = math.atan2(-right[1], -right[0])
            sweep = math.pi if direction > 0 else -math.pi
            pts += list(_arc(centre, r, start_angle, sweep))[:-1]
    # Transit back beyond the start edge: quarter turns of the same radius out of the last
    # leg and into the first (the closing leg, last point -> first, is the straight between).
    pts += list(_arc(pts[-1] - r * right, r, h + math.pi / 2, math.pi / 2))
    pts += list(_arc(pts[0] + r * right, r, h + math.pi, math.pi / 2))[:-1]
    heights, ref = _pick_height(height_agl_m, height_ellipsoid_m, name)
    return Route(np.array(pts), heights, ref, closed=True, name=name, min_radius_m=r)


# -- the resolved path -----------------------------------------------------------------------
class FlightPath:
    """A NED polyline the autopilot follows (closed or open), with along-track distance `s`.

    Lookups are pure-Python scalar code around a segment hint, because they run at the
    autopilot rate; `cross_track` is the vectorised version for scoring."""

    def __init__(self, points_ned, closed: bool, name: str = "path") -> None:
        pts = np.asarray(points_ned, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2 or not np.isfinite(pts).all():
            raise ConfigError(f"path {name!r}: expected at least 2 finite NED points, got shape {pts.shape}")
        self.name = name
        self.closed = bool(closed)
        self.points_ned = pts
        ends = np.vstack([pts[1:], pts[:1]]) if self.closed else pts[1:]
        self._a = pts[: len(ends)]
        self._d = ends - self._a
        self._len = np.linalg.norm(self._d[:, :2], axis=1)
        if np.any(self._len < 1e-6):
            raise ConfigError(f"path {name!r}: consecutive points coincide (segment {int(np.argmin(self._len))})")
        self._s0 = np.r_[0.0, np.cumsum(self._len)[:-1]]
        self.length_m = float(np.sum(self._len))
        # scalar copies for the per-step lookups
        self._rows = [
            (float(a[0]), float(a[1]), float(a[2]), float(d[0]), float(d[1]), float(d[2]), float(n), float(s0))
            for a, d, n, s0 in zip(self._a, self._d, self._len, self._s0)
        ]

    @property
    def n_segments(self) -> int:
        return len(self._rows)

    def locate(self, north: float, east: float, hint: int | None = None, window: int = 6) -> tuple[int, float, float]:
        """(segment, along-track s, distance m) of the closest point on the path, searching
        `window` segments around `hint` (all segments if None) so that a path crossing itself
        (a survey's transit leg) is followed in order."""
        n_seg = len(self._rows)
        if hint is None or n_seg <= 2 * window + 1:
            candidates = range(n_seg)
        elif self.closed:
            candidates = [(hint + k) % n_seg for k in range(-window, window + 1)]
        else:
            candidates = range(max(0, hint - window), min(n_seg, hint + window + 1))
        best_d2, best_i, best_s, best_u = math.inf, 0, 0.0, 0.0
        rows = self._rows
        for i in candidates:
            an, ae, _, dn, de, _, length, s0 = rows[i]
            u = ((north - an) * dn + (east - ae) * de) / (length * length)
            u = 0.0 if u < 0.0 else (1.0 if u > 1.0 else u)
            rn, re = north - an - u * dn, east - ae - u * de
            d2 = rn * rn + re * re
            # past a corner, outside it, the corner is the nearest point of both legs: take the
            # leg that starts there (the one ending there would lead straight on, off the path)
            if d2 < best_d2 or (d2 == best_d2 and best_u == 1.0 and u == 0.0):
                best_d2, best_i, best_s, best_u = d2, i, s0 + u * length, u
        return best_i, best_s, math.sqrt(best_d2)

    def point_at(self, s: float, hint: int = 0) -> tuple[float, float, float, float, float, int]:
        """(north, east, down, tangent_north, tangent_east, segment) at along-track `s`
        (wrapped on a closed path, clamped on an open one)."""
        if self.closed:
            s %= self.length_m
        else:
            s = min(max(s, 0.0), self.length_m)
        n_seg = len(self._rows)
        i = hint % n_seg
        rows = self._rows
        for _ in range(n_seg):
            s0, length = rows[i][7], rows[i][6]
            if s < s0:
                i = (i - 1) % n_seg
            elif s > s0 + length and i + 1 < n_seg:
                i += 1
            else:
                break
        an, ae, ad, dn, de, dd, length, s0 = rows[i]
        u = min(max((s - s0) / length, 0.0), 1.0)
        return an + u * dn, ae + u * de, ad + u * dd, dn / length, de / length, i

    def cross_track(self, points_ne) -> np.ndarray:
        """Unsigned distance (m) from each (north, east) point to the path (vectorised)."""
        p = np.atleast_2d(np.asarray(points_ne, dtype=np.float64))[:, None, :2]
        a, d = self._a[None, :, :2], self._d[None, :, :2]
        u = np.clip(np.sum((p - a) * d, axis=2) / (self._len**2)[None, :], 0.0, 1.0)
        r = p - a - u[..., None] * d
        return np.min(np.linalg.norm(r, axis=2), axis=1)

    def down_at(self, s: float, hint: int = 0) -> float:
        return self.point_at(s, hint)[2]
