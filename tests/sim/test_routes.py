"""sim.routes: waypoint routes, loiter patterns, map validation, the resolved path."""

import math

import numpy as np
import pytest

from orthonav.nav.errors import ConfigError
from orthonav.nav.maps import load_map
from orthonav.sim.routes import FlightPath, Route, lawnmower, racetrack


@pytest.fixture(scope="module")
def autzen():
    return load_map("autzen")  # 945 m (E-W) x 1302 m (N-S), flat at 108 m


def test_racetrack_geometry():
    rt = racetrack((10.0, -20.0), 600.0, 130.0, math.radians(30.0), height_agl_m=120.0)
    assert rt.closed and rt.height_ref == "agl" and rt.min_radius_m == 130.0
    path = FlightPath(np.c_[rt.points_ne, np.zeros(len(rt.points_ne))], closed=True)
    # two straights and two semicircles (arcs are 5° chords: within 0.05 %)
    assert path.length_m == pytest.approx(2 * 600.0 + 2 * math.pi * 130.0, rel=5e-4)
    fwd = np.array([math.cos(math.radians(30.0)), math.sin(math.radians(30.0))])
    centres = np.array([10.0, -20.0]) + np.outer([300.0, -300.0], fwd)
    along = (rt.points_ne - [10.0, -20.0]) @ fwd
    arc = np.abs(along) > 300.0 + 1e-6
    d = np.linalg.norm(rt.points_ne[arc] - centres[(along[arc] < 0).astype(int)], axis=1)
    assert np.allclose(d, 130.0)
    # clockwise: the first turn goes right (positive cross product of successive legs)
    a, b, c = rt.points_ne[0], rt.points_ne[1], rt.points_ne[2]
    (u0, u1), (w0, w1) = b - a, c - b
    assert u0 * w1 - u1 * w0 > 0


def _turn_radii(points: np.ndarray) -> np.ndarray:
    """Radius of the circle through each vertex and its neighbours (closed polyline)."""
    a, b, c = np.roll(points, 1, axis=0), points, np.roll(points, -1, axis=0)
    ab, bc, ca = (np.linalg.norm(x, axis=1) for x in (b - a, c - b, a - c))
    cross = np.abs((b - a)[:, 0] * (c - b)[:, 1] - (b - a)[:, 1] * (c - b)[:, 0])
    with np.errstate(divide="ignore"):
        return ab * bc * ca / (2 * cross)


def test_lawnmower_covers_the_area_and_loops_without_sharp_corners():
    lm = lawnmower((0.0, 0.0), 400.0, 600.0, 100.0, 0.0, height_ellipsoid_m=250.0)
    assert lm.closed and lm.height_ref == "ellipsoid" and lm.min_radius_m == 50.0
    # 5 legs fit in 400 m; the largest even number is 4, spanning 300 m
    ends = lm.points_ne[np.isclose(np.abs(lm.points_ne[:, 0]), 300.0)]
    assert np.allclose(np.unique(np.round(ends[:, 1], 6)), [-150.0, -50.0, 50.0, 150.0])
    assert np.all(np.abs(lm.points_ne[:, 0]) <= 300.0 + 50.0 + 1e-9)  # turns bulge by spacing/2
    assert np.all(np.abs(lm.points_ne[:, 1]) <= 150.0 + 1e-9)
    assert lm.points_ne[0] == pytest.approx([-300.0, -150.0])  # starts on the first leg
    # every vertex turns on a radius >= spacing/2 (5° chords of the arcs: 0.1 % short)
    assert np.min(_turn_radii(lm.points_ne)) >= 50.0 * 0.99


def test_latlon_route_round_trips_through_the_frame(autzen):
    ll = autzen.frame.ned_to_geodetic(np.array([[100.0, -50.0, 0.0], [-200.0, 80.0, 0.0]]))[:, :2]
    r = Route.from_latlon(ll, autzen.frame, height_agl_m=[100.0, 120.0])
    assert np.allclose(r.points_ne, [[100.0, -50.0], [-200.0, 80.0]], atol=1e-6)
    assert np.allclose(r.heights_m, [100.0, 120.0])


def test_path_resolves_agl_and_ellipsoid_heights(autzen):
    agl = Route.from_ne([[0, 0], [100, 0]], height_agl_m=120.0).path(autzen)
    assert np.allclose(agl.points_ned[:, 2], -120.0)  # origin at the flat terrain
    ell = Route.from_ne([[0, 0], [100, 0]], height_ellipsoid_m=300.0).path(autzen)
    assert np.allclose(ell.points_ned[:, 2], 108.0 - 300.0)


def test_agl_over_a_dem_follows_the_terrain():
    """Over a DEM the path gets a vertex every <= 20 m, each at the ground + AGL height."""
    vienna = load_map("vienna")
    pts = np.array([[-200.0, -200.0], [200.0, 150.0]])
    path = Route.from_ne(pts, height_agl_m=80.0).path(vienna)
    ne = path.points_ned[:, :2]
    assert np.allclose(ne[[0, -1]], pts)
    assert np.max(np.linalg.norm(np.diff(ne, axis=0), axis=1)) <= 20.0 + 1e-9
    ground = vienna.ground_height(ne[:, 0], ne[:, 1])
    assert np.allclose(vienna.frame.h0_m - path.points_ned[:, 2], ground + 80.0)
    assert np.ptp(ground) > 1.0  # the DEM is not flat there


def test_waypoint_off_the_map_names_index_and_map(autzen):
    r = Route.from_ne([[0, 0], [300, 0], [700, 100]], height_agl_m=100.0, name="survey")
    with pytest.raises(ConfigError, match=r"route 'survey': waypoint 2 .*outside map 'autzen'"):
        r.validate(autzen)


def test_leg_along_the_edge_inside_the_turn_margin_names_the_leg(autzen):
    """Both waypoints are on the map, but the leg between them runs 20 m from its east edge,
    inside the 110 m a J3Cub needs to turn."""
    east = autzen.bounds_ne[3] - 20.0
    r = Route.from_ne([[-100, 0], [-300, east], [300, east]], height_agl_m=100.0)
    r.validate(autzen, margin_m=0.0)  # on the map
    with pytest.raises(ConfigError, match=r"leg from waypoint 0 to waypoint 1 passes within .* of the edge of map 'autzen'"):
        r.validate(autzen, margin_m=110.0)


def test_racetrack_too_big_for_the_map(autzen):
    rt = racetrack((0.0, 0.0), 600.0, 400.0, 0.0, height_agl_m=120.0)
    with pytest.raises(ConfigError, match=r"route 'racetrack': waypoint \d+ .*outside map 'autzen'"):
        rt.path(autzen)


@pytest.mark.parametrize(
    "make, pattern",
    [
        (lambda: Route.from_ne([[0, 0], [float("nan"), 5]], height_agl_m=100.0), r"points_ne\[1\]"),
        (lambda: Route.from_ne([[0, 0], [5]], height_agl_m=100.0), r"points_ne: expected numbers"),
        (lambda: Route.from_ne([[0, 0], [5, 5]], height_agl_m="high"), r"heights_m: expected numbers"),
        (lambda: Route.from_ne([[0, 0], [5, 5]], height_agl_m=[100.0, float("inf")]), r"heights_m\[1\]"),
        (lambda: Route.from_ne([[0, 0], [5, 5]], height_agl_m=[100.0]), r"heights_m: expected one height per waypoint"),
        (lambda: Route.from_ne([[0, 0], [5, 5]]), r"exactly one of height_agl_m or height_ellipsoid_m"),
        (lambda: Route.from_ne([[0, 0], [5, 5]], height_agl_m=1.0, height_ellipsoid_m=1.0), r"exactly one"),
        (lambda: Route.from_ne([[0, 0], [5, 5]], height_agl_m=-10.0), r"heights_m\[0\]: a height above ground must be > 0"),
        (lambda: Route.from_ne([[0, 0]], height_agl_m=100.0), r"at least 2"),
        (lambda: Route.from_ne([[0, 0], [0, 0]], height_agl_m=100.0), r"waypoints 0 and 1 coincide"),
        (lambda: Route(np.zeros((2, 2)) + [[0, 0], [1, 1]], 100.0, "msl"), r"height_ref"),
        (lambda: racetrack((0, float("nan")), 600, 100, height_agl_m=100), r"racetrack\.center_ne"),
        (lambda: racetrack((0, 0), 600, -100, height_agl_m=100), r"racetrack\.turn_radius_m"),
        (lambda: lawnmower((0, 0), 400, 600, float("inf"), height_agl_m=100), r"lawnmower\.spacing_m"),
        (lambda: lawnmower((0, 0), 50, 600, 100, height_agl_m=100), r"fewer than two legs"),
    ],
)
def test_bad_routes_name_the_field(make, pattern):
    with pytest.raises(ConfigError, match=pattern):
        make()


def test_path_lookups_on_a_square():
    sq = FlightPath([[0, 0, -100], [100, 0, -100], [100, 100, -120], [0, 100, -120]], closed=True)
    assert sq.length_m == pytest.approx(400.0)
    seg, s, dist = sq.locate(50.0, -7.0)
    assert (seg, s, dist) == (0, pytest.approx(50.0), pytest.approx(7.0))
    seg, s, dist = sq.locate(120.0, 60.0, hint=1)
    assert seg == 1 and s == pytest.approx(160.0) and dist == pytest.approx(20.0)
    n, e, d, tn, te, seg = sq.point_at(150.0)
    assert (n, e, d) == (pytest.approx(100.0), pytest.approx(50.0), pytest.approx(-110.0))
    assert (tn, te, seg) == (pytest.approx(0.0), pytest.approx(1.0), 1)
    assert sq.point_at(410.0)[:2] == (pytest.approx(10.0), pytest.approx(0.0))  # wraps
    assert np.allclose(sq.cross_track([[50, -7], [50, 50], [120, 60]]), [7.0, 50.0, 20.0])


def test_open_path_clamps_and_the_window_follows_order():
    # an out-and-back: the return leg lies 10 m beside the outbound one
    back = FlightPath([[0, 0, 0], [500, 0, 0], [500, 10, 0], [0, 10, 0]], closed=False)
    assert back.point_at(-5.0)[:2] == (0.0, 0.0) and back.point_at(1e4)[:2] == (0.0, 10.0)
    seg, s, _ = back.locate(250.0, 6.0, hint=0, window=0)  # nearer the return leg, but we are outbound
    assert seg == 0 and s == pytest.approx(250.0)
    assert back.locate(250.0, 6.0)[0] == 2  # a global search takes the nearest


def test_locate_past_a_corner_takes_the_leg_that_starts_there():
    """Beyond a square's corner, outside it, the corner is the nearest point of both legs: the
    follower must be handed the next leg (the one ending there leads straight on, off the path)."""
    sq = FlightPath([[0, 0, -60], [100, 0, -60], [100, 100, -60], [0, 100, -60]], closed=True)
    seg, s, dist = sq.locate(110.0, -5.0, hint=0)  # 10 m past the north-east corner, outside the square
    assert seg == 1 and s == pytest.approx(100.0) and dist == pytest.approx(math.hypot(10.0, 5.0))
    _, _, _, tn, te, _ = sq.point_at(s, seg)
    assert (tn, te) == pytest.approx((0.0, 1.0))  # heading east along the second leg, not on north
    assert sq.locate(90.0, -5.0, hint=0)[0] == 0  # before the corner: still the first leg
