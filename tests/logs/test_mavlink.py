"""MAVLink bridge: a real pymavlink peer on loopback decodes GPS_INPUT / ODOMETRY and checks them."""

from __future__ import annotations

import math
import socket

import numpy as np
import pytest

from orthonav.logs.mavlink_bridge import (
    MAV,
    MavlinkBridge,
    euler_jacobian,
    gps_input_fields,
    mavutil,
    odometry_fields,
    parse_url,
    velocity_covariance,
)
from orthonav.nav import messages as m
from orthonav.nav.errors import ConfigError, MeasurementError
from orthonav.nav.geoid import geoid_undulation_m
from orthonav.nav.rotation import euler_from_quat, quat_from_euler, quat_multiply, quat_to_dcm, rotvec_to_quat


def _free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _cov15(rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(size=(15, 15)) * 0.3
    return a @ a.T + np.diag(np.linspace(1.0, 4.0, 15))


def _estimates(rng: np.random.Generator, n: int, rate: float = 50.0) -> list[m.NavEstimate]:
    out = []
    for k in range(n):
        euler = (0.0, 0.0, 0.3 + 0.01 * k) if k % 2 == 0 else (0.1, -0.2, 2.5)
        status = m.EstimatorStatus.HEALTHY if k % 4 < 2 else m.EstimatorStatus.DEGRADED
        out.append(m.NavEstimate(k / rate, np.array([100.0 + k, -50.0 + 0.5 * k, -120.0]), np.array([20.0, 5.0, -1.0]),
                                 quat_from_euler(*euler), np.zeros(3), np.zeros(3), _cov15(rng), status))
    return out


def _lambda_max_2x2(c: np.ndarray) -> float:
    a, b, d = c[0, 0], c[0, 1], c[1, 1]
    return (a + d) / 2 + math.sqrt(((a - d) / 2) ** 2 + b * b)


def _receive(rx, n_each: int, types=("GPS_INPUT", "ODOMETRY")) -> dict[str, list]:
    got: dict[str, list] = {t: [] for t in types}
    for _ in range(20 * n_each):
        msg = rx.recv_match(type=list(types), blocking=True, timeout=2.0)
        if msg is None:
            break
        got[msg.get_type()].append(msg)
        if all(len(v) >= n_each for v in got.values()):
            break
    return got


def test_peer_decodes_gps_input_and_odometry(frame):
    port = _free_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    ests = _estimates(np.random.default_rng(1), 100)
    try:
        with MavlinkBridge(frame, f"udpout:127.0.0.1:{port}", rate_hz=5.0) as bridge:
            sent = [e for e in ests if bridge.send(e)]
            got = _receive(rx, len(sent))
    finally:
        rx.close()
    # 2 s of estimates at 50 Hz, rate-limited to 5 Hz in estimate time.
    assert [e.t for e in sent] == pytest.approx([0.2 * i for i in range(10)])
    assert bridge.sent == {"GPS_INPUT": 10, "ODOMETRY": 10, "HEARTBEAT": 2}
    assert len(got["GPS_INPUT"]) == len(got["ODOMETRY"]) == 10
    for est, gps, odo in zip(sent, got["GPS_INPUT"], got["ODOMETRY"]):
        P = est.covariance
        lat, lon, h = frame.ned_to_geodetic(est.position_ned)
        assert gps.time_usec == odo.time_usec == round(est.t * 1e6)
        assert (gps.lat, gps.lon) == (round(lat * 1e7), round(lon * 1e7))
        assert gps.alt == pytest.approx(h - geoid_undulation_m(lat, lon), abs=1e-4)  # MSL: EGM2008 by default
        assert gps.fix_type == 3 and gps.satellites_visible == 12
        assert gps.horiz_accuracy == pytest.approx(math.sqrt(_lambda_max_2x2(P[:2, :2])), rel=1e-6)
        assert gps.horiz_accuracy > math.sqrt(max(P[0, 0], P[1, 1])) - 1e-6
        assert gps.vert_accuracy == pytest.approx(math.sqrt(P[2, 2]), rel=1e-6)
        assert gps.speed_accuracy == pytest.approx(math.sqrt(np.linalg.eigvalsh(P[3:6, 3:6]).max()), rel=1e-6)
        assert (gps.vn, gps.ve, gps.vd) == pytest.approx(tuple(est.velocity_ned), rel=1e-6)
        yaw = math.atan2(2 * (est.attitude[0] * est.attitude[3] + est.attitude[1] * est.attitude[2]),
                         1 - 2 * (est.attitude[2] ** 2 + est.attitude[3] ** 2))
        assert gps.yaw == round(math.degrees(yaw) * 100) % 36000

        assert (odo.frame_id, odo.child_frame_id) == (MAV.MAV_FRAME_LOCAL_NED, MAV.MAV_FRAME_BODY_FRD)
        assert (odo.x, odo.y, odo.z) == pytest.approx(tuple(est.position_ned), rel=1e-6)
        assert list(odo.q) == pytest.approx(list(est.attitude), abs=1e-7)
        v_body = quat_to_dcm(est.attitude).T @ est.velocity_ned
        assert (odo.vx, odo.vy, odo.vz) == pytest.approx(tuple(v_body), abs=1e-5)
        assert math.isnan(odo.rollspeed) and math.isnan(odo.velocity_covariance[15])
        pc = odo.pose_covariance
        # Upper triangle, row-major: [0]=xx [1]=xy [5]=x-yaw [6]=yy [11]=zz [15]=roll [18]=pitch [20]=yaw.
        assert (pc[0], pc[1], pc[6], pc[11]) == pytest.approx((P[0, 0], P[0, 1], P[1, 1], P[2, 2]), rel=1e-6)
        if est.attitude[1] == 0 and est.attitude[2] == 0:
            # Level: the yaw error is the NED z rotation error; roll/pitch errors are the NED
            # x/y rotation errors turned into the heading frame.
            c, s = math.cos(yaw), math.sin(yaw)
            Rh = np.array([[c, s], [-s, c]])
            rp = Rh @ P[6:8, 6:8] @ Rh.T
            assert (pc[15], pc[18], pc[20], pc[5]) == pytest.approx((rp[0, 0], rp[1, 1], P[8, 8], P[0, 8]), rel=1e-6)
        assert odo.quality == (100 if est.status == m.EstimatorStatus.HEALTHY else 50)
        assert odo.estimator_type == MAV.MAV_ESTIMATOR_TYPE_VIO


def _euler_after(attitude: np.ndarray, phi: np.ndarray) -> np.ndarray:
    return euler_from_quat(quat_multiply(rotvec_to_quat(phi), attitude))  # NED (left) perturbation


def test_euler_and_body_velocity_jacobians_match_finite_differences():
    q = quat_from_euler(0.3, -0.4, 2.0)
    E = euler_jacobian(q)
    h = 1e-6
    numeric = np.column_stack([(_euler_after(q, h * e) - _euler_after(q, -h * e)) / (2 * h) for e in np.eye(3)])
    assert np.allclose(E, numeric, atol=1e-6)
    assert euler_jacobian(quat_from_euler(0.0, math.pi / 2, 0.0)) is None

    rng = np.random.default_rng(3)
    est = m.NavEstimate(1.0, np.zeros(3), np.array([30.0, -4.0, 2.0]), q, np.zeros(3), np.zeros(3), _cov15(rng))

    def v_body(x: np.ndarray) -> np.ndarray:  # x = (dv_ned, phi_ned)
        att = quat_multiply(rotvec_to_quat(x[3:]), q)
        return quat_to_dcm(att).T @ (est.velocity_ned + x[:3])

    J = np.column_stack([(v_body(h * e) - v_body(-h * e)) / (2 * h) for e in np.eye(6)])
    Psub = est.covariance[np.ix_([3, 4, 5, 6, 7, 8], [3, 4, 5, 6, 7, 8])]
    assert np.allclose(velocity_covariance(est)[:3, :3], J @ Psub @ J.T, rtol=1e-5)


def test_failed_estimate_and_north_yaw(frame):
    est = m.NavEstimate(2.0, np.zeros(3), np.zeros(3), [1, 0, 0, 0], np.zeros(3), np.zeros(3), np.eye(15),
                        m.EstimatorStatus.FAILED, "diverged")
    g = gps_input_fields(est, frame)
    assert g["fix_type"] == 1 and g["yaw"] == 36000 and g["horiz_accuracy"] == 1.0
    assert odometry_fields(est)["quality"] == -1
    g = gps_input_fields(est, frame, gps_time_at_t0_s=604800.0 * 2300 + 10.0, geoid_undulation_m=-20.0)
    assert (g["time_week"], g["time_week_ms"]) == (2300, 12000) and g["alt"] == pytest.approx(frame.h0_m + 20.0)


def test_time_going_backwards_counts_a_reset(frame):
    port = _free_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    ests = _estimates(np.random.default_rng(2), 3, rate=1.0)
    try:
        with MavlinkBridge(frame, f"udpout:127.0.0.1:{port}", rate_hz=10.0, messages=("ODOMETRY",)) as bridge:
            assert bridge.send(ests[2]) and bridge.send(ests[0])
            got = _receive(rx, 2, ("ODOMETRY",))
    finally:
        rx.close()
    assert bridge.reset_counter == 1 and bridge.sent["GPS_INPUT"] == 0
    assert [o.reset_counter for o in got["ODOMETRY"]] == [0, 1]


def test_tcp_peer(frame):
    port = _free_port(socket.SOCK_STREAM)
    server = mavutil.mavlink_connection(f"tcpin:127.0.0.1:{port}")
    est = _estimates(np.random.default_rng(4), 1)[0]
    try:
        with MavlinkBridge(frame, f"tcp:127.0.0.1:{port}", messages=("GPS_INPUT",)) as bridge:
            bridge.send(est)
            bridge.send_origin()
            got = _receive(server, 1, ("GPS_INPUT", "SET_GPS_GLOBAL_ORIGIN"))
    finally:
        server.close()
    assert got["GPS_INPUT"][0].time_usec == 0 and got["GPS_INPUT"][0].fix_type == 3
    origin = got["SET_GPS_GLOBAL_ORIGIN"][0]
    msl_mm = round((130.0 - geoid_undulation_m(44.0521, -123.0868)) * 1000)  # 130 m above the ellipsoid, EGM2008 MSL
    assert (origin.latitude, origin.longitude, origin.altitude) == (440521000, -1230868000, msl_mm)
    assert abs(msl_mm - 152589) <= 1  # ~22.6 m of geoid below the ellipsoid at Autzen


@pytest.mark.parametrize("url, message", [
    ("udp:127.0.0.1:14550", "ambiguous"),
    ("serial:/dev/ttyUSB0:57600", "not supported"),
    ("udpout:127.0.0.1", "SCHEME:HOST:PORT"),
    ("udpout:127.0.0.1:99999", "1..65535"),
    ("udpout:127.0.0.1:abc", "1..65535"),
    ("udpout:192.168.1.10:14550", "needs --allow-remote"),
    ("udpin:0.0.0.0:14550", "not a loopback"),
    ("tcp:gcs.example.org:5760", "not a loopback"),
    (14550, "expected a string"),
])
def test_bad_urls_are_config_errors(url, message):
    with pytest.raises(ConfigError, match=message):
        parse_url(url)


def test_options_are_checked(frame):
    assert str(parse_url("udpout:192.168.1.10:14550", allow_remote=True)) == "udpout:192.168.1.10:14550"
    assert parse_url("udpout:localhost:14550").host == "localhost"
    assert parse_url("tcp:127.0.0.2:5760").port == 5760
    with pytest.raises(ConfigError, match="rate_hz"):
        MavlinkBridge(frame, rate_hz=0.0)
    with pytest.raises(ConfigError, match="messages"):
        MavlinkBridge(frame, messages=("ATTITUDE",))
    with pytest.raises(ConfigError, match="frame"):
        MavlinkBridge("not a frame")
    with pytest.raises(ConfigError, match="cannot open"):
        MavlinkBridge(frame, f"tcp:127.0.0.1:{_free_port(socket.SOCK_STREAM)}")  # nobody listening
    with MavlinkBridge(frame, f"udpout:127.0.0.1:{_free_port()}") as bridge:
        with pytest.raises(MeasurementError, match="NavEstimate"):
            bridge.send(m.BaroSample(0.0, 1.0, 1.0))


def test_udpin_waits_for_a_peer_then_streams_to_it(frame):
    """udpin listens: a GCS that connects first (udpout to our port, a heartbeat) receives the
    stream; with no peer the bridge says so instead of 'sending' into the void."""
    import threading

    port = _free_port()
    est = _estimates(np.random.default_rng(5), 1)[0]
    peer = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255)

    def knock() -> None:  # the peer speaks first, as a GCS would, until the bridge has heard it
        for _ in range(50):
            peer.mav.heartbeat_send(MAV.MAV_TYPE_GCS, MAV.MAV_AUTOPILOT_INVALID, 0, 0, MAV.MAV_STATE_ACTIVE)
            if stop.wait(0.1):
                return

    stop = threading.Event()
    threading.Thread(target=knock, daemon=True).start()
    try:
        with MavlinkBridge(frame, f"udpin:127.0.0.1:{port}", messages=("GPS_INPUT",), peer_timeout_s=10.0) as bridge:
            stop.set()
            assert bridge.peer
            bridge.send(est)
            got = _receive(peer, 1, ("GPS_INPUT",))
    finally:
        stop.set()
        peer.close()
    assert len(got["GPS_INPUT"]) == 1 and got["GPS_INPUT"][0].fix_type == 3
    lonely = _free_port()
    with pytest.raises(ConfigError, match=f"udpin:127.0.0.1:{lonely}: no peer sent anything within 0.3 s"):
        MavlinkBridge(frame, f"udpin:127.0.0.1:{lonely}", peer_timeout_s=0.3)


@pytest.mark.parametrize("autopilot, messages, frame_id", [
    ("ardupilot", {"GPS_INPUT"}, None),
    ("px4", {"ODOMETRY"}, mavutil.mavlink.MAV_FRAME_LOCAL_NED),
    ("generic", {"GPS_INPUT", "ODOMETRY"}, mavutil.mavlink.MAV_FRAME_LOCAL_NED),
])
def test_each_autopilot_gets_its_messages_and_frames(frame, autopilot, messages, frame_id):
    port = _free_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    ests = _estimates(np.random.default_rng(7), 10, rate=5.0)
    try:
        with MavlinkBridge(frame, f"udpout:127.0.0.1:{port}", rate_hz=5.0, autopilot=autopilot) as bridge:
            for e in ests:
                bridge.send(e)
            got = _receive(rx, 10)
    finally:
        rx.close()
    assert {k for k, v in bridge.sent.items() if v and k != "HEARTBEAT"} == messages
    assert {k for k, v in got.items() if v} == messages
    for odo in got["ODOMETRY"]:
        assert (odo.frame_id, odo.child_frame_id) == (frame_id, mavutil.mavlink.MAV_FRAME_BODY_FRD)
        assert all(math.isfinite(c) for c in odo.pose_covariance)  # the 6x6 pose block the EKFs read
        linear = [odo.velocity_covariance[i] for i in (0, 1, 2, 6, 7, 11)]  # the 3x3 velocity block (rates unknown: NaN)
        assert all(math.isfinite(c) for c in linear)


def test_ardupilot_odometry_is_local_frd_without_rates(frame):
    port = _free_port()
    rx = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
    est = _estimates(np.random.default_rng(8), 1)[0]
    try:
        with MavlinkBridge(frame, f"udpout:127.0.0.1:{port}", autopilot="ardupilot", messages=("ODOMETRY",)) as bridge:
            with pytest.raises(MeasurementError, match="body-velocity message without pose"):
                bridge.send(est, angular_rate=np.array([0.1, 0.0, 0.0]))
            bridge.send(est)
            odo = _receive(rx, 1, ("ODOMETRY",))["ODOMETRY"][0]
    finally:
        rx.close()
    # ArduPilot reads ODOMETRY only as LOCAL_FRD / BODY_FRD, and one with finite rates as a twist without pose
    assert (odo.frame_id, odo.child_frame_id) == (mavutil.mavlink.MAV_FRAME_LOCAL_FRD, mavutil.mavlink.MAV_FRAME_BODY_FRD)
    assert all(math.isnan(r) for r in (odo.rollspeed, odo.pitchspeed, odo.yawspeed))
    assert (odo.x, odo.y, odo.z) == pytest.approx(tuple(est.position_ned), abs=1e-3)


def test_an_unknown_autopilot_is_named(frame):
    with pytest.raises(ConfigError, match="MavlinkBridge.autopilot: expected one of"):
        MavlinkBridge(frame, "udpout:127.0.0.1:14599", autopilot="inav")
