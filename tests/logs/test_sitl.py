"""Real ArduPilot logs: a short ArduCopter SITL flight, its .tlog and .bin through the importer.

The flight runs where the SITL build is found ($ORTHONAV_SITL_DIR, else shared/sitl beside the
repository) and is skipped elsewhere. It is one test, so one flight: under pytest-xdist several
tests would land on different workers and each start a SITL. About 20 s wall clock at speedup 5.
The other tests need no SITL (a stand-in script plays a SITL that dies).
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from orthonav.logs import sitl
from orthonav.logs.tlog_import import import_log

# ~35 s simulated from arming to disarm: 8 m up, 25 m north, 25 m east, land.
SHORT = sitl.FlightPlan(altitude_m=8.0, waypoints_ne=((25.0, 0.0), (25.0, 25.0)), arrive_radius_m=2.0)


def _horizontal_span_m(log) -> float:
    """Largest horizontal distance of a GPS fix from the first one."""
    ne = np.array([g.position_ned[:2] for g in log.gps])
    return float(np.max(np.hypot(*(ne - ne[0]).T)))


def _check_streams(log, imu_rate_hz: tuple[float, float]) -> None:
    assert log.stats["imported"]["imu"] > 100 and log.gps and log.baro and log.heading, log.stats
    lo, hi = imu_rate_hz
    assert lo < log.stats["imu_rate_hz"] < hi, log.stats
    # standing on the ground before take-off: specific force ~ (0, 0, -g) in FRD
    still = np.array([s.specific_force for s in log.imu[:20]])
    np.testing.assert_allclose(np.median(still, axis=0), [0.0, 0.0, -9.81], atol=0.4)
    assert _horizontal_span_m(log) > 20.0, "GPS fixes should follow the 25 m legs"
    baro = np.array([b.height_m for b in log.baro])
    assert 5.0 < baro.max() - baro.min() < 15.0, "baro should see the 8 m climb"


@pytest.mark.timeout(240)
def test_sitl_flight_logs_import(tmp_path):
    install = sitl.find_sitl()
    if install is None:
        pytest.skip(f"ArduPilot SITL not found: set {sitl.SITL_DIR_ENV} to a folder with arducopter and copter.parm "
                    f"(looked in {', '.join(map(str, sitl.sitl_search_dirs()))})")
    flight = sitl.fly(tmp_path / "sitl", SHORT, install=install, speedup=5)
    assert flight.params["LOG_BITMASK"] == sitl.DEFAULT_PARAMS["LOG_BITMASK"]
    assert flight.duration_s > 0 and len(flight.bins) == 1, flight

    tlog = import_log(flight.tlog)
    assert tlog.notes["imu_source"] == "HIGHRES_IMU" and tlog.notes["gps_source"] == "GPS_RAW_INT"
    assert tlog.notes["baro_source"] == "SCALED_PRESSURE"
    _check_streams(tlog, (40.0, 60.0))  # HIGHRES_IMU requested at 50 Hz

    # ArduPilot drops the unwritten tail of its buffer when it closes a log, so a real .bin ends
    # inside a record: the import notes it and keeps everything before it.
    dataflash = import_log(flight.bins[0])
    assert not dataflash.truncated
    assert dataflash.notes["imu_source"] == "IMU"
    assert dataflash.stats["read"]["GPA"] > 0 and dataflash.stats["read"]["BARO"] > 0, dataflash.stats
    _check_streams(dataflash, (80.0, 120.0))  # IMU_FAST capped by LOG_FILE_RATEMAX 100


def test_find_sitl_looks_in_the_env_folder_first(tmp_path, monkeypatch):
    monkeypatch.setattr(sitl, "DEFAULT_SITL_DIR", tmp_path / "absent")
    monkeypatch.setenv(sitl.SITL_DIR_ENV, str(tmp_path))
    assert sitl.find_sitl() is None
    (tmp_path / "copter.parm").write_text("FRAME_CLASS 1\n")
    (tmp_path / "arducopter").write_text("#!/bin/sh\n")
    assert sitl.find_sitl() is None, "a binary that is not executable is no SITL"
    os.chmod(tmp_path / "arducopter", 0o755)
    (tmp_path / "README.md").write_text("unmodified builds of upstream master commit " + "ab" * 20 + " (2025)")
    found = sitl.find_sitl()
    assert found is not None and found.binary == (tmp_path / "arducopter").resolve() and found.commit == "ab" * 20


def test_a_sitl_that_dies_is_named_with_its_output(tmp_path):
    fake = tmp_path / "bin"
    fake.mkdir()
    (fake / "copter.parm").write_text("")
    (fake / "arducopter").write_text("#!/bin/sh\necho 'bind port failed'\nexit 3\n")
    os.chmod(fake / "arducopter", 0o755)
    install = sitl.SitlInstall(fake, fake / "arducopter", fake / "copter.parm", None)
    with pytest.raises(sitl.SitlError, match=r"exited with status 3 before serving MAVLink.*bind port failed"):
        sitl.fly(tmp_path / "run", SHORT, install=install)
    with pytest.raises(sitl.SitlError, match="empty working folder"):
        sitl.fly(tmp_path / "run", SHORT, install=install)
