"""sim.autopilot: guidance and control laws on synthetic navigation inputs (no JSBSim)."""

import math
import subprocess
import sys

import numpy as np
import pytest

from orthonav.nav.errors import ConfigError, MeasurementError
from orthonav.nav.messages import NavEstimate
from orthonav.nav.rotation import quat_from_euler
from orthonav.sim.autopilot import (
    ControlTrim,
    FixedWingAutopilot,
    MultirotorAutopilot,
    NavInput,
    circle_path,
)
from orthonav.sim.routes import FlightPath

NORTH = FlightPath([[-1000.0, 0.0, -100.0], [1000.0, 0.0, -100.0]], closed=False)
TRIM = ControlTrim(throttle=0.5, aileron=0.01, elevator=0.0, rudder=0.0, pitch_rad=0.02)


def nav(pos, vel, rpy=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0), airspeed=None, t=0.0):
    return NavInput(t, np.array(pos, float), np.array(vel, float), quat_from_euler(*rpy), np.array(rates, float), airspeed)


def fixed_wing(path=NORTH):
    return FixedWingAutopilot(path, TRIM, airspeed_mps=25.0, max_bank_rad=math.radians(30.0))


def test_l1_banks_towards_the_path_and_holds_wings_level_on_it():
    on = fixed_wing().update(nav([0, 0, -100], [25, 0, 0], rpy=(0, 0.02, 0), airspeed=25.0))
    left = fixed_wing().update(nav([0, -3, -100], [25, 0, 0], rpy=(0, 0.02, 0), airspeed=25.0))
    right = fixed_wing().update(nav([0, 3, -100], [25, 0, 0], rpy=(0, 0.02, 0), airspeed=25.0))
    assert abs(on.aileron - TRIM.aileron) < 1e-6
    assert left.aileron > TRIM.aileron + 0.05  # path to the right: roll right (+aileron)
    assert right.aileron < TRIM.aileron - 0.05
    assert left.aileron - TRIM.aileron == pytest.approx(TRIM.aileron - right.aileron, rel=1e-6)


def test_l1_lateral_acceleration_matches_the_law():
    """a = 2V²/L1·sin η with L1 = ζ·T·V/π; check the bank it asks for."""
    ap = fixed_wing()
    v = 25.0
    l1 = ap.l1_ratio * v
    bank, _ = ap._guidance(0.0, -10.0, v, 0.0, v)
    eta = math.asin(10.0 / l1)  # the reference point is L1 away, 10 m to the right
    assert bank == pytest.approx(math.atan(2 * v * v / l1 * math.sin(eta) / 9.80665), rel=1e-6)


def test_l1_on_a_circle_asks_for_the_circle_bank():
    """On a circle of radius R, L1 guidance demands exactly V²/R (Park, Deyst & How)."""
    r, v = 150.0, 25.0
    circle = circle_path([0.0, 0.0, -100.0], r)
    ap = fixed_wing(circle)
    # on the circle at its north point, flying clockwise (east)
    bank, _ = ap._guidance(r, 0.0, 0.0, v, v)
    assert bank == pytest.approx(math.atan(v * v / r / 9.80665), rel=0.01)


def test_target_behind_turns_at_the_bank_limit():
    bank, _ = fixed_wing()._guidance(0.0, 0.0, -25.0, 0.0, 25.0)  # flying south on a north path
    assert abs(bank) == pytest.approx(math.radians(30.0))


def test_longitudinal_loops_pull_up_when_low_and_add_power_when_slow():
    base = fixed_wing().update(nav([0, 0, -100], [25, 0, 0], rpy=(0, 0.02, 0), airspeed=25.0))
    low = fixed_wing().update(nav([0, 0, -90], [25, 0, 0], rpy=(0, 0.02, 0), airspeed=25.0))
    slow = fixed_wing().update(nav([0, 0, -100], [20, 0, 0], rpy=(0, 0.02, 0), airspeed=20.0))
    assert low.elevator < base.elevator  # JSBSim: -elevator pitches up
    assert slow.throttle > base.throttle
    assert base.throttle == pytest.approx(TRIM.throttle, abs=1e-6)


def test_no_airspeed_falls_back_to_ground_speed():
    a = fixed_wing().update(nav([0, 0, -100], [20, 0, 0], rpy=(0, 0.02, 0), airspeed=None))
    b = fixed_wing().update(nav([0, 0, -100], [20, 0, 0], rpy=(0, 0.02, 0), airspeed=20.0))
    assert a == b


def test_open_route_end_switches_to_a_loiter():
    ap = fixed_wing(FlightPath([[0, 0, -100], [500, 0, -100]], closed=False))
    ap.update(nav([400, 0, -100], [25, 0, 0], airspeed=25.0))
    ap.update(nav([520, 0, -100], [25, 0, 0], airspeed=25.0))
    assert ap.path.closed and "loiter" in ap.path.name
    centre = ap.path.points_ned.mean(axis=0)
    assert np.allclose(centre, [500, 0, -100], atol=1e-6)


def multirotor(path=NORTH):
    return MultirotorAutopilot(path, ControlTrim(throttle=0.41), speed_mps=8.0, max_tilt_rad=math.radians(20.0))


def test_multirotor_cruising_on_the_path_is_trimmed():
    cmd = multirotor().update(nav([0, 0, -100], [8, 0, 0]))
    assert cmd.throttle == pytest.approx(0.41, abs=1e-9)
    assert max(abs(cmd.aileron), abs(cmd.elevator), abs(cmd.rudder)) < 1e-9


def test_multirotor_tilts_towards_the_path_and_forward_when_slow():
    """5 m left of a northbound path, at rest."""
    cmd = multirotor().update(nav([0, -5, -100], [0, 0, 0]))
    # wants to go north (pitch down: -q) and east (roll right: +p); F450 sticks are body rates
    assert cmd.elevator < -0.1 and cmd.aileron > 0.1


def test_multirotor_climbs_when_low_and_yaws_to_the_path():
    low = multirotor().update(nav([0, 0, -95], [8, 0, 0]))  # 5 m below the path
    assert low.throttle > 0.41
    yawed = multirotor().update(nav([0, 0, -100], [8, 0, 0], rpy=(0, 0, 0.5)))  # nose 0.5 rad right
    assert yawed.rudder < -0.1


def test_navinput_rejects_non_finite_and_bad_shapes():
    with pytest.raises(MeasurementError, match=r"NavInput\.position_ned"):
        nav([0, float("nan"), 0], [0, 0, 0])
    with pytest.raises(MeasurementError, match=r"NavInput\.attitude"):
        NavInput(0.0, np.zeros(3), np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(MeasurementError, match=r"NavInput\.t"):
        nav([0, 0, 0], [0, 0, 0], t=float("inf"))
    with pytest.raises(MeasurementError, match=r"NavInput\.airspeed_mps"):
        nav([0, 0, 0], [0, 0, 0], airspeed=float("nan"))


def test_navinput_from_an_estimate():
    est = NavEstimate(3.0, np.array([1.0, 2, 3]), np.array([4.0, 5, 6]), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3), np.eye(15))
    n = NavInput.from_estimate(est, [0.1, 0.2, 0.3], airspeed_mps=22.0)
    assert n.t == 3.0 and np.array_equal(n.position_ned, [1, 2, 3]) and n.airspeed_mps == 22.0
    assert np.array_equal(n.angular_rate, [0.1, 0.2, 0.3])


def test_bad_autopilot_parameters():
    with pytest.raises(ConfigError, match=r"autopilot\.airspeed_mps"):
        FixedWingAutopilot(NORTH, TRIM, airspeed_mps=0.0, max_bank_rad=0.5)
    with pytest.raises(ConfigError, match=r"autopilot\.rate_hz"):
        MultirotorAutopilot(NORTH, TRIM, speed_mps=5.0, max_tilt_rad=0.3, rate_hz=float("nan"))


def test_autopilot_does_not_depend_on_jsbsim():
    """The autopilot must run on an estimator's output: it cannot even import JSBSim."""
    code = "import sys, orthonav.sim.autopilot; assert 'jsbsim' not in sys.modules, 'jsbsim imported'"
    subprocess.run([sys.executable, "-c", code], check=True)


def test_navinput_from_truth_carries_the_truth():
    from orthonav.nav.messages import TruthState

    truth = TruthState(2.5, np.array([1.0, 2, 3]), np.array([4.0, 5, 6]), np.array([1.0, 0, 0, 0]), np.array([0.1, 0, 0]),
                       np.array([0, 0, -9.8]), 44.0, -123.0, 228.0, 120.0, 25.0)
    n = NavInput.from_truth(truth)
    assert n.t == 2.5 and n.airspeed_mps == 25.0
    for name in ("position_ned", "velocity_ned", "attitude", "angular_rate"):
        assert np.array_equal(getattr(n, name), getattr(truth, name))
