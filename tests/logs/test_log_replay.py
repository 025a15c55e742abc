"""import-log then replay on real third-party logs: the estimator on the autopilot's own sensors,
GPS withheld in a window and scored against it, metrics.json/report/TUM like a run's."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from orthonav.logs.reader import read_flight
from orthonav.logs.tum import read_tum
from orthonav.scenarios.cli import app
from orthonav.scenarios.log_replay import is_imported, log_metrics, replay_log, replay_settings

DATA = Path(__file__).parent / "data"
ULOG = DATA / "px4_sample_log_small.ulg"  # PX4 (pyulog's test data), see data/SOURCE.md


def _cli(*args: str):
    return CliRunner().invoke(app, list(args))


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    out = tmp_path_factory.mktemp("ulog")
    res = _cli("import-log", str(ULOG), "--out", str(out), "--gps-denied", "3:")
    assert res.exit_code == 0, res.output
    assert "ulog, 1297 IMU" in res.output and "32 GPS" in res.output
    return out / "flight.mcap"


def test_an_imported_ulog_replays_with_gps_denied(imported, tmp_path):
    res = _cli("replay", str(imported), "--out", str(tmp_path))
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["status"] == "completed" and m["kind"] == "ulog" and m["scored_over"] == "gps_denied"
    assert m["gps_denied"][0][0] == 3.0 and m["n_epochs"] >= 15  # 5 Hz GPS over the last ~3.5 s
    assert m["counts"]["gps_withheld"] == m["n_epochs"]
    assert 0.0 < m["rmse_h_m"] < 5.0  # a parked vehicle: IMU + baro + heading hold it within metres
    est, truth = read_tum(tmp_path / "estimate.tum"), read_tum(tmp_path / "truth.tum")
    rmse = float(np.sqrt(np.mean(np.sum((est.position[:, :2] - truth.position[:, :2]) ** 2, axis=1))))
    assert rmse == pytest.approx(m["rmse_h_m"], abs=1e-9)
    report = (tmp_path / "report.md").read_text()
    assert f"| horizontal RMSE (m) | {m['rmse_h_m']:.2f} |" in report and (tmp_path / "error.png").stat().st_size > 1000


def test_the_imported_recording_is_stamped_with_the_logs_own_utc(imported):
    from mcap.reader import make_reader

    with open(imported, "rb") as f:
        first = min(message.log_time for _, _, message in make_reader(f).iter_messages())
    assert first // 10**9 == 1618986658  # 2021-04-21 06:30:58 UTC: the GPS's time at the log's first sample


def test_the_replay_repeats_and_a_setting_changes_it(imported):
    flight = read_flight(imported)
    assert is_imported(flight)
    a = log_metrics(replay_log(flight, replay_settings(flight)))
    b = log_metrics(replay_log(flight, replay_settings(flight)))
    for key in ("rmse_h_m", "rmse_3d_m", "max_err_h_m", "nees_pos_mean", "n_epochs"):
        assert a[key] == b[key], key
    ekf = log_metrics(replay_log(flight, replay_settings(flight, ["estimator.name=ekf"])))
    assert ekf["estimator"] == "ekf" and ekf["rmse_3d_m"] != a["rmse_3d_m"]
    whole = log_metrics(replay_log(flight, replay_settings(flight, ["gps_denied=[]"])))
    assert whole["scored_over"] == "whole_log" and whole["n_epochs"] > a["n_epochs"]
    assert whole["rmse_h_m"] < a["rmse_h_m"]  # with its GPS the estimate stays on it


@pytest.mark.parametrize("args, culprit", [
    (("--set", "estimator.init=prior"), "init"),
    (("--set", "gps_denied=[[5, 2]]"), "gps_denied"),
    (("--set", "imu.preset=nonsense"), "preset"),
    (("--rematch",), "--rematch"),
])
def test_bad_replay_settings_are_named(imported, tmp_path, args, culprit):
    res = _cli("replay", str(imported), "--out", str(tmp_path), *args)
    assert res.exit_code == 2 and culprit in res.output and "Traceback" not in res.output


@pytest.mark.parametrize("window", ["abc", "3", "a:b"])
def test_a_bad_window_is_named(tmp_path, window):
    res = _cli("import-log", str(ULOG), "--out", str(tmp_path), "--gps-denied", window)
    assert res.exit_code == 2 and f"--gps-denied {window!r}" in res.output
    assert not (tmp_path / "flight.mcap").exists()


def test_the_mavlink_streamer_refuses_an_imported_log(imported):
    res = _cli("mavlink", "--replay", str(imported), "--out", "udpout:127.0.0.1:14599")
    assert res.exit_code == 2 and "an imported autopilot log" in res.output


@pytest.mark.parametrize("name, window, imu", [("sitl_copter.tlog", "70:110", "HIGHRES_IMU 50 Hz"),
                                               ("sitl_copter.bin", "30:70", "IMU 100 Hz")])
def test_a_real_ardupilot_flight_replays_through_a_gps_outage(tmp_path, name, window, imu):
    """ArduPilot SITL's own telemetry and DataFlash logs of one copter flight (data/SOURCE.md)."""
    res = _cli("import-log", str(DATA / name), "--out", str(tmp_path), "--gps-denied", window)
    assert res.exit_code == 0, res.output
    assert imu.split()[0] in res.output and f"({imu.split()[1]} Hz)" in res.output
    res = _cli("replay", str(tmp_path / "flight.mcap"), "--out", str(tmp_path / "replay"))
    assert res.exit_code == 0, res.output
    m = json.loads((tmp_path / "replay" / "metrics.json").read_text())
    assert m["status"] == "completed" and m["n_epochs"] == 200  # 40 s of 5 Hz GPS withheld
    # 40 s of IMU + baro + heading alone through a square pattern: metres to tens of metres, not
    # the hundreds a wrong unit or axis gives, nor the decimetres of a replay that kept the GPS.
    assert 3.0 < m["rmse_h_m"] < 60.0 and m["drift_rate_mps"] > 0.1
    assert m["nees_pos_mean"] < 30.0
