"""sim.flight: closed-loop flights of our autopilot on JSBSim over the Autzen map.

Bounds (measured values in brackets, with the gains in sim/autopilot.py at 50 Hz, JSBSim at
200 Hz, calm air, 120 m AGL; errors are horizontal distance to the path and height error):
- J3Cub, racetrack 600 m x r 130 m, 120 s: cross-track RMS < 4 m [1.5], max < 8 m [3.9],
  height within 2 m [0.5].
- F450, racetrack 200 m x r 40 m at 8 m/s, 120 s: cross-track RMS < 1.5 m [0.8], max < 3 m [1.6],
  height within 0.5 m [0.01].
- c172x at 33 m/s, racetrack 600 m x r 170 m, 60 s: cross-track RMS < 5 m [2.1], max < 10 m
  [4.3], height within 4 m [2.2].
- J3Cub, lawnmower 700 m x 700 m at 230 m spacing, 600 s: cross-track max < 10 m [4.5], height
  within 2 m [0.6], never closer than 100 m to the map's edge [124].
- J3Cub in a 5 m/s wind with light MIL-F-8785C turbulence (seed 2), racetrack r 170 m, 120 s:
  cross-track RMS < 5 m [2.4], max < 20 m [10.7], height within 5 m [2.6].
- F450 over Vienna's DEM at 60 m AGL: height above ground within 1 m [0.35] while the
  ellipsoidal height follows the terrain.
"Capture" is immediate (each flight starts on its path); the first 10 s are excluded anyway.
"""

import math

import numpy as np
import pytest

from orthonav.nav.errors import ConfigError
from orthonav.nav.maps import load_map
from orthonav.sim.autopilot import NavInput
from orthonav.sim.flight import FlightSim, TerrainGrid, fly
from orthonav.sim.routes import Route, distance_inside, lawnmower, racetrack
from orthonav.sim.wind import Wind

HEIGHT = 120.0


@pytest.fixture(scope="module")
def autzen():
    return load_map("autzen")


def _arrays(truth):
    return {
        name: np.array([getattr(s, name) for s in truth])
        for name in ("t", "position_ned", "velocity_ned", "attitude", "angular_rate", "specific_force", "height_agl_m")
    }


def _check_flight(result, duration, xt_rms, xt_max, dh_max, height=HEIGHT):
    a = _arrays(result.truth)
    for name, values in a.items():
        assert np.isfinite(values).all(), name
    assert a["t"][-1] == pytest.approx(duration, abs=1e-6)
    after = a["t"] >= 10.0
    xt = result.sim.autopilot.path.cross_track(a["position_ned"][after, :2])
    dh = a["height_agl_m"][after] - height
    assert np.sqrt(np.mean(xt**2)) < xt_rms
    assert np.max(xt) < xt_max
    assert np.max(np.abs(dh)) < dh_max
    return a


@pytest.mark.parametrize(
    "aircraft, length, radius, duration, xt_rms, xt_max, dh_max",
    [
        ("J3Cub", 600.0, 130.0, 120.0, 4.0, 8.0, 2.0),
        ("F450", 200.0, 40.0, 120.0, 1.5, 3.0, 0.5),
    ],
)
def test_closed_route_is_flown_within_bounds_and_bit_identically(autzen, aircraft, length, radius, duration, xt_rms, xt_max, dh_max):
    route = racetrack((0.0, 0.0), length, radius, 0.0, height_agl_m=HEIGHT)
    first = fly(route, duration, autzen, aircraft=aircraft, sample_every=20)
    a = _check_flight(first, duration, xt_rms, xt_max, dh_max)
    # it went round: the heading covered the whole circle
    yaw = np.unwrap(2 * np.arctan2(a["attitude"][:, 3], a["attitude"][:, 0]))
    assert np.ptp(yaw) > 2 * math.pi
    second = fly(route, duration, autzen, aircraft=aircraft, sample_every=20)
    b = _arrays(second.truth)
    for name in a:
        assert np.array_equal(a[name], b[name]), name


def test_c172x_flies(autzen):
    route = racetrack((0.0, 0.0), 600.0, 170.0, 0.0, height_agl_m=HEIGHT)
    _check_flight(fly(route, 60.0, autzen, aircraft="c172x", sample_every=20), 60.0, 5.0, 10.0, 4.0)


def test_ten_minute_survey_stays_over_the_map(autzen):
    route = lawnmower((0.0, 0.0), 700.0, 700.0, 230.0, 0.0, height_agl_m=HEIGHT)
    result = fly(route, 600.0, autzen, aircraft="J3Cub", sample_every=100)
    a = _check_flight(result, 600.0, 4.0, 10.0, 2.0)
    assert np.min(distance_inside(autzen, a["position_ned"][:, :2])) > 100.0
    assert result.sim.autopilot.path.length_m < 25.0 * 600.0  # it lapped the pattern at least once


def test_fixed_wing_in_wind_and_light_turbulence(autzen):
    route = racetrack((0.0, 0.0), 600.0, 170.0, 0.0, height_agl_m=HEIGHT)
    wind = Wind(north_mps=4.0, east_mps=-3.0, turbulence="light")
    _check_flight(fly(route, 120.0, autzen, aircraft="J3Cub", wind=wind, seed=2, sample_every=20), 120.0, 5.0, 20.0, 5.0)


def test_multirotor_follows_the_terrain_of_a_dem_map():
    vienna = load_map("vienna")  # 500 m x 500 m with a DEM
    route = racetrack((0.0, 0.0), 200.0, 40.0, 0.0, height_agl_m=60.0)
    a = _check_flight(fly(route, 60.0, vienna, aircraft="F450", sample_every=20), 60.0, 1.5, 3.0, 1.0, height=60.0)
    h = np.array([p[2] for p in a["position_ned"]])
    assert np.ptp(h) > 1.0  # the ground under the route is not flat: the vehicle climbs and sinks


def test_terrain_grid_matches_the_dem():
    vienna = load_map("vienna")
    grid = TerrainGrid(vienna)
    pts = np.random.default_rng(0).uniform(-245.0, 245.0, size=(300, 2))
    ref = vienna.ground_height(pts[:, 0], pts[:, 1])
    assert np.max(np.abs(ref - [grid(n, e) for n, e in pts])) < 0.3


def test_autopilot_flies_on_the_navigation_source_not_on_truth(autzen):
    """A navigation source that believes the vehicle is 15 m east of where it is makes the
    autopilot put the true vehicle 15 m west of the path: it closes the loop on its input."""
    offset = np.array([0.0, 15.0, 0.0])

    def biased(truth):
        return NavInput(truth.t, truth.position_ned + offset, truth.velocity_ned, truth.attitude, truth.angular_rate)

    route = racetrack((0.0, 0.0), 200.0, 40.0, 0.0, height_agl_m=HEIGHT)  # first leg northbound at east -40
    sim = FlightSim.from_route(route, autzen, aircraft="F450", nav_source=biased)
    truth = sim.run(20.0, sample_every=20)
    east = np.array([s.position_ned[1] for s in truth if s.t > 12.0])
    assert np.mean(east) == pytest.approx(-40.0 - 15.0, abs=1.0)


def test_multirotor_stops_at_the_end_of_an_open_route(autzen):
    route = Route.from_ne([[0.0, 0.0], [60.0, 0.0], [60.0, 40.0]], height_agl_m=HEIGHT)
    result = fly(route, 40.0, autzen, aircraft="F450", sample_every=20)
    last = result.truth[-1]
    assert np.linalg.norm(last.position_ned[:2] - [60.0, 40.0]) < 1.5
    assert np.linalg.norm(last.velocity_ned) < 0.5


def test_fixed_wing_orbits_the_end_of_an_open_route(autzen):
    route = Route.from_ne([[-300.0, 0.0], [0.0, 0.0]], height_agl_m=HEIGHT)
    result = fly(route, 90.0, autzen, aircraft="J3Cub", sample_every=20)
    pilot = result.sim.autopilot
    assert pilot.path.closed and "loiter" in pilot.path.name
    late = np.array([s.position_ned[:2] for s in result.truth if s.t > 60.0])
    radius = np.linalg.norm(late, axis=1)  # distance from the last waypoint (0, 0)
    assert np.all(np.abs(radius - pilot.loiter_radius) < 15.0)
    with pytest.raises(ConfigError, match=r"orbits the last waypoint \(1\) of an open route"):
        FlightSim.from_route(Route.from_ne([[0.0, 0.0], [450.0, 0.0]], height_agl_m=HEIGHT), autzen)


def test_step_and_run_agree(autzen):
    """step() and run() are the same loop: the truth after n steps is identical."""
    route = racetrack((0.0, 0.0), 600.0, 130.0, 0.0, height_agl_m=HEIGHT)
    a = FlightSim.from_route(route, autzen)
    b = FlightSim.from_route(route, autzen)
    for _ in range(1000):
        ta = a.step()
    tb = b.run(1000 * b.aircraft.dt, sample_every=250)
    assert len(tb) == 4 and tb[-1].t == ta.t
    assert np.array_equal(tb[-1].position_ned, ta.position_ned) and np.array_equal(tb[-1].attitude, ta.attitude)


def test_bad_flight_inputs(autzen):
    on_map = racetrack((0.0, 0.0), 600.0, 130.0, 0.0, height_agl_m=HEIGHT)
    with pytest.raises(ConfigError, match=r"waypoint \d+ .*outside map 'autzen'"):
        FlightSim.from_route(racetrack((500.0, 0.0), 600.0, 130.0, height_agl_m=HEIGHT), autzen)
    with pytest.raises(ConfigError, match=r"turns of radius 50 m are tighter than J3Cub's 110 m"):
        FlightSim.from_route(racetrack((0.0, 0.0), 600.0, 50.0, height_agl_m=HEIGHT), autzen)
    with pytest.raises(ConfigError, match=r"tighter than J3Cub's 159 m at 25 m/s \+ 5.0 m/s wind"):
        FlightSim.from_route(on_map, autzen, wind=Wind(north_mps=3.0, east_mps=4.0))
    with pytest.raises(ConfigError, match=r"passes within .* it must stay 110\.\d m inside"):
        FlightSim.from_route(racetrack((0.0, 280.0), 600.0, 115.0, height_agl_m=HEIGHT), autzen)
    with pytest.raises(ConfigError, match=r"aircraft\.name: unknown aircraft 'B747'"):
        FlightSim.from_route(on_map, autzen, aircraft="B747")
    with pytest.raises(ConfigError, match=r"autopilot\.rate_hz: 33"):
        FlightSim.from_route(on_map, autzen, autopilot_hz=33.0)
    with pytest.raises(ConfigError, match=r"speed_mps"):
        FlightSim.from_route(on_map, autzen, speed_mps=float("nan"))
    with pytest.raises(ConfigError, match=r"route: expected a sim.routes.Route"):
        FlightSim.from_route([[0, 0], [100, 0]], autzen)
    sim = FlightSim.from_route(on_map, autzen)
    with pytest.raises(ConfigError, match=r"duration_s"):
        sim.run(float("nan"))
    with pytest.raises(ConfigError, match=r"sample_every"):
        sim.run(1.0, sample_every=0)
