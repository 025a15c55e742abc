"""The flight loop: an aircraft, its autopilot and a navigation source, stepped together.

`FlightSim.step()` advances one JSBSim step and returns the new `TruthState`; the autopilot
runs every `steps_per_update` steps on whatever `nav_source` makes of the current truth (the
truth itself by default; the closed-loop runner swaps in the estimator's output). The sensor
and camera layers call `step()` and sample the truth they need; `run()` collects truth at a
chosen decimation and builds a `TruthState` only on the steps it keeps (and at autopilot
updates), which is what keeps long runs fast.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from orthonav.nav.errors import ConfigError
from orthonav.nav.geo import LocalFrame
from orthonav.nav.maps import load_map
from orthonav.nav.messages import TruthState
from orthonav.nav.orthomap import OrthoMap
from orthonav.nav.validate import non_negative, positive
from orthonav.sim.aircraft import (
    DEFAULT_AIRCRAFT,
    DEFAULT_DT,
    MULTIROTOR_REST_HEIGHT_M,
    Aircraft,
    StartState,
    vehicle_spec,
)
from orthonav.sim.autopilot import LOITER_RADIUS_FACTOR, Autopilot, NavInput, make_autopilot
from orthonav.sim.routes import FlightPath, Route, distance_inside
from orthonav.sim.wind import Wind

NavSource = Callable[[TruthState], NavInput]

# Distance a multirotor's path keeps from the map's edge by default (its cross-track error
# stays well below this; a fixed-wing keeps its turn radius).
MULTIROTOR_MARGIN_M = 10.0
AUTOPILOT_HZ = 50.0


class FlightSim:
    """Steps `aircraft` and `autopilot` in `frame`; see the module docstring."""

    def __init__(
        self,
        aircraft: Aircraft,
        autopilot: Autopilot,
        frame: LocalFrame,
        *,
        nav_source: NavSource | None = None,
    ) -> None:
        ratio = 1.0 / (autopilot.rate_hz * aircraft.dt)
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ConfigError(
                f"autopilot.rate_hz: {autopilot.rate_hz} Hz is not the JSBSim rate {1 / aircraft.dt:g} Hz "
                "divided by a whole number"
            )
        self.aircraft = aircraft
        self.autopilot = autopilot
        self.frame = frame
        self.nav_source: NavSource = nav_source or NavInput.from_truth
        self.steps_per_update = int(round(ratio))
        self.n_steps = 0
        self.truth: TruthState = aircraft.state(frame)

    @property
    def t(self) -> float:
        return self.truth.t

    def _control(self, truth: TruthState) -> None:
        self.aircraft.apply(self.autopilot.update(self.nav_source(truth)))

    def step(self) -> TruthState:
        """One JSBSim step (autopilot first when it is due); the truth after it."""
        if self.n_steps % self.steps_per_update == 0:
            self._control(self.truth)
        self.aircraft.step()
        self.n_steps += 1
        self.truth = self.aircraft.state(self.frame)
        return self.truth

    def run(self, duration_s: float, sample_every: int = 1) -> list[TruthState]:
        """Fly `duration_s` more seconds; the truth after every `sample_every`-th step."""
        duration = non_negative(duration_s, "duration_s", ConfigError)
        if isinstance(sample_every, bool) or not isinstance(sample_every, int) or sample_every < 1:
            raise ConfigError(f"sample_every: expected a whole number of steps >= 1, got {sample_every!r}")
        n = int(round(duration / self.aircraft.dt))
        out: list[TruthState] = []
        aircraft, frame, per = self.aircraft, self.frame, self.steps_per_update
        for _ in range(n):
            if self.n_steps % per == 0:
                if self.truth.t != aircraft.t:  # skipped step: bring the truth up to date
                    self.truth = aircraft.state(frame)
                self._control(self.truth)
            aircraft.step()
            self.n_steps += 1
            if self.n_steps % sample_every == 0:
                self.truth = aircraft.state(frame)
                out.append(self.truth)
        if self.truth.t != aircraft.t:
            self.truth = aircraft.state(frame)
        return out

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def from_route(
        cls,
        route: Route,
        ortho_map: OrthoMap | str = "autzen",
        *,
        aircraft: str = DEFAULT_AIRCRAFT,
        speed_mps: float | None = None,
        dt: float = DEFAULT_DT,
        autopilot_hz: float | None = None,
        wind: Wind | None = None,
        seed: int = 0,
        margin_m: float | None = None,
        nav_source: NavSource | None = None,
        per_motor: bool = False,
        on_ground: bool = False,
    ) -> FlightSim:
        """Check `route` against the map and the vehicle, start the aircraft at the route's
        first point heading along it (trimmed, or hovering), and follow it. `autopilot_hz`
        must divide the JSBSim rate 1/dt; by default the divisor nearest 50 Hz (50 Hz at the
        default 200 Hz step). `margin_m` (default: the turn radius at airspeed + wind for a
        fixed-wing, 10 m for a multirotor) is how far inside the map's edge the route stays.
        `per_motor` and `on_ground` are for a multirotor an external flight controller flies
        (ArduCopter): motor by motor (`Aircraft(per_motor=True)`), and starting on its gear
        under the route's first point, rotors stopped, as a copter waits to arm and take off.
        The autopilot is still built (it carries the path) but cannot fly a per-motor aircraft."""
        spec = vehicle_spec(aircraft)
        if not isinstance(on_ground, bool):
            raise ConfigError(f"on_ground: expected True or False, got {on_ground!r}")
        if on_ground and (spec.kind != "multirotor" or not per_motor):
            raise ConfigError(f"on_ground: only a multirotor flown per motor starts on the ground; {aircraft} is a {spec.kind}"
                              + ("" if spec.kind != "multirotor" else " and per_motor is False"))
        if not isinstance(route, Route):
            raise ConfigError(f"route: expected a sim.routes.Route, got {type(route).__name__}")
        the_map = load_map(ortho_map) if isinstance(ortho_map, str) else ortho_map
        speed = spec.cruise_airspeed_mps if speed_mps is None else positive(speed_mps, "speed_mps", ConfigError)
        # Downwind the ground speed is airspeed + wind: the turn radius the route must allow.
        wind_speed = 0.0 if wind is None else math.hypot(wind.north_mps, wind.east_mps)
        turn_radius = spec.min_turn_radius_m(speed + wind_speed)
        if route.min_radius_m < turn_radius:
            in_wind = f" + {wind_speed:.1f} m/s wind" if wind_speed else ""
            raise ConfigError(
                f"route {route.name!r}: turns of radius {route.min_radius_m:.0f} m are tighter than {aircraft}'s "
                f"{turn_radius:.0f} m at {speed:.0f} m/s{in_wind} and {math.degrees(spec.max_bank_rad):.0f}° bank"
            )
        if margin_m is None:
            margin_m = turn_radius if spec.kind == "fixed_wing" else MULTIROTOR_MARGIN_M
        path = route.path(the_map, margin_m)
        if spec.kind == "fixed_wing" and not route.closed:
            # an open route ends in an orbit of its last waypoint (FixedWingAutopilot)
            orbit = LOITER_RADIUS_FACTOR * turn_radius
            room = float(distance_inside(the_map, route.points_ne[-1])[0])
            if room < orbit + margin_m:
                raise ConfigError(
                    f"route {route.name!r}: a fixed-wing orbits the last waypoint ({len(route.points_ne) - 1}) of an open "
                    f"route at {orbit:.0f} m radius; it is only {room:.0f} m inside map {the_map.name!r}, needs "
                    f"{orbit + margin_m:.0f} m (move it inwards or close the route)"
                )
        start = start_on_path(path, the_map, speed if spec.kind == "fixed_wing" else None)
        terrain = TerrainGrid(the_map) if the_map.has_dem else None
        if on_ground:  # resting on its gear on the ground the truth's height above ground is measured from
            n, e = path.points_ned[0, :2]
            ground = start.terrain_height_m if terrain is None else terrain(float(n), float(e))
            start = dataclasses.replace(start, height_m=ground + MULTIROTOR_REST_HEIGHT_M[spec.name], terrain_height_m=ground)
        plane = Aircraft(aircraft, start, dt=dt, wind=wind, seed=seed, terrain_height=terrain, per_motor=per_motor)
        if autopilot_hz is None:  # the whole-step rate nearest the 50 Hz the gains were tuned at
            autopilot_hz = 1.0 / (plane.dt * max(1, round(1.0 / (AUTOPILOT_HZ * plane.dt))))
        pilot = make_autopilot(spec, path, plane.trim, speed_mps=speed, rate_hz=autopilot_hz)
        return cls(plane, pilot, the_map.frame, nav_source=nav_source)


class TerrainGrid:
    """The map's DEM resampled once on a regular north/east grid, for the per-step
    height-above-ground of the truth (a direct DEM lookup goes through two CRS transforms,
    ~0.4 ms; this is a bilinear lookup in scalar math). Off the map it clamps to the edge."""

    def __init__(self, ortho_map: OrthoMap, spacing_m: float = 1.0) -> None:
        self.spacing = positive(spacing_m, "terrain.spacing_m", ConfigError)
        n0, n1, e0, e1 = ortho_map.bounds_ne
        self.n0, self.e0 = n0, e0
        north = np.arange(n0, n1 + spacing_m, spacing_m)
        east = np.arange(e0, e1 + spacing_m, spacing_m)
        nn, ee = np.meshgrid(north, east, indexing="ij")
        self._z = np.asarray(ortho_map.ground_height(nn, ee), dtype=np.float64)
        self._last_i, self._last_j = len(north) - 2, len(east) - 2

    def __call__(self, north: float, east: float) -> float:
        x = (north - self.n0) / self.spacing
        y = (east - self.e0) / self.spacing
        i = min(max(int(math.floor(x)), 0), self._last_i)
        j = min(max(int(math.floor(y)), 0), self._last_j)
        u = min(max(x - i, 0.0), 1.0)
        v = min(max(y - j, 0.0), 1.0)
        z = self._z.item
        return (1 - u) * ((1 - v) * z(i, j) + v * z(i, j + 1)) + u * ((1 - v) * z(i + 1, j) + v * z(i + 1, j + 1))


def start_on_path(path: FlightPath, ortho_map: OrthoMap, airspeed_mps: float | None) -> StartState:
    """A start state at the path's first point, heading along its first segment."""
    n, e, d, tn, te, _ = path.point_at(0.0)
    lat, lon, h = ortho_map.frame.ned_to_geodetic([n, e, d]).tolist()
    return StartState(
        lat_deg=lat,
        lon_deg=lon,
        height_m=h,
        heading_rad=math.atan2(te, tn),
        airspeed_mps=airspeed_mps,
        terrain_height_m=float(ortho_map.ground_height(n, e)),
    )


@dataclass(frozen=True)
class FlightResult:
    truth: list[TruthState]
    sim: FlightSim


def fly(route: Route, duration_s: float, ortho_map: OrthoMap | str = "autzen", *, sample_every: int = 1, **options) -> FlightResult:
    """Fly `route` for `duration_s` seconds (options as `FlightSim.from_route`) and return the
    truth after every `sample_every`-th JSBSim step, with the sim for inspection."""
    sim = FlightSim.from_route(route, ortho_map, **options)
    return FlightResult(sim.run(duration_s, sample_every), sim)
