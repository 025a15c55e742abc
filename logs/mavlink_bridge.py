"""Stream the navigation estimate to an autopilot over MAVLink 2 (pymavlink).

Two paths, both sent by default:

* ``GPS_INPUT`` - ArduPilot's external-GPS input (GPS_TYPE = 14, MAV). The estimate is
  presented as a 3D GNSS fix: lat/lon from the scenario's local frame; ``alt`` is MSL, as
  MAVLink defines it: the ellipsoid height minus the geoid undulation, EGM2008 at the fix
  (nav.geoid) unless `geoid_undulation_m` fixes one (a site's own figure). Accuracies are 1-sigma from the
  covariance: ``horiz_accuracy`` = sqrt of the largest eigenvalue of the north/east block
  (the worst horizontal direction), ``vert_accuracy`` = sqrt(P_dd), ``speed_accuracy`` = sqrt
  of the largest eigenvalue of the velocity block. HDOP/VDOP have no meaning for a map fix;
  they are sent as accuracy / `dop_reference_m` (1 m) so DOP-based arming checks scale with our
  uncertainty. ``yaw`` in cdeg (1..36000, 36000 = north), or 0 ("no yaw") with `send_yaw=False`:
  ArduPilot takes a GPS that sends yaw as a yaw source (EK3_SRC1_YAW = GPS), so leave it out
  unless the autopilot is meant to steer by our heading.
  A FAILED estimate goes out as fix_type 1 (no fix), so the autopilot stops trusting it.
* ``ODOMETRY`` - PX4's external-vision input: pose in MAV_FRAME_LOCAL_NED relative to the
  local frame origin (send `send_origin()` once so the autopilot's EKF origin matches),
  velocity in MAV_FRAME_BODY_FRD, quaternion body->NED (w, x, y, z). ``pose_covariance`` and
  ``velocity_covariance`` are the row-major upper triangles (21) of 6x6 matrices propagated
  from the 15x15 error-state covariance to first order: position block as is; roll/pitch/yaw
  through the inverse of the ZYX Euler-rate matrix (the estimate's attitude error is a NED
  rotation vector); body velocity through C_bn [I | [v_n]x]. Angular rates are not estimated:
  they and their covariance rows are NaN unless the caller passes `angular_rate`.
  ``quality`` 100/50/-1 for healthy/degraded/failed; ``reset_counter`` counts estimate-time
  jumps backwards (a new replay).

Autopilots (`AUTOPILOTS`, `autopilot=`): "ardupilot" sends GPS_INPUT by default, and ODOMETRY
(ExternalNav) only in the one frame pair ArduPilot reads, LOCAL_FRD / BODY_FRD, without angular
rates; "px4" sends ODOMETRY (EKF2 external vision) in LOCAL_NED / BODY_FRD; "generic" both
messages as above. `messages=` overrides which are sent, never their frames.

Rate: at most `rate_hz` per message in *estimate time* (sim time), plus a HEARTBEAT at
`heartbeat_hz`; pacing against the wall clock is the caller's business (a replay may run
faster than real time). Addresses: only loopback unless `allow_remote=True`. With ``udpin:``
the bridge listens: it can only answer a peer it has heard, so it waits (`peer_timeout_s`) for
the first message of one (a GCS or autopilot connecting with udpout) before streaming, and
raises ConfigError naming the address when none comes.
"""

from __future__ import annotations

import ipaddress
import math
import os
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # must precede the mavutil import: ODOMETRY needs MAVLink 2
from pymavlink import mavutil

from orthonav.nav import messages as m
from orthonav.nav.errors import ConfigError, MeasurementError
from orthonav.nav.geo import LocalFrame
from orthonav.nav.geoid import GEOID_MODEL
from orthonav.nav.geoid import geoid_undulation_m as geoid_undulation
from orthonav.nav.rotation import euler_from_quat, quat_to_dcm
from orthonav.nav.validate import finite, non_negative, positive

mavutil.set_dialect("ardupilotmega")  # re-reads MAVLINK20 in case mavutil was imported before us
MAV = mavutil.mavlink

SCHEMES = ("udpout", "udpin", "tcp")
MESSAGES = ("GPS_INPUT", "ODOMETRY")


@dataclass(frozen=True)
class AutopilotProfile:
    """What one autopilot reads, and in which frames: the messages sent unless told otherwise,
    ODOMETRY's pose frame (its velocity is always BODY_FRD), and whether ODOMETRY may carry
    angular rates (ArduPilot takes an ODOMETRY with finite rates for a body-velocity message
    without pose)."""

    name: str
    messages: tuple[str, ...]
    odometry_frame: int
    angular_rates: bool
    setup: str


AUTOPILOTS = {
    "generic": AutopilotProfile("generic", MESSAGES, MAV.MAV_FRAME_LOCAL_NED, True,
                                "GPS_INPUT and ODOMETRY (pose in LOCAL_NED): for a peer that is not an autopilot"),
    "ardupilot": AutopilotProfile("ardupilot", ("GPS_INPUT",), MAV.MAV_FRAME_LOCAL_FRD, False,
                                  "GPS_INPUT (GPS1_TYPE 14); ODOMETRY for ExternalNav (EK3_SRC1_POSXY 6) only as "
                                  "LOCAL_FRD / BODY_FRD without rates, the one pair ArduPilot reads"),
    "px4": AutopilotProfile("px4", ("ODOMETRY",), MAV.MAV_FRAME_LOCAL_NED, True,
                            "ODOMETRY for EKF2 external vision (EKF2_EV_CTRL): pose LOCAL_NED, velocity BODY_FRD"),
}
GPS_WEEK_S = 604800.0
PEER_TIMEOUT_S = 30.0  # how long a udpin bridge waits for its peer to speak first


GPS_EPOCH = "1980-01-06T00:00:00+00:00"
GPS_LEAP_S = 18  # GPS - UTC since 2017-01-01 (no leap second announced since)


def gps_seconds(utc: str | None) -> float:
    """GPS seconds since the GPS epoch of the UTC instant `utc` (ISO 8601; None: now)."""
    import datetime as dt

    try:
        when = dt.datetime.now(dt.UTC) if utc is None else dt.datetime.fromisoformat(utc)
    except ValueError:
        raise ConfigError(f"--gps-start: expected an ISO 8601 UTC time such as 2026-06-01T10:00:00Z, got {utc!r}") from None
    if when.tzinfo is None:
        when = when.replace(tzinfo=dt.UTC)
    seconds = (when - dt.datetime.fromisoformat(GPS_EPOCH)).total_seconds() + GPS_LEAP_S
    if seconds <= 0:
        raise ConfigError(f"--gps-start: {utc!r} is before the GPS epoch (1980-01-06)")
    return seconds
_QUALITY = {m.EstimatorStatus.HEALTHY: 100, m.EstimatorStatus.DEGRADED: 50, m.EstimatorStatus.FAILED: -1}


# --------------------------------------------------------------------------- URL
@dataclass(frozen=True)
class MavlinkUrl:
    scheme: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.scheme}:{self.host}:{self.port}"


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: not resolved here, so not known to be loopback


def parse_url(url: str, allow_remote: bool = False) -> MavlinkUrl:
    """Check a pymavlink connection string ``udpout:HOST:PORT`` / ``udpin:`` / ``tcp:``."""
    if not isinstance(url, str):
        raise ConfigError(f"mavlink url: expected a string like 'udpout:127.0.0.1:14550', got {url!r}")
    parts = url.split(":")
    if len(parts) != 3:
        raise ConfigError(f"mavlink url {url!r}: expected SCHEME:HOST:PORT with SCHEME in {SCHEMES}")
    scheme, host, port_text = parts
    if scheme == "udp":
        raise ConfigError(f"mavlink url {url!r}: 'udp:' is ambiguous (pymavlink listens on it); use 'udpout:' "
                          "to send to an autopilot/GCS listening there, or 'udpin:' to listen")
    if scheme not in SCHEMES:
        raise ConfigError(f"mavlink url {url!r}: scheme {scheme!r} not supported; expected one of {SCHEMES}")
    try:
        port = int(port_text)
    except ValueError:
        port = -1
    if not 1 <= port <= 65535:
        raise ConfigError(f"mavlink url {url!r}: port must be an integer in 1..65535, got {port_text!r}")
    if not host:
        raise ConfigError(f"mavlink url {url!r}: missing host")
    if not allow_remote and not _is_loopback(host):
        raise ConfigError(f"mavlink url {url!r}: {host} is not a loopback address; streaming navigation data "
                          "off this machine needs --allow-remote (allow_remote=True from Python)")
    return MavlinkUrl(scheme, host, port)


# --------------------------------------------------------------------------- fields
def horizontal_accuracy(cov_position: np.ndarray) -> float:
    """1-sigma along the worst horizontal direction: sqrt(max eigenvalue of the N/E block)."""
    return float(math.sqrt(max(0.0, float(np.linalg.eigvalsh(cov_position[:2, :2])[-1]))))


def _sqrt_max_eig(cov: np.ndarray) -> float:
    return float(math.sqrt(max(0.0, float(np.linalg.eigvalsh(cov)[-1]))))


def gps_input_fields(est: m.NavEstimate, frame: LocalFrame, *, gps_id: int = 0, satellites_visible: int = 12,
                     dop_reference_m: float = 1.0, geoid_undulation_m: float | None = None,
                     gps_time_at_t0_s: float | None = None, send_yaw: bool = True) -> dict:
    """The GPS_INPUT fields for one estimate (see the module doc for each choice)."""
    lat, lon, h = frame.ned_to_geodetic(est.position_ned)
    n = geoid_undulation_m if geoid_undulation_m is not None else geoid_undulation(float(lat), float(lon))
    cov = est.covariance
    h_acc, v_acc = horizontal_accuracy(cov[:3, :3]), float(math.sqrt(max(0.0, cov[2, 2])))
    yaw_cdeg = int(round(math.degrees(float(euler_from_quat(est.attitude)[2])) * 100.0)) % 36000
    week, week_ms = 0, 0
    if gps_time_at_t0_s is not None:
        gps_s = gps_time_at_t0_s + est.t
        week, week_ms = int(gps_s // GPS_WEEK_S), int(round((gps_s % GPS_WEEK_S) * 1000.0))
    return {
        "time_usec": _usec(est.t), "gps_id": gps_id, "ignore_flags": 0,
        "time_week_ms": week_ms, "time_week": week,
        "fix_type": 1 if est.status == m.EstimatorStatus.FAILED else 3,
        "lat": int(round(float(lat) * 1e7)), "lon": int(round(float(lon) * 1e7)),
        "alt": float(h) - n,
        "hdop": min(h_acc / dop_reference_m, 99.0), "vdop": min(v_acc / dop_reference_m, 99.0),
        "vn": float(est.velocity_ned[0]), "ve": float(est.velocity_ned[1]), "vd": float(est.velocity_ned[2]),
        "speed_accuracy": _sqrt_max_eig(cov[3:6, 3:6]), "horiz_accuracy": h_acc, "vert_accuracy": v_acc,
        "satellites_visible": satellites_visible, "yaw": (yaw_cdeg or 36000) if send_yaw else 0,
    }


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def euler_jacobian(attitude: np.ndarray) -> np.ndarray | None:
    """d(roll, pitch, yaw) / d(NED rotation-vector error) at `attitude`; None at gimbal lock.

    A NED-frame rotation rate w relates to ZYX Euler rates by w = M (roll', pitch', yaw')
    with M's columns Rz Ry e_x, Rz e_y, e_z; the Jacobian is M^-1."""
    roll, pitch, yaw = euler_from_quat(attitude)
    cp, sp, cy, sy = math.cos(pitch), math.sin(pitch), math.cos(yaw), math.sin(yaw)
    if abs(cp) < 1e-6:
        return None
    M = np.array([[cy * cp, -sy, 0.0], [sy * cp, cy, 0.0], [-sp, 0.0, 1.0]])
    return np.linalg.inv(M)


def pose_covariance(est: m.NavEstimate) -> np.ndarray:
    """6x6 covariance of (x, y, z, roll, pitch, yaw) from the 15x15 error-state covariance."""
    J = np.zeros((6, 15))
    J[:3, :3] = np.eye(3)
    E = euler_jacobian(est.attitude)
    if E is None:
        out = np.full((6, 6), np.nan)
        out[:3, :3] = est.covariance[:3, :3]
        return out
    J[3:, 6:9] = E
    return J @ est.covariance @ J.T


def velocity_covariance(est: m.NavEstimate, angular_rate_cov: np.ndarray | None = None) -> np.ndarray:
    """6x6 covariance of (body vx, vy, vz, p, q, r); angular-rate rows NaN when unknown.

    v_b = C_bn v_n; with the NED attitude error phi, d v_b = C_bn d v_n + C_bn [v_n]x phi."""
    C_bn = quat_to_dcm(est.attitude).T
    J = np.zeros((3, 15))
    J[:, 3:6] = C_bn
    J[:, 6:9] = C_bn @ _skew(est.velocity_ned)
    out = np.full((6, 6), np.nan)
    out[:3, :3] = J @ est.covariance @ J.T
    if angular_rate_cov is not None:
        out[3:, 3:] = angular_rate_cov
        out[:3, 3:] = out[3:, :3] = 0.0
    return out


def upper_triangle(matrix: np.ndarray) -> list[float]:
    """Row-major upper triangle (21 values of a 6x6), the MAVLink covariance layout."""
    rows, cols = np.triu_indices(6)
    return [float(x) for x in matrix[rows, cols]]


def odometry_fields(est: m.NavEstimate, angular_rate: np.ndarray | None = None,
                    angular_rate_cov: np.ndarray | None = None, reset_counter: int = 0,
                    frame_id: int = MAV.MAV_FRAME_LOCAL_NED) -> dict:
    """The ODOMETRY fields for one estimate (see the module doc); `frame_id` names the pose frame
    (LOCAL_NED, or LOCAL_FRD for ArduPilot: the same axes here, north-aligned)."""
    if frame_id not in (MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_FRAME_LOCAL_FRD):
        raise ConfigError(f"odometry_fields.frame_id: expected MAV_FRAME_LOCAL_NED or MAV_FRAME_LOCAL_FRD, got {frame_id!r}")
    v_body = quat_to_dcm(est.attitude).T @ est.velocity_ned
    rate = np.full(3, np.nan) if angular_rate is None else np.asarray(angular_rate, np.float64)
    return {
        "time_usec": _usec(est.t), "frame_id": frame_id, "child_frame_id": MAV.MAV_FRAME_BODY_FRD,
        "x": float(est.position_ned[0]), "y": float(est.position_ned[1]), "z": float(est.position_ned[2]),
        "q": [float(x) for x in est.attitude],
        "vx": float(v_body[0]), "vy": float(v_body[1]), "vz": float(v_body[2]),
        "rollspeed": float(rate[0]), "pitchspeed": float(rate[1]), "yawspeed": float(rate[2]),
        "pose_covariance": upper_triangle(pose_covariance(est)),
        "velocity_covariance": upper_triangle(velocity_covariance(est, angular_rate_cov)),
        "reset_counter": reset_counter % 256, "estimator_type": MAV.MAV_ESTIMATOR_TYPE_VIO,
        "quality": _QUALITY[est.status],
    }


def _usec(t: float) -> int:
    if t < 0:
        raise MeasurementError(f"NavEstimate.t: MAVLink time_usec needs t >= 0, got {t}")
    return int(round(t * 1e6))


# --------------------------------------------------------------------------- bridge
class MavlinkBridge:
    """Sends NavEstimates as GPS_INPUT and/or ODOMETRY at `rate_hz` (estimate time).

    Use as a context manager, call `send(estimate)` for every estimate (it drops the ones that
    come sooner than 1/rate_hz after the last one sent and returns whether it sent)."""

    def __init__(self, frame: LocalFrame, url: str = "udpout:127.0.0.1:14550", rate_hz: float = 10.0, *,
                 messages: tuple[str, ...] | None = None, autopilot: str = "generic", allow_remote: bool = False,
                 source_system: int = 1,
                 source_component: int = MAV.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, heartbeat_hz: float = 1.0,
                 satellites_visible: int = 12, dop_reference_m: float = 1.0, geoid_undulation_m: float | None = None,
                 gps_time_at_t0_s: float | None = None, peer_timeout_s: float = PEER_TIMEOUT_S, send_yaw: bool = True):
        if not isinstance(frame, LocalFrame):
            raise ConfigError(f"MavlinkBridge.frame: expected a nav.geo.LocalFrame, got {type(frame).__name__}")
        self.url = parse_url(url, allow_remote)
        self.period = 1.0 / positive(rate_hz, "MavlinkBridge.rate_hz", ConfigError)
        self.heartbeat_period = 1.0 / positive(heartbeat_hz, "MavlinkBridge.heartbeat_hz", ConfigError)
        if autopilot not in AUTOPILOTS:
            raise ConfigError(f"MavlinkBridge.autopilot: expected one of {sorted(AUTOPILOTS)}, got {autopilot!r}")
        self.autopilot = AUTOPILOTS[autopilot]
        messages = self.autopilot.messages if messages is None else messages
        unknown = set(messages) - set(MESSAGES)
        if unknown or not messages:
            raise ConfigError(f"MavlinkBridge.messages: expected a non-empty subset of {MESSAGES}, got {messages!r}")
        for name, value in (("source_system", source_system), ("source_component", source_component),
                            ("satellites_visible", satellites_visible)):
            if not isinstance(value, int) or not 0 <= value <= 255:
                raise ConfigError(f"MavlinkBridge.{name}: expected an integer in 0..255, got {value!r}")
        self.frame = frame
        self.messages = tuple(messages)
        # MSL for the fields MAVLink defines so: EGM2008 at each fix, or the caller's fixed figure
        self.geoid = GEOID_MODEL if geoid_undulation_m is None else f"fixed undulation {geoid_undulation_m:g} m"
        self._gps_options = {
            "satellites_visible": satellites_visible,
            "dop_reference_m": positive(dop_reference_m, "MavlinkBridge.dop_reference_m", ConfigError),
            "geoid_undulation_m": None if geoid_undulation_m is None else finite(
                geoid_undulation_m, "MavlinkBridge.geoid_undulation_m", ConfigError),
            "gps_time_at_t0_s": None if gps_time_at_t0_s is None else non_negative(
                gps_time_at_t0_s, "MavlinkBridge.gps_time_at_t0_s", ConfigError),
            "send_yaw": bool(send_yaw),
        }
        try:
            self._conn = mavutil.mavlink_connection(str(self.url), source_system=source_system,
                                                    source_component=source_component, retries=0)
        except OSError as exc:
            raise ConfigError(f"mavlink url {self.url}: cannot open: {exc}") from exc
        self.peer: tuple | None = None
        if self.url.scheme == "udpin":
            self.peer = self._wait_for_peer(positive(peer_timeout_s, "MavlinkBridge.peer_timeout_s", ConfigError))
        self._last_sent: float | None = None
        self._last_heartbeat: float | None = None
        self.reset_counter = 0
        self.sent = {name: 0 for name in (*MESSAGES, "HEARTBEAT")}

    def send(self, est: m.NavEstimate, angular_rate: np.ndarray | None = None,
             angular_rate_cov: np.ndarray | None = None) -> bool:
        """Send `est` if it is due; returns True when it went out."""
        if not isinstance(est, m.NavEstimate):
            raise MeasurementError(f"MavlinkBridge.send: expected a NavEstimate, got {type(est).__name__}")
        t = est.t
        if self._last_sent is not None and t < self._last_sent:
            self.reset_counter += 1  # time went backwards: a new run/replay started
            self._last_sent = self._last_heartbeat = None
        if self._last_heartbeat is None or t - self._last_heartbeat >= self.heartbeat_period * (1 - 1e-9):
            self._conn.mav.heartbeat_send(MAV.MAV_TYPE_ONBOARD_CONTROLLER, MAV.MAV_AUTOPILOT_INVALID, 0, 0,
                                          MAV.MAV_STATE_ACTIVE)
            self._last_heartbeat = t
            self.sent["HEARTBEAT"] += 1
        if self._last_sent is not None and t - self._last_sent < self.period * (1 - 1e-9):
            return False
        if "GPS_INPUT" in self.messages:
            self._conn.mav.gps_input_send(**gps_input_fields(est, self.frame, **self._gps_options))
            self.sent["GPS_INPUT"] += 1
        if "ODOMETRY" in self.messages:
            if angular_rate is not None and not self.autopilot.angular_rates:
                raise MeasurementError(f"MavlinkBridge.send: {self.autopilot.name} reads an ODOMETRY with angular rates as a "
                                       "body-velocity message without pose; send it without angular_rate")
            self._conn.mav.odometry_send(**odometry_fields(est, angular_rate, angular_rate_cov, self.reset_counter,
                                                           self.autopilot.odometry_frame))
            self.sent["ODOMETRY"] += 1
        self._last_sent = t
        return True

    def _wait_for_peer(self, timeout_s: float) -> tuple:
        """Block until a peer sends anything to our udpin port; its address (pymavlink then
        writes to it). Raises ConfigError after `timeout_s` without one."""
        msg = self._conn.recv_match(blocking=True, timeout=timeout_s)
        if msg is None:
            self._conn.close()
            raise ConfigError(f"mavlink url {self.url}: no peer sent anything within {timeout_s:g} s; with udpin the "
                              "autopilot or GCS connects first (udpout to this port), or use udpout: to send to it")
        heard = sorted(getattr(self._conn, "clients", ()) or ()) or [getattr(self._conn, "last_address", None)]
        return tuple(heard[0] or ())

    def send_origin(self, t: float = 0.0) -> None:
        """SET_GPS_GLOBAL_ORIGIN at the local frame origin (MSL height, mm, as GPS_INPUT's)."""
        f = self.frame
        n = self._gps_options["geoid_undulation_m"]
        n = geoid_undulation(f.lat0_deg, f.lon0_deg) if n is None else n
        self._conn.mav.set_gps_global_origin_send(0, int(round(f.lat0_deg * 1e7)), int(round(f.lon0_deg * 1e7)),
                                                  int(round((f.h0_m - n) * 1000)), _usec(t))

    def close(self) -> None:
        self._conn.close()

    def __enter__(self) -> MavlinkBridge:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
