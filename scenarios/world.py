"""Build the components of a run from a validated `Scenario`.

`build_world` opens the maps once (the navigation map, and the map the camera renders from:
a second raster, and/or an appearance-shifted copy) and turns each schema section into the
component's own config. The runner then asks the `World` for fresh stateful components
(flight, sensors, estimators, fix source), so nothing here holds run state.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from orthonav import matcher as matcher_registry
from orthonav.matcher.localizer import Localizer, LocalizerConfig
from orthonav.matcher.relocalize import RelocalizerConfig
from orthonav.nav.camera import PinholeCamera
from orthonav.nav.errors import ConfigError
from orthonav.nav.estimators import Estimator, EstimatorConfig, GpsInit, PriorInit, earth_rate_ned, make_estimator
from orthonav.nav.maps import load_map
from orthonav.nav.messages import TruthState
from orthonav.nav.orthomap import OrthoMap
from orthonav.nav.rng import rng_for
from orthonav.nav.rotation import quat_from_euler, quat_multiply
from orthonav.scenarios.fix_source import FaultInjector, FixSource, MatcherFixSource, OracleFixSource, RelocalizationPolicy
from orthonav.scenarios.schema import LawnmowerRoute, RacetrackRoute, Scenario, WaypointRoute, effects_config
from orthonav.sim.aircraft import vehicle_spec
from orthonav.sim.ardupilot_json import COPTER_DT
from orthonav.sim.camera import CameraConfig, CameraRenderer
from orthonav.sim.flight import FlightSim, NavSource
from orthonav.sim.routes import Route, lawnmower, racetrack
from orthonav.sim.sensors import BaroConfig, GpsConfig, HeadingConfig, ImuConfig
from orthonav.sim.wind import Wind

# The estimators fuse this long behind the newest IMU sample beyond the largest fix latency,
# so a fix arriving within one physics step of its arrival time is still in time.
LATENCY_MARGIN_S = 0.02


@dataclass
class World:
    """Everything static a run needs; `flight()`, `estimator()` etc. make fresh components."""

    scenario: Scenario
    nav_map: OrthoMap
    render_map: OrthoMap
    route: Route
    camera: PinholeCamera
    camera_config: CameraConfig
    imu: ImuConfig
    gps: GpsConfig
    baro: BaroConfig | None
    heading: HeadingConfig | None
    wind: Wind | None
    denial: list[tuple[float, float]]

    @property
    def kind(self) -> str:
        return vehicle_spec(self.scenario.vehicle.aircraft).kind

    def compass_bias_at(self, t: float) -> float:
        """The simulated compass bias at `t` (rad; 0 without a compass): scoring only."""
        return self.heading.bias_at(t) if self.heading is not None else 0.0

    @property
    def arducopter(self) -> bool:
        """ArduCopter flies this multirotor (`[autopilot] kind = "ardupilot"`)."""
        return self.scenario.autopilot.kind == "ardupilot" and self.kind == "multirotor"

    def flight(self, nav_source: NavSource | None = None) -> FlightSim:
        """The aircraft at the route's start and its built-in autopilot. For ArduCopter the
        multirotor is flown per motor, starts on its gear under the route's first point and
        steps at the 1200 Hz ArduCopter's servo frames come at (`COPTER_DT`; the sensors keep
        their own rates); anything else starts in the air at the default step."""
        v = self.scenario.vehicle
        external = dict(dt=COPTER_DT, per_motor=True, on_ground=True) if self.arducopter else {}
        return FlightSim.from_route(self.route, self.nav_map, aircraft=v.aircraft, speed_mps=v.speed_mps, wind=self.wind,
                                    seed=self.scenario.seed, nav_source=nav_source, **external)

    def renderer(self) -> CameraRenderer:
        return CameraRenderer(self.render_map, self.camera, self.camera_config, seed=self.scenario.seed)

    def faults(self) -> FaultInjector:
        s = self.scenario
        return FaultInjector(s.faults, s.seed, s.duration_s, s.dropout_windows())

    def fix_latency_max_s(self) -> float:
        f = self.scenario.faults
        return self.scenario.fix_source.latency_s + f.extra_latency_s + f.latency_jitter_s

    def estimator_config(self, truth0: TruthState) -> EstimatorConfig:
        """The estimators' configuration; with `init = "prior"` the prior is the truth at the
        start plus an error drawn from the stated sigmas (stream "estimator.init")."""
        e = self.scenario.estimator
        latency = e.max_latency_s if e.max_latency_s is not None else self.fix_latency_max_s() + LATENCY_MARGIN_S
        init = e.gps_init.build(GpsInit) if e.init == "gps" else self._drawn_prior(truth0)
        rate = earth_rate_ned(self.nav_map.frame.lat0_deg) if e.earth_rate else (0.0, 0.0, 0.0)
        return e.config(self.imu.noise, init, latency, rate)

    def _drawn_prior(self, truth: TruthState) -> PriorInit:
        p = self.scenario.estimator.prior
        z = rng_for(self.scenario.seed, "estimator.init").standard_normal(9)
        att = np.asarray(p.attitude_sigma_rad)
        pos_sigma = np.broadcast_to(np.asarray(p.position_sigma_m, float), (3,))
        position = truth.position_ned + z[0:3] * pos_sigma
        if p.horizontal_offset_m is not None:  # a kidnapped start: this far off, in this direction
            bearing = (math.radians(p.offset_bearing_deg) if p.offset_bearing_deg is not None
                       else float(rng_for(self.scenario.seed, "estimator.init.offset").uniform(0.0, 2.0 * math.pi)))
            position[:2] = truth.position_ned[:2] + p.horizontal_offset_m * np.array([math.cos(bearing), math.sin(bearing)])
        # attitude error: roll/pitch about the body axes, yaw about down (small angles)
        d_att = z[6:9] * att
        if p.heading_offset_deg is not None:
            d_att[2] = 0.0
        attitude = quat_multiply(truth.attitude, quat_from_euler(*d_att))
        if p.heading_offset_deg is not None:  # a confidently wrong heading: turned about down, exactly this far
            attitude = quat_multiply(quat_from_euler(0.0, 0.0, math.radians(p.heading_offset_deg)), attitude)
        return PriorInit(position, truth.velocity_ned + z[3:6] * p.velocity_sigma_mps,
                         attitude, pos_sigma, p.velocity_sigma_mps, att, t=truth.t)

    def estimator(self, config: EstimatorConfig) -> Estimator:
        e = self.scenario.estimator
        return make_estimator(e.name, config, e.gtsam_config())

    def fix_source(self) -> FixSource:
        s = self.scenario
        if s.fix_source.kind == "oracle":
            o = s.fix_source.oracle
            return OracleFixSource(o.sigma_horizontal_m, o.sigma_vertical_m, o.reported_sigma_scale, s.fix_source.latency_s,
                                   self.camera, self.nav_map, s.seed, sigma_yaw_rad=math.radians(o.sigma_yaw_deg))
        m = s.matcher
        opts = dict(m.options)
        if m.name == "litesam":
            opts.update(weights=m.weights, precision=m.precision or "fp32", max_size=m.input_size, seed=s.seed)
        if m.num_threads is not None:
            opts["num_threads"] = m.num_threads
        the_matcher = matcher_registry.load(m.registry_name, **opts)
        config = m.localizer.build(LocalizerConfig, latency_s=s.fix_source.latency_s)
        search = s.relocalization.search.build(RelocalizerConfig)
        return MatcherFixSource(Localizer(the_matcher, config, search), self.camera, self.nav_map)

    def relocalization(self) -> RelocalizationPolicy | None:
        """The runner's relocalization policy (None when off or without a matcher fix source)."""
        s = self.scenario
        if not s.relocalization.enabled or s.fix_source.kind != "matcher":
            return None
        return RelocalizationPolicy(s.relocalization.search_sigma_m, s.estimator.fix_timeout_s)


def _route(scenario: Scenario, ortho: OrthoMap) -> Route:
    r = scenario.route
    heights = {k: (np.asarray(v, float) if isinstance(v, list) else v) for k, v in r.heights().items()}
    if isinstance(r, RacetrackRoute):
        return racetrack(r.center_ne, r.length_m, r.turn_radius_m, math.radians(r.heading_deg), name=scenario.name, **heights)
    if isinstance(r, LawnmowerRoute):
        return lawnmower(r.center_ne, r.width_m, r.length_m, r.spacing_m, math.radians(r.heading_deg), name=scenario.name,
                         **heights)
    assert isinstance(r, WaypointRoute)
    if r.points_ne is not None:
        return Route.from_ne(r.points_ne, closed=r.closed, name=scenario.name, **heights)
    return Route.from_latlon(r.latlon_deg, ortho.frame, closed=r.closed, name=scenario.name, **heights)


def _render_map(scenario: Scenario, nav_map: OrthoMap) -> OrthoMap:
    """The map the camera sees: another raster of the area (in the navigation map's frame),
    and/or the appearance shift applied once to the whole image (stream "map.appearance")."""
    m = scenario.map
    base = nav_map
    if m.render is not None:
        base = load_map(m.render, origin=nav_map.frame).on_terrain_of(nav_map)
    shift = effects_config(scenario.faults.appearance_shift)
    if shift.active:
        base = base.with_image(shift.apply(base.rgb, rng_for(scenario.seed, "map.appearance")))
    return base


def build_world(scenario: Scenario) -> World:
    """Open the maps and build every component's config (see the module docstring)."""
    if not isinstance(scenario, Scenario):
        raise ConfigError(f"scenario: expected a scenarios.schema.Scenario, got {type(scenario).__name__}")
    nav_map = load_map(scenario.map.name)
    sensors, cam, faults = scenario.sensors, scenario.camera, scenario.faults
    effects = effects_config(cam.effects)
    if faults.clouds > 0:
        effects = dataclasses.replace(effects, clouds=dataclasses.replace(effects.clouds, coverage=faults.clouds))
    denial = scenario.denial_windows()
    return World(
        scenario=scenario,
        nav_map=nav_map,
        render_map=_render_map(scenario, nav_map),
        route=_route(scenario, nav_map),
        camera=cam.build(PinholeCamera),
        camera_config=cam.build(CameraConfig, effects=effects),
        imu=ImuConfig(sensors.imu.imu_noise(), sensors.imu.rate_hz),
        gps=sensors.gps.build(GpsConfig, denial=tuple(denial)),
        baro=sensors.baro.build(BaroConfig) if sensors.baro.enabled else None,
        heading=sensors.heading.build(HeadingConfig) if sensors.heading.enabled else None,
        wind=scenario.vehicle.wind.build(Wind) if scenario.vehicle.wind is not None else None,
        denial=denial,
    )
