"""Real ArduPilot logs: a short ArduCopter SITL flight, its .tlog and .bin through the importer.

The flight runs where the SITL build is found ($ORTHONAV_SITL_DIR, else shared/sitl beside the
repository) and is skipped elsewhere. It is one test, so one flight: under pytest-xdist several
tests would land on different workers and each start a SITL. About 20 s wall clock at speedup 5.
The other tests need no SITL (a stand-in script plays a SITL that dies).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from orthonav.logs import sitl
from orthonav.logs.tlog_import import import_log

# ~35 s simulated from arming to disarm: 8 m up, 25 m north, 25 m east, land.
REPO = Path(__file__).resolve().parents[2]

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
def test_sitl_flight_logs_import(tmp_path, copter_sitl):
    install = copter_sitl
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


# Enters a session, prints SITL's pid and pumps MAVLink until Ctrl-C; then says so and stays
# alive until its stdin closes. SITL exits by itself once its parent process has died, so the
# test looks for SITL while its parent still runs: only the session can have stopped it then.
CTRL_C_CHILD = """
import sys
from orthonav.logs import sitl
try:
    with sitl.sitl_session(sys.argv[1], tlog=False) as s:
        print(s.proc.pid, flush=True)
        while True:
            s.pump(0.2)
except KeyboardInterrupt:
    print("interrupted", flush=True)
    sys.stdin.read()
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _gone_within(pid: int, wall_s: float) -> bool:
    deadline = time.monotonic() + wall_s
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    return not _alive(pid)


@pytest.mark.timeout(120)
def test_sitl_never_outlives_its_session_on_ctrl_c(tmp_path, copter_sitl):
    """Ctrl-C (SIGINT at its default, to the Python process alone: SITL itself is not signalled)
    inside a `sitl_session` block: the KeyboardInterrupt leaves the block, SITL is gone, the
    process exits."""
    install = copter_sitl
    env = dict(os.environ, PYTHONPATH=str(REPO), **{sitl.SITL_DIR_ENV: str(install.directory)})
    # a terminal's process has Ctrl-C at its default; the test runner's worker may hand down an ignored SIGINT
    proc = subprocess.Popen([sys.executable, "-c", CTRL_C_CHILD, str(tmp_path / "sitl")], cwd=REPO, env=env, start_new_session=True,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    sitl_pid = None
    try:
        line = proc.stdout.readline()  # once the session is up (empty if the child died)
        if not line.strip().isdigit():
            proc.stdin.close()
            pytest.fail(f"no SITL pid from the child: {line!r} {proc.communicate(timeout=30)}")
        sitl_pid = int(line)
        assert _alive(sitl_pid)
        time.sleep(1.0)  # inside the block, pumping
        proc.send_signal(signal.SIGINT)
        assert proc.stdout.readline().strip() == "interrupted"
        assert proc.poll() is None
        assert _gone_within(sitl_pid, 5.0), f"SITL (pid {sitl_pid}) outlived its session after Ctrl-C"
        proc.stdin.close()
        assert proc.wait(timeout=30) == 0, proc.stderr.read()
        assert not _alive(sitl_pid)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if sitl_pid is not None and _alive(sitl_pid):
            os.kill(sitl_pid, signal.SIGKILL)


def test_the_instance_lock_nests_in_a_process_and_holds_off_another():
    """ArduPilot in the loop holds the lock around sitl_session, which takes it again: that must
    not deadlock, and another process must wait until the outermost hold ends."""
    script = ("from orthonav.logs import sitl\nprint('ready', flush=True)\n"
              "with sitl.instance_lock():\n    print('got it', flush=True)\n")
    with sitl.instance_lock():
        with sitl.instance_lock():
            other = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
            assert other.stdout.readline().strip() == "ready"
        time.sleep(1.0)  # the inner hold has ended, the outer still holds
        assert other.poll() is None
    assert other.communicate(timeout=30)[0].strip() == "got it"
