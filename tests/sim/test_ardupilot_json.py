"""sim.ardupilot_json: our JSBSim J3Cub as the physics of a real ArduPlane SITL (JSON backend).

The unit tests need no SITL. The SITL test runs where the ArduPlane build is found
($ORTHONAV_SITL_DIR, else shared/sitl beside the repository) and is skipped elsewhere; it is one
test, so one SITL (about 20 s wall clock at speedup 3). ArduPlane starts with plane-jsbsim.parm,
the J3Cub airborne at 600 m above ArduPilot's home (our frame origin, on the terrain); the test
sets ARMING_CHECK 0 to arm in the air without pre-arm checks (test only).
"""

from __future__ import annotations

import json
import math
import socket
import threading

import numpy as np
import pytest

from orthonav.nav.errors import SimError
from orthonav.nav.geo import LocalFrame
from orthonav.nav.messages import TruthState, trusted
from orthonav.nav.rotation import euler_from_quat, quat_from_euler
from orthonav.sim.aircraft import Aircraft, StartState
from orthonav.sim.ardupilot_json import (
    MAGIC_16,
    MAGIC_32,
    JsonPhysicsLink,
    ServoFrame,
    json_port,
    pack_servo_frame,
    parse_servo_frame,
    physics_reply,
    plane_controls,
    sitl_home,
)

FRAME = LocalFrame(44.05613, -123.06896, 108.0)  # Autzen's centre, flat terrain at 108 m
HEADING = math.radians(30.0)
RPM = "propulsion/engine[0]/engine-rpm"  # J3Cub's Continental A-65-8 piston engine


def _frame(count: int, pwm=(1500, 1500, 1000, 1500), rate: int = 200) -> ServoFrame:
    return ServoFrame(rate, count, tuple(pwm) + (0,) * (16 - len(pwm)))


def _aircraft(height_agl_m: float = 300.0) -> Aircraft:
    return Aircraft("J3Cub", StartState(FRAME.lat0_deg, FRAME.lon0_deg, FRAME.h0_m + height_agl_m, HEADING, terrain_height_m=FRAME.h0_m))


# --------------------------------------------------------------------------- frames
def test_parse_packed_frame_16_and_32():
    data = bytes.fromhex("1a48") + (400).to_bytes(2, "little") + (123456).to_bytes(4, "little") \
        + b"".join(v.to_bytes(2, "little") for v in range(1000, 1016))
    f = parse_servo_frame(data)
    assert (f.magic, f.frame_rate, f.frame_count) == (MAGIC_16, 400, 123456)
    assert f.pwm == tuple(range(1000, 1016))
    assert pack_servo_frame(f) == data
    f32 = ServoFrame(50, 7, tuple(range(1100, 1132)), MAGIC_32)
    assert parse_servo_frame(pack_servo_frame(f32)) == f32


def test_parse_rejects_bad_magic_and_length():
    good = pack_servo_frame(_frame(1))
    with pytest.raises(SimError, match="magic 12345"):
        parse_servo_frame((12345).to_bytes(2, "little") + good[2:])
    with pytest.raises(SimError, match="39 bytes, expected 40"):
        parse_servo_frame(good[:-1])
    with pytest.raises(SimError, match="72"):
        parse_servo_frame(MAGIC_32.to_bytes(2, "little") + good[2:])  # 16 channels under the 32-channel magic
    with pytest.raises(SimError, match="3 bytes"):
        parse_servo_frame(good[:3])


def test_plane_controls_mapping_and_clipping():
    c = plane_controls([1500, 1500, 1000, 1500])
    assert (c.aileron, c.elevator, c.throttle, c.rudder) == (0.0, 0.0, 0.0, 0.0)
    c = plane_controls([1750, 1250, 1600, 2000, 1500])
    assert c.aileron == pytest.approx(0.5) and c.elevator == pytest.approx(-0.5)
    assert c.throttle == pytest.approx(0.6) and c.rudder == pytest.approx(1.0)
    c = plane_controls([2500, 900, 2100, 800])
    assert (c.aileron, c.elevator, c.throttle, c.rudder) == (1.0, -1.0, 1.0, -1.0)
    c = plane_controls([0, 0, 0, 0])  # no output on the channel: neutral, throttle off
    assert (c.aileron, c.elevator, c.throttle, c.rudder) == (0.0, 0.0, 0.0, 0.0)
    assert plane_controls([1500, 1500, 900, 1500]).throttle == 0.0
    with pytest.raises(SimError, match="4 servo channels"):
        plane_controls([1500, 1500, 1000])


def test_json_port_and_home():
    assert json_port(0) == 9002 and json_port(3) == 9032  # "JSON control interface set to 127.0.0.1:9022" at -I2
    lat, lon, alt, yaw = sitl_home(FRAME, math.radians(-90.0))
    assert (lat, lon, alt) == (FRAME.lat0_deg, FRAME.lon0_deg, FRAME.h0_m) and yaw == pytest.approx(270.0)


# --------------------------------------------------------------------------- reply
def test_physics_reply_fields_units_and_order():
    q = quat_from_euler(0.1, -0.2, 2.0)  # body->NED, (w, x, y, z)
    truth = TruthState(t=3.0, position_ned=np.array([10.0, -20.0, -100.0]), velocity_ned=np.array([20.0, 5.0, -1.0]),
                       attitude=q, angular_rate=np.array([0.01, -0.02, 0.03]), specific_force=np.array([0.5, 0.1, -9.7]),
                       lat_deg=44.0, lon_deg=-123.0, height_m=208.0, height_agl_m=100.0, airspeed_mps=21.5)
    line = physics_reply(truth, 12.25)
    assert line.startswith(b"\n") and line.endswith(b"\n") and line.count(b"\n") == 2
    assert b" " not in line  # ArduPilot's parser matches "key":[ with no space
    d = json.loads(line)
    assert d["timestamp"] == 12.25
    assert d["imu"]["gyro"] == [0.01, -0.02, 0.03]          # body FRD rad/s
    assert d["imu"]["accel_body"] == [0.5, 0.1, -9.7]       # specific force, level flight ~ (0, 0, -g)
    assert d["position"] == [10.0, -20.0, -100.0]           # NED: 100 m up is down = -100
    assert d["velocity"] == [20.0, 5.0, -1.0]
    assert d["quaternion"] == pytest.approx(list(q)) and d["quaternion"][0] == pytest.approx(q[0])  # w first
    np.testing.assert_allclose(euler_from_quat(np.array(d["quaternion"])), [0.1, -0.2, 2.0], atol=1e-12)
    assert d["airspeed"] == 21.5
    bad = trusted(TruthState, t=3.0, position_ned=np.array([np.nan, 0.0, 0.0]), velocity_ned=np.zeros(3), attitude=q,
                  angular_rate=np.zeros(3), specific_force=np.zeros(3), lat_deg=44.0, lon_deg=-123.0, height_m=1.0,
                  height_agl_m=1.0, airspeed_mps=0.0, extra={})  # skips TruthState's own check
    with pytest.raises(SimError, match="not finite"):
        physics_reply(bad, 1.0)


def test_reply_from_a_trimmed_j3cub():
    d = json.loads(physics_reply(_aircraft().state(FRAME), 0.0))
    assert d["position"][2] == pytest.approx(-300.0, abs=0.01)
    assert d["imu"]["accel_body"][2] == pytest.approx(-9.8, abs=0.3)
    assert d["velocity"][0] == pytest.approx(25.0 * math.cos(HEADING), abs=0.1)
    assert euler_from_quat(np.array(d["quaternion"]))[2] == pytest.approx(HEADING, abs=1e-3)


# --------------------------------------------------------------------------- the link, with a fake ArduPilot
class FakeArduPilot:
    """Sends servo frames to a link on its own UDP socket and reads the replies, as SITL does."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.settimeout(5.0)
        self.port = port

    def send(self, frame: ServoFrame) -> dict:
        self.sock.sendto(pack_servo_frame(frame), ("127.0.0.1", self.port))
        return json.loads(self.sock.recv(65536))


def _run_link(frames: list[ServoFrame]) -> tuple[list[dict], JsonPhysicsLink, Aircraft]:
    aircraft = _aircraft()
    link = JsonPhysicsLink(aircraft, FRAME, port=0, frame_timeout_s=2.0)
    fake = FakeArduPilot(link.address[1])
    link.serve_background()
    try:
        replies = [fake.send(f) for f in frames]
    finally:
        link.close()
        fake.sock.close()
    return replies, link, aircraft


def test_link_steps_per_new_frame_and_is_deterministic():
    frames = [_frame(k, (1500, 1500, 1000 if k < 100 else 2000, 1500)) for k in range(300)]
    frames.insert(50, frames[49])  # a re-sent frame: answered again, no step
    frames[200:202] = [frames[200]]  # frame 201 lost: a gap of one
    replies, link, aircraft = _run_link(frames)
    assert (link.frames, link.repeats, link.gaps) == (299, 1, 1)
    assert replies[50] == replies[49]
    stamps = [r["timestamp"] for r in replies]
    assert stamps[0] == pytest.approx(0.005) and stamps[-1] == pytest.approx(299 * 0.005)
    assert aircraft.property("fcs/throttle-cmd-norm") == 1.0
    again, _, _ = _run_link(frames)
    assert again == replies


def test_link_steps_to_the_frame_rate():
    replies, link, _ = _run_link([_frame(k, rate=50) for k in range(10)] + [_frame(k, rate=1200) for k in range(10, 20)])
    dt = np.diff([r["timestamp"] for r in replies])
    np.testing.assert_allclose(dt[:9], 0.02)   # 4 JSBSim steps of 5 ms per 50 Hz frame
    np.testing.assert_allclose(dt[10:], 0.005)  # faster than the aircraft's step: one step per frame


def test_link_errors():
    aircraft = _aircraft()
    with JsonPhysicsLink(aircraft, FRAME, port=0, first_frame_timeout_s=0.3) as link:
        with pytest.raises(SimError, match="no servo frame from ArduPilot"):
            link.serve(1.0)
        with pytest.raises(SimError, match="already"):
            JsonPhysicsLink(aircraft, FRAME, port=link.address[1])
        fake = FakeArduPilot(link.address[1])
        link.frame_timeout_s = 0.3
        link.serve_background()
        fake.send(_frame(5))
        threading.Event().wait(1.0)
        assert not link.serving
        with pytest.raises(SimError, match="stopped sending servo frames after frame_count 5"):
            link.check()
        link._thread, link._error = None, None
        link.handle(pack_servo_frame(_frame(6)), fake.sock.getsockname())
        with pytest.raises(SimError, match="went back from 6 to 2"):
            link.handle(pack_servo_frame(_frame(2)), fake.sock.getsockname())
        fake.sock.close()


# --------------------------------------------------------------------------- real ArduPlane SITL
SPEEDUP = 3.0
START_AGL_M = 600.0  # airborne start (StartState must be above the terrain); MANUAL at idle glides down


def _link_on_free_instance(aircraft: Aircraft, on_frame) -> tuple[int, JsonPhysicsLink]:
    """A SITL instance whose SERIAL0 TCP port is free and whose JSON UDP port we could bind."""
    from orthonav.logs import sitl

    for instance in range(10):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", sitl.BASE_PORT + 10 * instance)) == 0:
                continue
        try:
            return instance, JsonPhysicsLink(aircraft, FRAME, json_port(instance), on_frame=on_frame, first_frame_timeout_s=60.0)
        except SimError:
            continue
    pytest.skip("no free SITL instance (TCP 5760+10*I and UDP 9002+10*I) in 0..9")


def _angle_deg(a: float, b: float) -> float:
    return abs(math.degrees(math.remainder(a - b, 2 * math.pi)))


@pytest.mark.timeout(240)
def test_arduplane_sitl_flies_on_our_jsbsim(tmp_path):
    from orthonav.logs import sitl

    install = sitl.find_sitl("arduplane", "plane-jsbsim.parm")
    if install is None:
        pytest.skip(f"ArduPilot SITL not found: set {sitl.SITL_DIR_ENV} to a folder with arduplane and plane-jsbsim.parm "
                    f"(looked in {', '.join(map(str, sitl.sitl_search_dirs()))})")
    aircraft = Aircraft("J3Cub", StartState(FRAME.lat0_deg, FRAME.lon0_deg, FRAME.h0_m + START_AGL_M, HEADING,
                                            terrain_height_m=FRAME.h0_m))
    seen: list[tuple[int, int, int, float, float]] = []  # frame_count, frame_rate, servo 3 PWM, engine RPM, physics t

    def on_frame(frame: ServoFrame, truth: TruthState) -> None:
        seen.append((frame.frame_count, frame.frame_rate, frame.pwm[2], aircraft.property(RPM), truth.t))

    instance, link = _link_on_free_instance(aircraft, on_frame)
    report: dict = {}
    with link:
        link.serve_background()
        with sitl.sitl_session(tmp_path / "sitl", install=install, model="JSON:127.0.0.1", speedup=SPEEDUP, instance=instance,
                               home=sitl_home(FRAME, HEADING), rates_hz={"ATTITUDE": 20.0, "SERVO_OUTPUT_RAW": 10.0},
                               tlog=False) as s:
            def alive(m):
                link.check()
                return None

            s.on_message(alive)
            s.wait("GPS 3D fix and EKF3 position on the JSON physics", 90.0, lambda m: s.position_ready())
            s.wait_s(5.0, "EKF settling")

            # MANUAL and armed before comparing: disarmed, ArduPlane takes itself to be on the ground and resets its
            # height datum now and then (seen: GLOBAL_POSITION_INT alt 12.6 m off the truth for ~1 s at boot ~28 s)
            for name in ("ARMING_CHECK", "ARMING_SKIPCHK"):
                try:
                    s.set_param(name, 0 if name == "ARMING_CHECK" else -1)  # test only: skip pre-arm checks
                    report["arming_param"] = name
                    break
                except sitl.SitlError:
                    continue
            s.set_mode("MANUAL")
            s.rc_override({3: 1000})
            s.arm(20.0)

            # ArduPilot's view of our JSBSim, sampled at each ATTITUDE for 5 s: against the last truth we sent
            errors: list[tuple[float, float, float, float, float]] = []

            def compare(m):
                link.check()
                if m is not None and m.get_type() == "ATTITUDE" and s.last("GLOBAL_POSITION_INT") is not None:
                    pos, truth = s.last("GLOBAL_POSITION_INT"), link.last_truth
                    roll, pitch, yaw = euler_from_quat(truth.attitude)
                    ned = FRAME.geodetic_to_ned(pos.lat * 1e-7, pos.lon * 1e-7, pos.alt * 1e-3)
                    errors.append((_angle_deg(m.roll, roll), _angle_deg(m.pitch, pitch), _angle_deg(m.yaw, yaw),
                                   float(np.hypot(*(ned[:2] - truth.position_ned[:2]))), abs(float(ned[2] - truth.position_ned[2]))))
                return None

            stop_compare = s.on_message(compare)
            s.wait_s(5.0, "compare ATTITUDE and GLOBAL_POSITION_INT with the truth")
            stop_compare()
            worst = np.max(errors, axis=0)
            report |= {"samples": len(errors), "max_err_roll_pitch_yaw_deg": worst[:3].round(2).tolist(),
                       "max_err_horiz_vert_m": worst[3:].round(2).tolist(), "median_err": np.median(errors, axis=0).round(2).tolist(),
                       "agl_m": round(link.last_truth.height_agl_m, 1), "speed_mps": round(float(np.linalg.norm(link.last_truth.velocity_ned)), 1)}
            print("ArduPilot vs JSBSim:", report)
            assert len(errors) > 50 and max(worst[:3]) < 5.0, report
            assert worst[3] < 10.0 and worst[4] < 10.0, report

            def hold(pwm: int, seconds: float) -> tuple[int, float]:
                until = s.boot_s + seconds
                state = {"sent": -1.0}

                def done(m):
                    link.check()
                    if s.boot_s - state["sent"] >= 0.5:
                        s.rc_override({3: pwm})
                        state["sent"] = s.boot_s
                    return s.boot_s >= until

                s.wait(f"throttle {pwm} us", seconds + 10.0, done)
                return seen[-1][2], seen[-1][3]

            # throttle stick low then high: servo 3 and the engine follow
            low_pwm, low_rpm = hold(1000, 3.0)
            high_pwm, high_rpm = hold(1900, 5.0)
            out = s.last("SERVO_OUTPUT_RAW")

            # FBWA: ArduPilot's roll controller on our aileron sign; a right stick must roll the J3Cub right, left left
            s.set_mode("FBWA")
            rolls = {}
            for stick in (1800, 1200):
                until = s.boot_s + 4.0
                s.wait(f"FBWA roll stick {stick}", 15.0,
                       lambda m, stick=stick, until=until: link.check() or s.rc_override({1: stick, 3: 1700}) or s.boot_s >= until)
                rolls[stick] = round(math.degrees(euler_from_quat(link.last_truth.attitude)[0]), 1)
            report["fbwa_roll_deg"] = rolls
            report |= {"low": (low_pwm, low_rpm), "high": (high_pwm, high_rpm), "servo3_raw": out.servo3_raw if out else None,
                       "armed": s.armed, "statustexts": s.statustexts[-8:]}
    rates = sorted({r for _, r, *_ in seen})
    report |= {"frames": link.frames, "repeats": link.repeats, "gaps": link.gaps, "frame_rates": rates[:5] + rates[-5:],
               "physics_s": link.physics_time_s}
    print("JSON link:", report)
    assert link.frames > 1000 and link.gaps == 0, report
    assert low_pwm <= 1100 and high_pwm >= 1800, report
    assert high_rpm > low_rpm + 500, report
    assert rolls[1800] > 15.0 and rolls[1200] < -15.0, report
