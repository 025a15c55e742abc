"""Real ArduPilot on our GPS_INPUT: ArduCopter SITL with GPS1_TYPE 14 (MAV) gets its only GPS from
`MavlinkBridge`, fed with SITL's own truth, and has to take it, fuse it in EKF3 and fly on it.

Skipped where no SITL build is found ($ORTHONAV_SITL_DIR, else shared/sitl beside the
repository). One test, so one SITL: under pytest-xdist several tests would each start one.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from orthonav.logs import sitl
from orthonav.logs.mavlink_bridge import MavlinkBridge, gps_seconds
from orthonav.nav.geo import LocalFrame
from orthonav.nav.geoid import geoid_undulation_m
from orthonav.nav.messages import EstimatorStatus, NavEstimate
from orthonav.nav.rotation import quat_from_euler

GPS_HZ = 10.0              # GPS_INPUT rate on SITL's boot clock (ArduPilot wants the mean interval < 215 ms)
SPEEDUP = 2.0             # the pacing holds on the boot clock at 1, 2 and 3 (seen here)
COMPID = 197               # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY, the bridge's default; sysid: the vehicle's
SIGMA_H_M, SIGMA_V_M, SIGMA_VEL = 0.5, 1.0, 0.2  # what the estimate claims (-> hdop 0.5, accuracies)
TAKEOFF_M, HOVER_S = 10.0, 10.0
RATES_HZ = {"ATTITUDE": 50.0, "SIM_STATE": 50.0, "GLOBAL_POSITION_INT": 10.0, "GPS_RAW_INT": 5.0,
            "EKF_STATUS_REPORT": 5.0, "SYS_STATUS": 1.0, "SYSTEM_TIME": 1.0}
COVARIANCE = np.diag([SIGMA_H_M**2] * 2 + [SIGMA_V_M**2] + [SIGMA_VEL**2] * 3 + [0.02**2] * 3 + [1e-4] * 3 + [1e-6] * 3)


class TruthFeed:
    """GPS_INPUT built from SITL's truth (SIM_STATE), sent at ticks k / GPS_HZ of the boot clock.

    SIM_STATE carries lat/lon (lat_int/lon_int, 1e-7 deg), ``alt`` (SITL's own altitude, which
    it treats as MSL: home 584.09 m at CMAC), NED velocity and Euler angles. The bridge subtracts
    the EGM2008 undulation to make MSL, so the estimate carries the ellipsoid height alt + N and
    ArduPilot is sent SITL's own altitude back."""

    def __init__(self, session: sitl.SitlSession, frame: LocalFrame, bridge: MavlinkBridge) -> None:
        self.s, self.frame, self.bridge = session, frame, bridge
        self.truth = session.last("SIM_STATE")
        self.k = math.floor(session.boot_s * GPS_HZ) + 1
        self.first_s: float | None = None
        self.lateness: list[float] = []   # boot time of sending minus the tick (simulated s)
        self.skipped = 0

    def __call__(self, msg) -> None:
        if msg.get_type() == "SIM_STATE":
            self.truth = msg
        tick = self.k / GPS_HZ
        if self.truth is None or self.s.boot_s < tick:
            return
        if self.bridge.send(self.estimate(tick, self.truth)):
            self.first_s = tick if self.first_s is None else self.first_s
            self.lateness.append(self.s.boot_s - tick)
        following = max(self.k + 1, math.floor(self.s.boot_s * GPS_HZ))  # fell behind: the latest due tick, not a burst
        self.skipped += following - (self.k + 1)
        self.k = following

    def estimate(self, t: float, st) -> NavEstimate:
        lat, lon = st.lat_int * 1e-7, st.lon_int * 1e-7
        ned = self.frame.geodetic_to_ned(lat, lon, st.alt + geoid_undulation_m(lat, lon))
        return NavEstimate(t, ned, np.array([st.vn, st.ve, st.vd], np.float64), quat_from_euler(st.roll, st.pitch, st.yaw),
                           np.zeros(3), np.zeros(3), COVARIANCE, EstimatorStatus.HEALTHY)

    def truth_ne(self) -> np.ndarray:
        lat, lon = self.truth.lat_int * 1e-7, self.truth.lon_int * 1e-7
        return self.frame.geodetic_to_ned(lat, lon, self.frame.h0_m)[:2]

    def ne(self, lat_e7: int, lon_e7: int) -> np.ndarray:
        return self.frame.geodetic_to_ned(lat_e7 * 1e-7, lon_e7 * 1e-7, self.frame.h0_m)[:2]


@pytest.mark.timeout(300)
def test_arducopter_flies_on_our_gps_input(tmp_path):
    """ArduCopter SITL (GPS1_TYPE 14) gets a 3D fix from our GPS_INPUT, EKF3 uses it, and it
    takes off, hovers and lands on it, its position matching SITL's truth.

    Seen on this machine (firmware "4.7.0-dev git 0bf03fb2", CMAC home; the same at speedup 1, 2
    and 3; what was seen, not asserted): first GPS_INPUT at 4.6 s of the boot clock; GPS_RAW_INT
    showed our 3D fix 0.7 s later (1.7-2.1 s at speedup 3), 0.00 m from the truth and its alt
    within 0.01 m of SITL's; "EKF3 IMU0 is using GPS" 37.3 s after the first GPS_INPUT, at 41.8 s
    of boot. That wait is EKF3's own start-up: with GPS_INPUT from 27.6 s of boot it came at the
    same 41.6 s (14 s after), and with or without our SET_GPS_GLOBAL_ORIGIN (without it the EKF
    origin was set from the fix, 10 s after it). Armed at the first try right after; in the 10 s
    hover GLOBAL_POSITION_INT stayed within 0.03 m of the truth (mean 0.01-0.02 m), relative altitude
    9.2-10.0 m; landed and disarmed 79 s after the first GPS_INPUT. Every GPS_INPUT left within
    4 ms (boot clock) of its 100 ms tick, none skipped. Wall time about 45 s at speedup 2 (85 s at 1).
    """
    install = sitl.find_sitl()
    if install is None:
        pytest.skip(f"ArduPilot SITL not found: set {sitl.SITL_DIR_ENV} to a folder with arducopter and copter.parm "
                    f"(looked in {', '.join(map(str, sitl.sitl_search_dirs()))})")
    gps_mav = install.directory / "gps_mav.parm"
    if not gps_mav.is_file():
        pytest.skip(f"ArduPilot SITL found in {install.directory} but without gps_mav.parm (GPS1_TYPE 14)")

    with sitl.sitl_session(tmp_path / "sitl", install=install, speedup=SPEEDUP, extra_defaults=[gps_mav], rates_hz=RATES_HZ) as s:
        assert s.param("GPS1_TYPE") == 14, "gps_mav.parm did not take: GPS1_TYPE is not 14 (MAV)"
        assert s.param("SERIAL1_PROTOCOL") in (1, 2), "SITL's SERIAL1 does not speak MAVLink"
        # before any GPS_INPUT: no fix, so the fix below is ours and not SITL's simulated GPS
        s.wait("SIM_STATE and GPS_RAW_INT", 10.0, lambda m: s.last("SIM_STATE") and s.last("GPS_RAW_INT"))
        s.wait_s(2.0)
        assert s.last("GPS_RAW_INT").fix_type < 3, f"a GPS fix before any GPS_INPUT: {s.last('GPS_RAW_INT')}"

        home = s.last("SIM_STATE")
        lat0, lon0 = home.lat_int * 1e-7, home.lon_int * 1e-7
        frame = LocalFrame(lat0, lon0, home.alt + geoid_undulation_m(lat0, lon0))
        url = f"tcp:127.0.0.1:{s.serial1_port}"
        with MavlinkBridge(frame, url, GPS_HZ, autopilot="ardupilot", source_system=s.sysid, source_component=COMPID,
                           gps_time_at_t0_s=gps_seconds(None) - s.boot_s) as bridge:
            assert bridge.messages == ("GPS_INPUT",), bridge.messages  # `orthonav mavlink --autopilot ardupilot`'s default
            bridge.send_origin(s.boot_s)  # as `orthonav mavlink` does before streaming
            feed = TruthFeed(s, frame, bridge)
            stop_feed = s.on_message(feed)

            gps = s.wait("3D fix from GPS_INPUT in GPS_RAW_INT", 60.0,
                         lambda m: m if m is not None and m.get_type() == "GPS_RAW_INT" and m.fix_type >= 3 else None)
            fix_s = s.boot_s
            fix_err = float(np.hypot(*(feed.ne(gps.lat, gps.lon) - feed.truth_ne())))
            alt_err = gps.alt * 1e-3 - feed.truth.alt
            assert fix_err < 1.0, f"GPS_RAW_INT {fix_err:.2f} m from SITL's truth ({gps})"
            assert abs(alt_err) < 0.5, f"GPS_RAW_INT alt {gps.alt * 1e-3:.2f} m MSL vs SITL's {feed.truth.alt:.2f} m"
            assert gps.satellites_visible == 12 and gps.eph == round(100 * SIGMA_H_M), f"not our fields: {gps}"

            def using_gps(m) -> bool:
                ekf = s.last("EKF_STATUS_REPORT")
                said = any("is using GPS" in text for text in s.statustexts)
                return said and ekf is not None and bool(ekf.flags & sitl.M.EKF_POS_HORIZ_ABS)

            s.wait("EKF3 using GPS (STATUSTEXT and EKF_STATUS_REPORT)", 90.0, using_gps)
            using_s = s.boot_s
            s.wait("GPS 3D fix and EKF3 position", 30.0, lambda m: s.position_ready())

            s.set_mode("GUIDED")
            s.arm()
            armed_s = s.boot_s
            s.takeoff(TAKEOFF_M)
            horiz, rel, fix_errs = [], [], []
            hover_end = s.boot_s + HOVER_S

            def hover(m) -> bool:
                s.expect_flying("GUIDED")
                if m is not None and m.get_type() == "GLOBAL_POSITION_INT":
                    horiz.append(float(np.hypot(*(feed.ne(m.lat, m.lon) - feed.truth_ne()))))
                    rel.append(m.relative_alt * 1e-3)
                if m is not None and m.get_type() == "GPS_RAW_INT":
                    fix_errs.append(float(np.hypot(*(feed.ne(m.lat, m.lon) - feed.truth_ne()))))
                return s.boot_s >= hover_end

            s.wait(f"hover {HOVER_S:g} s", HOVER_S + 5.0, hover)
            s.land()
            landed_s = s.boot_s
            stop_feed()
            sent, lateness, skipped = bridge.sent["GPS_INPUT"], max(feed.lateness), feed.skipped

    assert s.proc.poll() is not None, "SITL still running after the session"
    texts = "; ".join(t for t in s.statustexts if "GPS" in t or "EKF3" in t)
    figures = (f"firmware {s.firmware}, speedup {SPEEDUP:g}: first GPS_INPUT at {feed.first_s:.1f} s boot, 3D fix +{fix_s - feed.first_s:.1f} s, "
               f"EKF3 using GPS +{using_s - feed.first_s:.1f} s, armed +{armed_s - feed.first_s:.1f} s, landed +{landed_s - feed.first_s:.1f} s; "
               f"GPS_RAW_INT at the fix {fix_err:.2f} m (alt {alt_err:+.2f} m), in the hover max {max(fix_errs, default=math.nan):.2f} m; "
               f"GLOBAL_POSITION_INT in the hover max {max(horiz, default=math.nan):.2f} m ({len(horiz)} samples) from truth, "
               f"relative alt {min(rel, default=math.nan):.2f}..{max(rel, default=math.nan):.2f} m; {sent} GPS_INPUT, latest {lateness * 1e3:.0f} ms after its tick, "
               f"{skipped} ticks skipped. STATUSTEXTs: {texts}")
    print(figures)
    assert fix_errs and max(fix_errs) < 1.0, f"GPS_RAW_INT left SITL's truth in the hover: {figures}"
    assert horiz and max(horiz) < 3.0, f"ArduPilot's GLOBAL_POSITION_INT more than 3 m from SITL's truth in the hover: {figures}"
    assert rel and all(abs(r - TAKEOFF_M) < 1.5 for r in rel), f"relative altitude not near {TAKEOFF_M:g} m in the hover: {figures}"
