"""A JSBSim aircraft, headless and silent, with its true state in SI and the scenario frame.

JSBSim runs in imperial units and in a local-level frame that moves with the vehicle; this
wrapper is the boundary: it converts through `sim.units` and maps JSBSim's ECEF position,
ECEF velocity and attitude (Euler angles in the vehicle's geodetic NED, composed with that
NED's rotation into ECEF) into the scenario's fixed NED frame with one constant rotation
(`LocalFrame.ecef_to_ned_rotation`), so positions, velocities and attitudes are exact in that
frame rather than in the vehicle's own tangent plane.

Silence: JSBSim prints a banner, XML echoes and (for F450) configuration warnings, and some
models write CSV files into the working directory. A custom `FGLogger` routes all console
text to the `sim.jsbsim` logger at DEBUG level, and every declared output is redirected to
the null device before the first `run_ic()`.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Callable
from dataclasses import dataclass

import jsbsim
import numpy as np

from orthonav.nav.errors import ConfigError, SimError
from orthonav.nav.geo import LocalFrame, ned_to_ecef_quat
from orthonav.nav.messages import TruthState, trusted
from orthonav.nav.rotation import dcm_to_quat, quat_from_euler_floats, quat_multiply_floats, quat_normalize_floats
from orthonav.nav.validate import finite, non_negative, positive
from orthonav.sim.autopilot import ControlCommand, ControlTrim, G
from orthonav.sim.units import M_PER_FT
from orthonav.sim.wind import Wind

_LOG = logging.getLogger("orthonav.sim.jsbsim")


@dataclass(frozen=True)
class VehicleSpec:
    """What the rest of the simulator needs to know about a JSBSim model."""

    name: str
    kind: str  # "fixed_wing" or "multirotor"
    cruise_airspeed_mps: float  # default start/hold speed (multirotor: horizontal cruise)
    max_bank_rad: float  # bank (fixed-wing) or tilt (multirotor) the autopilot may command

    def min_turn_radius_m(self, speed_mps: float | None = None) -> float:
        """Radius of a coordinated turn at `max_bank_rad` (fixed-wing); 0 for a multirotor."""
        if self.kind != "fixed_wing":
            return 0.0
        v = self.cruise_airspeed_mps if speed_mps is None else speed_mps
        return v * v / (G * math.tan(self.max_bank_rad))


VEHICLES: dict[str, VehicleSpec] = {
    "J3Cub": VehicleSpec("J3Cub", "fixed_wing", 25.0, math.radians(30.0)),
    "c172x": VehicleSpec("c172x", "fixed_wing", 33.0, math.radians(35.0)),
    "F450": VehicleSpec("F450", "multirotor", 8.0, math.radians(20.0)),
}
# Collective whose thrust equals the weight with the rotors at steady speed (measured: the
# specific force at 0.41 / 0.412 is 9.76 / 9.84 m/s² against g = 9.80 m/s² at 44°N, 120 m
# AGL); the altitude loop's integrator trims the rest.
MULTIROTOR_HOVER_THROTTLE: dict[str, float] = {"F450": 0.411}
# Per-motor inputs of the multirotors an external flight controller can fly motor by motor
# (`Aircraft(..., per_motor=True)`), in JSBSim's engine order. F450's FlightControl.xml sums
# these "external" commands into each ESC after its own mixer; with its rate loops disengaged
# (fcs/ScasEngage 0) and no collective (fcs/throttle-cmd-norm 0) the mixer adds exactly zero,
# so each input drives its ESC actuator (0..1) alone -- the model's own hook, no file changed.
# F450 order: 0 front right, 1 aft left, 2 front left, 3 aft right: ArduCopter's frame X motors
# 1..4; engines 0 and 1 turn counter-clockwise seen from above, 2 and 3 clockwise (measured by
# tests/sim/test_ardupilot_copter.py: more thrust on 0 and 1 yaws the nose right), as frame X's.
MOTOR_INPUTS: dict[str, tuple[str, ...]] = {
    "F450": ("fcs/cmdFR_ext_nd", "fcs/cmdAL_ext_nd", "fcs/cmdFL_ext_nd", "fcs/cmdAR_ext_nd"),
}
# Height of the CG above flat terrain with the multirotor resting on its gear (m; measured: F450
# settles at 0.1507 m, its contact points 0.1524 m below the CG). A per-motor multirotor started
# at most GROUND_START_MARGIN_M above that starts on the ground with its rotors stopped.
MULTIROTOR_REST_HEIGHT_M: dict[str, float] = {"F450": 0.151}
GROUND_START_MARGIN_M = 0.1
DEFAULT_AIRCRAFT = "J3Cub"
# 200 Hz: the IMU samples exactly once per JSBSim step (DESIGN.md: IMU 200 Hz).
DEFAULT_DT = 1.0 / 200.0


def vehicle_spec(name: str) -> VehicleSpec:
    """The spec of a supported aircraft, or ConfigError listing the valid names."""
    if name not in VEHICLES:
        raise ConfigError(f"aircraft.name: unknown aircraft {name!r}; expected one of {sorted(VEHICLES)}")
    return VEHICLES[name]


@dataclass(frozen=True)
class MotorCommand:
    """One normalised command per motor in [0, 1] (0 = stopped), in the JSBSim model's engine
    order (`MOTOR_INPUTS`): an external flight controller's mixer output, e.g. ArduCopter's."""

    throttles: tuple[float, ...]

    def __post_init__(self) -> None:
        values = tuple(float(v) for v in self.throttles)
        bad = [(i, v) for i, v in enumerate(values) if not 0.0 <= v <= 1.0]  # NaN fails too
        if bad:
            raise SimError(f"MotorCommand.throttles: motor commands must be in [0, 1], got {bad} (index, value)")
        object.__setattr__(self, "throttles", values)


@dataclass(frozen=True)
class StartState:
    """Where and how the aircraft starts: WGS84 geodetic latitude/longitude (deg), height above
    the ellipsoid (m), true heading (rad from north), true airspeed (m/s; None = the vehicle's
    cruise speed, ignored for a multirotor, which starts in hover), and the terrain height
    above the ellipsoid (m) JSBSim uses for ground contact and AGL."""

    lat_deg: float
    lon_deg: float
    height_m: float
    heading_rad: float = 0.0
    airspeed_mps: float | None = None
    terrain_height_m: float = 0.0

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "height_m", "heading_rad", "terrain_height_m"):
            object.__setattr__(self, name, finite(getattr(self, name), f"start.{name}", ConfigError))
        if not -90.0 < self.lat_deg < 90.0:
            raise ConfigError(f"start.lat_deg: expected a latitude in (-90, 90), got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 360.0:
            raise ConfigError(f"start.lon_deg: expected a longitude in [-180, 360], got {self.lon_deg}")
        if self.airspeed_mps is not None:
            object.__setattr__(self, "airspeed_mps", non_negative(self.airspeed_mps, "start.airspeed_mps", ConfigError))
        if self.height_m <= self.terrain_height_m:
            raise ConfigError(
                f"start.height_m: {self.height_m} m is not above the terrain ({self.terrain_height_m} m); "
                "orthonav starts airborne"
            )


class _JSBSimLog(jsbsim.FGLogger):
    """Routes JSBSim's console output to Python logging (nothing reaches stdout/stderr)."""

    def __init__(self) -> None:
        super().__init__()
        self.buf: list[str] = []

    def set_level(self, level) -> None:
        self.buf = []

    def file_location(self, filename, line) -> None:
        pass

    def format(self, fmt) -> None:
        pass

    def message(self, msg) -> None:
        self.buf.append(msg)

    def flush(self) -> None:
        text, self.buf = "".join(self.buf).strip(), []
        if text:
            _LOG.debug(text)


def _quiet_fdm() -> tuple[jsbsim.FGFDMExec, _JSBSimLog]:
    """A new FDM with console output routed to logging; keep the logger alive with it."""
    # The logger is thread-local in JSBSim: install it in the calling thread every time.
    logger = _JSBSimLog()
    jsbsim.set_logger(logger)
    jsbsim.FGJSBBase().debug_lvl = 0
    fdm = jsbsim.FGFDMExec(None)
    fdm.set_debug_level(0)
    return fdm, logger


# Properties read for the truth state, in the order `state()` unpacks them.
_STATE_PROPS = (
    "position/ecef-x-ft", "position/ecef-y-ft", "position/ecef-z-ft",
    "velocities/ecef-x-fps", "velocities/ecef-y-fps", "velocities/ecef-z-fps",
    "velocities/pi-rad_sec", "velocities/qi-rad_sec", "velocities/ri-rad_sec",
    "forces/fbx-total-lbs", "forces/fby-total-lbs", "forces/fbz-total-lbs", "inertia/mass-slugs",
    "position/lat-geod-deg", "position/long-gc-deg", "position/geod-alt-ft", "velocities/vt-fps",
    "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
)
# Properties `apply()` sets, in ControlCommand's order.
_CONTROL_PROPS = ("fcs/aileron-cmd-norm", "fcs/elevator-cmd-norm", "fcs/rudder-cmd-norm", "fcs/throttle-cmd-norm")


@dataclass(frozen=True)
class _FrameConstants:
    """What `Aircraft.state` needs of a frame, as Python floats for scalar math."""

    frame: LocalFrame
    rot: tuple[float, ...]  # ECEF -> frame NED, row-major 3x3
    origin: tuple[float, float, float]  # frame origin in ECEF, m
    quat: tuple[float, float, float, float]  # of `rot`


class Aircraft:
    """One JSBSim vehicle, started trimmed (fixed-wing) or in hover (multirotor).

    `dt` is the JSBSim step (default 1/200 s, so a 200 Hz IMU samples every step).
    `terrain_height` optionally maps (north, east) in `frame` to the terrain height above the
    ellipsoid for `height_agl_m` (e.g. `OrthoMap.ground_height` over a DEM); by default the
    terrain is flat at `start.terrain_height_m`.

    `per_motor=True` (a multirotor in `MOTOR_INPUTS`) hands the motors to an external flight
    controller: JSBSim's own rate loops and mixer are off and `apply` takes a `MotorCommand`.
    Airborne it starts with every rotor at the hover command; started on its gear (`start` at
    most `GROUND_START_MARGIN_M` above `MULTIROTOR_REST_HEIGHT_M`) it starts with them stopped,
    as a disarmed vehicle on the ground.
    """

    def __init__(
        self,
        name: str = DEFAULT_AIRCRAFT,
        start: StartState | None = None,
        *,
        dt: float = DEFAULT_DT,
        wind: Wind | None = None,
        seed: int = 0,
        terrain_height: Callable[[float, float], float] | None = None,
        per_motor: bool = False,
    ) -> None:
        self.spec = vehicle_spec(name)
        if not isinstance(per_motor, bool):
            raise ConfigError(f"aircraft.per_motor: expected True or False, got {per_motor!r}")
        if per_motor and name not in MOTOR_INPUTS:
            raise ConfigError(f"aircraft.per_motor: {name!r} has no per-motor inputs; expected one of {sorted(MOTOR_INPUTS)}")
        self.per_motor = per_motor
        if not isinstance(start, StartState):
            raise ConfigError(f"aircraft.start: expected a StartState, got {type(start).__name__}")
        dt = positive(dt, "aircraft.dt", ConfigError)
        if dt > 0.05:
            raise ConfigError(f"aircraft.dt: expected a JSBSim step of at most 0.05 s, got {dt}")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or not 0 <= seed < 2**31:
            raise ConfigError(f"aircraft.seed: expected an integer in [0, 2^31), got {seed!r}")
        self.start = start
        self.wind = wind if wind is not None else Wind()
        if not isinstance(self.wind, Wind):
            raise ConfigError(f"aircraft.wind: expected a sim.wind.Wind, got {type(wind).__name__}")
        self.dt = dt
        self._terrain = terrain_height
        self._fdm, self._logger = self._load(name, dt, int(seed))
        self.trim = self._initialise()
        # Bound node getters: half the cost of fdm[name] per read, 20 reads per step.
        nodes = self._fdm.get_property_manager()
        self._state_getters = tuple(nodes.get_node(k).get_double_value for k in _STATE_PROPS)
        self._control_setters = tuple(nodes.get_node(k).set_double_value for k in _CONTROL_PROPS)
        self._motor_setters = tuple(nodes.get_node(k).set_double_value for k in MOTOR_INPUTS[name]) if per_motor else ()
        self._frame_cache: _FrameConstants | None = None

    # -- set-up ----------------------------------------------------------------------------
    @staticmethod
    def _load(name: str, dt: float, seed: int) -> tuple[jsbsim.FGFDMExec, _JSBSimLog]:
        fdm, logger = _quiet_fdm()
        if not fdm.load_model(name):
            raise SimError(f"aircraft.name: JSBSim could not load model {name!r}")
        n = 0
        while fdm.get_output_filename(n):  # no CSV or socket output anywhere
            fdm.set_output_filename(n, os.devnull)
            n += 1
        # ... and none written at all: formatting c172x's declared outputs for the null device
        # still cost a third of its JSBSim step.
        fdm.disable_output()
        fdm.set_dt(dt)
        fdm["simulation/randomseed"] = seed
        return fdm, logger

    def _velocity_ics(self, airspeed: float) -> dict[str, float]:
        """Ground velocity and horizontal wind as JSBSim initial conditions.

        JSBSim's trim resets the atmosphere's wind to the IC's, so the wind must go in the IC.
        Setting the ground velocity (air velocity along the heading + wind) first and the wind
        second is the order in which the IC keeps both as given (vw-dir is the direction the
        wind blows towards); the trim then holds `airspeed` with zero sideslip."""
        w, h = self.wind, self.start.heading_rad
        return {
            "ic/vn-fps": (airspeed * math.cos(h) + w.north_mps) / M_PER_FT,
            "ic/ve-fps": (airspeed * math.sin(h) + w.east_mps) / M_PER_FT,
            "ic/vd-fps": 0.0,
            "ic/vw-mag-fps": math.hypot(w.north_mps, w.east_mps) / M_PER_FT,
            "ic/vw-dir-deg": math.degrees(math.atan2(w.east_mps, w.north_mps)),
        }

    def _apply_turbulence(self) -> None:
        """Vertical wind and turbulence, set after the trim (JSBSim's IC has no vertical wind;
        the trim is for the steady horizontal wind, which the IC carries)."""
        w, fdm = self.wind, self._fdm
        fdm["atmosphere/wind-down-fps"] = w.down_mps / M_PER_FT
        if w.turbulence == "none":
            fdm["atmosphere/turb-type"] = 0
        else:
            fdm["atmosphere/turb-type"] = 3  # ttMilspec (MIL-F-8785C / MIL-HDBK-1797)
            fdm["atmosphere/turbulence/milspec/severity"] = w.severity_index
            fdm["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] = w.w20_mps / M_PER_FT

    def _initialise(self) -> ControlTrim:
        s, fdm, fixed_wing = self.start, self._fdm, self.spec.kind == "fixed_wing"
        speed = (s.airspeed_mps if s.airspeed_mps is not None else self.spec.cruise_airspeed_mps) if fixed_wing else 0.0
        ics = {
            "ic/lat-geod-deg": s.lat_deg,
            "ic/long-gc-deg": s.lon_deg,
            "ic/h-sl-ft": s.height_m / M_PER_FT,
            "ic/terrain-elevation-ft": s.terrain_height_m / M_PER_FT,
            "ic/psi-true-rad": s.heading_rad,
            **self._velocity_ics(speed),
        }
        for key, value in ics.items():
            fdm[key] = value
        fdm.run_ic()
        fdm.get_propulsion().init_running(-1)
        if not fixed_wing:
            # JSBSim cannot trim the quadcopter. Engage its rate SCAS, spin the motors up at
            # the hover collective for 1 s, then re-apply the initial conditions: run_ic()
            # keeps the rotor speeds, so the vehicle starts at the requested state with
            # hover thrust (and a valid specific force) at t = 0.
            throttle = MULTIROTOR_HOVER_THROTTLE[self.spec.name]
            if self.per_motor:
                # Rate loops off, no collective: the mixer adds zero and the motor inputs alone
                # drive the ESCs (see MOTOR_INPUTS). On the ground the rotors stay stopped.
                fdm["fcs/ScasEngage"] = 0.0
                fdm["fcs/throttle-cmd-norm"] = 0.0
                on_ground = s.height_m - s.terrain_height_m <= MULTIROTOR_REST_HEIGHT_M[self.spec.name] + GROUND_START_MARGIN_M
                for key in MOTOR_INPUTS[self.spec.name]:
                    fdm[key] = 0.0 if on_ground else throttle
            else:
                fdm["fcs/ScasEngage"] = 1.0
                fdm["fcs/throttle-cmd-norm"] = throttle
            for _ in range(round(1.0 / self.dt)):
                fdm.run()
            fdm.run_ic()
            fdm.set_sim_time(0.0)
            self._apply_turbulence()
            return ControlTrim(throttle=throttle)
        try:
            fdm.do_trim(1)  # tFull
        except jsbsim.TrimFailureError as exc:
            raise SimError(
                f"aircraft: JSBSim could not trim {self.spec.name} at {speed:.1f} m/s, "
                f"{s.height_m - s.terrain_height_m:.0f} m above the terrain ({exc})"
            ) from None
        self._apply_turbulence()
        return ControlTrim(
            throttle=fdm["fcs/throttle-cmd-norm"],
            aileron=fdm["fcs/aileron-cmd-norm"],
            elevator=fdm["fcs/elevator-cmd-norm"],
            rudder=fdm["fcs/rudder-cmd-norm"],
            pitch_rad=fdm["attitude/theta-rad"],
        )

    # -- stepping ----------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Simulated time since the start (s)."""
        return self._fdm.get_sim_time()

    def apply(self, cmd: ControlCommand | MotorCommand) -> None:
        """Set the normalised control inputs (multirotor: stick = body-rate reference, 0.75 rad/s
        per unit; throttle = collective), or with `per_motor` one command per motor."""
        if self.per_motor:
            if not isinstance(cmd, MotorCommand):
                raise SimError(f"aircraft: {self.spec.name} is flown per motor (per_motor=True): apply a MotorCommand, "
                               f"not a {type(cmd).__name__}")
            if len(cmd.throttles) != len(self._motor_setters):
                raise SimError(f"aircraft: {self.spec.name} has {len(self._motor_setters)} motors, "
                               f"the MotorCommand has {len(cmd.throttles)}")
            for set_motor, value in zip(self._motor_setters, cmd.throttles):
                set_motor(value)
            return
        if isinstance(cmd, MotorCommand):
            raise SimError(f"aircraft: a MotorCommand needs Aircraft({self.spec.name!r}, ..., per_motor=True)")
        aileron, elevator, rudder, throttle = self._control_setters
        aileron(cmd.aileron)
        elevator(cmd.elevator)
        rudder(cmd.rudder)
        throttle(cmd.throttle)

    def step(self, n: int = 1) -> None:
        """Advance `n` JSBSim steps of `dt`."""
        run = self._fdm.run
        for _ in range(n):
            if not run():
                raise SimError(f"aircraft: JSBSim stopped at t={self.t:.3f} s")

    # -- truth -------------------------------------------------------------------------------
    def _frame_constants(self, frame: LocalFrame) -> _FrameConstants:
        cache = self._frame_cache
        if cache is None or cache.frame is not frame:
            rot = frame.ecef_to_ned_rotation
            cache = _FrameConstants(frame, tuple(rot.ravel().tolist()), tuple(frame.origin_ecef_m.tolist()),
                                    tuple(dcm_to_quat(rot).tolist()))
            self._frame_cache = cache
        return cache

    def state(self, frame: LocalFrame) -> TruthState:
        """The true state now, in SI and in `frame` (see module docstring).

        `specific_force` is the non-gravitational force over mass at the CG — what an ideal
        accelerometer there measures — as JSBSim applied it over the step just taken;
        `angular_rate` is the inertial body rate after the step."""
        # Scalar float math throughout: numpy's per-call overhead on 3-vectors and 3x3s was
        # most of the cost of a step.
        c = self._frame_constants(frame)
        fdm = self._fdm
        values = [get() for get in self._state_getters]
        if not math.isfinite(sum(values)):  # one sum catches any NaN/inf; then say which
            bad = [k for k, v in zip(_STATE_PROPS, values) if not math.isfinite(v)]
            raise SimError(f"aircraft: JSBSim state is not finite at t={fdm.get_sim_time():.3f} s: {bad}")
        (x, y, z, vx, vy, vz, p, q, r, fx, fy, fz, mass, lat, lon, alt_ft, vt, phi, theta, psi) = values
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = c.rot
        ox, oy, oz = c.origin
        x, y, z = x * M_PER_FT - ox, y * M_PER_FT - oy, z * M_PER_FT - oz
        north, east = r00 * x + r01 * y + r02 * z, r10 * x + r11 * y + r12 * z
        pos = np.array((north, east, r20 * x + r21 * y + r22 * z))
        vx, vy, vz = vx * M_PER_FT, vy * M_PER_FT, vz * M_PER_FT
        vel = np.array((r00 * vx + r01 * vy + r02 * vz, r10 * vx + r11 * vy + r12 * vz, r20 * vx + r21 * vy + r22 * vz))
        # JSBSim's Euler angles are relative to the geodetic NED axes at the vehicle:
        # body -> vehicle NED -> ECEF -> frame NED.
        q_vehicle_ned = quat_multiply_floats(c.quat, ned_to_ecef_quat(lat, lon))
        attitude = quat_normalize_floats(quat_multiply_floats(q_vehicle_ned, quat_from_euler_floats(phi, theta, psi)))
        height = alt_ft * M_PER_FT
        ground = self.start.terrain_height_m if self._terrain is None else float(self._terrain(north, east))
        k = M_PER_FT / mass
        return trusted(
            TruthState,
            t=fdm.get_sim_time(),
            position_ned=pos,
            velocity_ned=vel,
            attitude=attitude,
            angular_rate=np.array((p, q, r)),
            specific_force=np.array((fx * k, fy * k, fz * k)),
            lat_deg=lat,
            lon_deg=lon,
            height_m=height,
            height_agl_m=height - ground,
            airspeed_mps=vt * M_PER_FT,
            extra={},
        )

    def property(self, name: str) -> float:
        """Raw JSBSim property (imperial units; for diagnostics and tests, not for SI code)."""
        return self._fdm.get_property_value(name)

