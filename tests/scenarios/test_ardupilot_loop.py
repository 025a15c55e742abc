"""ArduPilot SITL in the loop (`[autopilot] kind = "ardupilot"`).

The unit tests need no SITL: ArduPilot's flat-earth frame, the mission built from a route, the
held boot state, the lockstep flight against a fake ArduPilot, and the scenario checks. The SITL
tests run where the ArduPlane build is found ($ORTHONAV_SITL_DIR, else shared/sitl beside the
repository) and are skipped elsewhere, saying where they looked: a short flight in which ArduPlane
flies our J3Cub in AUTO and goes on flying on our estimate when GPS is denied, and a Ctrl-C in the
middle of one, after which no SITL process may be left.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from orthonav.logs import sitl
from orthonav.logs.reader import read_flight
from orthonav.nav.errors import ConfigError, OrthonavError
from orthonav.nav.geo import FlatEarthFrame, LocalFrame
from orthonav.nav.rotation import quat_to_dcm
from orthonav.scenarios.ardupilot_loop import ArduPilotLoop, mission_items, waypoints_along
from orthonav.scenarios.cli_common import EXIT_SIGINT
from orthonav.scenarios.loader import load_scenario
from orthonav.scenarios.runner import run
from orthonav.scenarios.world import build_world
from orthonav.sim.ardupilot_flight import ArduPilotFlight
from orthonav.sim.ardupilot_json import JsonPhysicsLink, ServoFrame, held_state, pack_servo_frame
from orthonav.sim.routes import racetrack

M = sitl.M
AUTZEN = (44.05613, -123.06896)


# --------------------------------------------------------------------------- geometry, mission
def test_flat_earth_frame_is_ardupilots_arithmetic():
    f = FlatEarthFrame(*AUTZEN, 130.0)
    ned = np.array([[500.0, -400.0, -150.0], [-1200.0, 900.0, 20.0], [0.0, 0.0, 0.0]])
    lla = f.ned_to_geodetic(ned)
    np.testing.assert_allclose(f.geodetic_to_ned(*lla.T), ned, atol=1e-6)
    assert lla[0, 2] == pytest.approx(280.0) and tuple(lla[2]) == (*AUTZEN, 130.0)
    # ArduPilot's degree: 0.011131884502145034 m per 1e-7 deg of latitude (a sphere), scaled by cos(mean lat) east
    assert lla[0, 0] - AUTZEN[0] == pytest.approx(500.0 / 111318.84502145034, rel=1e-12)
    assert (lla[0, 1] - AUTZEN[1]) * 111318.84502145034 * math.cos(math.radians((lla[0, 0] + AUTZEN[0]) / 2)) == pytest.approx(-400.0)
    # and WGS84's tangent plane differs from it by ~0.2 % (why SITL's world needs its own frame)
    wgs = LocalFrame(*AUTZEN, 130.0).geodetic_to_ned(*lla[0])
    assert 0.5 < np.linalg.norm(wgs[:2] - ned[0, :2]) < 0.005 * np.linalg.norm(ned[0, :2])


def test_waypoints_and_mission_from_a_racetrack():
    route = racetrack(center_ne=(0.0, 0.0), length_m=600.0, turn_radius_m=180.0, height_agl_m=150.0)
    from orthonav.nav.maps import load_map

    path = route.path(load_map("autzen"), 100.0)
    wps = waypoints_along(path.points_ned, closed=True, spacing_m=150.0)
    gaps = np.linalg.norm(np.diff(np.vstack([wps, wps[:1]])[:, :2], axis=0), axis=1)
    assert len(wps) == round(path.length_m / 150.0) and np.all(gaps < 155.0) and np.all(gaps > 100.0)
    frame = FlatEarthFrame(*AUTZEN, 130.0)
    items = mission_items(wps, True, frame, laps=2, loiter_radius_m=170.0)
    assert len(items) == 1 + 2 * len(wps) + 1
    assert items[0].command == M.MAV_CMD_NAV_WAYPOINT and (items[0].lat_deg, items[0].lon_deg, items[0].alt_m) == (*AUTZEN, 130.0)
    assert all(i.command == M.MAV_CMD_NAV_WAYPOINT for i in items[1:-1])
    assert all(i.frame == M.MAV_FRAME_GLOBAL_INT for i in items)  # MSL: ArduPlane's home moves to where it arms
    np.testing.assert_allclose([i.alt_m for i in items[1:1 + len(wps)]], 130.0 - wps[:, 2])  # the frame's heights
    back = frame.geodetic_to_ned(items[1].lat_deg, items[1].lon_deg, 0.0)
    np.testing.assert_allclose(back[:2], wps[0, :2], atol=1e-6)
    assert items[1 + len(wps)].lat_deg == items[1].lat_deg  # the second lap starts where the first did
    loiter = items[-1]
    assert loiter.command == M.MAV_CMD_NAV_LOITER_UNLIM and loiter.params[2] == 170.0
    np.testing.assert_allclose(frame.geodetic_to_ned(loiter.lat_deg, loiter.lon_deg, 0.0)[:2], wps[:, :2].mean(axis=0), atol=1.0)


def test_held_state_is_still_and_feels_gravity():
    s = load_scenario("ardupilot_plane_denied", ["record.enabled=false"])
    truth = build_world(s).flight().truth
    held = held_state(truth)
    assert np.all(held.velocity_ned == 0) and np.all(held.angular_rate == 0) and held.airspeed_mps == 0
    np.testing.assert_allclose(quat_to_dcm(held.attitude) @ held.specific_force, [0, 0, -9.80665], atol=1e-9)
    np.testing.assert_array_equal(held.position_ned, truth.position_ned)


def test_scenario_checks_for_ardupilot():
    with pytest.raises(OrthonavError, match="F450 is a multirotor"):
        load_scenario("ardupilot_plane_denied", ['vehicle.aircraft="F450"', 'route.kind="racetrack"'])
    with pytest.raises(OrthonavError, match="10 Hz or more"):
        load_scenario("ardupilot_plane_denied", ["sensors.gps.rate_hz=5.0"])
    s = load_scenario("ardupilot_plane_denied", ["autopilot.sitl_dir='/nonexistent/sitl'"])
    with pytest.raises(ConfigError, match=r"no ArduPlane SITL .* /nonexistent/sitl; set autopilot.sitl_dir or \$ORTHONAV_SITL_DIR"):
        ArduPilotLoop._find(s.autopilot.sitl_dir)


# --------------------------------------------------------------------------- lockstep against a fake ArduPilot
def test_flight_steps_in_lockstep_and_hands_over_the_controls():
    s = load_scenario("ardupilot_plane_denied", ["record.enabled=false"])
    flight = build_world(s).flight()
    link = JsonPhysicsLink(flight.aircraft, flight.frame, port=0, frame_timeout_s=2.0)
    ap = ArduPilotFlight(flight, link)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.settimeout(5.0)

    def frame(k, throttle_us=1000, rate=100):  # 100 Hz: two 5 ms JSBSim steps per frame
        return pack_servo_frame(ServoFrame(rate, k, (1500, 1500, throttle_us, 1500) + (0,) * 12))

    try:
        ap.hold()
        replies = []
        for k in range(3):  # the boot hold: the start state, held, time advancing
            sock.sendto(frame(k), link.address)
            replies.append(json.loads(sock.recv(65536)))
        ap.release()
        assert ap.hold_s == pytest.approx(0.03) and [r["velocity"] for r in replies] == [[0.0, 0.0, 0.0]] * 3
        t0 = flight.aircraft.t
        sock.sendto(frame(3), link.address)
        ap.step()                              # the frame's first step: no reply yet
        sock.settimeout(0.2)
        with pytest.raises(TimeoutError):
            sock.recv(65536)
        sock.settimeout(5.0)
        ap.step()                              # its second: the reply, 10 ms on
        reply = json.loads(sock.recv(65536))
        assert reply["timestamp"] == pytest.approx(0.04) and flight.aircraft.t == pytest.approx(t0 + 0.01)
        assert reply["velocity"][0] ** 2 + reply["velocity"][1] ** 2 > 20.0 ** 2  # flying: released from the hold
        builtin = flight.aircraft.property("fcs/throttle-cmd-norm")
        assert builtin > 0.2                   # the built-in autopilot's throttle, ArduPilot's 1000 us ignored
        ap.hand_over()
        sock.sendto(frame(4, throttle_us=1800), link.address)
        ap.step()
        assert flight.aircraft.property("fcs/throttle-cmd-norm") == pytest.approx(0.8)  # ArduPilot's PWM now
        ap.step()
        sock.recv(65536)
        assert ap.handed_over_t == pytest.approx(flight.t - 0.01) and flight.n_steps == 4
    finally:
        link.close()
        sock.close()


# --------------------------------------------------------------------------- real ArduPlane SITL
def _arduplane() -> sitl.SitlInstall:
    install = sitl.find_sitl("arduplane", "plane-jsbsim.parm")
    if install is None:
        pytest.skip(f"ArduPilot SITL not found: set {sitl.SITL_DIR_ENV} to a folder with arduplane and plane-jsbsim.parm "
                    f"(looked in {', '.join(map(str, sitl.sitl_search_dirs()))})")
    return install


def _sitl_processes_in(folder: Path) -> list[int]:
    """PIDs of processes whose working folder is under `folder` (SITL runs in <out>/ardupilot)."""
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if Path(os.readlink(proc / "cwd")).is_relative_to(folder):
                    pids.append(int(proc.name))
            except OSError:
                continue
    return pids


@pytest.mark.timeout(400)
def test_arduplane_flies_on_our_gps_then_on_our_estimate(tmp_path):
    _arduplane()
    s = load_scenario("ardupilot_plane_denied", ["duration_s=100", "gps_denial.windows=[[50.0, inf]]", 'fix_source.kind="oracle"',
                                                 "record.camera_every_n=0"])
    r = run(s, tmp_path)
    a = r.autopilot
    print("ArduPilot in the loop:", {k: a[k] for k in ("handed_over_at_s", "events", "gps_input", "mission", "ekf_rmse_h_m",
                                                       "ekf_rmse_h_denied_m", "ekf_max_h_denied_m")})
    assert r.status == "completed", (r.reason, a["statustexts"][-10:])
    assert a["firmware"].startswith("4.") and a["handed_over_at_s"] is not None and a["handed_over_at_s"] < 45.0
    assert a["gps_input"]["gps"] >= 10 * 45 and a["gps_input"]["estimate"] >= 10 * 45  # 10 Hz before and in the denial
    assert a["mission"]["reached"] >= 3  # AUTO flew the route's waypoints, the last of them GPS-denied
    assert a["ekf_samples_denied"] > 300 and a["ekf_rmse_h_denied_m"] < 5.0 and a["ekf_max_h_denied_m"] < 10.0
    last = a["ekf_flag_changes"][-1]
    assert int(last["flags"], 16) & M.EKF_POS_HORIZ_ABS and last["t"] < 50.0  # absolute position held through the denial
    assert not _sitl_processes_in(tmp_path)  # SITL stopped with the run
    flight = read_flight(tmp_path / "flight.mcap")
    kinds = {rec.type for rec in flight.autopilot}
    assert {"GLOBAL_POSITION_INT", "EKF_STATUS_REPORT", "MISSION_ITEM_REACHED", "STATUSTEXT"} <= kinds


@pytest.mark.timeout(240)
def test_ctrl_c_stops_sitl_with_the_run(tmp_path):
    _arduplane()
    out = tmp_path / "run"
    cmd = [sys.executable, "-c", "from orthonav.scenarios.cli import app; app()", "run", "ardupilot_plane_denied", "--out", str(out),
           "--set", 'fix_source.kind="oracle"', "--set", "record.camera_every_n=0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env={**os.environ, "COLUMNS": "120"})
    deadline = time.monotonic() + 120
    while not _sitl_processes_in(out / "ardupilot"):
        assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read().decode() if proc.poll() else "no SITL"
        time.sleep(0.2)
    time.sleep(8.0)  # into the flight
    proc.send_signal(signal.SIGINT)
    text = proc.communicate(timeout=120)[0].decode()
    assert proc.returncode == EXIT_SIGINT, text
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"] == "interrupted" and "Ctrl-C" in m["reason"], m["reason"]
    assert not _sitl_processes_in(out), "SITL outlived the run"
