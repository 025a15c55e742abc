"""Recording: lossless round trip, Foxglove display channels, metadata, bad input, rerun."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy.spatial.transform import Rotation

from orthonav.logs import schemas
from orthonav.logs.reader import read_flight
from orthonav.logs.recorder import Recorder, file_checksum
from orthonav.nav import messages as m
from orthonav.nav.errors import ConfigError, LogError
from orthonav.nav.provenance import provenance


def _record(path: Path, frame, msgs, **kwargs) -> None:
    with Recorder(path, frame, {"scenario": {"name": "t", "seed": 3}, "seeds": [3, 4]}, **kwargs) as rec:
        for msg in msgs:
            rec.write(msg)
        rec.write_rejection(1.5, "few_inliers", {"n_inliers": 4, "needed": 12})
        rec.write_event(1.0, "gps_denied", {"until": 30.0})
        rec.write_status(1.2, m.EstimatorStatus.DEGRADED, "no fix for 10 s", {"since": 0.2})
        rec.write_overlay(1.0, np.zeros((30, 40, 3), np.uint8))


def test_round_trip_is_bit_exact_and_in_order(tmp_path, frame, make_run, same_message):
    msgs = make_run()
    path = tmp_path / "run.mcap"
    _record(path, frame, msgs, chunk_size=16 * 1024)
    flight = read_flight(path)
    assert not flight.truncated and flight.problem is None and not flight.lossy_images
    assert flight.frame == frame
    nav_timeline = [x for x in flight.timeline if type(x).__module__ == "orthonav.nav.messages"]
    assert len(nav_timeline) == len(msgs)
    for a, b in zip(msgs, nav_timeline):
        same_message(a, b)
    by_type = {t: [x for x in msgs if isinstance(x, t)] for t in (m.ImuSample, m.CameraFrame, m.NavEstimate)}
    assert len(flight.imu) == len(by_type[m.ImuSample]) == 400
    assert len(flight.camera) == 2 and flight.camera[0].image.ndim == 3 and flight.camera[1].image.ndim == 2
    assert flight.camera[1].valid is None and flight.camera[0].valid.dtype == bool
    assert [e.status for e in flight.estimates] == [e.status for e in by_type[m.NavEstimate]]
    truth0 = next(x for x in msgs if isinstance(x, m.TruthState))
    assert flight.truth[0].extra == {"throttle": truth0.extra["throttle"], "mode": "cruise", "wp": [1, 2]}
    assert flight.rejections == [schemas.RejectionRecord(1.5, "few_inliers", {"n_inliers": 4, "needed": 12})]
    assert flight.events == [schemas.Event(1.0, "gps_denied", {"until": 30.0})]
    assert flight.statuses == [schemas.StatusRecord(1.2, "degraded", "no fix for 10 s", {"since": 0.2})]
    assert [type(x) for x in flight.measurements()] == [type(x) for x in msgs if not isinstance(x, (m.NavEstimate, m.TruthState))]


def test_metadata_and_provenance(tmp_path, frame):
    path = tmp_path / "meta.mcap"
    weights = tmp_path / "w.bin"
    weights.write_bytes(b"abc")
    meta = {"scenario": {"name": "demo", "route": [[0, 0], [100, 50.5]]}, "seed": 42,
            "weights_sha256": file_checksum(weights), "provenance": provenance()}
    with Recorder(path, frame, meta) as rec:
        rec.add_metadata("result", {"status": "ok", "rmse_m": 3.25})
    flight = read_flight(path)
    assert flight.run == meta
    assert flight.metadata["result"] == {"status": "ok", "rmse_m": 3.25}
    assert meta["weights_sha256"] == "sha256:ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
    prov = meta["provenance"]
    assert prov["packages"]["mcap"] == "1.6.0" and prov["packages"]["pymavlink"] == "2.4.50"
    assert prov["git_commit"] is None or re.fullmatch(r"[0-9a-f]{40}", prov["git_commit"])
    assert flight.metadata["orthonav"]["format"] == "orthonav-mcap"


def _decoded(path: Path) -> dict[str, list]:
    """Messages per topic through the official (seeking, summary-based) reader."""
    out: dict[str, list] = {}
    with open(path, "rb") as f:
        for _, channel, message, decoded in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=["/gps/fix", "/fix/matcher", "/estimate/fix", "/estimate/pose", "/truth/fix", "/camera/image", "/tf"]):
            out.setdefault(channel.topic, []).append((message, decoded))
    return out


def test_foxglove_channels_carry_geodetic_fixes_poses_and_images(tmp_path, frame, make_run):
    msgs = make_run(seconds=1.0)
    path = tmp_path / "fox.mcap"
    _record(path, frame, msgs)
    topics = _decoded(path)
    gps = [x for x in msgs if isinstance(x, m.GpsFix)]
    _, fix = topics["/gps/fix"][0]
    lat, lon, h = frame.ned_to_geodetic(gps[0].position_ned)
    assert (fix.latitude, fix.longitude, fix.altitude) == (lat, lon, h)
    enu = np.array(fix.position_covariance).reshape(3, 3)
    ned = gps[0].cov_position
    assert enu[0, 0] == ned[1, 1] and enu[1, 1] == ned[0, 0] and enu[2, 2] == ned[2, 2]
    assert enu[0, 1] == ned[1, 0] and enu[0, 2] == -ned[1, 2] and enu[1, 2] == -ned[0, 2]
    assert fix.position_covariance_type == fix.PositionCovarianceType.KNOWN
    assert fix.HasField("color") and fix.color.a == 1.0
    assert (fix.velocity.x, fix.velocity.y, fix.velocity.z) == (gps[0].velocity_ned[1], gps[0].velocity_ned[0], -gps[0].velocity_ned[2])

    est = [x for x in msgs if isinstance(x, m.NavEstimate)][1]
    _, pose = topics["/estimate/pose"][1]
    q = pose.pose.orientation
    assert pose.frame_id == "ned" and [q.w, q.x, q.y, q.z] == est.attitude.tolist()
    assert [pose.pose.position.x, pose.pose.position.y, pose.pose.position.z] == est.position_ned.tolist()
    start = schemas.utc_ns(schemas.DEFAULT_START_UTC)  # log times are Unix time: t = 0 at the scenario's start date
    assert pose.timestamp.seconds * 10**9 + pose.timestamp.nanos == start + round(est.t * 1e9)

    # A map fix is logged when it arrives, stamped with its capture time.
    afix = next(x for x in msgs if isinstance(x, m.AbsoluteFix))
    message, loc = topics["/fix/matcher"][0]
    assert message.log_time == start + round(afix.t_arrival * 1e9)
    assert loc.timestamp.seconds * 10**9 + loc.timestamp.nanos == start + round(afix.t * 1e9)

    truth = next(x for x in msgs if isinstance(x, m.TruthState))
    _, tfix = topics["/truth/fix"][0]
    assert (tfix.latitude, tfix.longitude, tfix.altitude) == (truth.lat_deg, truth.lon_deg, truth.height_m)

    _, img = topics["/camera/image"][0]
    assert img.format == "png" and img.data[:4] == b"\x89PNG"


def test_log_times_are_unix_time_from_the_start_date_and_tf_places_ned_in_map(tmp_path, frame, make_run):
    msgs = make_run(seconds=2.5)
    path = tmp_path / "epoch.mcap"
    start = schemas.utc_ns("2024-03-01T12:00:00+01:00")
    assert start == 1709290800 * 10**9
    with Recorder(path, frame, {"scenario": "t"}, start_unix_ns=start) as rec:
        for msg in msgs:
            rec.write(msg)
    topics = _decoded(path)
    assert min(message.log_time for items in topics.values() for message, _ in items) >= start
    tfs = topics["/tf"]
    assert len(tfs) == 3  # once per second of log time: 0, 1, 2 s
    _, tf = tfs[0]
    assert (tf.parent_frame_id, tf.child_frame_id) == ("map", "ned")
    q = tf.rotation  # the map (ENU) coordinates of a NED vector: east, north, up
    rot = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    assert np.allclose(rot @ [1.0, 2.0, 3.0], [2.0, 1.0, -3.0])
    assert read_flight(path).metadata["orthonav"]["start_unix_ns"] == str(start)
    assert read_flight(path).imu[0].t == next(x for x in msgs if isinstance(x, m.ImuSample)).t  # t itself round-trips


@pytest.mark.parametrize("text", ["2024-03-01", "yesterday", "2024-03-01T12:00:00"])
def test_a_bad_start_date_is_named(text):
    with pytest.raises(LogError, match="start_utc"):
        schemas.utc_ns(text)


def test_jpeg_frames_are_flagged_lossy(tmp_path, frame, make_run):
    cams = [x for x in make_run(seconds=1.0) if isinstance(x, m.CameraFrame)]
    path = tmp_path / "jpeg.mcap"
    with Recorder(path, frame, image_format="jpeg") as rec:
        for c in cams:
            rec.write(c)
    flight = read_flight(path)
    assert flight.lossy_images and flight.camera[0].image.shape == cams[0].image.shape
    assert flight.camera[0].t == cams[0].t and np.array_equal(flight.camera[0].valid, cams[0].valid)


def test_a_failing_run_keeps_what_it_wrote(tmp_path, frame, make_run):
    msgs = make_run(seconds=0.5)
    path = tmp_path / "fail.mcap"
    with pytest.raises(RuntimeError):
        with Recorder(path, frame) as rec:
            for msg in msgs:
                rec.write(msg)
            raise RuntimeError("estimator exploded")
    flight = read_flight(path)  # finished file: no recovery needed
    assert len(flight.imu) == 100
    assert flight.events[-1].kind == "run_failed" and "estimator exploded" in flight.events[-1].detail["error"]


def test_bad_arguments_raise_clear_errors(tmp_path, frame):
    with pytest.raises(ConfigError, match="Recorder.frame"):
        Recorder(tmp_path / "x.mcap", (44.0, -123.0))
    with pytest.raises(ConfigError, match="chunk_size"):
        Recorder(tmp_path / "x.mcap", frame, chunk_size=10)
    with pytest.raises(ConfigError, match="image_format"):
        Recorder(tmp_path / "x.mcap", frame, image_format="bmp")
    with pytest.raises(LogError, match="no_such_dir"):
        Recorder(tmp_path / "no_such_dir" / "x.mcap", frame)
    with pytest.raises(LogError, match=r"metadata\.run\.gain"):
        Recorder(tmp_path / "x.mcap", frame, {"gain": float("nan")})
    with Recorder(tmp_path / "y.mcap", frame) as rec:
        with pytest.raises(LogError, match="cannot record a dict"):
            rec.write({"t": 0.0})
        with pytest.raises(LogError, match=">= 0"):
            rec.write(m.BaroSample(-1.0, 10.0, 0.5))
        with pytest.raises(LogError, match=r"Rejection.detail.residual"):
            rec.write_rejection(0.0, "outlier", {"residual": float("inf")})
        with pytest.raises(LogError, match="write_status.status"):
            rec.write_status(0.0, "great")
    with pytest.raises(LogError, match="closed"):
        rec.write(m.BaroSample(0.0, 10.0, 0.5))


def test_the_file_opens_in_rerun(tmp_path, frame, make_run):
    """rerun-sdk's own MCAP importer ingests it; its verifier accepts the result."""
    pytest.importorskip("rerun")
    cli = Path(sys.executable).with_name("rerun")
    cli = str(cli) if cli.exists() else shutil.which("rerun")
    if cli is None:
        pytest.skip("rerun CLI not installed")
    env = dict(os.environ, RERUN_ANALYTICS="0")
    subprocess.run([cli, "analytics", "disable"], capture_output=True, env=env, timeout=60)
    mcap_path, rrd_path = tmp_path / "viz.mcap", tmp_path / "viz.rrd"
    _record(mcap_path, frame, make_run(seconds=1.0))
    code = ("import sys, rerun as rr; rr.init('orthonav_test', spawn=False); rr.save(sys.argv[2]); "
            "rr.log_file_from_path(sys.argv[1]); rr.disconnect()")
    subprocess.run([sys.executable, "-c", code, str(mcap_path), str(rrd_path)], check=True, env=env, timeout=120)
    verify = subprocess.run([cli, "rrd", "verify", str(rrd_path)], capture_output=True, text=True, env=env, timeout=120)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    printed = subprocess.run([cli, "rrd", "print", str(rrd_path)], capture_output=True, text=True, env=env, timeout=120)
    text = printed.stdout + printed.stderr
    for entity, component in [("/estimate/fix", "GeoPoints:positions"), ("/gps/fix", "GeoPoints:colors"),
                              ("/fix/matcher", "GeoPoints:positions"), ("/camera/image", "EncodedImage:blob")]:
        assert re.search(rf"{re.escape(entity)} - data columns: \[[^\]]*{component}", text), (entity, component)
    check = subprocess.run([cli, "mcap", "check", str(mcap_path)], capture_output=True, text=True, env=env, timeout=120)
    assert check.returncode == 0, check.stdout + check.stderr
