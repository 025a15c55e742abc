"""ArduPilot SITL in the loop (`[autopilot] kind = "ardupilot"`): a real ArduPlane (fixed-wing)
or ArduCopter (the F450, motor by motor) flies our JSBSim aircraft on our GPS, then on our
visual-inertial estimate.

How a run goes (the runner calls `ArduPilotLoop.start`, `after_step`, `drain` and `close`):

1. The vehicle's firmware (`FIRMWARE`) starts as a child process in ``<out>/ardupilot`` (its
   eeprom, its DataFlash logs, its console output, a .tlog of our link), on the first free SITL
   instance (its own TCP and UDP ports, so runs beside each other do not meet), with ArduPilot's
   defaults for the model plus `plane_params` or `copter_params` (GPS from MAVLink, our
   airframe's speed and limits; `[autopilot] params` on top). Its physics is our JSBSim
   (`sim.ardupilot_flight`): while it boots, the start state is held still; its home is our
   frame's origin at its MSL height.
2. The route becomes its mission (item 0 home; for a copter a take-off to the route's height;
   the route's path every `WAYPOINT_SPACING_M`, a copter's corners kept, `laps` times round;
   then a loiter over its centre), uploaded before our t = 0.
3. From t = 0 the aircraft flies, a plane at first under our built-in autopilot (a copter waits
   on the ground, its motors stopped), and every GPS epoch (the receiver's rate, >= 5 Hz)
   ArduPilot gets a GPS_INPUT: our simulated receiver's fix while GPS is there, our
   estimator's estimate (IMU-propagated between visual fixes) while it is denied. Our MAVLink
   bridge builds it (`autopilot="ardupilot"`, no yaw: ArduPilot steers by its own compass),
   from SERIAL1.
4. A pilot thread waits for ArduPilot's EKF3 to use that GPS. ArduPlane: arm, set the mission's
   current item to the waypoint ahead, switch to AUTO and hand over. ArduCopter: arm in GUIDED
   on the ground and hand over there (its armed motor outputs now spin the rotors), then AUTO
   and MAV_CMD_MISSION_START: it takes off and flies the route. From the hand-over on
   ArduPilot's outputs fly the aircraft. The camera, the matcher and our estimator run as in
   any run.
5. Every message of `RECORDED` goes into flight.mcap (``/autopilot/mavlink``); at the end
   `summary` scores ArduPilot's own EKF position (GLOBAL_POSITION_INT) against the JSBSim truth.

Positions cross between the two worlds through `FlatEarthFrame`, ArduPilot's own arithmetic
from NED to latitude/longitude, so both agree on where the aircraft is to the millimetre.
ArduPilot's clock is ours plus the boot hold (`hold_s`). SITL is stopped when the run ends,
however it ends (Ctrl-C included): `close` runs in the runner's ``finally``.
"""

from __future__ import annotations

import collections
import contextlib
import math
import tempfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from orthonav.logs import sitl
from orthonav.logs.mavlink_bridge import MavlinkBridge, gps_seconds
from orthonav.nav.errors import ConfigError, SimError
from orthonav.nav.geo import FlatEarthFrame, LocalFrame
from orthonav.nav.geoid import geoid_undulation_m
from orthonav.nav.messages import EstimatorStatus, GpsFix, NavEstimate
from orthonav.sim.aircraft import MotorCommand
from orthonav.sim.ardupilot_flight import ArduPilotFlight
from orthonav.sim.ardupilot_json import COPTER_MOTORS, JsonPhysicsLink, copter_controls, json_port, plane_controls
from orthonav.sim.autopilot import ControlCommand
from orthonav.sim.flight import FlightSim
from orthonav.sim.sensors import TIME_TOL_S

M = sitl.M
WAYPOINT_SPACING_M = 150.0      # the route's path sampled this often into mission waypoints
CORNER_DEG = 30.0               # a copter's waypoints keep the path's turns sharper than this
GPS_INPUT_COMPID = sitl.GPS_INPUT_COMPID
# what the run records from ArduPilot, and at what rate it is asked for (simulated Hz)
RATES_HZ: dict[str, float] = {"GLOBAL_POSITION_INT": 10.0, "LOCAL_POSITION_NED": 10.0, "EKF_STATUS_REPORT": 2.0,
                              "GPS_RAW_INT": 5.0, "ATTITUDE": 10.0, "MISSION_CURRENT": 1.0, "SYS_STATUS": 1.0,
                              "SYSTEM_TIME": 1.0, "SERVO_OUTPUT_RAW": 2.0}
RECORDED = frozenset(RATES_HZ) | {"STATUSTEXT", "MISSION_ITEM_REACHED", "HEARTBEAT", "GPS_GLOBAL_ORIGIN"}


@dataclass(frozen=True)
class Firmware:
    """One ArduPilot vehicle as the loop runs it: its SITL binary and ArduPilot's default
    parameters for the model, the waf target that builds it (for the error that says so), and
    how its servo outputs drive our aircraft (`sim.ardupilot_json`)."""

    name: str
    binary: str
    defaults: str
    waf_target: str
    controls: Callable[[Sequence[int]], ControlCommand | MotorCommand]


# by vehicle kind (sim.aircraft.VehicleSpec.kind)
FIRMWARE: dict[str, Firmware] = {
    "fixed_wing": Firmware("ArduPlane", "arduplane", "plane-jsbsim.parm", "plane", plane_controls),
    "multirotor": Firmware("ArduCopter", "arducopter", "copter.parm", "copter", copter_controls),
}


def plane_params(speed_mps: float, trim_throttle: float, max_bank_deg: float, turn_radius_m: float) -> dict[str, float]:
    """ArduPlane parameters for our airframe and our GPS: GPS_INPUT as its only GPS (GPS1_TYPE
    14) with the latency it really has (one step, not the 200 ms a MAVLink GPS is assumed to
    have), cruise airspeed and trim throttle from our JSBSim trim, the bank our route allows,
    waypoint and loiter radii for its turns, a DataFlash log of the flight only, EKF3 alone
    (ArduPilot's JSBSim-plane defaults also run the retired EKF2), and no airspeed sensor:
    SITL's simulated pitot, fed our true airspeed through the JSON link, read 19 m/s at 25 and
    sank further as its simulated board warmed, until ArduPilot disabled it, so ArduPlane flies
    on its synthetic airspeed (EKF3's wind estimate), as a plane without a pitot does."""
    return {
        "GPS1_TYPE": 14, "GPS1_DELAY_MS": 10,
        "AIRSPEED_CRUISE": round(speed_mps, 1), "AIRSPEED_MIN": round(0.75 * speed_mps),
        "AIRSPEED_MAX": round(1.4 * speed_mps), "TRIM_THROTTLE": round(100.0 * trim_throttle),
        "ROLL_LIMIT_DEG": round(max_bank_deg), "WP_RADIUS": 40, "WP_LOITER_RAD": round(1.5 * turn_radius_m),
        "LOG_DISARMED": 0, "EK2_ENABLE": 0, "ARSPD_TYPE": 0,
    }


def copter_params(speed_mps: float, max_tilt_deg: float, gps_sigma_h_m: float) -> dict[str, float]:
    """ArduCopter parameters for our F450 flown motor by motor and for our GPS: a frame X quad
    (FRAME_CLASS 1, FRAME_TYPE 1: motors 1..4 are the F450's JSBSim engines 0..3, see
    `sim.ardupilot_json`; copter.parm has the plus frame), the PWM range `copter_controls` maps
    to 0..1 (MOT_PWM_MIN/MAX), its hover thrust (MOT_THST_HOVER 0.19: our hover command 0.411
    through ArduCopter's spin range and thrust curve, as tests/sim/test_ardupilot_copter.py
    measured), GPS_INPUT as its only GPS with the latency it really has (GPS1_TYPE 14,
    GPS1_DELAY_MS 10, as for ArduPlane), the route's speed as its waypoint speed (WPNAV_SPEED,
    cm/s), its lean limited to the tilt our vehicle allows (ANGLE_MAX, cdeg), no geofence
    (copter.parm's FENCE_RADIUS 150 m round home would cut a route's far side), a DataFlash log
    of the flight only, and an arming HDOP limit our receiver passes: the bridge sends HDOP as
    the fix's 1-sigma horizontal accuracy in metres, so our receiver's `gps_sigma_h_m` (1.5 m by
    default) reads HDOP 1.5, which ArduCopter's default GPS_HDOP_GOOD 1.4 refused ("Arm: High
    GPS HDOP") until the denial; the limit is twice that sigma (never below the default), so a
    healthy receiver arms and one twice as bad does not."""
    return {
        "FRAME_CLASS": 1, "FRAME_TYPE": 1, "MOT_PWM_MIN": 1000, "MOT_PWM_MAX": 2000, "MOT_THST_HOVER": 0.19,
        "GPS1_TYPE": 14, "GPS1_DELAY_MS": 10, "GPS_HDOP_GOOD": max(140, round(200.0 * gps_sigma_h_m)),
        "WPNAV_SPEED": round(100.0 * speed_mps), "ANGLE_MAX": round(100.0 * max_tilt_deg),
        "FENCE_ENABLE": 0, "LOG_DISARMED": 0,
    }


def external_nav_params() -> dict[str, float]:
    """EKF3's second source set for `fix_path = "external_nav"`: horizontal position and velocity
    from ExternalNav (our ODOMETRY), height from the baro, yaw from the compass, as ArduPilot's
    GPS/non-GPS transitions are set up; VISO_TYPE 1 takes ODOMETRY from MAVLink with the latency
    it has (VISO_DELAY_MS 10, as GPS1_DELAY_MS), and EK3_SRC_OPTIONS 0 fuses only the active
    set's velocities. The run switches to set 2 when GPS is denied and back when it returns."""
    return {"VISO_TYPE": 1, "VISO_DELAY_MS": 10, "EK3_SRC2_POSXY": 6, "EK3_SRC2_VELXY": 6, "EK3_SRC2_POSZ": 1,
            "EK3_SRC2_VELZ": 6, "EK3_SRC2_YAW": 1, "EK3_SRC_OPTIONS": 0}


def mission_items(path_ned: np.ndarray, closed: bool, frame: LocalFrame, laps: int, loiter_radius_m: float,
                  takeoff: bool = False) -> list[sitl.MissionItem]:
    """Item 0 (home, a placeholder ArduPilot overwrites), with `takeoff` (a copter on the ground)
    a NAV_TAKEOFF straight up to the first waypoint's height, the route's waypoints `laps` times
    (altitude MSL: `frame`'s heights, as ArduPlane moves home to where it arms, in the air, and a
    copter's home is the take-off point, not our frame's origin), then an unlimited loiter over
    the route's centre at the route's mean height: the mission's end, over the map (home may lie
    at its edge, so RTL is left to ArduPilot's failsafes; a copter's RTL would also land it,
    which our run scores as a crash below `termination.min_height_agl_m`)."""
    msl = M.MAV_FRAME_GLOBAL_INT
    wps = [sitl.MissionItem(M.MAV_CMD_NAV_WAYPOINT, msl, float(lat), float(lon), float(h)) for lat, lon, h in frame.ned_to_geodetic(path_ned)]
    home = sitl.MissionItem(M.MAV_CMD_NAV_WAYPOINT, msl, frame.lat0_deg, frame.lon0_deg, frame.h0_m)
    climb = [sitl.MissionItem(M.MAV_CMD_NAV_TAKEOFF, msl, wps[0].lat_deg, wps[0].lon_deg, wps[0].alt_m)] if takeoff else []
    lat, lon, h = frame.ned_to_geodetic(np.mean(path_ned, axis=0))
    loiter = sitl.MissionItem(M.MAV_CMD_NAV_LOITER_UNLIM, msl, float(lat), float(lon), float(h), (0.0, 0.0, float(loiter_radius_m), 0.0))
    return [home, *climb, *(wps * (laps if closed else 1)), loiter]


def waypoints_along(points_ned: np.ndarray, closed: bool, spacing_m: float = WAYPOINT_SPACING_M,
                    corner_deg: float | None = None) -> np.ndarray:
    """The path's points every `spacing_m` of its length (a closed path's last one short of the
    start, which the next lap begins with). With `corner_deg` (a copter, which flies straight
    from waypoint to waypoint) the start and every vertex where the path turns by more than
    that are kept, and each stretch between two of them is sampled on its own at `spacing_m` or
    less, so no corner is cut."""
    pts = np.asarray(points_ned, float)
    if corner_deg is not None:  # repeated points have no direction
        pts = pts[np.r_[True, np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1) > 1e-9]]
        if closed and len(pts) > 1 and np.linalg.norm(pts[-1, :2] - pts[0, :2]) <= 1e-9:
            pts = pts[:-1]
    if closed:
        pts = np.vstack([pts, pts[:1]])
    seg = np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if corner_deg is None:
        n = max(3, int(round(s[-1] / spacing_m)))
        at = np.linspace(0.0, s[-1], n, endpoint=not closed)
    else:
        ends = s[sorted({0, *_corners(pts, closed, corner_deg), len(pts) - 1})]
        at = np.concatenate([np.linspace(a, b, max(1, math.ceil((b - a) / spacing_m - 1e-9)), endpoint=False)
                             for a, b in zip(ends[:-1], ends[1:])] + ([] if closed else [s[-1:]]))
    return np.stack([np.interp(at, s, pts[:, k]) for k in range(3)], axis=-1)


def _corners(ring: np.ndarray, closed: bool, corner_deg: float) -> list[int]:
    """Indices into `ring` (a closed path's first point repeated at its end) of the vertices
    where the horizontal direction turns by more than `corner_deg`."""
    d = np.diff(ring[:, :2], axis=0)
    heading = np.arctan2(d[:, 1], d[:, 0])
    turn = np.degrees(np.abs(np.remainder(np.diff(heading) + math.pi, 2 * math.pi) - math.pi))  # at vertices 1..n-2
    out = [i + 1 for i in np.flatnonzero(turn > corner_deg)]
    if closed and math.degrees(abs(math.remainder(heading[0] - heading[-1], 2 * math.pi))) > corner_deg:
        out.append(0)
    return out


@dataclass
class _Stopped(Exception):
    """Internal: the run ended; the pilot thread stops pumping."""


class ArduPilotLoop:
    """ArduPilot SITL for one run: see the module docstring. `kind` is the vehicle's kind
    ("fixed_wing": ArduPlane, "multirotor": ArduCopter), `params` its firmware's parameters
    (`plane_params`, `copter_params`; `[autopilot] params` go on top). `start(flight)` returns
    the flight the runner steps; `after_step(truth_t, gps, estimator)` after every step;
    `drain()` the recorded messages so far; `close()` always."""

    def __init__(self, scenario, out: Path | None, frame: LocalFrame, route_path: np.ndarray, route_closed: bool,
                 kind: str, params: dict[str, float]) -> None:
        if kind not in FIRMWARE:
            raise ConfigError(f"ArduPilotLoop.kind: no ArduPilot firmware for a {kind!r}; expected one of {sorted(FIRMWARE)}")
        a = scenario.autopilot
        self.scenario, self.settings = scenario, a
        self.kind, self.firmware = kind, FIRMWARE[kind]
        self.copter = kind == "multirotor"
        self.install = self._find(a.sitl_dir, kind)
        # SITL's working folder: under the run's --out, else a temporary one (a run without outputs)
        self.workdir = (out if out is not None else Path(tempfile.mkdtemp(prefix="orthonav-"))) / "ardupilot"
        self.frame = frame
        self.undulation_m = float(geoid_undulation_m(frame.lat0_deg, frame.lon0_deg))
        self.ap_frame = FlatEarthFrame(frame.lat0_deg, frame.lon0_deg, frame.h0_m - self.undulation_m)  # home, MSL
        self.external_nav = a.fix_path == "external_nav"
        self.params = dict(params) | (external_nav_params() if self.external_nav else {}) | dict(a.params)
        self.waypoints = waypoints_along(route_path, route_closed, corner_deg=CORNER_DEG if self.copter else None)
        self.items = mission_items(self.waypoints, route_closed, self.ap_frame, a.laps,
                                   0.0 if self.copter else self.params["WP_LOITER_RAD"], takeoff=self.copter)
        self.gps_period = 1.0 / scenario.sensors.gps.rate_hz
        self.denial = scenario.denial_windows()
        self._stack = contextlib.ExitStack()
        self._stop = threading.Event()
        self._messages: collections.deque = collections.deque()
        self._pilot: threading.Thread | None = None
        self.error: BaseException | None = None
        self.flight: ArduPilotFlight | None = None
        self.session: sitl.SitlSession | None = None
        self.bridge: MavlinkBridge | None = None
        self.odometry: MavlinkBridge | None = None   # external_nav: ODOMETRY on SERIAL2
        self.ekf_origin_ned: np.ndarray | None = None  # ArduPilot's EKF origin in our frame (GPS_GLOBAL_ORIGIN)
        self._source_set = 1                          # EKF3 source set wanted (the pilot switches it)
        self._k = 1                          # next GPS_INPUT epoch, k * gps_period
        self._last_gps: GpsFix | None = None
        self.sent = {"gps": 0, "estimate": 0, "odometry": 0}
        self.events: list[tuple[float, str]] = []   # (t, what) of the pilot's steps
        self.positions: list[tuple[float, float, float, float]] = []  # GLOBAL_POSITION_INT: t, n, e, d (our frame)
        self.ekf_flags: list[tuple[float, int]] = []  # EKF_STATUS_REPORT flags, each change once
        self.reached: list[tuple[float, int]] = []
        self.current: list[tuple[float, int]] = []

    @staticmethod
    def _find(sitl_dir: str | None, kind: str = "fixed_wing") -> sitl.SitlInstall:
        """The SITL build of `kind`'s firmware in `sitl_dir`, else in `sitl.sitl_search_dirs()`."""
        fw = FIRMWARE[kind]
        if sitl_dir is not None:
            directory = Path(sitl_dir).expanduser()
            install = sitl.find_sitl(fw.binary, fw.defaults, [directory])
            where = [directory]
        else:
            install = sitl.find_sitl(fw.binary, fw.defaults)
            where = sitl.sitl_search_dirs()
        if install is None:
            raise ConfigError(f"autopilot.kind = 'ardupilot': no {fw.name} SITL ({fw.binary} and {fw.defaults}) in "
                              f"{', '.join(map(str, where))}; set autopilot.sitl_dir or ${sitl.SITL_DIR_ENV} to the folder "
                              f"of an ArduPilot SITL build (./waf configure --board sitl && ./waf {fw.waf_target})")
        return install

    # -- the clock
    @property
    def hold_s(self) -> float:
        return self.flight.hold_s if self.flight is not None else 0.0

    def _t(self, msg) -> float:
        boot_ms = getattr(msg, "time_boot_ms", None)
        boot = boot_ms * 1e-3 if boot_ms is not None else self.session.boot_s
        return boot - self.hold_s

    # -- start
    def start(self, flight: FlightSim) -> ArduPilotFlight:
        """Start SITL against `flight` held still, upload the mission, connect the GPS bridge;
        the flight for the runner to step from t = 0."""
        a = self.settings
        stack = self._stack
        # held until our SITL serves SERIAL0: another session picking meanwhile would take this
        # instance too (its SERIAL0 is not served yet, our JSON port already bound)
        with sitl.instance_lock():
            instance, link = self._link_on_free_instance(flight)
            stack.callback(link.close)
            # a copter waits on the ground with its motors stopped until it is armed and handed over
            idle = MotorCommand((0.0,) * COPTER_MOTORS) if self.copter else None
            self.flight = ap = ArduPilotFlight(flight, link, self.firmware.controls, idle)
            ap.hold()
            self.workdir.mkdir(parents=True, exist_ok=True)
            home = (self.ap_frame.lat0_deg, self.ap_frame.lon0_deg, self.ap_frame.h0_m, 0.0)
            self.session = s = stack.enter_context(sitl.sitl_session(
                self.workdir, install=self.install, model="JSON:127.0.0.1", speedup=a.speedup, instance=instance,
                boot_params=self.params, rates_hz=RATES_HZ, home=home, wall_speedup=0.25))
        s.on_message(self._note)
        s.upload_mission(self.items)
        self.bridge = stack.enter_context(MavlinkBridge(
            self.ap_frame, f"tcp:127.0.0.1:{s.serial1_port}", 1.0 / self.gps_period, autopilot="ardupilot",
            source_system=s.sysid, source_component=GPS_INPUT_COMPID, geoid_undulation_m=0.0, send_yaw=False,
            gps_time_at_t0_s=gps_seconds(self.scenario.record.start_utc)))
        if self.external_nav:
            self.odometry = stack.enter_context(MavlinkBridge(
                self.ap_frame, f"tcp:127.0.0.1:{s.serial_port(2)}", 1.0 / self.gps_period, messages=("ODOMETRY",),
                autopilot="ardupilot", source_system=s.sysid, source_component=GPS_INPUT_COMPID))
        ap.release()
        self._pilot = threading.Thread(target=self._fly, name="ardupilot-pilot", daemon=True)
        self._pilot.start()
        return ap

    def _link_on_free_instance(self, flight: FlightSim) -> tuple[int, JsonPhysicsLink]:
        for instance in range(10):
            if sitl.port_in_use(sitl.BASE_PORT + 10 * instance):
                continue
            try:
                link = JsonPhysicsLink(flight.aircraft, flight.frame, json_port(instance), controls=self.firmware.controls,
                                       first_frame_timeout_s=60.0, frame_timeout_s=30.0)
            except SimError:
                continue
            return instance, link
        raise SimError("ArduPilot SITL: no free instance in 0..9 (TCP 5760 + 10*I and UDP 9002 + 10*I all taken)")

    # -- the pilot (its own thread: SitlSession's waits pump MAVLink while the runner steps)
    def _fly(self) -> None:
        s, a = self.session, self.settings
        try:
            s.wait("EKF3 using our GPS_INPUT (3D fix and absolute position)", a.ready_timeout_s, lambda m: s.position_ready())
            self._step_done("ekf_ready")
            if self.copter:
                self._start_copter()
            else:
                self._start_plane()
            s.wait("the run", math.inf, lambda m: self._switch_sources())
        except (_Stopped, sitl.SitlCancelled):
            pass
        except BaseException as exc:  # handed to the runner's thread by after_step
            self.error = exc

    def _switch_sources(self) -> bool:
        """external_nav: put EKF3 on the source set the denial wants (MAV_CMD_SET_EKF_SOURCE_SET,
        checked); never done (the pilot pumps until the run ends)."""
        wanted = self._source_set
        if self.external_nav and wanted != getattr(self, "_active_set", 1):
            s = self.session
            if self.ekf_origin_ned is None:  # sent once when the origin was set; ask again
                s.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, what="request GPS_GLOBAL_ORIGIN")
            if s.command(M.MAV_CMD_SET_EKF_SOURCE_SET, wanted, what="SET_EKF_SOURCE_SET") != M.MAV_RESULT_ACCEPTED:
                s.fail(f"MAV_CMD_SET_EKF_SOURCE_SET {wanted} refused")
            self._active_set = wanted
            self._step_done(f"EKF3 source set {wanted} ({'ExternalNav' if wanted == 2 else 'GPS'})")
        return False

    def _step_done(self, what: str) -> None:
        self.events.append((self.session.boot_s - self.hold_s, what))

    def _start_plane(self) -> None:
        """ArduPlane, flying under our autopilot: arm in MANUAL at idle throttle, make the
        waypoint ahead current, AUTO, and hand over."""
        s = self.session
        s.rc_override({3: 1000})
        s.set_mode("MANUAL")
        s.arm(30.0)
        self._step_done("armed")
        seq = self._waypoint_ahead()
        if s.command(M.MAV_CMD_DO_SET_MISSION_CURRENT, seq, what="DO_SET_MISSION_CURRENT") != M.MAV_RESULT_ACCEPTED:
            s.fail(f"DO_SET_MISSION_CURRENT {seq} refused")
        s.set_mode("AUTO")
        self.flight.hand_over()
        self._step_done(f"auto from item {seq}")

    def _start_copter(self) -> None:
        """ArduCopter, on the ground, motors stopped: arm in GUIDED and hand over at once (from
        now its armed outputs, spinning up, drive the rotors), then AUTO and MISSION_START: the
        take-off item and the route."""

        def armed() -> None:
            self.flight.hand_over()
            self._step_done("armed, motors handed over")

        self.session.start_mission("GUIDED", on_armed=armed)
        self._step_done("auto: mission started")

    def _waypoint_ahead(self) -> int:
        """The mission item of the first waypoint ahead of the aircraft (more than one waypoint
        radius away, in front of it), so AUTO flies on along the route instead of turning back."""
        truth = self.flight.truth
        p, v = truth.position_ned[:2], truth.velocity_ned[:2]
        n_wp = len(self.waypoints)
        rel = self.waypoints[:, :2] - p
        ahead = (rel @ v > 0) & (np.linalg.norm(rel, axis=1) > 2.0 * self.params["WP_RADIUS"])
        score = np.where(ahead, np.linalg.norm(rel, axis=1), np.inf)
        return 1 + int(np.argmin(score)) % n_wp

    def _note(self, msg) -> None:
        """Every message on the pilot's link: keep what is recorded and scored; stop when asked."""
        if self._stop.is_set():
            raise _Stopped()
        name = msg.get_type()
        if name not in RECORDED or (self.session is not None and msg.get_srcSystem() != self.session.sysid):
            return
        t = self._t(msg)
        self._messages.append((t, name, self.session.boot_s if self.session else 0.0, msg.to_dict()))
        if name == "GLOBAL_POSITION_INT":
            n, e, d = self.ap_frame.geodetic_to_ned(msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3)
            self.positions.append((t, float(n), float(e), float(d)))
        elif name == "EKF_STATUS_REPORT" and (not self.ekf_flags or self.ekf_flags[-1][1] != msg.flags):
            self.ekf_flags.append((t, int(msg.flags)))
        elif name == "MISSION_ITEM_REACHED":
            self.reached.append((t, int(msg.seq)))
        elif name == "GPS_GLOBAL_ORIGIN":
            self.ekf_origin_ned = self.ap_frame.geodetic_to_ned(msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif name == "MISSION_CURRENT" and (not self.current or self.current[-1][1] != msg.seq):
            self.current.append((t, int(msg.seq)))

    # -- every step
    def gps(self, fix: GpsFix) -> None:
        """Our receiver's latest fix (the runner passes each one)."""
        self._last_gps = fix

    def after_step(self, t: float, estimate) -> None:
        """Send what is due at `t`: GPS_INPUT (the receiver's fix; in denial `estimate(t)`), and
        with external_nav ODOMETRY from `estimate(t)` at every epoch (ArduPilot will not arm
        while its visual odometry is silent) and no GPS_INPUT in denial, where the pilot puts
        EKF3 on its ExternalNav source set. Raises the pilot thread's error, if it failed."""
        if self.error is not None:
            error, self.error = self.error, None
            raise error if isinstance(error, SimError) else SimError(f"ArduPilot pilot: {type(error).__name__}: {error}")
        tick = self._k * self.gps_period
        if t < tick - TIME_TOL_S:
            return
        # the next epoch after t, with the same tolerance in seconds (JSBSim's clock, a sum of
        # steps, runs a little behind k * period: one in periods made many epochs go out twice)
        self._k = math.floor((t + TIME_TOL_S) / self.gps_period) + 1
        denied = any(t0 <= tick < t1 for t0, t1 in self.denial)
        self._source_set = 2 if denied else 1
        est = estimate(t) if denied or self.external_nav else None
        if self.external_nav and est is not None and self.ekf_origin_ned is not None:
            # ExternalNav positions are NED from ArduPilot's EKF origin
            self.odometry.send(replace(est, position_ned=est.position_ned - self.ekf_origin_ned))
            self.sent["odometry"] += 1
        if not denied:
            fix = self._last_gps
            if fix is None or fix.t < tick - TIME_TOL_S:
                return
            self.bridge.send(self._fix_estimate(fix))
            self.sent["gps"] += 1
        elif est is not None and not self.external_nav:
            self.bridge.send(est)
            self.sent["estimate"] += 1

    @staticmethod
    def _fix_estimate(fix: GpsFix) -> NavEstimate:
        cov = np.zeros((15, 15))
        cov[:3, :3], cov[3:6, 3:6] = fix.cov_position, fix.cov_velocity
        cov[6:9, 6:9] = np.eye(3)  # attitude unknown to a receiver: not sent (no yaw)
        return NavEstimate(fix.t, fix.position_ned, fix.velocity_ned, np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3),
                           np.zeros(3), cov, EstimatorStatus.HEALTHY)

    def drain(self) -> list[tuple[float, str, float, dict]]:
        """The recorded messages received since the last call: (t, type, boot s, fields); those
        of the boot hold (before our t = 0) at t = 0, their boot time telling them apart."""
        out = []
        while self._messages:
            t, name, boot_s, fields = self._messages.popleft()
            out.append((max(t, 0.0), name, boot_s, fields))
        return out

    # -- the end
    def close(self) -> None:
        """Stop the pilot and SITL (however the run ended)."""
        self._stop.set()
        if self.session is not None:
            self.session.cancel()  # the held physics stops SITL's clock: no message would wake the pilot
        if self._pilot is not None:
            self._pilot.join(timeout=5.0)
        self._stack.close()

    def summary(self, t: np.ndarray, truth: np.ndarray, t_end: float) -> dict:
        """What ArduPilot did and how well its own EKF knew where it was, against the truth."""
        s = self.session
        out: dict = {
            "kind": "ardupilot", "vehicle": self.firmware.name, "firmware": s.firmware if s else None,
            "hand_over": "armed in GUIDED, then AUTO" if self.copter else "in AUTO",
            "sitl_commit": self.install.commit, "fix_path": self.settings.fix_path,
            "hold_s": self.hold_s, "handed_over_at_s": self.flight.handed_over_t if self.flight else None,
            "events": [{"t": round(et, 2), "what": what} for et, what in self.events],
            "gps_input": dict(self.sent), "params": self.params,
            "mission": self._mission_figures(t_end),
            "ekf_flag_changes": [{"t": round(ft, 2), "flags": hex(flags)} for ft, flags in self.ekf_flags],
            "statustexts": s.statustexts if s else [],
        }
        out |= self._ekf_errors(t, truth)
        return out

    def _mission_figures(self, t_end: float) -> dict:
        last_wp = len(self.items) - 2  # the item before the final loiter
        reached = [seq for _, seq in self.reached]
        done = next((rt for rt, seq in self.reached if seq == last_wp), None)
        return {"items": len(self.items), "waypoints_per_lap": len(self.waypoints), "laps": self.settings.laps, "takeoff": self.copter,
                "reached": len(reached), "completed": done is not None, "completed_at_s": done,
                "denied_completed": done is not None and any(t0 <= done < t1 for t0, t1 in self.denial)}

    def _ekf_errors(self, t: np.ndarray, truth: np.ndarray) -> dict:
        """Horizontal error of ArduPilot's EKF (GLOBAL_POSITION_INT) against the truth at the
        message's boot time, over the whole run after the hand-over and over the denied part."""
        if not self.positions or len(t) < 2:
            return {"ekf_rmse_h_m": None, "ekf_max_h_m": None, "ekf_rmse_h_denied_m": None, "ekf_max_h_denied_m": None,
                    "ekf_samples_denied": 0}
        p = np.array(self.positions)
        keep = (p[:, 0] >= t[0]) & (p[:, 0] <= t[-1])
        p = p[keep]
        true_n = np.interp(p[:, 0], t, truth[:, 0])
        true_e = np.interp(p[:, 0], t, truth[:, 1])
        err = np.hypot(p[:, 1] - true_n, p[:, 2] - true_e)
        after = p[:, 0] >= (self.flight.handed_over_t if self.flight and self.flight.handed_over_t is not None else math.inf)
        denied = after & np.array([any(t0 <= x < t1 for t0, t1 in self.denial) for x in p[:, 0]], bool)

        def rmse(mask):
            return float(np.sqrt(np.mean(err[mask] ** 2))) if mask.any() else None

        return {"ekf_rmse_h_m": rmse(after), "ekf_max_h_m": float(err[after].max()) if after.any() else None,
                "ekf_rmse_h_denied_m": rmse(denied), "ekf_max_h_denied_m": float(err[denied].max()) if denied.any() else None,
                "ekf_samples_denied": int(denied.sum())}
