"""The closed loop: oracle fixes meet an accuracy bound, a real matcher closes the loop, faults
become statuses with the recording kept, and the same seed gives the same metrics."""

from __future__ import annotations

import numpy as np
import pytest

from orthonav.logs.reader import read_flight
from orthonav.matcher.litesam.inference import DEFAULT_WEIGHTS
from orthonav.nav.messages import AbsoluteFix, EstimatorStatus, NavEstimate
from orthonav.scenarios.fix_source import FaultInjector, FixAttempt, MatcherFixSource
from orthonav.scenarios.report import compute_metrics, deterministic
from orthonav.scenarios.runner import run
from orthonav.scenarios.world import build_world
from tests.scenarios.small_scenarios import make_scenario


def _cross_track(result) -> np.ndarray:
    path = result.world.route.path(result.world.nav_map)
    return path.cross_track(result.truth[:, :2])


def test_oracle_closed_loop_60s_meets_the_rmse_bound(tmp_path):
    """60 s, GPS lost at 15 s, consumer-MEMS IMU, oracle fixes of 2 m (1σ per axis) at 1 Hz
    with 0.2 s latency. Bound: horizontal RMSE over the 45 s of denial below 2.5 m (one fix's
    horizontal RMS is 2.8 m), worst error below 6 m; measured 1.62 m (seed 0) and 1.49 m
    (seed 1). The dead-reckoning twin of the same flight drifts to 9-18 m RMSE."""
    s = make_scenario("duration_s=60", "gps_denial.windows=[[15, inf]]")
    r = run(s, tmp_path)
    m = compute_metrics(r)
    assert m["status"] == "completed" and m["duration_s"] == pytest.approx(60.0)
    assert r.on_estimate_from == pytest.approx(15.0)  # the autopilot flew on the estimate from the denial on
    assert m["scored_over"] == "gps_denied" and m["n_epochs"] == 451
    assert m["rmse_h_m"] < 2.5 and m["max_err_h_m"] < 6.0
    assert m["dead_reckoning"]["rmse_h_m"] > 3 * m["rmse_h_m"]
    assert m["fix_accept_rate"] > 0.9 and m["hit_rate_30m"] == 1.0
    # Flying on the estimate, the aircraft still follows its route.
    denied = r.t >= 15.0
    assert _cross_track(r)[denied].max() < 20.0
    # Fixes reach the estimator after their latency, in capture-time order.
    assert all(f.t_arrival == pytest.approx(f.t + 0.2) for f in r.fixes)
    flight = read_flight(tmp_path / "flight.mcap")
    assert len(flight.fixes) == m["counts"]["fixes_delivered"] and len(flight.imu) == 12000
    assert [e.kind for e in flight.events] == ["gps_denied", "run_end"]
    assert flight.run["scenario"]["gps_denial"]["windows"] == [[15.0, 61.0]]


def test_same_seed_same_metrics_and_faults_use_their_own_streams():
    faults = ("faults.outlier_rate=0.3", "faults.outlier_magnitude_m=60", "faults.dropout_probability=0.2",
              "faults.latency_jitter_s=0.1")
    a = compute_metrics(run(make_scenario(*faults, "seed=4")))
    b = compute_metrics(run(make_scenario(*faults, "seed=4")))
    assert deterministic(a) == deterministic(b)
    assert a["faults_injected"]["outlier"] > 0 and a["faults_injected"]["dropout"] > 0
    assert a["fix_outcomes"]["rejected"] >= a["faults_injected"]["outlier"] - 1  # the gate refuses 60 m jumps
    assert a["status"] == "completed" and a["rmse_h_m"] < 4.0
    c = compute_metrics(run(make_scenario(*faults, "seed=5")))
    assert c["rmse_h_m"] != a["rmse_h_m"]


def test_matcher_runs_repeat_exactly():
    """Rendering effects (clouds, noise: seeded streams), SIFT and MAGSAC repeat for a seed."""
    sets = ("duration_s=12", "gps_denial.windows=[[5, inf]]", "fix_source.kind=matcher", "camera.effects=harsh",
            "record.enabled=false")
    a, b = (deterministic(compute_metrics(run(make_scenario(*sets)))) for _ in range(2))
    assert a == b and a["fixes_made"] >= 5


def test_fault_streams_are_independent():
    """Turning outliers on does not move which fixes drop out (each fault has its stream)."""
    fix = AbsoluteFix(1.0, np.zeros(3), np.eye(3), 1.2)

    def dropped(*sets):
        s = make_scenario("faults.dropout_probability=0.3", *sets)
        inj = FaultInjector(s.faults, s.seed, s.duration_s, s.dropout_windows())
        return [inj.apply(FixAttempt(1.0, fix)).fix is None for _ in range(200)]

    assert dropped() == dropped("faults.outlier_rate=0.5") and 30 < sum(dropped()) < 90


def test_matcher_fix_source_needs_an_estimate_not_the_truth():
    world = build_world(make_scenario("fix_source.kind=matcher", "matcher.name=sift"))
    source = world.fix_source()
    assert isinstance(source, MatcherFixSource) and source.needs_frame
    z = np.zeros(3)
    lost = NavEstimate(1.0, z, z, np.array([1.0, 0, 0, 0]), z, z, np.eye(15), EstimatorStatus.FAILED, "not initialized")
    out = source.attempt(1.0, lost, None, truth=None)
    assert out.fix is None and out.reason == "no_frame"
    frame = world.renderer().render(np.array([0.0, 0.0, -150.0]), np.array([1.0, 0, 0, 0]), 1.0).frame
    out = source.attempt(1.0, lost, frame, truth=None)
    assert out.fix is None and out.reason == "no_prior"


def test_sift_in_the_loop(tmp_path):
    """SIFT fixes against the orthophoto keep the estimate within metres while the autopilot
    flies on it (GPS lost at 10 s of 30 s, mild camera effects)."""
    s = make_scenario("duration_s=30", "fix_source.kind=matcher", "matcher.name=sift", "camera.effects=mild")
    r = run(s, tmp_path)
    m = compute_metrics(r)
    assert m["status"] == "completed" and m["matcher"] == "sift"
    assert m["fixes_accepted"] >= 17 and m["fix_accept_rate"] > 0.8
    assert m["hit_rate_30m"] == 1.0 and m["rmse_at_30m"] < 3.0
    assert m["rmse_h_m"] < 3.0 and m["dead_reckoning"]["rmse_h_m"] > m["rmse_h_m"]
    assert m["stage_seconds"]["matcher"] > 0 and m["stage_seconds"]["render"] > 0
    flight = read_flight(tmp_path / "flight.mcap")
    assert len(flight.camera) == 6  # every 5th of 30 frames
    assert {f.source for f in flight.fixes} == {"matcher:sift"}
    overlays = _overlays(tmp_path / "flight.mcap")
    matched = [f for f in r.frames if f.n_inliers > 0]  # attempts that got as far as geometry
    assert len(overlays) == len(matched) and len(matched) >= 0.8 * len(r.frames)
    assert overlays[0].shape[0] == 360 and overlays[0].shape[2] == 3


def _overlays(path):
    """Decoded match-overlay images (foxglove.CompressedImage on /matcher/overlay)."""
    import cv2
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    with open(path, "rb") as f:
        msgs = [m for _, ch, _, m in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
            topics=["/matcher/overlay"])]
    return [cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_COLOR) for m in msgs]


def _litesam_run(tmp_path, weights: str | None):
    sets = ["duration_s=8", "gps_denial.windows=[[4, inf]]", "fix_source.kind=matcher", "matcher.name=litesam",
            "matcher.num_threads=1", "matcher.input_size=320"]
    if weights is not None:
        sets.append(f"matcher.weights='{weights}'")
    return compute_metrics(run(make_scenario(*sets), tmp_path))


def test_litesam_plumbing_with_random_weights(tmp_path):
    """A random-init LiteSAM only proves the plumbing: frames go through it and the run ends
    cleanly; its matches are noise, so the localizer rejects them (not a quality test)."""
    m = _litesam_run(tmp_path, "random")
    assert m["status"] == "completed" and m["matcher"] == "litesam" and m["frames"] == 4
    assert sum(m["frame_outcomes"].values()) == 8


@pytest.mark.skipif(not DEFAULT_WEIGHTS.is_file(), reason=f"no trained LiteSAM weights at {DEFAULT_WEIGHTS} "
                                                           "(produced by `orthonav train-matcher`)")
def test_litesam_in_the_loop_with_the_shipped_weights(tmp_path):
    m = _litesam_run(tmp_path, None)
    assert m["status"] == "completed" and m["fixes_accepted"] >= 2


def test_solver_failure_is_a_status_and_the_recording_is_kept(tmp_path):
    """A genuine GTSAM failure: Cholesky on a tactical-grade IMU's tiny bias random walk is an
    'indeterminate linear system' (shared/reference/packages.md)."""
    s = make_scenario("sensors.imu.preset=tactical", "estimator.gtsam.factorization=CHOLESKY")
    r = run(s, tmp_path)
    assert r.status == "solver_failed" and "Indeterminate linear system" in r.reason
    assert 0 < r.t_end < s.duration_s
    flight = read_flight(tmp_path / "flight.mcap", recover=True)
    assert not flight.truncated and flight.imu and flight.truth
    assert flight.events[-1].kind == "run_end" and flight.events[-1].detail["status"] == "solver_failed"
    assert flight.imu[-1].t == pytest.approx(r.t_end)
    m = compute_metrics(r)
    assert m["status"] == "solver_failed" and m["rmse_h_m"] is None  # nothing in the denial to score


def test_leaving_the_map_is_a_status(tmp_path):
    """Fixes biased 200 m east (a misregistered map) with the gate off, on a racetrack near the
    map's west edge: the estimate follows the fixes, the autopilot steers the estimate onto the
    route and so the aircraft 200 m west, off the map."""
    biased = ("duration_s=120", "route.center_ne=[0, -150]", "faults.fix_bias_ne_m=[0, 200]",
              "estimator.gate.probability=1.0", "estimator.gate.kernel=none")
    r = run(make_scenario(*biased, "termination.lost_error_m=2000"), tmp_path)
    assert r.status == "off_map" and "left map 'autzen'" in r.reason
    assert 10.0 < r.t_end < 60.0
    flight = read_flight(tmp_path / "flight.mcap", recover=True)
    assert flight.events[-1].detail["status"] == "off_map"
    assert flight.truth[-1].t == pytest.approx(r.t_end)
    assert compute_metrics(r)["status"] == "off_map"
    lost = run(make_scenario(*biased, "termination.lost_error_m=100", "record.enabled=false"))
    assert lost.status == "lost" and lost.t_end < r.t_end


def test_world_applies_appearance_shift_and_clouds():
    """The camera renders from a shifted copy of the map (same georeferencing); the localizer
    keeps matching against the original; clouds are a per-frame camera effect."""
    s = make_scenario("map.name=vienna", "vehicle.aircraft=F450", "route.length_m=200", "route.turn_radius_m=60",
                      "route.height_agl_m=80", "faults.appearance_shift={preset='off', color={season=1.0}}",
                      "faults.clouds=0.3", "fix_source.kind=matcher")
    w = build_world(s)
    assert w.render_map is not w.nav_map and np.array_equal(w.render_map.pixel_to_ne, w.nav_map.pixel_to_ne)
    diff = np.abs(w.render_map.rgb.astype(int) - w.nav_map.rgb.astype(int)).mean()
    assert diff > 2.0 and w.camera_config.effects.clouds.coverage == 0.3
    assert w.fix_source().map is w.nav_map and w.renderer().map is w.render_map
    plain = build_world(make_scenario("map.name=vienna", "vehicle.aircraft=F450", "route.length_m=200",
                                      "route.turn_radius_m=60", "route.height_agl_m=80"))
    assert plain.render_map is plain.nav_map and not plain.camera_config.effects.active
