"""Sensors: noise statistics match their configuration, exact rates, independent seeded streams."""

import math
from dataclasses import fields, replace

import numpy as np
import pytest

from orthonav.nav.errors import ConfigError, SimError
from orthonav.nav.imu_model import ImuNoise, imu_preset
from orthonav.nav.messages import BaroSample, GpsFix, HeadingSample, ImuSample, TruthState
from orthonav.nav.rotation import quat_from_euler
from orthonav.sim.sensors import (
    BaroConfig,
    BaroSensor,
    GpsConfig,
    GpsSensor,
    HeadingConfig,
    HeadingSensor,
    ImuConfig,
    ImuSensor,
    SensorSuite,
)

G = 9.81
LEVEL_F = np.array([0.0, 0.0, -G])


def truth_at(t, position=(0.0, 0.0, -100.0), velocity=(0.0, 0.0, 0.0), yaw=0.0, f=LEVEL_F, w=(0.0, 0.0, 0.0)):
    return TruthState(t, np.asarray(position, float), np.asarray(velocity, float), quat_from_euler(0.0, 0.0, yaw),
                      np.asarray(w, float), np.asarray(f, float), 44.0, -123.0, 208.0, 100.0)  # fmt: skip


def run_suite(suite, physics_hz, duration, make_truth):
    msgs = []
    for k in range(int(round(duration * physics_hz)) + 1):
        msgs += suite.step(make_truth(k / physics_hz))
    return msgs


def white_sigma(x, step_sigma=0.0):
    """White-noise sigma from first differences: var(dx) = 2 sigma^2 + step^2 (robust to a slow bias)."""
    d = np.diff(x, axis=0)
    return np.sqrt((d.var(axis=0) - step_sigma**2) / 2.0)


# -- IMU -----------------------------------------------------------------------------------


def test_imu_stationary_noise_and_mean_match_the_preset():
    noise = imu_preset("consumer-mems")
    suite = SensorSuite.build(11, gps=None, baro=None, heading=None)
    msgs = run_suite(suite, 200.0, 60.0, lambda t: truth_at(t))
    assert len(msgs) == 12001 and all(isinstance(m, ImuSample) for m in msgs)
    f = np.array([m.specific_force for m in msgs])
    w = np.array([m.angular_rate for m in msgs])
    rate = 200.0
    assert white_sigma(f, noise.accel_bias_step_sigma(rate)) == pytest.approx(np.full(3, noise.accel_sigma(rate)), rel=0.1)
    assert white_sigma(w, noise.gyro_bias_step_sigma(rate)) == pytest.approx(np.full(3, noise.gyro_sigma(rate)), rel=0.1)
    # Mean specific force is (0, 0, -g) in FRD once the true bias is removed.
    hist = suite["imu"].bias_history()
    assert len(hist.t) == len(msgs) and np.array_equal(hist.t, [m.t for m in msgs])
    mean = (f - hist.accel).mean(axis=0)
    assert mean == pytest.approx(LEVEL_F, abs=4 * noise.accel_sigma(rate) / math.sqrt(len(f)))
    assert np.abs(f.mean(axis=0) - LEVEL_F).max() < 4 * noise.accelerometer_bias_sigma  # turn-on bias is bounded


def test_imu_level_flight_at_jsbsim_rate_gets_exact_200_hz():
    # JSBSim steps at 120 Hz: the suite interpolates truth to every 5 ms IMU stamp.
    noise = imu_preset("industrial")
    suite = SensorSuite.build(4, imu=ImuConfig(noise), gps=None, baro=None, heading=None)
    msgs = run_suite(suite, 120.0, 30.0, lambda t: truth_at(t, position=(50.0 * t, 0.0, -300.0), velocity=(50.0, 0.0, 0.0)))
    t = np.array([m.t for m in msgs])
    assert len(t) == 6001 and np.array_equal(t, np.arange(6001) / 200.0)
    assert all(m.dt == 0.005 for m in msgs)
    f = np.array([m.specific_force for m in msgs])
    w = np.array([m.angular_rate for m in msgs])
    assert white_sigma(f) == pytest.approx(np.full(3, noise.accel_sigma(200.0)), rel=0.1)
    assert white_sigma(w) == pytest.approx(np.full(3, noise.gyro_sigma(200.0)), rel=0.1)
    assert (f - suite["imu"].bias_history().accel).mean(axis=0) == pytest.approx(LEVEL_F, abs=1e-3)


def test_imu_batch_equals_sample_by_sample():
    cfg = ImuConfig(replace(imu_preset("consumer-mems"), scale_factor_sigma=0.01, misalignment_sigma=1e-3))
    a, b = ImuSensor(cfg, 9), ImuSensor(cfg, 9)
    one = [a.sample(truth_at(k / 200.0, w=(0.1, -0.2, 0.3))) for k in range(2500)]
    t, f, w = b.simulate(np.tile(LEVEL_F, (2500, 1)), np.tile([0.1, -0.2, 0.3], (2500, 1)))
    assert np.array_equal(t, [s.t for s in one])
    assert np.array_equal(f, [s.specific_force for s in one]) and np.array_equal(w, [s.angular_rate for s in one])
    assert np.array_equal(a.bias_history().gyro, b.bias_history().gyro)
    # Scale factor and misalignment are fixed per run and applied before bias and noise.
    assert not np.allclose(a.accel_matrix, np.eye(3))
    expected = (a.accel_matrix @ LEVEL_F) + a.bias_history().accel
    assert np.abs(f - expected).mean(axis=0) == pytest.approx(np.full(3, cfg.noise.accel_sigma(200) * math.sqrt(2 / math.pi)), rel=0.1)


def test_imu_bias_random_walk_matches_the_configured_density():
    # Allan variance of long stationary runs: AVAR(tau) = N^2/tau + K^2 tau/3. Parameters are
    # chosen so the random walk dominates at tau = 2 s with a modest number of samples.
    noise = ImuNoise(1e-3, 5e-3, 1e-4, 5e-4)
    imu = ImuSensor(ImuConfig(noise, 200.0), 21, record_bias=False)
    n = 200 * 1600
    _, f, w = imu.simulate(np.tile(LEVEL_F, (n, 1)), np.zeros((n, 3)))
    m, tau = 400, 2.0
    for data, density, rw in ((f, noise.accelerometer_noise_density, noise.accelerometer_random_walk),
                              (w, noise.gyroscope_noise_density, noise.gyroscope_random_walk)):  # fmt: skip
        sigma_white = white_sigma(data).mean()
        assert sigma_white == pytest.approx(density * math.sqrt(200.0), rel=0.1)
        clusters = data[: n // m * m].reshape(-1, m, 3).mean(axis=1)
        avar = 0.5 * np.mean(np.diff(clusters, axis=0) ** 2)
        k2 = 3.0 / tau * (avar - sigma_white**2 / m)
        assert math.sqrt(k2) == pytest.approx(rw, rel=0.1)


@pytest.mark.parametrize("preset", ["consumer-mems", "industrial", "tactical"])
def test_imu_true_bias_follows_the_preset_random_walk(preset):
    noise = imu_preset(preset)
    imu = ImuSensor(ImuConfig(preset), 3)
    imu.simulate(np.tile(LEVEL_F, (100_000, 1)), np.zeros((100_000, 3)))
    hist = imu.bias_history()
    lag = 200  # 1 s: increments of a random walk grow as K sqrt(lag / rate)
    da = hist.accel[lag:] - hist.accel[:-lag]
    dg = hist.gyro[lag:] - hist.gyro[:-lag]
    assert da.std() == pytest.approx(noise.accelerometer_random_walk, rel=0.1)
    assert dg.std() == pytest.approx(noise.gyroscope_random_walk, rel=0.1)


def test_imu_turn_on_bias_spread_matches_sigma():
    noise = imu_preset("consumer-mems")
    b = np.array([ImuSensor(ImuConfig(noise), seed).accel_bias for seed in range(400)])
    g = np.array([ImuSensor(ImuConfig(noise), seed).gyro_bias for seed in range(400)])
    assert b.std() == pytest.approx(noise.accelerometer_bias_sigma, rel=0.1)
    assert g.std() == pytest.approx(noise.gyroscope_bias_sigma, rel=0.1)


def test_ideal_imu_reproduces_interpolated_truth():
    # No noise: samples between 120 Hz truth steps are the linear interpolation of truth.
    suite = SensorSuite.build(0, imu=ImuConfig(ImuNoise(0, 0, 0, 0)), gps=None, baro=None, heading=None)
    msgs = run_suite(suite, 120.0, 1.0, lambda t: truth_at(t, f=(t, 2 * t, -G), w=(0.0, 0.0, -t)))
    f = np.array([m.specific_force for m in msgs])
    t = np.array([m.t for m in msgs])
    assert np.allclose(f, np.c_[t, 2 * t, np.full_like(t, -G)], atol=1e-12)
    assert np.allclose([m.angular_rate[2] for m in msgs], -t, atol=1e-12)


# -- scheduling and determinism ------------------------------------------------------------


def test_each_sensor_runs_at_its_rate_with_exact_stamps():
    suite = SensorSuite.build(1)
    msgs = run_suite(suite, 120.0, 2.0, lambda t: truth_at(t, position=(20.0 * t, 0.0, -100.0)))
    for kind, rate in ((ImuSample, 200), (GpsFix, 5), (BaroSample, 20), (HeadingSample, 10)):
        t = [m.t for m in msgs if isinstance(m, kind)]
        assert t == [k / rate for k in range(2 * rate + 1)], kind
    assert [m.t for m in msgs] == sorted(m.t for m in msgs)


def test_messages_equal_what_the_validating_constructors_make():
    # The sensors build their messages without re-validation; the public constructors (which
    # coerce and check every field) must give the same fields with the same types.
    cfg = ImuConfig(replace(imu_preset("consumer-mems"), scale_factor_sigma=0.01, misalignment_sigma=1e-3))
    suite = SensorSuite.build(5, imu=cfg)
    msgs = run_suite(suite, 200.0, 1.0, lambda t: truth_at(t, velocity=(3.0, 1.0, 0.5), yaw=0.3, w=(0.1, 0.0, -0.2)))
    assert {type(m) for m in msgs} == {ImuSample, GpsFix, BaroSample, HeadingSample}
    for m in msgs:
        again = type(m)(**{f.name: getattr(m, f.name) for f in fields(m)})
        for f in fields(m):
            a, b = getattr(m, f.name), getattr(again, f.name)
            assert type(a) is type(b) and np.array_equal(a, b), (type(m).__name__, f.name)


def test_clocks_start_at_the_first_truth():
    suite = SensorSuite.build(1, gps=None, baro=None, heading=None)
    msgs = run_suite(suite, 100.0, 0.1, lambda t: truth_at(t + 0.013))
    assert msgs[0].t == 0.015 and msgs[-1].t == 0.11


def test_same_seed_same_outputs():
    def run(seed):
        msgs = run_suite(SensorSuite.build(seed), 100.0, 3.0, lambda t: truth_at(t, velocity=(10.0, 0, 0)))
        return [np.concatenate([np.ravel(getattr(m, f)) for f in ("specific_force", "position_ned", "height_m", "yaw_rad") if hasattr(m, f)]) for m in msgs]

    a, b, c = run(5), run(5), run(6)
    assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))


def test_streams_are_independent_and_adding_a_sensor_changes_nothing_else():
    cfg = ImuConfig("consumer-mems")
    n = 20_000
    _, f1, _ = ImuSensor(cfg, 7, name="imu").simulate(np.tile(LEVEL_F, (n, 1)), np.zeros((n, 3)))
    _, f2, _ = ImuSensor(cfg, 7, name="imu2").simulate(np.tile(LEVEL_F, (n, 1)), np.zeros((n, 3)))
    e1, e2 = np.diff(f1, axis=0).ravel(), np.diff(f2, axis=0).ravel()
    assert abs(np.corrcoef(e1, e2)[0, 1]) < 4 / math.sqrt(len(e1))

    def imu_outputs(suite):
        named = [pair for k in range(401) for pair in suite.step_named(truth_at(k / 200.0))]
        return np.array([m.specific_force for name, m in named if name == "imu"])

    alone = imu_outputs(SensorSuite.build(7, gps=None, baro=None, heading=None))
    more = SensorSuite.build(7, extra=[ImuSensor(cfg, 7, name="imu_backup"), BaroSensor(BaroConfig(sigma_m=2.0), 7, name="baro2")])
    assert np.array_equal(alone, imu_outputs(more)[: len(alone)])


def test_bad_time_is_rejected():
    suite = SensorSuite.build(1)
    suite.step(truth_at(1.0))
    with pytest.raises(SimError, match="truth time must increase"):
        suite.step(truth_at(1.0))
    imu = ImuSensor(ImuConfig(), 1)
    with pytest.raises(SimError, match="imu: truth at t=0.003.*due at t=0.000"):
        imu.sample(truth_at(0.003))
    with pytest.raises(SimError, match="imu.simulate"):
        imu.simulate(np.zeros((3, 2)), np.zeros((3, 2)))


# -- GPS -----------------------------------------------------------------------------------


def _run_sensor(sensor, n, make_truth):
    out = []
    for k in range(n):
        out.append(sensor.sample(make_truth(k / sensor.clock.rate_hz)))
    return out


def test_gps_noise_covariance_and_denial():
    cfg = GpsConfig(sigma_horizontal_m=2.0, sigma_vertical_m=4.0, sigma_velocity_mps=0.2, denial=[(100.0, 200.0), (300.0, 310.5)])
    fixes = _run_sensor(GpsSensor(cfg, 2), 5 * 600, lambda t: truth_at(t, position=(30.0 * t, 5.0, -150.0), velocity=(30.0, 0, 0)))
    times = np.array([f.t for f in fixes if f is not None])
    assert not np.any((times >= 100.0) & (times < 200.0)) and not np.any((times >= 300.0) & (times < 310.5))
    assert 200.0 in times and 310.6 in times and 99.8 in times
    assert len(times) == 3000 - 500 - 53
    kept = [f for f in fixes if f is not None]
    err = np.array([f.position_ned - [30.0 * f.t, 5.0, -150.0] for f in kept])
    verr = np.array([f.velocity_ned - [30.0, 0, 0] for f in kept])
    assert err.std(axis=0) == pytest.approx([2.0, 2.0, 4.0], rel=0.1)
    assert verr.std(axis=0) == pytest.approx([0.2, 0.2, 0.2], rel=0.1)
    assert np.allclose(kept[0].cov_position, np.diag([4.0, 4.0, 16.0])) and np.allclose(kept[0].cov_velocity, np.eye(3) * 0.04)
    # A denial window does not change the noise outside it.
    open_sky = _run_sensor(GpsSensor(replace(cfg, denial=()), 2), 5 * 600, lambda t: truth_at(t, position=(30.0 * t, 5.0, -150.0)))
    by_t = {f.t: f.position_ned for f in open_sky}
    assert all(np.array_equal(f.position_ned, by_t[f.t]) for f in kept)


def test_gps_gauss_markov_error_is_correlated():
    cfg = GpsConfig(sigma_horizontal_m=3.0, sigma_vertical_m=3.0, correlation_time_s=2.0)
    fixes = _run_sensor(GpsSensor(cfg, 8), 20_000, lambda t: truth_at(t))
    err = np.array([f.position_ned - [0.0, 0.0, -100.0] for f in fixes])
    rho = np.mean([np.corrcoef(err[:-1, i], err[1:, i])[0, 1] for i in range(3)])
    assert rho == pytest.approx(math.exp(-0.2 / 2.0), abs=0.01)
    assert err.std() == pytest.approx(3.0, rel=0.1)


# -- barometer -----------------------------------------------------------------------------


def test_baro_height_noise_and_random_walk_bias():
    cfg = BaroConfig(sigma_m=0.5, bias_initial_sigma_m=0.0, bias_model="random_walk", bias_random_walk=0.05)
    baro = BaroSensor(cfg, 4)
    heights, biases = [], []
    for k in range(20 * 1000):
        biases.append(baro.bias_m)
        heights.append(baro.sample(truth_at(k / 20.0, position=(0.0, 0.0, -120.0))).height_m)
    heights, biases = np.array(heights), np.array(biases)
    assert biases[0] == 0.0
    assert (heights - biases - 120.0).std() == pytest.approx(0.5, rel=0.1)
    lag = 200  # 10 s
    assert (biases[lag:] - biases[:-lag]).std() == pytest.approx(0.05 * math.sqrt(10.0), rel=0.1)
    assert baro.sample(truth_at(1000.0)).sigma_m == 0.5


def test_baro_gauss_markov_bias_is_stationary():
    cfg = BaroConfig(sigma_m=0.0, bias_initial_sigma_m=1.5, bias_model="gauss_markov", bias_sigma_m=1.5, bias_tau_s=2.0)
    baro = BaroSensor(cfg, 6)
    h = np.array([baro.sample(truth_at(k / 20.0, position=(0.0, 0.0, 0.0))).height_m for k in range(40_000)])
    assert h.std() == pytest.approx(1.5, rel=0.1)
    a = math.exp(-0.05 / 2.0)
    resid = h[1:] - a * h[:-1]
    assert resid.std() == pytest.approx(1.5 * math.sqrt(1 - a * a), rel=0.05)
    assert baro.sample(truth_at(2000.0)).sigma_m > 0  # an ideal sensor reports a tiny positive sigma


# -- heading -------------------------------------------------------------------------------


def test_heading_noise_bias_and_wrap():
    cfg = HeadingConfig(sigma_rad=0.02, bias_rad=0.05)
    yaw_true = math.pi - 0.03  # bias pushes it over +pi
    out = np.array([s.yaw_rad for s in _run_sensor(HeadingSensor(cfg, 1), 5000, lambda t: truth_at(t, yaw=yaw_true))])
    assert np.all((out > -math.pi) & (out <= math.pi))
    assert np.mean(out < 0) == pytest.approx(0.84, abs=0.03)  # P(yaw + bias + noise > pi) = P(z > -1)
    err = (out - yaw_true + math.pi) % (2 * math.pi) - math.pi
    assert err.mean() == pytest.approx(0.05, abs=0.002)
    assert err.std() == pytest.approx(0.02, rel=0.1)


# -- configuration -------------------------------------------------------------------------


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: ImuConfig(rate_hz=0), "imu.rate_hz"),
        (lambda: ImuConfig("automotive"), "imu.preset"),
        (lambda: ImuConfig(noise=3.0), "imu.noise"),
        (lambda: ImuNoise(-1e-3, 0, 0, 0), "imu.accelerometer_noise_density"),
        (lambda: GpsConfig(rate_hz=-5), "gps.rate_hz"),
        (lambda: GpsConfig(sigma_horizontal_m=-1), "gps.sigma_horizontal_m"),
        (lambda: GpsConfig(sigma_velocity_mps=float("nan")), "gps.sigma_velocity_mps"),
        (lambda: GpsConfig(denial=[(20.0, 10.0)]), r"gps.denial\[0\]"),
        (lambda: GpsConfig(denial=[(10.0, 20.0), (15.0, 30.0)]), r"gps.denial\[1\]"),
        (lambda: GpsConfig(denial=[(10.0,)]), r"gps.denial\[0\]"),
        (lambda: GpsConfig(denial=5), "gps.denial"),
        (lambda: BaroConfig(sigma_m=-0.1), "baro.sigma_m"),
        (lambda: BaroConfig(bias_model="drift"), "baro.bias_model"),
        (lambda: BaroConfig(bias_tau_s=0), "baro.bias_tau_s"),
        (lambda: HeadingConfig(rate_hz=0), "heading.rate_hz"),
        (lambda: HeadingConfig(bias_rad=4.0), "heading.bias_rad"),
        (lambda: SensorSuite([ImuSensor(ImuConfig(), 1), ImuSensor(ImuConfig(), 1)]), "sensors: names must be unique"),
        (lambda: ImuSensor(GpsConfig(), 1), "imu: expected config type ImuConfig"),
    ],
)
def test_bad_config_names_the_field(make, field):
    with pytest.raises(ConfigError, match=field):
        make()
