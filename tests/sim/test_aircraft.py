"""sim.aircraft: JSBSim headless and silent, its truth in SI and in the scenario frame."""

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from orthonav.nav.errors import ConfigError
from orthonav.nav.geo import LocalFrame
from orthonav.nav.rotation import euler_from_quat, quat_to_dcm
from orthonav.sim.aircraft import VEHICLES, Aircraft, StartState
from orthonav.sim.autopilot import ControlCommand
from orthonav.sim.units import M_PER_FT
from orthonav.sim.wind import Wind

REPO = Path(__file__).resolve().parents[2]
FRAME = LocalFrame(44.05613, -123.06896, 108.0)  # Autzen's centre, flat terrain at 108 m
LAT, LON = 44.0575, -123.0671  # ~160 m north, ~150 m east of the origin


def start(**kw):
    args = dict(lat_deg=LAT, lon_deg=LON, height_m=228.0, heading_rad=math.radians(45.0), terrain_height_m=108.0)
    args.update(kw)
    return StartState(**args)


_SILENT_SCRIPT = """
import math, sys
from orthonav.nav.geo import LocalFrame
from orthonav.sim.aircraft import Aircraft, StartState
frame = LocalFrame(44.05613, -123.06896, 108.0)
for name in sys.argv[1:]:
    plane = Aircraft(name, StartState(44.0575, -123.0671, 228.0, math.radians(45.0), None, 108.0))
    plane.step(200)
    plane.state(frame)
"""


def test_load_trim_and_fly_is_silent_and_writes_no_files(tmp_path):
    """In a fresh process (JSBSim prints its banner once per process, from C++): nothing on
    stdout/stderr at the file-descriptor level and no CSV or other file in the working
    directory (c172x declares CSV and socket outputs, F450 prints configuration warnings)."""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(
        [sys.executable, "-c", _SILENT_SCRIPT, *sorted(VEHICLES)], cwd=tmp_path, env=env, capture_output=True
    )
    assert proc.returncode == 0, proc.stderr.decode()
    assert proc.stdout == b"" and proc.stderr == b""
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name", sorted(VEHICLES))
def test_silent_in_process_too(name, capfd, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    capfd.readouterr()
    Aircraft(name, start()).step(100)
    assert capfd.readouterr() == ("", "")
    assert list(tmp_path.iterdir()) == []


def test_unknown_aircraft_names_the_field_and_the_valid_names():
    with pytest.raises(ConfigError, match=r"aircraft\.name.*'Cessna'.*\['F450', 'J3Cub', 'c172x'\]"):
        Aircraft("Cessna", start())


@pytest.mark.parametrize(
    "field, value, pattern",
    [
        ("lat_deg", float("nan"), r"start\.lat_deg"),
        ("lat_deg", 91.0, r"start\.lat_deg: expected a latitude"),
        ("lon_deg", 400.0, r"start\.lon_deg: expected a longitude"),
        ("height_m", float("inf"), r"start\.height_m"),
        ("heading_rad", "north", r"start\.heading_rad"),
        ("height_m", 100.0, r"start\.height_m.*not above the terrain"),
        ("airspeed_mps", -3.0, r"start\.airspeed_mps"),
    ],
)
def test_bad_start_values_name_the_field(field, value, pattern):
    with pytest.raises(ConfigError, match=pattern):
        start(**{field: value})


def test_bad_dt_and_seed():
    with pytest.raises(ConfigError, match=r"aircraft\.dt"):
        Aircraft("J3Cub", start(), dt=0.0)
    with pytest.raises(ConfigError, match=r"aircraft\.seed"):
        Aircraft("J3Cub", start(), seed=-1)
    with pytest.raises(ConfigError, match=r"aircraft\.start"):
        Aircraft("J3Cub", None)


def test_start_state_in_si_and_in_the_frame():
    plane = Aircraft("J3Cub", start(airspeed_mps=26.0))
    s = plane.state(FRAME)
    expected = FRAME.geodetic_to_ned(LAT, LON, 228.0)
    # JSBSim's h-sl equals the ellipsoidal height to millimetres; geodetic latitude comes back
    assert np.allclose(s.position_ned, expected, atol=0.01)
    assert s.lat_deg == pytest.approx(LAT, abs=1e-9) and s.lon_deg == pytest.approx(LON, abs=1e-9)
    assert s.height_m == pytest.approx(228.0, abs=0.01) and s.height_agl_m == pytest.approx(120.0, abs=0.01)
    assert s.airspeed_mps == pytest.approx(26.0, abs=1e-6)
    yaw = euler_from_quat(s.attitude)[2]
    assert yaw == pytest.approx(math.radians(45.0), abs=1e-3)  # 150 m from the origin: ~2e-5 rad of frame rotation
    assert np.allclose(s.velocity_ned[:2], 26.0 * np.array([math.cos(yaw), math.sin(yaw)]), atol=0.05)
    assert s.t == 0.0


def test_level_trimmed_flight_specific_force_is_minus_gravity_in_body():
    """Steady level flight: f = a - g averages to -g in FRD, ≈ (0, 0, -9.81) (x gets g·sin θ)."""
    plane = Aircraft("J3Cub", start())
    samples = []
    for _ in range(10 * 200):  # 10 s at 200 Hz, trimmed, controls untouched
        plane.step()
        samples.append(plane.state(FRAME))
    f = np.mean([s.specific_force for s in samples], axis=0)
    assert np.allclose(f, [0.0, 0.0, -9.81], atol=0.25)
    g_local = plane.property("accelerations/gravity-ft_sec2") * M_PER_FT
    c_nb = quat_to_dcm(samples[-1].attitude)
    assert np.allclose(f, -c_nb.T @ np.array([0.0, 0.0, g_local]), atol=0.02)
    assert np.linalg.norm(f) == pytest.approx(g_local, abs=0.02)
    assert abs(samples[-1].height_agl_m - 120.0) < 1.0  # trimmed: holds height open-loop


def test_truth_is_kinematically_consistent_in_a_manoeuvre():
    """Velocity is the derivative of position, and C_nb·f + g the derivative of velocity:
    the frames and signs an IMU simulation relies on."""
    plane = Aircraft("J3Cub", start())
    plane.apply(ControlCommand(aileron=0.15, elevator=-0.05, rudder=0.0, throttle=plane.trim.throttle))
    states = []
    for _ in range(4 * 200):
        plane.step()
        states.append(plane.state(FRAME))
    dt = plane.dt
    p = np.array([s.position_ned for s in states])
    v = np.array([s.velocity_ned for s in states])
    assert np.max(np.abs(euler_from_quat(states[-1].attitude)[0])) > math.radians(20)  # it really banks
    # central differences against the mid-point values
    assert np.allclose((p[2:] - p[:-2]) / (2 * dt), v[1:-1], atol=0.02)
    g = plane.property("accelerations/gravity-ft_sec2") * M_PER_FT
    acc = np.array([quat_to_dcm(s.attitude) @ s.specific_force for s in states]) + [0.0, 0.0, g]
    # the force applied over step k moves v[k-1] -> v[k]
    dv = (v[1:] - v[:-1]) / dt
    assert np.allclose(dv, acc[1:], atol=0.06)  # measured 0.02 (Earth rate terms, integration)


def test_multirotor_starts_hovering_with_valid_thrust():
    plane = Aircraft("F450", start())
    s = plane.state(FRAME)
    assert s.t == 0.0 and np.allclose(s.velocity_ned, 0.0, atol=1e-9)
    assert s.specific_force[2] == pytest.approx(-9.80, abs=0.1)  # rotors already at hover speed
    assert plane.trim.throttle == pytest.approx(0.411)
    plane.step(200)
    assert abs(plane.state(FRAME).velocity_ned[2]) < 0.3


def test_configurable_dt_keeps_time_on_the_grid():
    plane = Aircraft("J3Cub", start(), dt=1.0 / 400.0)
    plane.step(400)
    assert plane.t == pytest.approx(1.0, abs=1e-9)
    assert plane.dt == 1.0 / 400.0


def test_steady_wind_is_trimmed_into_the_start():
    wind = Wind(north_mps=4.0, east_mps=-3.0)
    plane = Aircraft("J3Cub", start(heading_rad=0.0), wind=wind)
    s = plane.state(FRAME)
    assert s.airspeed_mps == pytest.approx(25.0, abs=1e-3)
    assert np.allclose(s.velocity_ned[:2], [25.0 + 4.0, -3.0], atol=0.05)  # ground = air + wind
    plane.step(5 * 200)
    assert plane.state(FRAME).airspeed_mps == pytest.approx(25.0, abs=0.5)


def test_turbulence_is_seeded():
    """JSBSim's MIL-F-8785C turbulence draws from the FDM's generator, seeded by
    simulation/randomseed: same seed -> identical flight, another seed -> another one."""

    def fly(seed):
        plane = Aircraft("J3Cub", start(), wind=Wind(turbulence="moderate"), seed=seed)
        plane.step(10 * 200)
        return plane.state(FRAME).position_ned

    a, b, c = fly(7), fly(7), fly(8)
    assert np.array_equal(a, b)
    assert np.linalg.norm(a - c) > 0.5


def test_bad_wind():
    with pytest.raises(ConfigError, match=r"wind\.turbulence.*'gusty'"):
        Wind(turbulence="gusty")
    with pytest.raises(ConfigError, match=r"wind\.east_mps"):
        Wind(east_mps=float("nan"))


def test_the_frame_helpers_the_truth_relies_on():
    """nav.geo.ecef_to_ned and nav.rotation.dcm_from_euler (added for the per-step truth)
    agree with the reference conversions."""
    import pymap3d

    from orthonav.nav.rotation import dcm_from_euler, quat_from_euler

    pts = np.array([[44.06, -123.07, 300.0], [44.05, -123.06, 90.0]])
    ecef = np.array([pymap3d.geodetic2ecef(*p) for p in pts])
    assert np.allclose(FRAME.ecef_to_ned(ecef), FRAME.geodetic_to_ned(pts[:, 0], pts[:, 1], pts[:, 2]), atol=1e-6)
    for rpy in [(0.3, -0.2, 2.5), (-1.0, 1.2, -3.0)]:
        assert np.allclose(dcm_from_euler(*rpy), quat_to_dcm(quat_from_euler(*rpy)), atol=1e-12)


def test_truth_is_a_complete_valid_truthstate():
    """Aircraft.state builds TruthState without its per-field checks (speed); it must still
    be exactly what the validating constructor makes of the same fields."""
    from dataclasses import fields

    from orthonav.nav.messages import TruthState

    truth = Aircraft("J3Cub", start()).state(FRAME)
    again = TruthState(**{f.name: getattr(truth, f.name) for f in fields(TruthState)})
    for f in fields(TruthState):
        a, b = getattr(truth, f.name), getattr(again, f.name)
        assert type(a) is type(b) and np.array_equal(a, b), f.name
        if isinstance(a, np.ndarray):
            assert a.dtype == np.float64
