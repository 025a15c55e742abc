"""Our waypoint autopilot: L1 guidance for fixed-wings, a cascaded controller for multirotors.

The autopilot sees the vehicle only through a `NavInput` (position, velocity, attitude, body
rates, optionally airspeed) — truth today, the navigation estimate once GPS is denied — and
returns a `ControlCommand` the aircraft wrapper applies. It never reads JSBSim, so the same
code closes the loop on an estimator's output.

Fixed-wing: lateral guidance by the L1 law of Park, Deyst & How (2004): a reference point at
distance L1 ahead on the path, lateral acceleration a = 2V²/L1·sin(η), bank = atan(a/g); a
roll loop on ailerons, a yaw-rate (turn coordination) loop on the rudder, altitude -> climb
rate -> pitch -> elevator, and airspeed -> throttle (a PI pair with a climb feed-forward —
the "TECS-like" split: pitch trades height, throttle adds energy).

Multirotor (F450): position -> velocity -> acceleration -> tilt -> body-rate reference, as
stick inputs to JSBSim's rate SCAS (0.75 rad/s per unit stick), and altitude -> collective.

Gains were tuned on the JSBSim models at a 50 Hz update rate; they are per vehicle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from orthonav.nav.errors import ConfigError, MeasurementError
from orthonav.nav.messages import NavEstimate, TruthState
from orthonav.nav.rotation import euler_from_quat_floats
from orthonav.nav.validate import positive
from orthonav.sim.routes import FlightPath

if TYPE_CHECKING:
    from orthonav.sim.aircraft import VehicleSpec

G = 9.80665
# A fixed-wing at the end of an open route orbits its last waypoint at this many turn radii.
LOITER_RADIUS_FACTOR = 1.5


@dataclass(frozen=True)
class NavInput:
    """What the autopilot knows: NED position (m) and velocity (m/s) in the scenario frame,
    body->NED attitude quaternion (w, x, y, z), body FRD rates (rad/s; the gyro, which an
    autopilot has even without GPS) and, if there is a pitot, true airspeed (m/s)."""

    t: float
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    attitude: np.ndarray
    angular_rate: np.ndarray
    airspeed_mps: float | None = None

    def __post_init__(self) -> None:
        for name, size in (("position_ned", 3), ("velocity_ned", 3), ("attitude", 4), ("angular_rate", 3)):
            v = np.asarray(getattr(self, name), dtype=np.float64)
            if v.shape != (size,) or not np.isfinite(v).all():
                raise MeasurementError(f"NavInput.{name}: expected {size} finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, v)
        t = float(self.t)
        if not math.isfinite(t):
            raise MeasurementError(f"NavInput.t: expected a finite time, got {self.t!r}")
        object.__setattr__(self, "t", t)
        if self.airspeed_mps is not None and not math.isfinite(float(self.airspeed_mps)):
            raise MeasurementError(f"NavInput.airspeed_mps: expected a finite speed or None, got {self.airspeed_mps!r}")

    @classmethod
    def from_truth(cls, truth: TruthState) -> NavInput:
        """The truth as navigation input. TruthState has already checked every field, so this
        skips the re-validation (it runs at the autopilot rate)."""
        nav = object.__new__(cls)
        for name in ("t", "position_ned", "velocity_ned", "attitude", "angular_rate", "airspeed_mps"):
            object.__setattr__(nav, name, getattr(truth, name))
        return nav

    @classmethod
    def from_estimate(cls, est: NavEstimate, angular_rate, airspeed_mps: float | None = None) -> NavInput:
        """From an estimator's output plus the latest (bias-corrected) gyro reading."""
        return cls(est.t, est.position_ned, est.velocity_ned, est.attitude, angular_rate, airspeed_mps)


@dataclass(frozen=True)
class ControlCommand:
    """Normalised inputs. Fixed-wing: surfaces in [-1, 1] (JSBSim signs: +aileron rolls right,
    +elevator pitches down, +rudder yaws left), throttle in [0, 1]. Multirotor: the sticks are
    body-rate references (+aileron = +p, +elevator = +q, +rudder = +r, 0.75 rad/s per unit)
    and throttle the collective."""

    aileron: float
    elevator: float
    rudder: float
    throttle: float


@dataclass(frozen=True)
class ControlTrim:
    """Control positions and pitch at the start (feed-forward). Fixed-wing: from JSBSim's trim;
    multirotor: `throttle` is the hover collective."""

    throttle: float
    aileron: float = 0.0
    elevator: float = 0.0
    rudder: float = 0.0
    pitch_rad: float = 0.0


class Autopilot(Protocol):
    rate_hz: float
    path: FlightPath

    def update(self, nav: NavInput) -> ControlCommand: ...


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else (hi if x > hi else x)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class _Integrator:
    """A clamped integrator (anti-windup by saturation)."""

    __slots__ = ("value", "limit")

    def __init__(self, limit: float) -> None:
        self.value = 0.0
        self.limit = limit

    def add(self, x: float) -> float:
        self.value = _clip(self.value + x, -self.limit, self.limit)
        return self.value


class _PathFollower:
    """What both autopilots share: the path, the trim, the update rate and the segment hint."""

    def __init__(self, path: FlightPath, trim: ControlTrim, rate_hz: float) -> None:
        if not isinstance(path, FlightPath):
            raise ConfigError(f"autopilot.path: expected a sim.routes.FlightPath, got {type(path).__name__}")
        self.path = path
        self.trim = trim
        self.rate_hz = positive(rate_hz, "autopilot.rate_hz", ConfigError)
        self.dt = 1.0 / self.rate_hz
        self._seg: int | None = None
        self.last_cross_track_m = 0.0  # distance to the path at the last update (diagnostics)


# -- fixed-wing ------------------------------------------------------------------------------
@dataclass(frozen=True)
class FixedWingGains:
    l1_period_s: float = 14.0  # L1 period T (L1 = ζ·T·V/π)
    l1_damping: float = 0.75
    roll_kp: float = 2.5  # aileron per rad of bank error
    roll_ki: float = 0.05
    roll_kd: float = 0.1  # aileron per rad/s of roll rate
    yaw_kr: float = 0.6  # rudder per rad/s of yaw-rate error (sign per airframe below)
    rudder_sign: float = -1.0  # JSBSim light aircraft: +rudder yaws left
    height_kp: float = 0.4  # climb-rate command per m of height error (1/s)
    max_climb_mps: float = 3.0
    climb_kp: float = 0.1  # pitch per m/s of climb-rate error (rad·s/m)
    height_ki: float = 0.01  # pitch per m·s of height error
    turn_pitch: float = 1.0  # pitch feed-forward per unit of (1/cos(bank) - 1)
    pitch_kp: float = 3.0  # elevator per rad of pitch error
    pitch_kd: float = 0.3  # elevator per rad/s of pitch rate
    max_pitch_rad: float = math.radians(15.0)
    speed_kp: float = 0.08  # throttle per m/s of airspeed error
    speed_ki: float = 0.02
    climb_throttle: float = 0.05  # throttle feed-forward per m/s of commanded climb


FIXED_WING_GAINS: dict[str, FixedWingGains] = {
    "J3Cub": FixedWingGains(),
    "c172x": FixedWingGains(pitch_kp=4.0, pitch_kd=0.5),
}


class FixedWingAutopilot(_PathFollower):
    """L1 path following + altitude/airspeed hold for a fixed-wing (see module docstring)."""

    def __init__(
        self,
        path: FlightPath,
        trim: ControlTrim,
        *,
        airspeed_mps: float,
        max_bank_rad: float,
        gains: FixedWingGains = FixedWingGains(),
        rate_hz: float = 50.0,
        loiter_radius_m: float | None = None,
    ) -> None:
        super().__init__(path, trim, rate_hz)
        self.airspeed_cmd = positive(airspeed_mps, "autopilot.airspeed_mps", ConfigError)
        self.max_bank = positive(max_bank_rad, "autopilot.max_bank_rad", ConfigError)
        self.g = gains
        self.l1_ratio = gains.l1_damping * gains.l1_period_s / math.pi
        self.loiter_radius = loiter_radius_m or LOITER_RADIUS_FACTOR * airspeed_mps**2 / (G * math.tan(max_bank_rad))
        self._i_roll = _Integrator(0.3)
        self._i_height = _Integrator(math.radians(8.0))
        self._i_speed = _Integrator(0.4)

    def _guidance(self, n: float, e: float, vn: float, ve: float, speed: float) -> tuple[float, float]:
        """(bank command rad, commanded down m) from the L1 law."""
        path = self.path
        seg, s, dist = path.locate(n, e, self._seg)
        if not path.closed and s >= path.length_m - 1e-3 and self._seg is not None:
            # End of an open route: orbit its last waypoint.
            last = path.points_ned[-1]
            self.path = path = circle_path(last, self.loiter_radius, name=f"{path.name} loiter")
            seg, s, dist = path.locate(n, e, None)
        self._seg = seg
        self.last_cross_track_m = dist
        l1 = max(self.l1_ratio * speed, 1.0)
        ahead = math.sqrt(l1 * l1 - dist * dist) if dist < l1 else 0.0
        tn, te, _, _, _, _ = path.point_at(s + ahead, seg)
        down_cmd = path.point_at(s, seg)[2]
        dn, de = tn - n, te - e
        l1_eff = max(math.hypot(dn, de), 1e-3)
        eta = _wrap(math.atan2(de, dn) - math.atan2(ve, vn))
        if abs(eta) > math.pi / 2:  # target behind: turn as hard as allowed towards it
            return math.copysign(self.max_bank, eta), down_cmd
        a_lat = 2.0 * speed * speed / l1_eff * math.sin(eta)
        return _clip(math.atan(a_lat / G), -self.max_bank, self.max_bank), down_cmd

    def update(self, nav: NavInput) -> ControlCommand:
        g, dt, trim = self.g, self.dt, self.trim
        n, e, d = nav.position_ned.tolist()
        vn, ve, vd = nav.velocity_ned.tolist()
        roll, pitch, yaw = euler_from_quat_floats(*nav.attitude.tolist())
        p, q, r = nav.angular_rate.tolist()
        ground_speed = max(math.hypot(vn, ve), 1.0)
        airspeed = nav.airspeed_mps if nav.airspeed_mps is not None else ground_speed

        bank_cmd, down_cmd = self._guidance(n, e, vn, ve, ground_speed)
        roll_err = bank_cmd - roll
        aileron = trim.aileron + g.roll_kp * roll_err - g.roll_kd * p + self._i_roll.add(g.roll_ki * roll_err * dt)
        # coordinated turn: body yaw rate r = g·sin(bank)/V
        r_cmd = G * math.sin(roll) * math.cos(pitch) / max(airspeed, 1.0)
        rudder = trim.rudder + g.rudder_sign * g.yaw_kr * (r_cmd - r)

        h_err = -down_cmd + d  # commanded height - height
        climb_cmd = _clip(g.height_kp * h_err, -g.max_climb_mps, g.max_climb_mps)
        turn_ff = g.turn_pitch * (1.0 / max(math.cos(roll), 0.5) - 1.0)
        pitch_cmd = (
            trim.pitch_rad
            + g.climb_kp * (climb_cmd + vd)
            + self._i_height.add(g.height_ki * h_err * dt)
            + turn_ff
        )
        pitch_cmd = _clip(pitch_cmd, -g.max_pitch_rad, g.max_pitch_rad)
        # damp pitch rate about the rate of a level coordinated turn, q = g·sin(φ)·tan(φ)/V
        q_turn = G * math.sin(roll) * math.tan(roll) / max(airspeed, 1.0)
        elevator = trim.elevator - (g.pitch_kp * (pitch_cmd - pitch) - g.pitch_kd * (q - q_turn))

        v_err = self.airspeed_cmd - airspeed
        throttle = (
            trim.throttle
            + g.speed_kp * v_err
            + self._i_speed.add(g.speed_ki * v_err * dt)
            + g.climb_throttle * climb_cmd
        )
        return ControlCommand(
            aileron=_clip(aileron, -1.0, 1.0),
            elevator=_clip(elevator, -1.0, 1.0),
            rudder=_clip(rudder, -1.0, 1.0),
            throttle=_clip(throttle, 0.0, 1.0),
        )


# -- multirotor ------------------------------------------------------------------------------
@dataclass(frozen=True)
class MultirotorGains:
    cross_kp: float = 0.8  # lateral velocity per m of cross-track error (1/s)
    max_correction_mps: float = 3.0
    slow_down_kp: float = 0.5  # along-track speed per m to the end of an open route
    vel_kp: float = 1.2  # horizontal acceleration per m/s of velocity error (1/s)
    vel_ki: float = 0.2
    att_kp: float = 4.0  # body rate per rad of attitude error (1/s)
    yaw_kp: float = 1.5
    max_yaw_rate: float = 0.6
    height_kp: float = 1.0  # climb-rate command per m of height error (1/s)
    max_climb_mps: float = 2.0
    climb_kp: float = 0.08  # collective per m/s of climb-rate error
    climb_ki: float = 0.04
    stick_per_rad_s: float = 1.0 / 0.75  # F450 SCAS: 0.75 rad/s per unit stick


MULTIROTOR_GAINS: dict[str, MultirotorGains] = {"F450": MultirotorGains()}


class MultirotorAutopilot(_PathFollower):
    """Path following for a multirotor: velocity along the path plus a cross-track
    correction, a velocity loop producing tilt, an attitude loop producing body-rate sticks,
    and an altitude loop on the collective. The nose points along the path."""

    def __init__(
        self,
        path: FlightPath,
        trim: ControlTrim,
        *,
        speed_mps: float,
        max_tilt_rad: float,
        gains: MultirotorGains = MultirotorGains(),
        rate_hz: float = 50.0,
    ) -> None:
        super().__init__(path, trim, rate_hz)
        self.speed = positive(speed_mps, "autopilot.speed_mps", ConfigError)
        self.max_tilt = positive(max_tilt_rad, "autopilot.max_tilt_rad", ConfigError)
        self.g = gains
        self._i_vn = _Integrator(2.0)
        self._i_ve = _Integrator(2.0)
        self._i_climb = _Integrator(0.15)

    def update(self, nav: NavInput) -> ControlCommand:
        g, dt, path = self.g, self.dt, self.path
        n, e, d = nav.position_ned.tolist()
        vn, ve, vd = nav.velocity_ned.tolist()
        roll, pitch, yaw = euler_from_quat_floats(*nav.attitude.tolist())

        seg, s, dist = path.locate(n, e, self._seg)
        self._seg = seg
        self.last_cross_track_m = dist
        cn, ce, down_cmd, tn, te, _ = path.point_at(s, seg)
        along = self.speed
        if not path.closed:
            along = min(along, g.slow_down_kp * (path.length_m - s))
        corr_n, corr_e = g.cross_kp * (cn - n), g.cross_kp * (ce - e)
        corr = math.hypot(corr_n, corr_e)
        if corr > g.max_correction_mps:
            corr_n, corr_e = corr_n * g.max_correction_mps / corr, corr_e * g.max_correction_mps / corr
        vn_cmd, ve_cmd = along * tn + corr_n, along * te + corr_e

        en, ee = vn_cmd - vn, ve_cmd - ve
        an = g.vel_kp * en + self._i_vn.add(g.vel_ki * en * dt)
        ae = g.vel_kp * ee + self._i_ve.add(g.vel_ki * ee * dt)
        yaw_cmd = math.atan2(te, tn)
        cy, sy = math.cos(yaw), math.sin(yaw)
        a_fwd, a_right = an * cy + ae * sy, -an * sy + ae * cy
        limit = math.tan(self.max_tilt)
        pitch_cmd = -math.atan(_clip(a_fwd / G, -limit, limit))
        roll_cmd = math.atan(_clip(a_right / G, -limit, limit) * math.cos(pitch_cmd))

        # attitude error -> Euler rates -> body rates
        phi_dot = g.att_kp * (roll_cmd - roll)
        theta_dot = g.att_kp * (pitch_cmd - pitch)
        psi_dot = _clip(g.yaw_kp * _wrap(yaw_cmd - yaw), -g.max_yaw_rate, g.max_yaw_rate)
        sr, cr, sp, cp = math.sin(roll), math.cos(roll), math.sin(pitch), math.cos(pitch)
        p_cmd = phi_dot - psi_dot * sp
        q_cmd = theta_dot * cr + psi_dot * sr * cp
        r_cmd = -theta_dot * sr + psi_dot * cr * cp

        h_err = -down_cmd + d
        climb_cmd = _clip(g.height_kp * h_err, -g.max_climb_mps, g.max_climb_mps)
        c_err = climb_cmd + vd
        tilt = max(cr * cp, 0.5)
        throttle = self.trim.throttle / math.sqrt(tilt) + g.climb_kp * c_err + self._i_climb.add(g.climb_ki * c_err * dt)
        k = g.stick_per_rad_s
        return ControlCommand(
            aileron=_clip(p_cmd * k, -1.0, 1.0),
            elevator=_clip(q_cmd * k, -1.0, 1.0),
            rudder=_clip(r_cmd * k, -1.0, 1.0),
            throttle=_clip(throttle, 0.0, 1.0),
        )


def circle_path(center_ned, radius_m: float, *, name: str = "circle") -> FlightPath:
    """A closed clockwise circle at the centre's height (a fixed-wing's loiter)."""
    c = np.asarray(center_ned, dtype=np.float64)
    k = max(24, int(math.ceil(2 * math.pi * radius_m / 10.0)))
    a = np.arange(k) * (2 * math.pi / k)
    pts = np.c_[c[0] + radius_m * np.cos(a), c[1] + radius_m * np.sin(a), np.full(k, c[2])]
    return FlightPath(pts, closed=True, name=name)


def make_autopilot(
    spec: VehicleSpec, path: FlightPath, trim: ControlTrim, *, speed_mps: float | None = None, rate_hz: float = 50.0
) -> FixedWingAutopilot | MultirotorAutopilot:
    """The autopilot for a vehicle (its kind and tuned gains), following `path`."""
    speed = spec.cruise_airspeed_mps if speed_mps is None else positive(speed_mps, "autopilot.speed_mps", ConfigError)
    if spec.kind == "fixed_wing":
        return FixedWingAutopilot(
            path, trim, airspeed_mps=speed, max_bank_rad=spec.max_bank_rad, gains=FIXED_WING_GAINS[spec.name], rate_hz=rate_hz
        )
    return MultirotorAutopilot(
        path, trim, speed_mps=speed, max_tilt_rad=spec.max_bank_rad, gains=MULTIROTOR_GAINS[spec.name], rate_hz=rate_hz
    )
