"""Fly ArduPilot's own SITL copter and keep the logs it makes, so the log import is tested on
real autopilot output (real EKF3, real DataFlash writer, real MAVLink streams) and not only on
logs we generate ourselves.

The binaries are test fixtures of the project's machines, not part of orthonav: ArduPilot is
GPLv3, so we never copy, vendor or ship them. `find_sitl` looks for them (``$ORTHONAV_SITL_DIR``,
else ``shared/sitl`` next to the repository) and returns None when absent, so a test can skip.

`sitl_session` is a context manager that starts ``arducopter --model quad`` in an empty working
folder (SITL writes eeprom.bin and logs/*.BIN there), connects to its SERIAL0 as a ground station,
records every MAVLink message it receives as a .tlog (per packet an 8-byte big-endian UNIX-µs
receive stamp, then the packet, as MAVProxy and QGC write them), sets the parameters and streams,
yields a `SitlSession` (waits, commands, modes, arm, take-off, land, the last message per type,
the STATUSTEXTs, the TCP port of SERIAL1 for a second MAVLink client) and stops SITL when the
block ends, however it ends. `fly` is one use of it: wait for a GPS fix and an EKF3 position, fly a
small GUIDED pattern, land, wait for the DataFlash log to close. `gps_input_flight` is another:
the copter's only GPS is our `MavlinkBridge`'s GPS_INPUT, fed with SITL's own truth; it takes
off, hovers and lands on it, and returns what it measured (benchmarks/sitl_gps_input.py).
Timeouts count the autopilot's boot clock (simulated seconds), so they hold at any speedup; a
wall-clock cap and a stall check (`STALL_WALL_S` without MAVLink) catch a SITL that hangs.

With ``speedup > 1`` the tlog's receive stamps advance `speedup` times slower than the autopilot
clock. The importer times most messages by boot time, which is right either way, but places
those stamped in UNIX time (GPS_RAW_INT) by receive time: fly fixtures at speedup 1.

Command line (the committed fixtures were made so): ``python -m orthonav.logs.sitl WORKDIR``.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import fcntl
import math
import os
import random
import re
import socket
import statistics
import struct
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import NoReturn

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # before mavutil: SITL talks MAVLink 2 and so do we
from pymavlink import mavutil

from orthonav.logs.mavlink_bridge import MavlinkBridge, gps_seconds
from orthonav.nav.errors import ConfigError, SimError
from orthonav.nav.geo import LocalFrame
from orthonav.nav.geoid import geoid_undulation_m
from orthonav.nav.messages import EstimatorStatus, NavEstimate
from orthonav.nav.rotation import quat_from_euler

mavutil.set_dialect("ardupilotmega")  # re-reads MAVLINK20 in case mavutil was imported before us
M = mavutil.mavlink

SITL_DIR_ENV = "ORTHONAV_SITL_DIR"
DEFAULT_SITL_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "sitl"
BASE_PORT = 5760          # SERIAL0 of instance 0; instance I serves on BASE_PORT + 10 * I
SERIAL_PORT_OFFSETS = {0: 0, 1: 2, 2: 3}  # SITL's TCP ports: SERIAL0 5760, SERIAL1 5762, SERIAL2 5763 (+ 10 * I)
STALL_WALL_S = 15.0       # no MAVLink for this long (wall clock) means SITL hung or died
HEARTBEAT_WALL_S = 30.0
LOG_PERSIST_S = 15.0      # AP_Logger goes on logging this long after disarm (seen on this build)

# ArduCopter LOG_BITMASK bits (ArduCopter/defines.h). BARO is written under the IMU bit and GPA
# with GPS; ATTITUDE_MED gives ATT at 10 Hz; IMU alone is 25 Hz, IMU_FAST the 400 Hz loop rate
# (then capped by LOG_FILE_RATEMAX). Nothing else: PID, RCIN/RCOUT, CTUN, NTUN... add megabytes.
LOG_ATTITUDE_MED = 1 << 1
LOG_GPS = 1 << 2
LOG_IMU = 1 << 7
LOG_IMU_FAST = 1 << 18

DEFAULT_PARAMS: dict[str, float] = {
    "LOG_BITMASK": LOG_ATTITUDE_MED | LOG_GPS | LOG_IMU | LOG_IMU_FAST,
    "LOG_DISARMED": 0,        # the .bin holds the flight only (opened at arming)
    "LOG_FILE_DSRMROT": 1,    # one .bin per flight, closed after disarm
    "EK3_LOG_LEVEL": 3,       # no XKF* streaming records: most of a default log, not imported
    "LOG_FILE_RATEMAX": 100,  # Hz cap on streaming records: IMU (both IMUs) and SITL's SIM2 truth, 400 Hz else
    "SIM_ESC_TELEM": 0,       # SITL's simulated ESC telemetry would add ESC/ESCX records per motor
}
# Parameters read only at boot go in a defaults file after ArduPilot's own (a PARAM_SET would
# need a reboot); the flight checks their PARAM_VALUE. None by default. (SIM_IMU_COUNT 1 would
# halve the IMU records, but then this build refuses to arm: "3D Accel calibration needed".)
DEFAULT_BOOT_PARAMS: dict[str, float] = {}

# Telemetry the tlog must hold, in simulated Hz. GPS_RAW_INT at the receiver's own 5 Hz
# (GPS1_RATE_MS 200): ArduPilot streams at the requested rate and repeats the last fix when
# asked for more. GLOBAL_POSITION_INT and EKF_STATUS_REPORT also drive the flight; SYSTEM_TIME
# ties UNIX time to boot time.
DEFAULT_RATES_HZ: dict[str, float] = {
    "HIGHRES_IMU": 50.0, "RAW_IMU": 50.0, "SCALED_PRESSURE": 20.0, "ATTITUDE": 25.0,
    "GPS_RAW_INT": 5.0, "GLOBAL_POSITION_INT": 10.0, "EKF_STATUS_REPORT": 2.0, "SYS_STATUS": 1.0,
    "SYSTEM_TIME": 1.0,
}
_FLIGHT_STREAMS = ("GLOBAL_POSITION_INT", "GPS_RAW_INT", "EKF_STATUS_REPORT")  # the session's waits watch these
# A session's streams unless the caller names its own (with _FLIGHT_STREAMS always added at DEFAULT_RATES_HZ).
SESSION_RATES_HZ: dict[str, float] = {"ATTITUDE": 10.0, "SYS_STATUS": 1.0, "SYSTEM_TIME": 1.0}

_EKF_READY = M.EKF_ATTITUDE | M.EKF_VELOCITY_HORIZ | M.EKF_POS_HORIZ_ABS | M.EKF_POS_VERT_ABS | M.EKF_PRED_POS_HORIZ_ABS
_EKF_BAD = M.EKF_CONST_POS_MODE | M.EKF_UNINITIALIZED | M.EKF_GPS_GLITCHING
_POSITION_ONLY = (M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE
                  | M.POSITION_TARGET_TYPEMASK_AX_IGNORE | M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
                  | M.POSITION_TARGET_TYPEMASK_YAW_IGNORE | M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)


class SitlError(SimError):
    """ArduPilot SITL did not start, did not answer, or refused or failed a step of the flight."""


class SitlCancelled(SitlError):
    """A wait ended by `SitlSession.cancel()` (the run is ending): not a failure of the autopilot."""


@dataclass(frozen=True)
class SitlInstall:
    """Where a usable SITL build is: the binary, ArduPilot's default parameters for its model,
    and the upstream commit it was built from (read from the folder's README, None if unstated)."""

    directory: Path
    binary: Path
    defaults: Path
    commit: str | None


@dataclass(frozen=True)
class FlightPlan:
    """What to fly: take off to `altitude_m`, visit `waypoints_ne` (metres north/east of the
    take-off point) in GUIDED, then `end` ("LAND" or "RTL") until the autopilot disarms.
    The default is a closed 80 m square at 30 m, about 100 s from arming to disarm."""

    altitude_m: float = 30.0
    waypoints_ne: tuple[tuple[float, float], ...] = ((80.0, 0.0), (80.0, 80.0), (0.0, 80.0), (0.0, 0.0))
    arrive_radius_m: float = 3.0
    end: str = "LAND"

    def __post_init__(self) -> None:
        if self.end not in ("LAND", "RTL"):
            raise ConfigError(f"FlightPlan.end: expected 'LAND' or 'RTL', got {self.end!r}")
        if not 2.0 <= self.altitude_m <= 120.0:
            raise ConfigError(f"FlightPlan.altitude_m: expected 2..120 m, got {self.altitude_m}")
        if self.arrive_radius_m <= 0.0:
            raise ConfigError(f"FlightPlan.arrive_radius_m: expected > 0 m, got {self.arrive_radius_m}")


@dataclass(frozen=True)
class MissionItem:
    """One mission item as MISSION_ITEM_INT carries it: a MAV_CMD (`command`), its MAV_FRAME,
    latitude/longitude (deg), altitude (m, in `frame`) and param1..4. ArduPilot keeps item 0 as
    home (it overwrites it with the real home): a mission's first item is a placeholder for it."""

    command: int
    frame: int = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_m: float = 0.0
    params: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    @property
    def name(self) -> str:
        entry = M.enums["MAV_CMD"].get(self.command)
        return entry.name if entry is not None else f"MAV_CMD {self.command}"


@dataclass
class MissionFlight:
    """What `SitlSession.fly_mission` saw. Times are the autopilot's boot clock (simulated s)."""

    count: int                                # items uploaded, home (item 0) included
    reached: list[tuple[int, float]]          # MISSION_ITEM_REACHED seq and the boot time it came at, in order
    current: list[int]                        # MISSION_CURRENT seqs, each change once
    last_reached: bool                        # MISSION_ITEM_REACHED for the last item (count - 1)
    armed_boot_s: float
    started_boot_s: float                     # MAV_CMD_MISSION_START accepted
    disarmed_boot_s: float | None             # None if still armed when the wait ended
    max_rel_alt_m: float                      # GLOBAL_POSITION_INT relative altitude during the mission
    final_rel_alt_m: float                    # at the end
    statustexts: list[str] = field(default_factory=list)

    @property
    def disarmed(self) -> bool:
        return self.disarmed_boot_s is not None

    @property
    def landed(self) -> bool:
        """Disarmed within 1 m of home's altitude."""
        return self.disarmed and abs(self.final_rel_alt_m) < 1.0


@dataclass
class SitlFlight:
    """The logs of one SITL flight and what was flown (for SOURCE notes and test messages)."""

    tlog: Path
    bins: list[Path]
    workdir: Path
    binary: Path
    sitl_commit: str | None             # from the SITL folder's README
    firmware: str                       # from the autopilot's AUTOPILOT_VERSION, e.g. "4.7.0-dev git 0bf03fb2"
    model: str
    speedup: float
    instance: int
    sysid: int
    plan: FlightPlan
    params: dict[str, float]            # as the autopilot echoed them in PARAM_VALUE
    rates_hz: dict[str, float]
    home: tuple[float, float, float]    # lat, lon (deg), altitude MSL (m) at take-off
    waypoints: list[tuple[float, float]]  # lat, lon (deg) of each target
    armed_boot_s: float                 # autopilot boot clock at arming / disarm (simulated s)
    disarmed_boot_s: float
    wall_s: float
    started_utc: str
    statustexts: list[str] = field(default_factory=list)

    @property
    def duration_s(self) -> float:
        """Simulated seconds from arming to disarm."""
        return self.disarmed_boot_s - self.armed_boot_s


# --------------------------------------------------------------------------- finding SITL
def sitl_search_dirs() -> list[Path]:
    """The folders `find_sitl` looks in, first match wins (also for skip messages)."""
    env = os.environ.get(SITL_DIR_ENV)
    return ([Path(env).expanduser()] if env else []) + [DEFAULT_SITL_DIR]


def find_sitl(vehicle: str = "arducopter", defaults: str = "copter.parm",
              directories: Sequence[Path] | None = None) -> SitlInstall | None:
    """The first folder of `directories` (default `sitl_search_dirs`) holding an executable
    `vehicle` and its `defaults` parameter file, or None. Nothing is copied: SITL runs from where it is."""
    for directory in (sitl_search_dirs() if directories is None else directories):
        binary, parm = directory / vehicle, directory / defaults
        if binary.is_file() and os.access(binary, os.X_OK) and parm.is_file():
            return SitlInstall(directory.resolve(), binary.resolve(), parm.resolve(), _readme_commit(directory))
    return None


def _readme_commit(directory: Path) -> str | None:
    readme = directory / "README.md"
    if not readme.is_file():
        return None
    found = re.search(r"commit\s+([0-9a-f]{40})", readme.read_text(errors="replace"))
    return found.group(1) if found else None


def port_in_use(port: int) -> bool:
    """Something listens on TCP `port` of loopback (a SITL instance serving its SERIAL0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


_LOCK_GUARD = threading.RLock()  # one process's holds of the file lock, counted (flock does not nest)
_lock_holds: list = []


@contextlib.contextmanager
def instance_lock() -> Iterator[None]:
    """Held from picking an instance until its SITL serves SERIAL0, so that sessions started at
    the same moment (pytest-xdist workers, two scripts) do not pick the same instance. Nests
    within a process: a caller that binds an instance's ports itself before `sitl_session`
    (the JSON physics link) holds it around both."""
    with _LOCK_GUARD:
        if not _lock_holds:  # the outermost hold takes the file lock
            lock = open(Path(tempfile.gettempdir()) / "orthonav-sitl-instances.lock", "a+")
            fcntl.flock(lock, fcntl.LOCK_EX)
            _lock_holds.append(lock)
        else:
            _lock_holds.append(None)
        try:
            yield
        finally:
            held = _lock_holds.pop()
            if held is not None:
                fcntl.flock(held, fcntl.LOCK_UN)
                held.close()


def _pick_instance(instance: int | None) -> int:
    """A SITL instance whose SERIAL0 port nobody serves yet: a SITL already on that port (another
    test, another engineer's run) would take our commands."""
    for i in [instance] if instance is not None else range(10):
        if not port_in_use(BASE_PORT + 10 * i):
            return i
    if instance is not None:
        raise SitlError(f"TCP port {BASE_PORT + 10 * instance} (SITL instance {instance}) is already served by another process")
    raise SitlError(f"TCP ports {BASE_PORT}..{BASE_PORT + 90} (SITL instances 0-9) are all in use")


# --------------------------------------------------------------------------- the link
class _Link:
    """One MAVLink connection to SITL. Every received message goes through `pump`, which writes it
    to the tlog and keeps what the waits look at: the last message per type, the boot clock and
    the last STATUSTEXTs (for error messages); then it hands the message to each listener."""

    def __init__(self, conn, tlog, proc: subprocess.Popen, output: Path, speedup: float) -> None:
        self.conn, self.tlog, self.proc, self.output, self.speedup = conn, tlog, proc, output, speedup
        self.last: dict[str, object] = {}   # the autopilot's last message per type
        self.others: dict[tuple[tuple[int, int], str], object] = {}  # other systems' and components', per (source, type)
        self.autopilot: tuple[int, int] | None = None  # (sysid, compid) once its HEARTBEAT came; before, all count
        self.texts: collections.deque[str] = collections.deque(maxlen=12)
        self.all_texts: list[str] = []
        self.listeners: list[Callable[[object], None]] = []
        self.boot_s = 0.0
        self.target = (1, 1)
        self.firmware = ""
        self._heard = time.monotonic()
        self._beat = 0.0
        self.cancelled = threading.Event()

    def pump(self, wall_timeout: float = 0.05):
        """Receive at most one message and return it if the autopilot sent it (None if none came
        within `wall_timeout`, or it came from another client: the listeners get those too).
        SitlCancelled once `cancelled` is set (from another thread)."""
        if self.cancelled.is_set():
            raise SitlCancelled("ArduPilot SITL: the wait was cancelled (the session is ending)")
        now = time.monotonic()
        if now - self._beat >= 1.0:  # we are a GCS: send its heartbeat like any ground station
            self._beat = now
            self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        msg = self.conn.recv_match(blocking=True, timeout=wall_timeout)
        if msg is None or msg.get_type() == "BAD_DATA":
            if self.proc.poll() is not None:
                self.fail(f"SITL exited with status {self.proc.returncode}")
            if time.monotonic() - self._heard > STALL_WALL_S:
                self.fail(f"SITL sent no MAVLink for {STALL_WALL_S:.0f} s (wall clock)")
            return None
        self._heard = time.monotonic()
        self.tlog.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(msg.get_msgbuf()))
        name = msg.get_type()
        if self.autopilot is not None and (msg.get_srcSystem(), msg.get_srcComponent()) != self.autopilot:
            # routed to us from another client of the autopilot (e.g. a companion's HEARTBEAT and GPS_INPUT):
            # kept apart, so that the waits only see the autopilot's state and boot clock
            self.others[(msg.get_srcSystem(), msg.get_srcComponent()), name] = msg
            for listener in self.listeners:
                listener(msg)
            return None
        self.last[name] = msg
        boot_ms = getattr(msg, "time_boot_ms", None)
        if boot_ms is not None:
            self.boot_s = max(self.boot_s, boot_ms * 1e-3)
        if name == "STATUSTEXT":
            text = f"[{self.boot_s:7.1f} s] {msg.text.rstrip(chr(0))}"
            self.texts.append(text)
            self.all_texts.append(text)
        for listener in self.listeners:
            listener(msg)
        return msg

    def wait(self, what: str, sim_timeout_s: float, done, required: bool = True):
        """Pump until `done(msg)` returns something truthy (msg may be None) and return it. After
        `sim_timeout_s` of the autopilot's clock, or a wall-clock cap (the boot clock is unknown
        until a stream carries time_boot_ms), fail naming `what`, or return None if not `required`."""
        deadline = self.boot_s + sim_timeout_s
        wall_deadline = time.monotonic() + 30.0 + 3.0 * sim_timeout_s / self.speedup
        while True:
            result = done(self.pump())
            if result:
                return result
            if self.boot_s > deadline or time.monotonic() > wall_deadline:
                if not required:
                    return None
                self.fail(f"{what}: not done within {sim_timeout_s:.0f} s (simulated)")

    def fail(self, what: str) -> NoReturn:
        texts = "; ".join(self.texts) or "none"
        tail = ""
        if self.output.is_file():
            tail = " | ".join(self.output.read_text(errors="replace").strip().splitlines()[-5:])
        raise SitlError(f"ArduPilot SITL: {what}. Last STATUSTEXTs: {texts}. SITL output ({self.output}): {tail or 'empty'}")

    def armed(self) -> bool:
        hb = self.last.get("HEARTBEAT")
        return bool(hb is not None and hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    def mode_number(self, name: str) -> int:
        mapping = mavutil.mode_mapping_byname(self.last["HEARTBEAT"].type) or {}
        if name not in mapping:
            self.fail(f"flight mode {name} unknown for vehicle type {self.last['HEARTBEAT'].type}")
        return mapping[name]

    def position(self) -> tuple[float, float, float, float]:
        """lat, lon (deg), altitude MSL and above home (m) from the last GLOBAL_POSITION_INT."""
        p = self.last.get("GLOBAL_POSITION_INT")
        if p is None:
            self.fail("no GLOBAL_POSITION_INT received")
        return p.lat * 1e-7, p.lon * 1e-7, p.alt * 1e-3, p.relative_alt * 1e-3

    # -- requests, each checked against the autopilot's answer
    def command(self, what: str, command: int, *params: float, sim_timeout_s: float = 5.0) -> int:
        """COMMAND_LONG, then the result of its COMMAND_ACK (fails if none comes)."""
        self.conn.mav.command_long_send(*self.target, command, 0, *(list(params) + [0.0] * 7)[:7])
        ack = self.wait(f"{what} (no COMMAND_ACK)", sim_timeout_s,
                        lambda m: m if m is not None and m.get_type() == "COMMAND_ACK" and m.command == command else None)
        return ack.result

    def set_mode(self, name: str) -> None:
        mode = self.mode_number(name)
        result = self.command(f"set mode {name}", M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode)
        if result != M.MAV_RESULT_ACCEPTED:
            self.fail(f"mode {name} refused (MAV_RESULT {result})")
        self.wait(f"mode {name} in HEARTBEAT", 10.0, lambda m: m is not None and m.get_type() == "HEARTBEAT" and m.custom_mode == mode)

    def param(self, name: str, sim_timeout_s: float = 6.0):
        """The PARAM_VALUE of `name`; fails naming it when the firmware has no such parameter."""
        for _ in range(3):
            self.conn.mav.param_request_read_send(*self.target, name.encode(), -1)
            value = self.wait(f"PARAM_VALUE {name}", sim_timeout_s / 3, required=False,
                              done=lambda m: m if m is not None and m.get_type() == "PARAM_VALUE" and m.param_id == name else None)
            if value is not None:
                return value
        self.fail(f"parameter {name}: no PARAM_VALUE (does this firmware have it?)")

    def set_param(self, name: str, value: float) -> float:
        """PARAM_SET, then check that the autopilot's PARAM_VALUE echo holds `value`."""
        current = self.param(name)
        for _ in range(3):
            self.conn.mav.param_set_send(*self.target, name.encode(), float(value), current.param_type)
            echo = self.wait(f"PARAM_SET {name}={value:g} (no PARAM_VALUE)", 5.0,
                             lambda m: m if m is not None and m.get_type() == "PARAM_VALUE" and m.param_id == name else None)
            if math.isclose(echo.param_value, value, rel_tol=1e-6, abs_tol=1e-6):
                return echo.param_value
        self.fail(f"PARAM_SET {name}={value:g}: the autopilot kept {echo.param_value:g}")

    def request_rate(self, name: str, hz: float) -> None:
        msg_id = getattr(M, f"MAVLINK_MSG_ID_{name}", None)
        if msg_id is None:
            self.fail(f"message {name} is not in the ardupilotmega dialect")
        result = self.command(f"SET_MESSAGE_INTERVAL {name}", M.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
        if result != M.MAV_RESULT_ACCEPTED:
            self.fail(f"SET_MESSAGE_INTERVAL {name} at {hz:g} Hz refused (MAV_RESULT {result})")


# --------------------------------------------------------------------------- the steps
def _connect(port: int, sysid: int, proc: subprocess.Popen, output: Path, tlog, speedup: float) -> _Link:
    """Connect once SITL listens, then wait for the autopilot's heartbeat (wall clock: before it
    there is no boot clock to count). A heartbeat from another system id means another SITL won
    the port between our check and our start: fail rather than fly someone else's vehicle."""
    url = f"tcp:127.0.0.1:{port}"
    deadline = time.monotonic() + HEARTBEAT_WALL_S
    conn = None
    while conn is None:
        if proc.poll() is not None:
            _Link(None, tlog, proc, output, speedup).fail(f"SITL exited with status {proc.returncode} before serving MAVLink on {url}")
        try:
            conn = mavutil.mavlink_connection(url, source_system=255, source_component=M.MAV_COMP_ID_MISSIONPLANNER, retries=0)
        except OSError:
            if time.monotonic() > deadline:
                _Link(None, tlog, proc, output, speedup).fail(f"nothing listens on {url} after {HEARTBEAT_WALL_S:.0f} s")
            time.sleep(0.2)
    link = _Link(conn, tlog, proc, output, speedup)
    while True:
        msg = link.pump(0.2)
        if msg is not None and msg.get_type() == "HEARTBEAT" and msg.autopilot != M.MAV_AUTOPILOT_INVALID:
            if msg.get_srcSystem() != sysid:
                link.fail(f"{url} is served by system {msg.get_srcSystem()}, not our SITL (--sysid {sysid})")
            link.target = link.autopilot = (msg.get_srcSystem(), msg.get_srcComponent())
            return link
        if time.monotonic() > deadline:
            link.fail(f"no autopilot HEARTBEAT on {url} within {HEARTBEAT_WALL_S:.0f} s")


def _configure(link: _Link, rates_hz: dict[str, float], params: dict[str, float], boot_params: dict[str, float]) -> dict[str, float]:
    """Note the firmware version, start the tlog's streams, check the boot parameters, set the
    runtime ones; returns every parameter as the autopilot echoed it."""
    link.command("request AUTOPILOT_VERSION", M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    v = link.wait("AUTOPILOT_VERSION", 5.0, lambda m: m if m is not None and m.get_type() == "AUTOPILOT_VERSION" else None)
    kind = {0: "-dev", 64: "-alpha", 128: "-beta", 192: "-rc", 255: ""}.get(v.flight_sw_version & 0xFF, "")
    git = bytes(v.flight_custom_version).rstrip(b"\0").decode("ascii", "replace")
    link.firmware = f"{v.flight_sw_version >> 24}.{v.flight_sw_version >> 16 & 0xFF}.{v.flight_sw_version >> 8 & 0xFF}{kind} git {git}"
    for name, hz in rates_hz.items():
        link.request_rate(name, hz)
    echoed = {}
    for name, value in boot_params.items():
        echoed[name] = link.param(name).param_value
        if not math.isclose(echoed[name], value, rel_tol=1e-6, abs_tol=1e-6):
            link.fail(f"boot parameter {name}={value:g} did not take: the autopilot has {echoed[name]:g}")
    return echoed | {name: link.set_param(name, value) for name, value in params.items()}


def _stop(proc: subprocess.Popen, wall_s: float = 10.0) -> None:
    """SIGTERM, then SIGKILL if SITL has not exited within `wall_s`."""
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=wall_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=wall_s)


# --------------------------------------------------------------------------- the session
class SitlSession:
    """A running ArduPilot SITL and our ground-station link to it (its SERIAL0), as `sitl_session`
    yields it. Waits count the autopilot's boot clock (`boot_s`, simulated seconds, from the
    time_boot_ms of the streams); every step that the autopilot can refuse fails with a SitlError
    naming the step, the last STATUSTEXTs and the tail of SITL's output.

    A second MAVLink client (a companion computer, our MAVLink bridge) connects to
    ``tcp:127.0.0.1:<serial_port(1)>``: SITL serves SERIAL0 on TCP 5760 + 10*I, SERIAL1 on
    5762 + 10*I and SERIAL2 on 5763 + 10*I (I the instance); both SERIAL1 and SERIAL2 speak MAVLink.
    ArduPilot routes that client's messages (its HEARTBEAT, its GPS_INPUT) to our link as well:
    the waits and `last(name)` see only the autopilot's, `last(name, source)` the others'."""

    def __init__(self, link: _Link, *, install: SitlInstall, workdir: Path, model: str, speedup: float, instance: int,
                 sysid: int, rates_hz: dict[str, float], started_utc: str, tlog: Path | None, output: Path) -> None:
        self._link = link
        self.install, self.workdir, self.model, self.speedup = install, workdir, model, speedup
        self.instance, self.sysid, self.rates_hz, self.started_utc = instance, sysid, rates_hz, started_utc
        self.tlog, self.output = tlog, output
        self.params: dict[str, float] = {}  # boot and runtime parameters as the autopilot echoed them

    # -- state
    @property
    def proc(self) -> subprocess.Popen:
        """The SITL process (``proc.poll()`` is not None once the session has ended)."""
        return self._link.proc

    @property
    def firmware(self) -> str:
        """From AUTOPILOT_VERSION, e.g. "4.7.0-dev git 90700977"."""
        return self._link.firmware

    @property
    def boot_s(self) -> float:
        """The autopilot's boot clock (simulated s) as of the last message with time_boot_ms."""
        return self._link.boot_s

    @property
    def statustexts(self) -> list[str]:
        """Every STATUSTEXT so far, each prefixed with the boot time it came at."""
        return list(self._link.all_texts)

    @property
    def armed(self) -> bool:
        return self._link.armed()

    def last(self, name: str, source: tuple[int, int] | None = None):
        """The last message of type `name` (a pymavlink message) from the autopilot, or from
        `source` (sysid, compid) when given (another client whose messages SITL routes to us); None if none came."""
        if source is None or source == self._link.autopilot:
            return self._link.last.get(name)
        return self._link.others.get((tuple(source), name))

    def position(self) -> tuple[float, float, float, float]:
        """lat, lon (deg), altitude MSL and above home (m) from the last GLOBAL_POSITION_INT."""
        return self._link.position()

    def position_ready(self) -> bool:
        """GPS_RAW_INT has a 3D fix and EKF3 reports attitude, horizontal velocity and absolute
        horizontal and vertical position, without constant-position mode or a GPS glitch."""
        gps, ekf = self.last("GPS_RAW_INT"), self.last("EKF_STATUS_REPORT")
        return bool(gps is not None and gps.fix_type >= 3 and ekf is not None
                    and ekf.flags & _EKF_READY == _EKF_READY and not ekf.flags & _EKF_BAD)

    def serial_port(self, serial: int = 1) -> int:
        """The TCP port SITL serves its SERIALn on (n in 0..2; SERIAL3/4 are its simulated GPSes)."""
        if serial not in SERIAL_PORT_OFFSETS:
            raise ConfigError(f"SitlSession.serial_port: SITL serves SERIAL0..2 on TCP, not SERIAL{serial}")
        return BASE_PORT + SERIAL_PORT_OFFSETS[serial] + 10 * self.instance

    @property
    def serial1_port(self) -> int:
        return self.serial_port(1)

    # -- the link
    def on_message(self, listener: Callable[[object], None]) -> Callable[[], None]:
        """Call `listener(msg)` with every message received from now on, also inside the waits
        (so a caller can feed the autopilot while it waits for an arm or a climb); returns the
        function that stops it."""
        self._link.listeners.append(listener)
        return lambda: self._link.listeners.remove(listener) if listener in self._link.listeners else None

    def pump(self, wall_timeout_s: float = 0.05):
        """Receive at most one message; the autopilot's, or None (none came within `wall_timeout_s`,
        or it was another client's: `on_message` listeners get every message)."""
        return self._link.pump(wall_timeout_s)

    def cancel(self) -> None:
        """End the waits of another thread at once (SitlCancelled from its next pump): with an
        external physics in lockstep, a held aircraft stops the autopilot's clock and its
        messages, and a wait would otherwise run on to its wall-clock cap."""
        self._link.cancelled.set()

    def wait(self, what: str, sim_timeout_s: float, done: Callable[[object], object], required: bool = True):
        """Pump until `done(msg)` (msg may be None) returns something truthy and return that;
        after `sim_timeout_s` on the boot clock fail naming `what` (or return None if not `required`)."""
        return self._link.wait(what, sim_timeout_s, done, required)

    def wait_s(self, seconds: float, what: str = "pause") -> None:
        """Pump for `seconds` of the boot clock."""
        until = self.boot_s + seconds
        self.wait(what, seconds + 10.0, lambda m: self.boot_s >= until)

    def fail(self, what: str) -> NoReturn:
        """Raise a SitlError naming `what`, the last STATUSTEXTs and the tail of SITL's output."""
        self._link.fail(what)

    # -- requests
    def command(self, command: int, *params: float, what: str | None = None, sim_timeout_s: float = 5.0) -> int:
        """COMMAND_LONG to the autopilot; the MAV_RESULT of its COMMAND_ACK."""
        return self._link.command(what or f"command {command}", command, *params, sim_timeout_s=sim_timeout_s)

    def param(self, name: str) -> float:
        """The autopilot's value of parameter `name` (fails if the firmware has no such parameter)."""
        return float(self._link.param(name).param_value)

    def set_param(self, name: str, value: float) -> float:
        """Set `name` at runtime and return the value the autopilot echoed (fails if it kept another)."""
        return float(self._link.set_param(name, value))

    def request_rate(self, name: str, hz: float) -> None:
        """SET_MESSAGE_INTERVAL for message `name` on this link, in simulated Hz."""
        self._link.request_rate(name, hz)

    def rc_override(self, channels: dict[int, int]) -> None:
        """RC_CHANNELS_OVERRIDE: channel number (1..18) -> PWM µs; the other channels are released
        (0 for 1..8, 65534 for 9..18, as MAVLink defines). Nothing acknowledges it, and ArduPilot
        drops an override after RC_OVERRIDE_TIME (default 3 s): send it again at least that often."""
        bad = [ch for ch in channels if not 1 <= ch <= 18]
        if bad:
            raise ConfigError(f"SitlSession.rc_override: channels are 1..18, got {bad}")
        values = [channels.get(ch, 0 if ch <= 8 else 65534) for ch in range(1, 19)]
        self._link.conn.mav.rc_channels_override_send(*self._link.target, *values)

    def mode_number(self, name: str) -> int:
        return self._link.mode_number(name)

    def set_mode(self, name: str) -> None:
        """Switch flight mode and wait for the HEARTBEAT to show it."""
        self._link.set_mode(name)

    def expect_flying(self, mode: str) -> None:
        """Fail unless the vehicle is armed and in flight mode `mode`."""
        hb = self.last("HEARTBEAT")
        if not self.armed:
            self.fail("disarmed in flight")
        if hb.custom_mode != self.mode_number(mode):
            self.fail(f"left {mode} (now custom mode {hb.custom_mode})")

    def arm(self, sim_timeout_s: float = 60.0) -> None:
        """Arm, retrying every 2 s while pre-arm checks still fail; their STATUSTEXTs end up in the error."""
        deadline = self.boot_s + sim_timeout_s
        while self.boot_s < deadline:
            if self.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arm") == M.MAV_RESULT_ACCEPTED:
                self.wait("armed flag in HEARTBEAT", 5.0, lambda m: self.armed)
                return
            self.wait_s(2.0, "retry pause")
        self.fail(f"arming refused for {sim_timeout_s:.0f} s (simulated)")

    def takeoff(self, altitude_m: float, sim_timeout_s: float | None = None, mode: str = "GUIDED") -> None:
        """NAV_TAKEOFF to `altitude_m` above home (armed, in `mode`), then wait until the relative
        altitude is within 1 m of it."""
        if self.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude_m, what="takeoff") != M.MAV_RESULT_ACCEPTED:
            self.fail("NAV_TAKEOFF refused")
        timeout = altitude_m + 30.0 if sim_timeout_s is None else sim_timeout_s
        self.wait(f"climb to {altitude_m:g} m", timeout, lambda m: self.expect_flying(mode) or self.position()[3] >= altitude_m - 1.0)

    def goto(self, lat_deg: float, lon_deg: float, relative_alt_m: float) -> None:
        """SET_POSITION_TARGET_GLOBAL_INT (position only, altitude above home): a GUIDED target.
        Nothing acknowledges it; wait on `position()` for the arrival."""
        self._link.conn.mav.set_position_target_global_int_send(
            0, *self._link.target, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, _POSITION_ONLY, round(lat_deg * 1e7), round(lon_deg * 1e7),
            relative_alt_m, 0, 0, 0, 0, 0, 0, 0, 0)

    def land(self, mode: str = "LAND", sim_timeout_s: float | None = None) -> None:
        """Switch to `mode` (LAND, RTL) and wait until the autopilot disarms."""
        self.set_mode(mode)
        timeout = max(self.position()[3], 0.0) / 0.5 + 90.0 if sim_timeout_s is None else sim_timeout_s
        self.wait(f"{mode} until disarmed", timeout, lambda m: not self.armed)

    # -- missions
    def upload_mission(self, items: Sequence[MissionItem], sim_timeout_s: float = 10.0) -> int:
        """Upload `items` (item 0 is home for ArduPilot) with the MAVLink mission protocol:
        MISSION_COUNT, then answer each MISSION_REQUEST_INT (MISSION_ITEM_INT) or legacy
        MISSION_REQUEST (MISSION_ITEM) until the MISSION_ACK. Returns the number of items.
        Raises SitlError naming the item and the MAV_MISSION_RESULT when the ack is not
        MAV_MISSION_ACCEPTED, when the autopilot asks for an item beyond the count, or when it
        goes quiet for `sim_timeout_s` (simulated) mid-upload."""
        items = list(items)
        if not items:
            raise ConfigError("SitlSession.upload_mission: no items (item 0, home, at least)")
        link = self._link
        link.conn.mav.mission_count_send(*link.target, len(items))
        sent: list[int] = []

        def answer(m):
            if m is None:
                return None
            name = m.get_type()
            if name == "MISSION_ACK" and getattr(m, "mission_type", 0) == M.MAV_MISSION_TYPE_MISSION:
                return m
            if name in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and getattr(m, "mission_type", 0) == M.MAV_MISSION_TYPE_MISSION:
                if not 0 <= m.seq < len(items):
                    self.fail(f"mission upload: the autopilot asked for item {m.seq} of a {len(items)}-item mission")
                self._send_item(m.seq, items[m.seq], as_int=name == "MISSION_REQUEST_INT")
                sent.append(m.seq)
                deadline[0] = self.boot_s + sim_timeout_s
            return None

        deadline = [self.boot_s + sim_timeout_s]  # moved on by each request: the timeout is per item
        ack = self.wait("mission upload", 3.0 * sim_timeout_s * len(items), lambda m: answer(m) or self.boot_s > deadline[0])
        if ack is True:
            awaited = f"item {sent[-1] + 1} request" if sent and sent[-1] + 1 < len(items) else "MISSION_ACK" if sent else "first item request"
            self.fail(f"mission upload of {len(items)} items: no {awaited} within {sim_timeout_s:g} s (simulated), items sent {sent}")
        result = M.enums["MAV_MISSION_RESULT"].get(ack.type)
        result_name = result.name if result is not None else f"MAV_MISSION_RESULT {ack.type}"
        if ack.type != M.MAV_MISSION_ACCEPTED:
            seq = sent[-1] if sent else None
            item = f"item {seq} ({items[seq].name})" if seq is not None else "MISSION_COUNT (before any item)"
            self.fail(f"mission upload refused at {item}: MISSION_ACK {result_name}")
        if sorted(set(sent)) != list(range(len(items))):
            self.fail(f"mission upload: MISSION_ACK {result_name} but items {sorted(set(range(len(items))) - set(sent))} never requested")
        self._mission_count = len(items)
        return len(items)

    def _send_item(self, seq: int, item: MissionItem, as_int: bool) -> None:
        mav, target = self._link.conn.mav, self._link.target
        p1, p2, p3, p4 = (list(item.params) + [0.0] * 4)[:4]
        if as_int:
            mav.mission_item_int_send(*target, seq, item.frame, item.command, 0, 1, p1, p2, p3, p4,
                                      round(item.lat_deg * 1e7), round(item.lon_deg * 1e7), item.alt_m)
        else:  # MISSION_ITEM: float degrees, and the non-INT frame of the same meaning
            frame = {M.MAV_FRAME_GLOBAL_INT: M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                     M.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT: M.MAV_FRAME_GLOBAL_TERRAIN_ALT}.get(item.frame, item.frame)
            mav.mission_item_send(*target, seq, frame, item.command, 0, 1, p1, p2, p3, p4, item.lat_deg, item.lon_deg, item.alt_m)

    def start_mission(self, arm_mode: str = "GUIDED", on_armed: Callable[[], None] | None = None) -> float:
        """Start the mission last uploaded as ArduCopter wants it started from MAVLink: arm in
        `arm_mode` (GUIDED), call `on_armed()` (e.g. hand the motors to the autopilot), switch to
        AUTO, then MAV_CMD_MISSION_START (which also sets the copter's auto-armed state, so no
        throttle is needed). Returns the boot time it armed at."""
        self.set_mode(arm_mode)
        self.arm()
        armed_s = self.boot_s
        if on_armed is not None:
            on_armed()
        self.set_mode("AUTO")
        result = self.command(M.MAV_CMD_MISSION_START, 0, 0, what="MISSION_START")
        if result != M.MAV_RESULT_ACCEPTED:
            self.fail(f"MAV_CMD_MISSION_START refused (MAV_RESULT {result})")
        return armed_s

    def fly_mission(self, sim_timeout_s: float = 300.0, arm_mode: str = "GUIDED") -> MissionFlight:
        """Fly the mission last uploaded with `upload_mission`, started by `start_mission` (arm in
        `arm_mode`, AUTO, MAV_CMD_MISSION_START). Waits on the boot clock until the autopilot
        disarms (the mission ends with RTL or LAND) or `sim_timeout_s` passes, noting
        MISSION_ITEM_REACHED and MISSION_CURRENT; fails if it leaves AUTO while armed."""
        count = getattr(self, "_mission_count", None)
        if count is None:
            raise ConfigError("SitlSession.fly_mission: upload a mission first (upload_mission)")
        reached: list[tuple[int, float]] = []
        current: list[int] = []
        alts: list[float] = []

        def note(m) -> None:
            name = m.get_type()
            if name == "MISSION_ITEM_REACHED":
                reached.append((int(m.seq), self.boot_s))
            elif name == "MISSION_CURRENT" and (not current or current[-1] != m.seq):
                current.append(int(m.seq))
            elif name == "GLOBAL_POSITION_INT":
                alts.append(m.relative_alt * 1e-3)

        self.request_rate("MISSION_CURRENT", 2.0)  # not among the session's streams otherwise
        stops: list[Callable[[], None]] = []
        try:
            armed_s = self.start_mission(arm_mode, on_armed=lambda: stops.append(self.on_message(note)))
            started_s = self.boot_s
            auto = self.mode_number("AUTO")

            def done(m) -> bool:
                if not self.armed:
                    return True
                if self.last("HEARTBEAT").custom_mode != auto:
                    self.fail(f"left AUTO during the mission (now custom mode {self.last('HEARTBEAT').custom_mode}); reached {reached}")
                return False

            finished = self.wait("mission in AUTO until disarmed", sim_timeout_s, done, required=False)
            disarmed_s = self.boot_s if finished else None
            if finished:
                self.wait_s(1.0, "MISSION_ITEM_REACHED after disarm")  # the last one may trail the disarm
        finally:
            for stop in stops:
                stop()
        return MissionFlight(count=count, reached=reached, current=current, last_reached=any(seq == count - 1 for seq, _ in reached),
                             armed_boot_s=armed_s, started_boot_s=started_s, disarmed_boot_s=disarmed_s,
                             max_rel_alt_m=max(alts, default=0.0), final_rel_alt_m=self.position()[3], statustexts=self.statustexts)


@contextlib.contextmanager
def sitl_session(workdir: str | Path, *, install: SitlInstall | None = None, model: str = "quad", speedup: float = 1.0,
                 instance: int | None = None, params: dict[str, float] | None = None, boot_params: dict[str, float] | None = None,
                 extra_defaults: Sequence[str | Path] = (), rates_hz: dict[str, float] | None = None,
                 home: tuple[float, float, float, float] | None = None, sysid: int | None = None,
                 tlog: bool = True, wall_speedup: float | None = None) -> Iterator[SitlSession]:
    """Start ArduPilot SITL in the empty folder `workdir`, connect, configure, and yield the
    `SitlSession`; SITL is stopped when the block ends, however it ends (also on an exception or
    KeyboardInterrupt).

    The defaults files are ArduPilot's own for the model, then `extra_defaults` (e.g. a file with
    ``GPS1_TYPE 14``), then `boot_params` written to one more file (checked by a PARAM read);
    `params` are set at runtime (PARAM_SET, checked against the echo). `rates_hz` are the streams
    on our link (default `SESSION_RATES_HZ`; GLOBAL_POSITION_INT, GPS_RAW_INT and
    EKF_STATUS_REPORT are always requested, the waits watch them). `home` is SITL's
    ``--home lat,lon,alt,yaw`` (default its own: CMAC, Canberra), `instance` None takes the first
    free SITL instance, `sysid` (MAV_SYSID, default random in 2..250) tells our SITL from one
    started beside it. With `tlog` every message received is kept in ``workdir/flight.tlog``.
    `wall_speedup` is the pace the waits' wall-clock caps assume (default `speedup`): lower it when
    an external physics (the JSON backend, in lockstep) runs the autopilot's clock slower."""
    install = install or find_sitl()
    if install is None:
        raise SitlError(f"ArduPilot SITL not found: set {SITL_DIR_ENV} to a folder with arducopter and copter.parm "
                        f"(looked in {', '.join(map(str, sitl_search_dirs()))})")
    if not speedup > 0:
        raise ConfigError(f"sitl_session.speedup: expected > 0, got {speedup}")
    workdir = Path(workdir).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    if any(workdir.iterdir()):
        raise SitlError(f"{workdir}: SITL needs an empty working folder (it writes eeprom.bin and logs/ there)")
    defaults = [str(install.defaults)]
    for extra in extra_defaults:
        if not Path(extra).is_file():
            raise ConfigError(f"sitl_session.extra_defaults: {extra} is not a file")
        defaults.append(str(Path(extra).resolve()))
    params = dict(params or {})
    boot_params = dict(boot_params or {})
    rates_hz = dict(SESSION_RATES_HZ if rates_hz is None else rates_hz)
    for name in _FLIGHT_STREAMS:
        rates_hz.setdefault(name, DEFAULT_RATES_HZ[name])
    sysid = random.randint(2, 250) if sysid is None else sysid
    if boot_params:
        extra = workdir / "orthonav-boot.parm"
        extra.write_text("".join(f"{name} {value:g}\n" for name, value in boot_params.items()))
        defaults.append(str(extra))
    output = workdir / f"{install.binary.name}.out"
    tlog_path = workdir / "flight.tlog" if tlog else None
    started_utc = datetime.now(UTC).isoformat(timespec="seconds")
    link = None
    with contextlib.ExitStack() as files:
        out = files.enter_context(open(output, "wb"))
        tlog_file = files.enter_context(open(tlog_path or os.devnull, "wb"))
        picking = files.enter_context(contextlib.ExitStack())
        picking.enter_context(instance_lock())
        instance = _pick_instance(instance)
        cmd = [str(install.binary), "--model", model, "--speedup", f"{speedup:g}", "--defaults", ",".join(defaults),
               f"-I{instance}", "--sysid", str(sysid), "-w"]
        if home is not None:
            cmd += ["--home", ",".join(f"{x:.10g}" for x in home)]
        proc = subprocess.Popen(cmd, cwd=workdir, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT)
        try:
            link = _connect(BASE_PORT + 10 * instance, sysid, proc, output, tlog_file,
                            speedup if wall_speedup is None else wall_speedup)
            picking.close()  # our SITL serves its SERIAL0 now: a session starting beside us sees the instance taken
            session = SitlSession(link, install=install, workdir=workdir, model=model, speedup=speedup, instance=instance,
                                  sysid=sysid, rates_hz=rates_hz, started_utc=started_utc, tlog=tlog_path, output=output)
            session.params = _configure(link, rates_hz, params, boot_params)
            yield session
        finally:
            if link is not None and link.conn is not None:
                link.conn.close()
            _stop(proc)


# --------------------------------------------------------------------------- the flight
@dataclass
class _Flown:
    home: tuple[float, float, float]
    targets: list[tuple[float, float]]
    armed_s: float
    disarmed_s: float


def _fly_plan(s: SitlSession, plan: FlightPlan) -> _Flown:
    """GUIDED, arm, take off, visit each waypoint, then LAND/RTL until disarmed."""
    s.set_mode("GUIDED")
    s.arm()
    armed_s = s.boot_s
    lat0, lon0, alt0, _ = s.position()
    frame = LocalFrame(lat0, lon0, alt0)  # MSL height as frame height: only horizontal offsets are used
    s.takeoff(plan.altitude_m)
    targets, prev = [], (0.0, 0.0)
    for north, east in plan.waypoints_ne:
        lat, lon, _ = (float(x) for x in frame.ned_to_geodetic([north, east, 0.0]))
        targets.append((lat, lon))
        s.goto(lat, lon, plan.altitude_m)

        def arrived(m, target=(north, east)) -> bool:
            s.expect_flying("GUIDED")
            n, e, _ = frame.geodetic_to_ned(*s.position()[:3])
            return math.hypot(n - target[0], e - target[1]) <= plan.arrive_radius_m

        leg = math.hypot(north - prev[0], east - prev[1])
        s.wait(f"reach waypoint {north:g} m N, {east:g} m E", leg / 2.0 + 30.0, arrived)
        prev = (north, east)
    s.land(plan.end, plan.altitude_m / 0.5 + 90.0)
    return _Flown((lat0, lon0, alt0), targets, armed_s, s.boot_s)


def _closed_bins(s: SitlSession, quiet_s: float = 3.0) -> list[Path]:
    """The .BIN files once ArduPilot has closed them. It goes on logging for `LOG_PERSIST_S`
    after disarm; stopping SITL before would lose more of the log's end. While logging, the
    writer grows the file at least every 2 s, so `quiet_s` (simulated) without growth means closed.
    (Even then the file ends inside its last record: ArduPilot writes 512-byte aligned blocks and
    drops the rest of its buffer when it closes a log.)"""
    logs = s.workdir / "logs"
    state = {"sizes": None, "since": s.boot_s, "checked": -1.0}

    def closed(m) -> bool:
        if s.boot_s - state["checked"] < 0.25:
            return False
        state["checked"] = s.boot_s
        sizes = [(b, b.stat().st_size) for b in sorted(logs.glob("*.BIN"))]
        if sizes != state["sizes"]:
            state["sizes"], state["since"] = sizes, s.boot_s
        return bool(sizes) and s.boot_s - state["since"] >= quiet_s

    s.wait(f"DataFlash log in {logs} closed after disarm", LOG_PERSIST_S + 20.0, closed)
    bins = [b for b, n in state["sizes"] if n > 0]
    if not bins:
        s.fail(f"only empty DataFlash logs in {logs} after the flight")
    return bins


def fly(workdir: str | Path, plan: FlightPlan = FlightPlan(), *, install: SitlInstall | None = None, speedup: float = 1.0,
        instance: int | None = None, params: dict[str, float] | None = None, boot_params: dict[str, float] | None = None,
        rates_hz: dict[str, float] | None = None, home: tuple[float, float, float, float] | None = None,
        sysid: int | None = None, ready_timeout_s: float = 120.0) -> SitlFlight:
    """Fly `plan` in ArduCopter SITL run in the empty folder `workdir` and return its logs.

    `params` are set at runtime with PARAM_SET (default `DEFAULT_PARAMS`: a small .bin),
    `boot_params` go in a defaults file (default `DEFAULT_BOOT_PARAMS`), `rates_hz` are the
    tlog's streams (default `DEFAULT_RATES_HZ`); `home`, `instance` and `sysid` as for
    `sitl_session`. Raises SitlError naming the failed step and the last STATUSTEXTs; SITL is
    stopped always."""
    params = dict(DEFAULT_PARAMS if params is None else params)
    boot_params = dict(DEFAULT_BOOT_PARAMS if boot_params is None else boot_params)
    rates_hz = dict(DEFAULT_RATES_HZ if rates_hz is None else rates_hz)
    wall0 = time.monotonic()
    with sitl_session(workdir, install=install, model="quad", speedup=speedup, instance=instance, params=params,
                      boot_params=boot_params, rates_hz=rates_hz, home=home, sysid=sysid) as s:
        s.wait("GPS 3D fix and EKF3 position", ready_timeout_s, lambda m: s.position_ready())
        flown = _fly_plan(s, plan)
        bins = _closed_bins(s)
    return SitlFlight(s.tlog, bins, s.workdir, s.install.binary, s.install.commit, s.firmware, s.model, speedup, s.instance, s.sysid,
                      plan, s.params, s.rates_hz, flown.home, flown.targets, flown.armed_s, flown.disarmed_s, time.monotonic() - wall0,
                      s.started_utc, s.statustexts)


# --------------------------------------------------------------------------- flying on our GPS_INPUT
GPS_INPUT_HZ = 10.0        # GPS_INPUT rate on SITL's boot clock (ArduPilot wants the mean interval < 215 ms)
GPS_INPUT_COMPID = 197     # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, the bridge's default; sysid: the vehicle's
GPS_INPUT_SIGMAS = (0.5, 1.0, 0.2)  # 1-sigma the estimate claims: horizontal m, vertical m, velocity m/s (-> hdop 0.5)
GPS_INPUT_RATES_HZ: dict[str, float] = {"ATTITUDE": 50.0, "SIM_STATE": 50.0, "GLOBAL_POSITION_INT": 10.0, "GPS_RAW_INT": 5.0,
                                        "EKF_STATUS_REPORT": 5.0, "SYS_STATUS": 1.0, "SYSTEM_TIME": 1.0}
# read back after boot: what the autopilot took the GPS and EKF3 sources from
GPS_INPUT_PARAMS = ("GPS1_TYPE", "SERIAL1_PROTOCOL", "EK3_SRC1_POSXY", "EK3_SRC1_VELXY", "EK3_SRC1_VELZ", "EK3_SRC1_POSZ",
                    "EK3_SRC1_YAW", "GPS1_DELAY_MS")


@dataclass
class GpsInputFlight:
    """What `gps_input_flight` measured. Times are the autopilot's boot clock (simulated s);
    errors are horizontal distances from SITL's truth (SIM_STATE) at the time of the message."""

    firmware: str                       # from AUTOPILOT_VERSION
    sitl_commit: str | None             # from the SITL folder's README
    speedup: float
    gps_hz: float
    altitude_m: float
    hover_s: float
    sigmas: tuple[float, float, float]  # claimed 1-sigma: horizontal m, vertical m, velocity m/s
    home: tuple[float, float, float]    # SITL's truth at the start: lat, lon (deg), altitude (m, SITL's, which it treats as MSL)
    params: dict[str, float]            # `GPS_INPUT_PARAMS` as the autopilot read them back
    bridge_messages: tuple[str, ...]    # what the bridge sends with autopilot="ardupilot"
    fix_type_before: int                # GPS_RAW_INT fix_type before any GPS_INPUT (< 3: no fix of its own)
    first_input_boot_s: float           # the first GPS_INPUT's tick
    fix_boot_s: float                   # GPS_RAW_INT first shows a 3D fix
    fix_err_m: float                    # that GPS_RAW_INT's distance from the truth, its altitude error (m)
    fix_alt_err_m: float
    fix_satellites: int                 # that GPS_RAW_INT's satellites_visible and eph (cm): our fields
    fix_eph: int
    using_gps_boot_s: float             # "EKF3 ... is using GPS" said and EKF_STATUS_REPORT has absolute horizontal position
    armed: bool                         # armed in GUIDED (the flight fails otherwise)
    armed_boot_s: float
    hover_fix_err_max_m: float | None   # GPS_RAW_INT in the hover
    hover_err_max_m: float | None       # GLOBAL_POSITION_INT (EKF3's solution) in the hover
    hover_err_median_m: float | None
    hover_samples: int
    rel_alt_min_m: float | None         # GLOBAL_POSITION_INT relative altitude in the hover
    rel_alt_max_m: float | None
    landed_boot_s: float                # LAND until disarmed
    gps_input_sent: int
    ticks_skipped: int                  # ticks passed over when the feed fell behind (the latest due one is sent)
    late_max_s: float | None            # boot time of sending minus its tick, worst GPS_INPUT
    sitl_stopped: bool
    wall_s: float
    statustexts: list[str] = field(default_factory=list)

    @property
    def fix_delay_s(self) -> float:
        return self.fix_boot_s - self.first_input_boot_s

    @property
    def using_gps_delay_s(self) -> float:
        return self.using_gps_boot_s - self.first_input_boot_s

    @property
    def landed_delay_s(self) -> float:
        return self.landed_boot_s - self.first_input_boot_s


class _TruthFeed:
    """GPS_INPUT built from SITL's truth (SIM_STATE), sent at ticks k / gps_hz of the boot clock.

    SIM_STATE carries lat/lon (lat_int/lon_int, 1e-7 deg), ``alt`` (SITL's own altitude, which
    it treats as MSL: home 584.09 m at CMAC), NED velocity and Euler angles. The bridge subtracts
    the EGM2008 undulation to make MSL, so the estimate carries the ellipsoid height alt + N and
    ArduPilot is sent SITL's own altitude back."""

    def __init__(self, session: SitlSession, frame: LocalFrame, bridge, gps_hz: float, covariance: np.ndarray) -> None:
        self.s, self.frame, self.bridge, self.gps_hz, self.covariance = session, frame, bridge, gps_hz, covariance
        self.truth = session.last("SIM_STATE")
        self.k = math.floor(session.boot_s * gps_hz) + 1
        self.first_s: float | None = None
        self.lateness: list[float] = []   # boot time of sending minus the tick (simulated s)
        self.skipped = 0

    def __call__(self, msg) -> None:
        if msg.get_type() == "SIM_STATE":
            self.truth = msg
        tick = self.k / self.gps_hz
        if self.truth is None or self.s.boot_s < tick:
            return
        if self.bridge.send(self.estimate(tick, self.truth)):
            self.first_s = tick if self.first_s is None else self.first_s
            self.lateness.append(self.s.boot_s - tick)
        following = max(self.k + 1, math.floor(self.s.boot_s * self.gps_hz))  # fell behind: the latest due tick, not a burst
        self.skipped += following - (self.k + 1)
        self.k = following

    def estimate(self, t: float, st) -> NavEstimate:
        lat, lon = st.lat_int * 1e-7, st.lon_int * 1e-7
        ned = self.frame.geodetic_to_ned(lat, lon, st.alt + geoid_undulation_m(lat, lon))
        return NavEstimate(t, ned, np.array([st.vn, st.ve, st.vd], np.float64), quat_from_euler(st.roll, st.pitch, st.yaw),
                           np.zeros(3), np.zeros(3), self.covariance, EstimatorStatus.HEALTHY)

    def error_m(self, lat_e7: int, lon_e7: int) -> float:
        """Horizontal distance of a MAVLink position (1e-7 deg) from the latest truth."""
        a = self.frame.geodetic_to_ned(lat_e7 * 1e-7, lon_e7 * 1e-7, self.frame.h0_m)[:2]
        b = self.frame.geodetic_to_ned(self.truth.lat_int * 1e-7, self.truth.lon_int * 1e-7, self.frame.h0_m)[:2]
        return float(math.hypot(*(a - b)))


def gps_input_flight(workdir: str | Path, *, speedup: float = 2.0, install: SitlInstall | None = None, hover_s: float = 10.0,
                     altitude_m: float = 10.0, gps_hz: float = GPS_INPUT_HZ) -> GpsInputFlight:
    """ArduCopter SITL whose only GPS is our GPS_INPUT, in the empty folder `workdir`: SITL boots
    with ArduPilot's copter defaults plus the SITL folder's ``gps_mav.parm`` (GPS1_TYPE 14, MAV);
    `MavlinkBridge(autopilot="ardupilot")` connects to SERIAL1 with the vehicle's sysid and
    component 197, sends SET_GPS_GLOBAL_ORIGIN, then GPS_INPUT at `gps_hz` of the boot clock,
    built from SITL's own truth (SIM_STATE) with a claimed 1-sigma of `GPS_INPUT_SIGMAS`. Then:
    wait for the 3D fix in GPS_RAW_INT, for EKF3 to use GPS, arm in GUIDED, take off to
    `altitude_m`, hover `hover_s` (simulated) noting GPS_RAW_INT and GLOBAL_POSITION_INT against
    the truth, LAND until disarmed, stop SITL.

    Raises SitlError when there is no SITL build or no gps_mav.parm, when GPS1_TYPE is not 14
    or the autopilot has a fix before any GPS_INPUT (the figures would not be of our GPS), and
    when a step fails; SITL is stopped always."""
    install = install or find_sitl()
    if install is None:
        raise SitlError(f"ArduPilot SITL not found: set {SITL_DIR_ENV} to a folder with arducopter and copter.parm "
                        f"(looked in {', '.join(map(str, sitl_search_dirs()))})")
    gps_mav = install.directory / "gps_mav.parm"
    if not gps_mav.is_file():
        raise SitlError(f"ArduPilot SITL found in {install.directory} but without gps_mav.parm (GPS1_TYPE 14)")
    if not 2.0 <= altitude_m <= 120.0:
        raise ConfigError(f"gps_input_flight.altitude_m: expected 2..120 m, got {altitude_m}")
    if not hover_s > 0 or not gps_hz >= 5.0:
        raise ConfigError(f"gps_input_flight: expected hover_s > 0 and gps_hz >= 5, got {hover_s}, {gps_hz}")
    sigma_h, sigma_v, sigma_vel = GPS_INPUT_SIGMAS
    covariance = np.diag([sigma_h**2] * 2 + [sigma_v**2] + [sigma_vel**2] * 3 + [0.02**2] * 3 + [1e-4] * 3 + [1e-6] * 3)
    wall0 = time.monotonic()
    with sitl_session(workdir, install=install, speedup=speedup, extra_defaults=[gps_mav], rates_hz=GPS_INPUT_RATES_HZ) as s:
        params = {name: s.param(name) for name in GPS_INPUT_PARAMS}
        if params["GPS1_TYPE"] != 14:
            s.fail(f"{gps_mav} did not take: GPS1_TYPE is {params['GPS1_TYPE']:g}, not 14 (MAV)")
        # before any GPS_INPUT: no fix, so the fix below is ours and not SITL's simulated GPS
        s.wait("SIM_STATE and GPS_RAW_INT", 10.0, lambda m: s.last("SIM_STATE") and s.last("GPS_RAW_INT"))
        s.wait_s(2.0)
        fix_type_before = int(s.last("GPS_RAW_INT").fix_type)
        if fix_type_before >= 3:
            s.fail(f"a GPS fix before any GPS_INPUT: {s.last('GPS_RAW_INT')}")

        start = s.last("SIM_STATE")
        lat0, lon0 = start.lat_int * 1e-7, start.lon_int * 1e-7
        frame = LocalFrame(lat0, lon0, start.alt + geoid_undulation_m(lat0, lon0))
        with MavlinkBridge(frame, f"tcp:127.0.0.1:{s.serial1_port}", gps_hz, autopilot="ardupilot", source_system=s.sysid,
                           source_component=GPS_INPUT_COMPID, gps_time_at_t0_s=gps_seconds(None) - s.boot_s) as bridge:
            bridge.send_origin(s.boot_s)  # as `orthonav mavlink` does before streaming
            feed = _TruthFeed(s, frame, bridge, gps_hz, covariance)
            stop_feed = s.on_message(feed)

            gps = s.wait("3D fix from GPS_INPUT in GPS_RAW_INT", 60.0,
                         lambda m: m if m is not None and m.get_type() == "GPS_RAW_INT" and m.fix_type >= 3 else None)
            fix_s = s.boot_s
            fix_err, fix_alt_err = feed.error_m(gps.lat, gps.lon), gps.alt * 1e-3 - feed.truth.alt

            def using_gps(m) -> bool:
                ekf = s.last("EKF_STATUS_REPORT")
                said = any("is using GPS" in text for text in s.statustexts)
                return said and ekf is not None and bool(ekf.flags & M.EKF_POS_HORIZ_ABS)

            s.wait("EKF3 using GPS (STATUSTEXT and EKF_STATUS_REPORT)", 90.0, using_gps)
            using_s = s.boot_s
            s.wait("GPS 3D fix and EKF3 position", 30.0, lambda m: s.position_ready())

            s.set_mode("GUIDED")
            s.arm()
            armed, armed_s = s.armed, s.boot_s
            s.takeoff(altitude_m)
            horiz: list[float] = []
            rel: list[float] = []
            fix_errs: list[float] = []
            hover_end = s.boot_s + hover_s

            def hover(m) -> bool:
                s.expect_flying("GUIDED")
                if m is not None and m.get_type() == "GLOBAL_POSITION_INT":
                    horiz.append(feed.error_m(m.lat, m.lon))
                    rel.append(m.relative_alt * 1e-3)
                if m is not None and m.get_type() == "GPS_RAW_INT":
                    fix_errs.append(feed.error_m(m.lat, m.lon))
                return s.boot_s >= hover_end

            s.wait(f"hover {hover_s:g} s", hover_s + 5.0, hover)
            s.land()
            landed_s = s.boot_s
            stop_feed()
            sent, messages = bridge.sent["GPS_INPUT"], bridge.messages
    return GpsInputFlight(
        firmware=s.firmware, sitl_commit=install.commit, speedup=speedup, gps_hz=gps_hz, altitude_m=altitude_m, hover_s=hover_s,
        sigmas=GPS_INPUT_SIGMAS, home=(lat0, lon0, float(start.alt)), params=params, bridge_messages=messages,
        fix_type_before=fix_type_before, first_input_boot_s=feed.first_s, fix_boot_s=fix_s, fix_err_m=fix_err,
        fix_alt_err_m=float(fix_alt_err), fix_satellites=int(gps.satellites_visible), fix_eph=int(gps.eph), using_gps_boot_s=using_s,
        armed=armed, armed_boot_s=armed_s, hover_fix_err_max_m=max(fix_errs, default=None), hover_err_max_m=max(horiz, default=None),
        hover_err_median_m=statistics.median(horiz) if horiz else None, hover_samples=len(horiz),
        rel_alt_min_m=min(rel, default=None), rel_alt_max_m=max(rel, default=None), landed_boot_s=landed_s, gps_input_sent=sent,
        ticks_skipped=feed.skipped, late_max_s=max(feed.lateness, default=None), sitl_stopped=s.proc.poll() is not None,
        wall_s=time.monotonic() - wall0, statustexts=s.statustexts)


def main(argv: list[str] | None = None) -> None:
    """``python -m orthonav.logs.sitl WORKDIR``: fly the default plan and print what was made."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("workdir", type=Path, help="empty folder for SITL (eeprom.bin, logs/*.BIN, flight.tlog)")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--instance", type=int, default=None)
    ap.add_argument("--sysid", type=int, default=None)
    args = ap.parse_args(argv)
    flight = fly(args.workdir, speedup=args.speedup, instance=args.instance, sysid=args.sysid)
    summary = asdict(flight) | {"duration_s": flight.duration_s}
    summary["sizes"] = {str(p): p.stat().st_size for p in [flight.tlog, *flight.bins]}
    for key, value in summary.items():
        print(f"{key}: {value}")


if __name__ == "__main__":
    main()
