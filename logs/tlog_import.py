"""Import recorded autopilot flights (ArduPilot .tlog telemetry and .bin DataFlash, PX4 .ulg ULog)
as nav messages.

The point is replay: run our estimator on a real flight's IMU, with the flight's GPS cut out in
chosen windows (`gps_denied=[(t0, t1), ...]`, seconds from the log start), and score it against
the GPS that was cut. What becomes what, and the conventions assumed:

* IMU (`ImuSample`): .tlog ``HIGHRES_IMU`` (m/s², rad/s) if present, else ``RAW_IMU`` /
  ``SCALED_IMU{,2,3}`` (mG, mrad/s; ArduPilot fills RAW_IMU with the same scaled values as
  SCALED_IMU). .bin ``IMU`` (m/s², rad/s). ArduPilot's body frame is FRD and its accelerometer
  reports specific force, so at rest and level z reads about -1000 mG (-9.81 m/s²), exactly
  our convention: no sign changes, only units (1 mG = 9.80665e-3 m/s²). `dt` is the time since
  the previous sample (the first sample, which has none, is skipped). Telemetry IMU streams are
  often 10-50 Hz: check `stats` before trusting a replay on them; .bin has the full rate.
* GPS (`GpsFix`): .tlog ``GPS_RAW_INT`` (3D fixes only; height above the ellipsoid when
  ``alt_ellipsoid`` is sent, else MSL; velocity from ground speed and course, vertical velocity
  unknown -> 0 with sigma `vd_unknown_sigma`); if a log has no GPS_RAW_INT,
  ``GLOBAL_POSITION_INT`` (the autopilot's *fused* position, not raw GNSS - noted in `notes`).
  .bin ``GPS`` (+ ``GPA`` accuracies, VZ positive down). Sigmas from h_acc/v_acc/vel_acc (GPA
  HAcc/VAcc/SAcc) where the log has them, else `gps_sigma` (horizontal, vertical, speed).
  The local frame is `frame`, or by default the first 3D fix (same height reference).
* Baro (`BaroSample`): ``SCALED_PRESSURE`` (.tlog) / ``BARO`` (.bin) pressure -> pressure
  altitude with the ISA standard atmosphere (valid below 11 km); .tlog without pressure falls
  back to ``VFR_HUD.alt``. Referenced so the baro height equals the first GPS fix kept after
  the gps_denied cut (-down) at that fix's time, else 0 at the first sample.
* Heading (`HeadingSample`): ``ATTITUDE.yaw`` / ``ATT.Yaw`` - the autopilot's EKF yaw (true
  north), not a raw compass; sigma `heading_sigma_rad`.
* PX4 ULog (read with pyulog): IMU ``sensor_combined`` (m/s², rad/s, body FRD, specific force:
  PX4's conventions are ours), GPS ``vehicle_gps_position`` / ``sensor_gps`` (ellipsoid height
  when logged, eph/epv/s_variance_m_s as sigmas, NED velocity), baro ``vehicle_air_data``
  pressure (else ``sensor_baro``), heading from ``vehicle_attitude.q`` (the EKF's). Instance 0
  of each topic (sensor_combined has one).

Time: the autopilot's boot clock (time_boot_ms / time_usec / TimeUS), shifted so the first
imported sample is t = 0; messages without one (VFR_HUD, UNIX-stamped times) are placed via
the median offset between the tlog's receive stamps and boot time.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # before mavutil: telemetry logs are MAVLink 2
from pymavlink import DFReader, mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from orthonav.logs.recorder import Recorder, file_checksum
from orthonav.nav import messages as m
from orthonav.nav.errors import ConfigError, LogError
from orthonav.nav.geo import LocalFrame
from orthonav.nav.rotation import wrap_angle
from orthonav.nav.validate import finite, positive

MG = 9.80665e-3          # m/s² per milli-g
ISA_P0_PA = 101325.0
ISA_SCALE_M = 44330.769  # T0 / L = 288.15 K / 0.0065 K/m
ISA_EXPONENT = 0.190263  # R L / (g M)

# Preference order of the sources of each stream (first present wins; never mixed).
TLOG_IMU = ("HIGHRES_IMU", "RAW_IMU", "SCALED_IMU")
TLOG_GPS = ("GPS_RAW_INT", "GLOBAL_POSITION_INT")
TLOG_BARO = ("SCALED_PRESSURE", "VFR_HUD")
_SCALED_IMU_BY_INSTANCE = {0: "SCALED_IMU", 1: "SCALED_IMU2", 2: "SCALED_IMU3"}
_TLOG_WANTED = {"HIGHRES_IMU", "RAW_IMU", "SCALED_IMU", "SCALED_IMU2", "SCALED_IMU3", "GPS_RAW_INT",
                "GLOBAL_POSITION_INT", "SCALED_PRESSURE", "VFR_HUD", "ATTITUDE"}
_BIN_WANTED = ["IMU", "GPS", "GPA", "BARO", "ATT"]
ULOG_IMU = ("sensor_combined",)
ULOG_GPS = ("vehicle_gps_position", "sensor_gps")
ULOG_BARO = ("vehicle_air_data", "sensor_baro")
ULOG_HEADING = ("vehicle_attitude",)
_ULOG_MAGIC = b"ULog\x01\x12\x35"
_UNIX_US = 1e15  # a time_usec above this (year 2001+) is UNIX time, not boot time


def pressure_altitude(pressure_pa: np.ndarray) -> np.ndarray:
    """ISA pressure altitude (m) of static pressure (Pa), troposphere formula."""
    return ISA_SCALE_M * (1.0 - (np.asarray(pressure_pa, np.float64) / ISA_P0_PA) ** ISA_EXPONENT)


@dataclass
class _Gps:
    t: float
    lat: float
    lon: float
    h: float
    vel: tuple[float, float, float]
    sigma: tuple[float, float, float, float]  # horizontal, vertical, speed, vertical speed


@dataclass
class _Raw:
    """Per-source streams as read from a log, on the autopilot's clock (s)."""

    imu: dict[str, list] = field(default_factory=dict)      # (t, f(3), w(3))
    gps: dict[str, list] = field(default_factory=dict)      # _Gps
    baro: dict[str, list] = field(default_factory=dict)     # (t, altitude_m)
    heading: dict[str, list] = field(default_factory=dict)  # (t, yaw_rad)
    counts: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)
    unix_minus_boot_s: float | None = None  # Unix time of the autopilot's boot-clock 0, where the log tells

    def skip(self, why: str) -> None:
        self.skipped[why] = self.skipped.get(why, 0) + 1


@dataclass
class ImportedLog:
    """An autopilot log as nav messages on one clock (t = 0 at the first imported sample)."""

    source: Path
    kind: str
    frame: LocalFrame
    imu: list[m.ImuSample]
    gps: list[m.GpsFix]
    baro: list[m.BaroSample]
    heading: list[m.HeadingSample]
    gps_denied: list[tuple[float, float]]
    t0_boot_s: float
    stats: dict
    notes: dict
    truncated: bool = False
    problem: str | None = None
    start_unix_ns: int | None = None  # Unix time of t = 0 (tlog receive stamps, ULog GPS UTC); None: unknown

    def messages(self) -> list:
        """All messages in time order (ties: IMU first, then GPS, baro, heading)."""
        tagged = [(x.t, i, x) for i, stream in enumerate((self.imu, self.gps, self.baro, self.heading)) for x in stream]
        tagged.sort(key=lambda item: (item[0], item[1]))
        return [x for _, _, x in tagged]


# --------------------------------------------------------------------------- options
def _windows(gps_denied) -> list[tuple[float, float]]:
    out = []
    for i, window in enumerate(gps_denied or ()):
        try:
            t0, t1 = window
        except (TypeError, ValueError):
            raise ConfigError(f"gps_denied[{i}]: expected a (start_s, end_s) pair, got {window!r}") from None
        t0, t1 = finite(t0, f"gps_denied[{i}][0]", ConfigError), finite(t1, f"gps_denied[{i}][1]", ConfigError)
        if not t0 < t1:
            raise ConfigError(f"gps_denied[{i}]: start {t0} must be before end {t1}")
        out.append((t0, t1))
    return out


def import_log(path: str | Path, *, frame: LocalFrame | None = None, gps_denied=(), imu_instance: int = 0,
               gps_sigma: tuple[float, float, float] = (2.5, 5.0, 0.5), vd_unknown_sigma: float = 10.0,
               baro_sigma_m: float = 0.5, heading_sigma_rad: float = 0.05, recover: bool = False) -> ImportedLog:
    """Read a `.tlog`, `.bin` or `.ulg` log into nav messages (see the module doc for the mapping).

    A log that is not what its suffix says, is empty, truncated or corrupt raises LogError
    naming the file and byte offset; `recover=True` keeps the readable prefix instead."""
    p = Path(path)
    windows = _windows(gps_denied)
    if frame is not None and not isinstance(frame, LocalFrame):
        raise ConfigError(f"import_log.frame: expected a nav.geo.LocalFrame or None, got {type(frame).__name__}")
    if imu_instance not in (0, 1, 2):
        raise ConfigError(f"import_log.imu_instance: expected 0, 1 or 2, got {imu_instance!r}")
    if len(gps_sigma) != 3:
        raise ConfigError(f"import_log.gps_sigma: expected (horizontal, vertical, speed) sigmas, got {gps_sigma!r}")
    sigmas = tuple(positive(x, f"import_log.gps_sigma[{i}]", ConfigError) for i, x in enumerate(gps_sigma))
    sigmas += (positive(vd_unknown_sigma, "import_log.vd_unknown_sigma", ConfigError),)
    positive(baro_sigma_m, "import_log.baro_sigma_m", ConfigError)
    positive(heading_sigma_rad, "import_log.heading_sigma_rad", ConfigError)
    if not p.is_file():
        raise LogError(f"{p}: no such log file")
    if p.stat().st_size == 0:
        raise LogError(f"{p}: empty file")
    suffix = p.suffix.lower()
    if suffix == ".tlog":
        kind, (raw, problem) = "tlog", _read_tlog(p, p.read_bytes(), imu_instance, sigmas)
    elif suffix == ".bin":
        kind, (raw, problem) = "dataflash", _read_dataflash(p, imu_instance, sigmas)
    elif suffix == ".ulg":
        kind, (raw, problem) = "ulog", _read_ulog(p, sigmas)
    else:
        raise LogError(f"{p}: unknown log type {suffix!r}; expected .tlog (MAVLink telemetry), .bin (DataFlash) "
                       "or .ulg (PX4 ULog)")
    n_read = sum(raw.counts.values())
    if problem is not None and not recover:
        raise LogError(f"{p}: {problem}; {n_read} messages before it are readable with recover=True")
    return _build(p, kind, raw, frame, windows, baro_sigma_m, heading_sigma_rad, problem)


# --------------------------------------------------------------------------- .tlog
def _tlog_records(path: Path, data: bytes) -> tuple[list[int], str | None]:
    """The thin framing check a .tlog gets before pymavlink reads it: the byte offset of each
    complete record ([8-byte big-endian UNIX µs][MAVLink packet]) and, where the readable part
    ends early, why (truncated, or no record starts there), so an error can name the byte."""
    offsets: list[int] = []
    off, n = 0, len(data)
    while off < n:
        if n - off < 8 + 8:
            return offsets, f"truncated at byte {off}: a {n - off}-byte tail is too short for a record"
        (stamp_us,) = struct.unpack_from(">Q", data, off)
        magic = data[off + 8]
        if magic == mavlink2.PROTOCOL_MARKER_V2:
            length = 12 + data[off + 9] + (mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN if data[off + 10] & 1 else 0)
        elif magic == mavlink2.PROTOCOL_MARKER_V1:
            length = 8 + data[off + 9]
        else:
            length = 0
        if length == 0 or not 1e15 < stamp_us < 4.2e15:
            if not offsets:
                raise LogError(f"{path}: not a MAVLink telemetry log: a .tlog record is an 8-byte big-endian UNIX "
                               f"time in µs and a MAVLink packet starting 0xFD/0xFE; byte 0 has neither")
            return offsets, f"corrupt at byte {off}: no tlog record starts there (stamp {stamp_us}, byte 0x{magic:02x})"
        if off + 8 + length > n:
            return offsets, f"truncated at byte {off}: the record needs {8 + length} bytes, the file has {n - off} left"
        offsets.append(off)
        off += 8 + length
    return offsets, None


def _tlog_packets(path: Path, data: bytes) -> tuple[list[tuple[float, object]], str | None]:
    """(receive time s, decoded message) per record, read by pymavlink's tlog reader (mavlogfile)
    over the records the framing check found complete; a packet it cannot decode (BAD_DATA: a
    bad CRC, an unknown message) ends the readable part, named by its byte offset."""
    offsets, problem = _tlog_records(path, data)
    if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # mavutil was imported before MAVLINK20 was set
        mavutil.set_dialect("ardupilotmega")
    reader = mavutil.mavlogfile(str(path), robust_parsing=True)
    out: list[tuple[float, object]] = []
    try:
        for at in offsets:
            msg = reader.recv_msg()
            if msg is None:
                return out, f"unreadable from byte {at}: pymavlink's tlog reader ended there"
            if msg.get_type() == "BAD_DATA":
                reason = str(getattr(msg, "reason", "bad data"))
                if not out:
                    raise LogError(f"{path}: not a MAVLink telemetry log: first packet does not decode ({reason})")
                return out, f"corrupt MAVLink packet at byte {at}: {reason}"
            out.append((float(msg._timestamp), msg))
    finally:
        reader.close()
    return out, problem


def _boot_time(msg) -> float | None:
    usec = getattr(msg, "time_usec", None)
    if usec is not None:
        return None if usec > _UNIX_US else usec * 1e-6
    ms = getattr(msg, "time_boot_ms", None)
    return None if ms is None else ms * 1e-3


def _read_tlog(path: Path, data: bytes, instance: int, sigmas: tuple) -> tuple[_Raw, str | None]:
    packets, problem = _tlog_packets(path, data)
    raw = _Raw()
    wanted = []
    for recv, msg in packets:
        name = msg.get_type()
        raw.counts[name] = raw.counts.get(name, 0) + 1
        if name in _TLOG_WANTED:
            wanted.append((recv, _boot_time(msg), msg))
    offsets = [recv - boot for recv, boot, _ in wanted if boot is not None]
    offset = float(np.median(offsets)) if offsets else 0.0
    raw.unix_minus_boot_s = offset if offsets else None
    scaled = _SCALED_IMU_BY_INSTANCE[instance]
    for recv, boot, msg in wanted:
        t = recv - offset if boot is None else boot
        name = msg.get_type()
        if name in ("HIGHRES_IMU", "RAW_IMU") and getattr(msg, "id", 0) == instance:
            si = 1.0 if name == "HIGHRES_IMU" else MG
            wi = 1.0 if name == "HIGHRES_IMU" else 1e-3
            raw.imu.setdefault(name, []).append((t, np.array([msg.xacc, msg.yacc, msg.zacc], float) * si,
                                                 np.array([msg.xgyro, msg.ygyro, msg.zgyro], float) * wi))
        elif name == scaled:
            raw.imu.setdefault("SCALED_IMU", []).append((t, np.array([msg.xacc, msg.yacc, msg.zacc], float) * MG,
                                                         np.array([msg.xgyro, msg.ygyro, msg.zgyro], float) * 1e-3))
        elif name == "GPS_RAW_INT":
            _gps_raw_int(raw, t, msg, sigmas)
        elif name == "GLOBAL_POSITION_INT":
            if msg.lat == 0 and msg.lon == 0:
                raw.skip("GLOBAL_POSITION_INT without position")
                continue
            raw.notes.setdefault("gps_height", "MSL (alt; no geoid model)")
            raw.gps.setdefault(name, []).append(_Gps(t, msg.lat / 1e7, msg.lon / 1e7, msg.alt * 1e-3,
                                                     (msg.vx * 0.01, msg.vy * 0.01, msg.vz * 0.01),
                                                     sigmas[:3] + (sigmas[2],)))
        elif name == "SCALED_PRESSURE":
            if msg.press_abs <= 0:
                raw.skip("SCALED_PRESSURE with pressure <= 0")
                continue
            raw.baro.setdefault(name, []).append((t, float(pressure_altitude(msg.press_abs * 100.0))))
        elif name == "VFR_HUD":
            raw.baro.setdefault(name, []).append((t, float(msg.alt)))
        elif name == "ATTITUDE":
            raw.heading.setdefault(name, []).append((t, float(msg.yaw)))
    if "GPS_RAW_INT" not in raw.gps and "GLOBAL_POSITION_INT" in raw.gps:
        raw.notes["gps"] = "GLOBAL_POSITION_INT: the autopilot's fused position, not raw GNSS"
    return raw, problem


def _gps_raw_int(raw: _Raw, t: float, msg, sigmas: tuple) -> None:
    if msg.fix_type < 3:
        raw.skip("GPS_RAW_INT without a 3D fix")
        return
    ellipsoid = getattr(msg, "alt_ellipsoid", 0)
    h = (ellipsoid if ellipsoid else msg.alt) * 1e-3
    raw.notes.setdefault("gps_height", "ellipsoid (alt_ellipsoid)" if ellipsoid else "MSL (alt; no geoid model)")
    known_vel = msg.vel != 65535 and msg.cog != 65535
    speed, course = (msg.vel * 0.01, math.radians(msg.cog * 0.01)) if known_vel else (0.0, 0.0)
    h_acc, v_acc, s_acc = (getattr(msg, k, 0) for k in ("h_acc", "v_acc", "vel_acc"))
    sigma = (h_acc * 1e-3 if h_acc else sigmas[0], v_acc * 1e-3 if v_acc else sigmas[1],
             (s_acc * 1e-3 if s_acc else sigmas[2]) if known_vel else sigmas[3], sigmas[3])
    raw.gps.setdefault("GPS_RAW_INT", []).append(
        _Gps(t, msg.lat / 1e7, msg.lon / 1e7, h, (speed * math.cos(course), speed * math.sin(course), 0.0), sigma))


# --------------------------------------------------------------------------- .bin
def _read_dataflash(path: Path, instance: int, sigmas: tuple) -> tuple[_Raw, str | None]:
    with open(path, "rb") as f:
        head = f.read(3)
    if head != b"\xa3\x95\x80":
        raise LogError(f"{path}: not an ArduPilot DataFlash log: it must start with a FMT record (A3 95 80), "
                       f"starts with {head.hex(' ')}")
    chatter = io.StringIO()
    with contextlib.redirect_stderr(chatter), contextlib.redirect_stdout(chatter):
        try:
            reader = DFReader.DFReader_binary(str(path), zero_time_base=False)
        except Exception as exc:  # pymavlink raises assorted types on damaged logs
            raise LogError(f"{path}: DataFlash log does not parse: {type(exc).__name__}: {exc}") from exc
        try:
            records = list(iter(lambda: reader.recv_match(type=_BIN_WANTED), None))
            tail = _dataflash_cut_tail(reader, reader.data_len)
        finally:
            reader.close()
    raw = _Raw()
    if tail is not None:
        raw.notes["dataflash_tail"] = tail
    if chatter.getvalue().strip():
        raw.notes["dataflash_reader"] = " | ".join(chatter.getvalue().strip().splitlines()[:5])
    accuracy = {}
    for msg in records:
        if msg.get_type() == "GPA" and getattr(msg, "I", 0) == 0:
            accuracy[msg.TimeUS] = msg
    for msg in records:
        name = msg.get_type()
        raw.counts[name] = raw.counts.get(name, 0) + 1
        t = msg.TimeUS * 1e-6
        if name == "IMU" and getattr(msg, "I", 0) == instance:
            raw.imu.setdefault(name, []).append((t, np.array([msg.AccX, msg.AccY, msg.AccZ], float),
                                                 np.array([msg.GyrX, msg.GyrY, msg.GyrZ], float)))
        elif name == "GPS" and getattr(msg, "I", 0) == 0:
            if msg.Status < 3:
                raw.skip("GPS without a 3D fix")
                continue
            gpa = accuracy.get(msg.TimeUS)
            sigma = (sigmas[0], sigmas[1], sigmas[2], sigmas[2])
            if gpa is not None:
                sigma = (gpa.HAcc or sigmas[0], gpa.VAcc or sigmas[1], gpa.SAcc or sigmas[2], gpa.SAcc or sigmas[2])
            course = math.radians(msg.GCrs)
            raw.gps.setdefault(name, []).append(_Gps(t, msg.Lat, msg.Lng, msg.Alt,
                                                     (msg.Spd * math.cos(course), msg.Spd * math.sin(course), msg.VZ),
                                                     sigma))
            raw.notes.setdefault("gps_height", "MSL (GPS.Alt; no geoid model)")
        elif name == "BARO" and getattr(msg, "I", 0) == 0:
            raw.baro.setdefault(name, []).append((t, float(pressure_altitude(msg.Press))))
        elif name == "ATT":
            raw.heading.setdefault(name, []).append((t, float(wrap_angle(math.radians(msg.Yaw)))))
    return raw, None  # a cut last record is how DataFlash logs end (see _dataflash_cut_tail)


def _dataflash_cut_tail(reader, size: int) -> str | None:
    """What ends a DataFlash log inside its last record, if one does. ArduPilot itself ends its
    logs so (it writes 512-byte blocks and drops the rest of its buffer on closing), and a log cut
    by a power loss looks the same: either way the records before it are the log, so this is a
    note, not a truncation. Other trailing bytes (block logs are padded) say nothing."""
    starts = [offsets[-1] for offsets in reader.offsets if offsets]
    if not starts:
        return None
    last = max(starts)
    fmt = reader.formats.get(reader.data_map[last + 2]) if last + 2 < size else None
    if fmt is not None and last + fmt.len > size:
        return (f"the last record ({fmt.name} at byte {last}) is cut short, {size - last} of {fmt.len} bytes, as "
                "ArduPilot ends its logs: ignored")
    return None


# --------------------------------------------------------------------------- .ulg
def _read_ulog(path: Path, sigmas: tuple) -> tuple[_Raw, str | None]:
    with open(path, "rb") as f:
        head = f.read(len(_ULOG_MAGIC))
    if head != _ULOG_MAGIC:
        raise LogError(f"{path}: not a PX4 ULog: it must start with 'ULog' 01 12 35, starts with {head.hex(' ')}")
    from pyulog import ULog

    topics = [*ULOG_IMU, *ULOG_GPS, *ULOG_BARO, *ULOG_HEADING]
    chatter = io.StringIO()
    with contextlib.redirect_stderr(chatter), contextlib.redirect_stdout(chatter):
        try:
            ulog = ULog(str(path), topics)
        except Exception as exc:  # pyulog raises assorted types on damaged files
            raise LogError(f"{path}: ULog does not parse: {type(exc).__name__}: {exc}") from exc
    raw = _Raw()
    if chatter.getvalue().strip():
        raw.notes["ulog_reader"] = " | ".join(chatter.getvalue().strip().splitlines()[:5])
    for d in ulog.data_list:
        raw.counts[d.name] = raw.counts.get(d.name, 0) + len(d.data["timestamp"])
        if d.multi_id == 0:
            _ulog_topic(raw, d.name, d.data, sigmas)
    problem = "corrupt data inside the file (pyulog skipped it)" if ulog.file_corruption else None
    return raw, problem


def _ulog_topic(raw: _Raw, name: str, d: dict, sigmas: tuple) -> None:
    t = d["timestamp"] * 1e-6
    if name == "sensor_combined":
        acc = np.stack([d[f"accelerometer_m_s2[{i}]"] for i in range(3)], 1).astype(float)
        gyro = np.stack([d[f"gyro_rad[{i}]"] for i in range(3)], 1).astype(float)
        raw.imu[name] = [(float(ti), a, w) for ti, a, w in zip(t, acc, gyro)]
    elif name in ULOG_GPS:
        utc = d["time_utc_usec"].astype(np.float64) if "time_utc_usec" in d else np.zeros(len(t))
        if raw.unix_minus_boot_s is None and (utc > _UNIX_US).any():  # the GPS's UTC against the boot clock
            ok = utc > _UNIX_US
            raw.unix_minus_boot_s = float(np.median(utc[ok] - d["timestamp"][ok])) * 1e-6
        new = "latitude_deg" in d  # PX4 >= 1.14 names
        lat = d["latitude_deg"] if new else d["lat"] * 1e-7
        lon = d["longitude_deg"] if new else d["lon"] * 1e-7
        ell = d.get("altitude_ellipsoid_m" if new else "alt_ellipsoid")
        msl = d["altitude_msl_m"] if new else d["alt"] * 1e-3
        h = ell * (1.0 if new else 1e-3) if ell is not None and np.any(ell) else msl
        raw.notes.setdefault("gps_height", "ellipsoid" if h is not msl else "MSL (no geoid model)")
        for i, ti in enumerate(t):
            if d["fix_type"][i] < 3:
                raw.skip(f"{name} without a 3D fix")
                continue
            s_acc = float(d.get("s_variance_m_s", np.zeros(len(t)))[i]) or sigmas[2]
            raw.gps.setdefault(name, []).append(_Gps(
                float(ti), float(lat[i]), float(lon[i]), float(h[i]),
                (float(d["vel_n_m_s"][i]), float(d["vel_e_m_s"][i]), float(d["vel_d_m_s"][i])),
                (float(d["eph"][i]) or sigmas[0], float(d["epv"][i]) or sigmas[1], s_acc, s_acc)))
    elif name in ULOG_BARO:
        pressure = d["baro_pressure_pa"] if name == "vehicle_air_data" else d["pressure"]
        ok = pressure > 0
        if (~ok).any():
            raw.skipped[f"{name} with pressure <= 0"] = int((~ok).sum())
        raw.baro[name] = [(float(ti), float(a)) for ti, a in zip(t[ok], pressure_altitude(pressure[ok]))]
    elif name == "vehicle_attitude":
        w, x, y, z = (d[f"q[{i}]"].astype(float) for i in range(4))
        yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        raw.heading[name] = [(float(ti), float(v)) for ti, v in zip(t, yaw)]


# --------------------------------------------------------------------------- build
def _pick(streams: dict[str, list], order: tuple[str, ...], what: str, notes: dict) -> list:
    for name in order:
        if streams.get(name):
            notes.setdefault(f"{what}_source", name)
            return streams[name]
    return []


def _build(path: Path, kind: str, raw: _Raw, frame: LocalFrame | None, windows: list, baro_sigma: float,
           heading_sigma: float, problem: str | None) -> ImportedLog:
    order = {"tlog": (TLOG_IMU, TLOG_GPS, TLOG_BARO, ("ATTITUDE",)),
             "dataflash": (("IMU",), ("GPS",), ("BARO",), ("ATT",)),
             "ulog": (ULOG_IMU, ULOG_GPS, ULOG_BARO, ULOG_HEADING)}[kind]
    notes = dict(raw.notes)
    imu = sorted(_pick(raw.imu, order[0], "imu", notes), key=lambda r: r[0])
    gps = sorted(_pick(raw.gps, order[1], "gps", notes), key=lambda r: r.t)
    baro = sorted(_pick(raw.baro, order[2], "baro", notes), key=lambda r: r[0])
    heading = sorted(_pick(raw.heading, order[3], "heading", notes), key=lambda r: r[0])
    starts = [s[0][0] if not isinstance(s[0], _Gps) else s[0].t for s in (imu, gps, baro, heading) if s]
    if not starts:
        raise LogError(f"{path}: no IMU, GPS, baro or attitude messages in this {kind} log "
                       f"(found: {', '.join(sorted(raw.counts)) or 'nothing'})")
    if frame is None:
        if not gps:
            raise LogError(f"{path}: no 3D GPS fix to place the local frame at; pass frame=LocalFrame(...)")
        frame = LocalFrame(gps[0].lat, gps[0].lon, gps[0].h)
    t0 = min(starts)
    skipped = dict(raw.skipped)

    def count(why: str) -> None:
        skipped[why] = skipped.get(why, 0) + 1

    imu_out = []
    for prev, cur in zip(imu, imu[1:]):
        dt = cur[0] - prev[0]
        if dt <= 0:
            count("IMU sample not after the previous one")
            continue
        imu_out.append(m.ImuSample(cur[0] - t0, cur[1], cur[2], dt))
    if imu:
        count("first IMU sample (no dt)")

    gps_out = []
    if gps:
        ned = frame.geodetic_to_ned([g.lat for g in gps], [g.lon for g in gps], [g.h for g in gps])
        for g, pos in zip(gps, np.atleast_2d(ned)):
            t = g.t - t0
            if any(a <= t < b for a, b in windows):
                count("GPS inside a gps_denied window")
                continue
            sh, sv, ss, svd = g.sigma
            gps_out.append(m.GpsFix(t, pos, np.array(g.vel), np.diag([sh * sh, sh * sh, sv * sv]),
                                    np.diag([ss * ss, ss * ss, svd * svd])))

    baro_out = []
    if baro:
        times = np.array([b[0] - t0 for b in baro])
        alts = np.array([b[1] for b in baro])
        if gps_out:
            ref_t, ref_h = gps_out[0].t, -float(gps_out[0].position_ned[2])
            offset = ref_h - float(np.interp(ref_t, times, alts))
            notes["baro_reference"] = f"first kept GPS fix at t={ref_t:.3f} s"
        else:
            offset = -float(alts[0])
            notes["baro_reference"] = "0 at the first baro sample (no GPS kept)"
        baro_out = [m.BaroSample(float(t), float(a + offset), baro_sigma) for t, a in zip(times, alts)]

    heading_out = [m.HeadingSample(h[0] - t0, float(wrap_angle(h[1])), heading_sigma) for h in heading]
    stats = {"read": dict(sorted(raw.counts.items())), "skipped": skipped,
             "imported": {"imu": len(imu_out), "gps": len(gps_out), "baro": len(baro_out), "heading": len(heading_out)}}
    if len(imu_out) > 1:
        stats["imu_rate_hz"] = (len(imu_out) - 1) / (imu_out[-1].t - imu_out[0].t)
    start = None if raw.unix_minus_boot_s is None else int(round((raw.unix_minus_boot_s + t0) * 1e9))
    notes["start_utc"] = ("from the log's clock" if start is not None
                          else "not in the log: the recording starts at logs.schemas.DEFAULT_START_UTC")
    return ImportedLog(path, kind, frame, imu_out, gps_out, baro_out, heading_out, windows, t0, stats, notes,
                       truncated=problem is not None, problem=problem, start_unix_ns=start)


# --------------------------------------------------------------------------- to MCAP
def write_mcap(log: ImportedLog, out: str | Path, metadata: dict | None = None, **recorder_options) -> Path:
    """Record an imported log as an orthonav MCAP (the channels a live run writes), with the
    gps_denied windows as events and the import's provenance as metadata."""
    meta = {"source": {"path": str(log.source), "kind": log.kind, "checksum": file_checksum(log.source),
                       "t0_boot_s": log.t0_boot_s, "truncated": log.truncated, "problem": log.problem},
            "gps_denied": [list(w) for w in log.gps_denied], "import_stats": log.stats, "import_notes": log.notes}
    meta.update(metadata or {})
    items: list[tuple] = [(x.t, 1, i, x) for i, x in enumerate(log.messages())]
    for a, b in log.gps_denied:
        items += [(max(a, 0.0), 0, -1, ("gps_denied_start", [a, b])), (max(b, 0.0), 0, -1, ("gps_denied_end", [a, b]))]
    items.sort(key=lambda item: item[:3])
    with Recorder(out, log.frame, meta, **{"start_unix_ns": log.start_unix_ns, **recorder_options}) as rec:
        for t, is_message, _, item in items:
            if is_message:
                rec.write(item)
            else:
                rec.write_event(t, item[0], {"window": item[1]})
    return Path(out)


def import_to_mcap(src: str | Path, out: str | Path, **options) -> ImportedLog:
    """`import_log(src, **options)` then `write_mcap` to `out`."""
    log = import_log(src, **options)
    write_mcap(log, out)
    return log
