"""Autopilot-log import on logs generated with pymavlink (.tlog) and by hand (.bin DataFlash)."""

from __future__ import annotations

import math
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from orthonav.logs.reader import read_flight
from orthonav.logs.tlog_import import MG, import_log, import_to_mcap, pressure_altitude
from orthonav.nav.errors import ConfigError, LogError
from orthonav.nav.geo import LocalFrame

UNIX0 = 1_700_000_000.0  # receive clock of the generated logs
BOOT0 = 5.0              # autopilot boot time at the first message
LAT0, LON0 = 44.0521, -123.0868


def _write_tlog(path: Path, records: list[tuple[float, object]]) -> list[int]:
    """A .tlog as MAVProxy writes it: per packet an 8-byte big-endian UNIX µs stamp.
    Returns the byte offset of each record."""
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    offsets, chunks, at = [], [], 0
    for recv_s, msg in records:
        chunk = struct.pack(">Q", int(round(recv_s * 1e6))) + msg.pack(mav)
        offsets.append(at)
        chunks.append(chunk)
        at += len(chunk)
    path.write_bytes(b"".join(chunks))
    return offsets


def _flight(seconds: float = 20.0, highres: bool = False, gps: str = "raw", baro: str = "pressure") -> list:
    """A synthetic flight: IMU 50 Hz, GPS 5 Hz, baro/attitude 10 Hz, with known values."""
    mav = mavlink2.MAVLink(None)
    out = []
    latency = 0.003
    for k in range(int(seconds * 50)):
        boot = BOOT0 + k * 0.02
        recv = UNIX0 + boot + latency
        us, ms = int(round(boot * 1e6)), int(round(boot * 1e3))
        out.append((recv, mav.raw_imu_encode(us, 10, -20, -1000, 1, -2, 3, 0, 0, 0)))
        if highres:
            out.append((recv, mav.highres_imu_encode(us, 0.1, -0.2, -9.8, 0.001, -0.002, 0.003, 0, 0, 0, 0, 0, 0, 20, 0)))
        if k % 10 == 0:
            i = k // 10
            lat, lon = int(round((LAT0 + i * 1e-5) * 1e7)), int(round(LON0 * 1e7))
            if gps == "raw":
                fix_type = 2 if i == 3 else 3
                out.append((recv, mav.gps_raw_int_encode(us, fix_type, lat, lon, 150_000, 120, 200, 1000, 9000, 12,
                                                         alt_ellipsoid=130_000 + i * 100, h_acc=1500, v_acc=3000,
                                                         vel_acc=200)))
            else:
                out.append((recv, mav.global_position_int_encode(ms, lat, lon, 150_000, 20_000, 100, 1000, -50, 9000)))
        if k % 5 == 0:
            j = k // 5
            if baro == "pressure":
                out.append((recv, mav.scaled_pressure_encode(ms, 1000.0 - j * 0.01, 0.0, 2000)))
            else:
                out.append((recv, mav.vfr_hud_encode(20.0, 10.0, 90, 50, 150.0 + j * 0.1, 0.5)))
            out.append((recv, mav.attitude_encode(ms, 0.01, -0.02, 1.0 + 0.001 * j, 0, 0, 0)))
        if k % 50 == 0:
            out.append((recv, mav.heartbeat_encode(1, 3, 0, 0, 4)))
    return out


def test_tlog_becomes_nav_messages_with_si_units(tmp_path):
    path = tmp_path / "flight.tlog"
    _write_tlog(path, _flight())
    log = import_log(path)
    assert log.kind == "tlog" and log.t0_boot_s == pytest.approx(BOOT0)
    # IMU: mG / mrad/s in FRD -> m/s² / rad/s, no sign change; the first sample has no dt.
    assert len(log.imu) == 999 and log.imu[0].t == pytest.approx(0.02) and log.imu[0].dt == pytest.approx(0.02)
    assert log.imu[0].specific_force.tolist() == [10 * MG, -20 * MG, -1000 * MG]
    assert log.imu[0].specific_force[2] == pytest.approx(-9.80665)
    assert log.imu[0].angular_rate.tolist() == [0.001, -0.002, 0.003]
    assert log.notes["imu_source"] == "RAW_IMU" and log.stats["imu_rate_hz"] == pytest.approx(50.0)
    # GPS: the 2D fix is skipped; frame origin at the first fix, ellipsoid height.
    assert log.frame == LocalFrame(LAT0, LON0, 130.0)
    assert len(log.gps) == 99 and log.stats["skipped"]["GPS_RAW_INT without a 3D fix"] == 1
    g = log.gps[5]  # i = 6 (i = 3 was skipped)
    expected = log.frame.geodetic_to_ned(LAT0 + 6e-5, LON0, 130.6)
    assert g.t == pytest.approx(1.2) and np.allclose(g.position_ned, expected, atol=1e-9)
    assert g.position_ned[0] == pytest.approx(6e-5 * 111_100, rel=0.01)  # ~6.7 m north
    assert np.allclose(g.velocity_ned, [0.0, 10.0, 0.0], atol=1e-12)
    assert np.allclose(np.diag(g.cov_position), [1.5**2, 1.5**2, 3.0**2])
    assert np.allclose(np.diag(g.cov_velocity), [0.2**2, 0.2**2, 10.0**2])
    # Baro: ISA pressure altitude, referenced to the first GPS fix (height 0 in this frame).
    assert log.baro[0].height_m == pytest.approx(0.0, abs=1e-9)
    dh = pressure_altitude(np.array([100000.0 - 100 * 0.01 * 100, 100000.0]))
    assert log.baro[100].height_m - log.baro[0].height_m == pytest.approx(dh[0] - dh[1], rel=1e-6)
    # Heading from ATTITUDE yaw.
    assert log.heading[2].yaw_rad == pytest.approx(1.002, abs=1e-6) and log.heading[2].t == pytest.approx(0.2)
    assert log.stats["read"]["HEARTBEAT"] == 20


def test_isa_pressure_altitude():
    # ISA table: 0 m at 101325 Pa, 1000 m at 89874.6 Pa, 5000 m at 54019.9 Pa.
    assert pressure_altitude(np.array([101325.0, 89874.6, 54019.9])) == pytest.approx([0.0, 1000.0, 5000.0], abs=0.5)


def test_gps_denied_window_and_mcap_round_trip(tmp_path, same_message):
    src, out = tmp_path / "flight.tlog", tmp_path / "flight.mcap"
    _write_tlog(src, _flight())
    log = import_to_mcap(src, out, gps_denied=[(5.0, 10.0)])
    assert not any(5.0 <= g.t < 10.0 for g in log.gps) and any(g.t >= 10.0 for g in log.gps)
    assert log.stats["skipped"]["GPS inside a gps_denied window"] == 25
    flight = read_flight(out)
    assert flight.frame == log.frame
    recorded = [x for x in flight.timeline if type(x).__name__ != "Event"]
    assert len(recorded) == len(log.messages())
    for a, b in zip(log.messages(), recorded):
        same_message(a, b)
    assert len(flight.imu) == len(log.imu) and len(flight.gps) == len(log.gps)
    kinds = [(e.t, e.kind) for e in flight.events]
    assert kinds == [(5.0, "gps_denied_start"), (10.0, "gps_denied_end")]
    assert flight.run["source"]["kind"] == "tlog" and flight.run["source"]["checksum"].startswith("sha256:")
    assert flight.run["gps_denied"] == [[5.0, 10.0]]
    assert flight.run["import_stats"]["imported"]["gps"] == len(log.gps)


def test_source_preferences_and_fallbacks(tmp_path):
    path = tmp_path / "alt.tlog"
    _write_tlog(path, _flight(seconds=4.0, highres=True, gps="global", baro="vfr"))
    log = import_log(path, frame=LocalFrame(LAT0, LON0, 100.0))
    assert log.notes["imu_source"] == "HIGHRES_IMU"
    assert log.imu[0].specific_force.tolist() == pytest.approx([0.1, -0.2, -9.8])
    assert log.notes["gps_source"] == "GLOBAL_POSITION_INT" and "fused" in log.notes["gps"]
    assert np.allclose(log.gps[0].velocity_ned, [1.0, 10.0, -0.5])
    assert log.gps[0].position_ned[2] == pytest.approx(-50.0, abs=1e-6)  # MSL 150 m in a frame at 100 m
    # VFR_HUD has no timestamp: placed via the median receive-boot offset (latency 3 ms).
    assert log.notes["baro_source"] == "VFR_HUD"
    assert log.baro[3].t == pytest.approx(0.3, abs=2e-6)
    assert log.baro[3].height_m - log.baro[0].height_m == pytest.approx(0.3, abs=1e-4)


def test_malformed_tlogs_raise_log_errors(tmp_path):
    good = tmp_path / "good.tlog"
    offsets = _write_tlog(good, _flight(seconds=2.0))
    data = good.read_bytes()
    cases = {
        "empty.tlog": (b"", "empty file"),
        "noise.tlog": (np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8).tobytes(), "not a MAVLink telemetry log"),
        "cut.tlog": (data[: offsets[50] + 20], rf"truncated at byte {offsets[50]}: the record needs"),
    }
    corrupt = bytearray(data)
    corrupt[offsets[100] + 8 + 10] ^= 0x55  # first payload byte of record 100
    cases["crc.tlog"] = (bytes(corrupt), rf"corrupt MAVLink packet at byte {offsets[100]}: invalid MAVLink CRC")
    for name, (content, message) in cases.items():
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(LogError, match=message) as err:
            import_log(p)
        assert name in str(err.value)
    with pytest.raises(LogError, match="no such log file"):
        import_log(tmp_path / "missing.tlog")
    with pytest.raises(LogError, match="unknown log type '.csv'"):
        (tmp_path / "x.csv").write_bytes(b"1,2")
        import_log(tmp_path / "x.csv")
    heartbeats = tmp_path / "hb.tlog"
    _write_tlog(heartbeats, [(UNIX0 + i, mavlink2.MAVLink(None).heartbeat_encode(1, 3, 0, 0, 4)) for i in range(3)])
    with pytest.raises(LogError, match="no IMU, GPS, baro or attitude messages.*HEARTBEAT"):
        import_log(heartbeats)


def test_truncated_tlog_recovers_its_prefix(tmp_path, same_message):
    p = tmp_path / "cut.tlog"
    offsets = _write_tlog(p, _flight(seconds=4.0))
    full = import_log(p)
    p.write_bytes(p.read_bytes()[: offsets[len(offsets) // 2] + 11])
    log = import_log(p, recover=True)
    assert log.truncated and log.problem.startswith(f"truncated at byte {offsets[len(offsets) // 2]}")
    assert len(full.imu) // 3 < len(log.imu) < len(full.imu)
    for a, b in zip(log.imu, full.imu):
        same_message(a, b)


def test_bad_options_are_config_errors(tmp_path):
    p = tmp_path / "f.tlog"
    _write_tlog(p, _flight(seconds=1.0))
    with pytest.raises(ConfigError, match=r"gps_denied\[0\]: start 10.0 must be before end 5.0"):
        import_log(p, gps_denied=[(10.0, 5.0)])
    with pytest.raises(ConfigError, match=r"gps_denied\[1\]: expected a \(start_s, end_s\) pair"):
        import_log(p, gps_denied=[(1.0, 2.0), (3.0,)])
    with pytest.raises(ConfigError, match="imu_instance"):
        import_log(p, imu_instance=5)
    with pytest.raises(ConfigError, match=r"gps_sigma\[1\]"):
        import_log(p, gps_sigma=(1.0, -1.0, 1.0))


# --------------------------------------------------------------------------- DataFlash
_BIN_FORMATS = {  # type id: (name, format chars, struct, columns)
    128: ("FMT", "BBnNZ", "<BB4s16s64s", "Type,Length,Name,Format,Columns"),
    129: ("IMU", "QBffffff", "<QBffffff", "TimeUS,I,GyrX,GyrY,GyrZ,AccX,AccY,AccZ"),
    130: ("GPS", "QBBLLefff", "<QBBiiifff", "TimeUS,I,Status,Lat,Lng,Alt,Spd,GCrs,VZ"),
    131: ("GPA", "QBCCC", "<QBHHH", "TimeUS,I,HAcc,VAcc,SAcc"),
    132: ("BARO", "QBff", "<QBff", "TimeUS,I,Alt,Press"),
    133: ("ATT", "QccC", "<QhhH", "TimeUS,Roll,Pitch,Yaw"),
}


def _bin_record(type_id: int, *values) -> bytes:
    return bytes([0xA3, 0x95, type_id]) + struct.pack(_BIN_FORMATS[type_id][2], *values)


def _write_bin(path: Path, seconds: float = 4.0) -> None:
    out = []
    for type_id, (name, chars, fmt, cols) in _BIN_FORMATS.items():
        out.append(_bin_record(128, type_id, 3 + struct.calcsize(fmt), name.encode(), chars.encode(), cols.encode()))
    for k in range(int(seconds * 100)):
        us = int(round((BOOT0 + k * 0.01) * 1e6))
        out.append(_bin_record(129, us, 0, 0.01, -0.02, 0.03, 0.5, -0.25, -9.75))
        out.append(_bin_record(129, us, 1, 9.0, 9.0, 9.0, 9.0, 9.0, 9.0))  # a second IMU, not selected
        if k % 20 == 0:
            i = k // 20
            out.append(_bin_record(130, us, 0, 3, int(round((LAT0 + i * 1e-5) * 1e7)), int(round(LON0 * 1e7)),
                                   15000 + i, 12.0, 180.0, 0.5))
            out.append(_bin_record(131, us, 0, 120, 250, 30))
        if k % 10 == 0:
            out.append(_bin_record(132, us, 0, 0.0, 95000.0 - k))
            out.append(_bin_record(133, us, 100, -200, 27000))  # yaw 270 deg
    path.write_bytes(b"".join(out))


def test_dataflash_bin_import(tmp_path):
    p = tmp_path / "flight.bin"
    _write_bin(p)
    log = import_log(p)
    assert log.kind == "dataflash" and log.notes["imu_source"] == "IMU"
    assert len(log.imu) == 399 and log.imu[0].dt == pytest.approx(0.01)
    f32 = np.float32
    assert log.imu[5].specific_force.tolist() == [float(f32(0.5)), float(f32(-0.25)), float(f32(-9.75))]
    assert log.imu[5].angular_rate.tolist() == [float(f32(0.01)), float(f32(-0.02)), float(f32(0.03))]
    assert log.frame.lat0_deg == pytest.approx(LAT0, abs=1e-9) and log.frame.h0_m == pytest.approx(150.0)
    g = log.gps[1]
    assert np.allclose(g.velocity_ned, [-12.0, 0.0, 0.5], atol=1e-5)  # course 180 deg, VZ down
    assert np.allclose(np.diag(g.cov_position), [1.2**2, 1.2**2, 2.5**2]) and g.cov_velocity[0, 0] == pytest.approx(0.09)
    assert log.heading[0].yaw_rad == pytest.approx(-math.pi / 2)
    assert log.baro[1].height_m - log.baro[0].height_m == pytest.approx(
        float(pressure_altitude(94990.0) - pressure_altitude(95000.0)), rel=1e-6)


def test_malformed_dataflash_raises(tmp_path):
    good = tmp_path / "good.bin"
    _write_bin(good, seconds=1.0)
    data = good.read_bytes()
    cut = tmp_path / "cut.bin"
    cut.write_bytes(data[:-7])
    log = import_log(cut)  # ArduPilot ends its own logs inside a record: the records before it are the log
    assert not log.truncated and re.match(r"the last record \(\w+ at byte \d+\) is cut short", log.notes["dataflash_tail"])
    assert len(import_log(good).imu) - 1 <= len(log.imu) <= len(import_log(good).imu)
    noise = tmp_path / "noise.bin"
    noise.write_bytes(np.random.default_rng(1).integers(0, 256, 3000, dtype=np.uint8).tobytes())
    with pytest.raises(LogError, match="noise.bin: not an ArduPilot DataFlash log"):
        import_log(noise)
    (tmp_path / "empty.bin").write_bytes(b"")
    with pytest.raises(LogError, match="empty.bin: empty file"):
        import_log(tmp_path / "empty.bin")
    only_formats = tmp_path / "fmt.bin"
    only_formats.write_bytes(data[: 6 * 89])
    with pytest.raises(LogError, match="no IMU, GPS, baro or attitude messages"):
        import_log(only_formats)
