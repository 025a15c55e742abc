"""Simulated navigation sensors: IMU, GPS, barometer and heading, each on its own exact clock.

Every sensor draws from its own named stream (`nav.rng.rng_for(seed, name)`), so adding or
removing a sensor never changes another one's noise. Time stamps are exact multiples of the
sensor period (k / rate_hz). `SensorSuite.step(truth)` takes truth at the physics rate, whatever
it is, and returns every measurement whose stamp fell in the step, sampled from truth
interpolated to that stamp; a sensor used alone needs truth exactly at its stamps.

Sensors take `nav.messages.TruthState`, so they work with any truth source (JSBSim, a
recorded flight, a synthetic trajectory in a test).
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, Protocol

import numpy as np

from orthonav.nav.baro_model import BARO_BIAS_RANDOM_WALK
from orthonav.nav.errors import ConfigError, SimError
from orthonav.nav.imu_model import ImuNoise, imu_preset
from orthonav.nav.messages import BaroSample, GpsFix, HeadingSample, ImuSample, TruthState, trusted
from orthonav.nav.rng import rng_for
from orthonav.nav.rotation import euler_from_quat_floats, quat_normalize, wrap_angle
from orthonav.nav.validate import finite, non_negative, positive

# Stamps and truth times closer than this are the same instant (physics clocks accumulate
# float error; 1 us is far below any sensor period).
TIME_TOL_S = 1e-6
# Messages require a positive sigma; an ideal (noise-free) sensor reports this floor.
SIGMA_FLOOR = 1e-9


class SampleClock:
    """Stamps k / rate_hz for k = 0, 1, ...; `due(t)` says whether the next one has come."""

    def __init__(self, rate_hz: float, name: str) -> None:
        self.rate_hz = positive(rate_hz, f"{name}.rate_hz", ConfigError)
        self.period = 1.0 / self.rate_hz
        self.name = name
        self.index = 0

    @property
    def next_time(self) -> float:
        return self.index / self.rate_hz

    def start_at(self, t: float) -> None:
        """Skip the stamps before `t` (a run that does not start at t = 0)."""
        self.index = max(0, math.ceil(t * self.rate_hz - TIME_TOL_S * self.rate_hz))

    def due(self, t: float) -> bool:
        return self.index / self.rate_hz <= t + TIME_TOL_S  # next_time, inlined (called per sensor per step)

    def take(self, t: float) -> float:
        """Consume the next stamp for truth at time `t` (which must be that stamp)."""
        stamp = self.next_time
        if abs(t - stamp) > TIME_TOL_S:
            raise SimError(
                f"{self.name}: truth at t={t:.6f} s but the next sample is due at t={stamp:.6f} s "
                f"(period {self.period:g} s); step a SensorSuite, which interpolates truth to each stamp"
            )
        self.index += 1
        return stamp


class Sensor(Protocol):
    """What the scheduler needs: a name, a clock, and a sample at the clock's stamp
    (None when the sensor has no output for that stamp, e.g. GPS inside a denial window)."""

    name: str
    clock: SampleClock

    def sample(self, truth: TruthState) -> Any | None: ...


class _NormalBuffer:
    """Standard normals drawn from `rng` in fixed-size blocks and handed out row by row, so a
    run sampled one row at a time and one sampled in batches get identical numbers."""

    def __init__(self, rng: np.random.Generator, width: int, block: int = 1024) -> None:
        self.rng, self.width, self.block = rng, width, block
        self.buf = np.empty((0, width))
        self.pos = 0
        self._rows: list[list[float]] | None = None  # the block as Python floats, for `row`

    def _refill(self) -> None:
        self.buf, self.pos, self._rows = self.rng.standard_normal((self.block, self.width)), 0, None

    def row(self) -> list[float]:
        """The next row as Python floats (the per-sample path: scalar math on a list is several
        times faster than numpy on a 1-row array, and rounds the same)."""
        if self.pos == len(self.buf):
            self._refill()
        rows = self._rows
        if rows is None:
            rows = self._rows = self.buf.tolist()
        self.pos += 1
        return rows[self.pos - 1]

    def take(self, n: int) -> np.ndarray:
        out = []
        while n > 0:
            if self.pos == len(self.buf):
                self._refill()
            k = min(n, len(self.buf) - self.pos)
            out.append(self.buf[self.pos : self.pos + k])
            self.pos += k
            n -= k
        return out[0] if len(out) == 1 else np.concatenate(out)


class _ClockedSensor:
    """Shared set-up: config type check, the clock, and the sensor's own named stream (any
    fixed per-run draws a subclass makes in __init__ come first, then blocks of normals)."""

    config_type: type = object
    normals_width: int = 1

    def __init__(self, config: Any, seed: int, name: str) -> None:
        if not isinstance(config, self.config_type):
            raise ConfigError(f"{name}: expected config type {self.config_type.__name__}, got {type(config).__name__}")
        self.name, self.config = name, config
        self.clock = SampleClock(config.rate_hz, name)
        self._rng = rng_for(seed, name)
        self._normals = _NormalBuffer(self._rng, self.normals_width)


# -- IMU -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImuConfig:
    """IMU noise (an `ImuNoise` or a preset name from `nav.imu_model.IMU_PRESETS`) and rate."""

    noise: ImuNoise | str = "consumer-mems"
    rate_hz: float = 200.0

    def __post_init__(self) -> None:
        if isinstance(self.noise, str):
            object.__setattr__(self, "noise", imu_preset(self.noise))
        elif not isinstance(self.noise, ImuNoise):
            raise ConfigError(f"imu.noise: expected an ImuNoise or a preset name, got {type(self.noise).__name__}")
        object.__setattr__(self, "rate_hz", positive(self.rate_hz, "imu.rate_hz", ConfigError))


@dataclass(frozen=True)
class ImuBiasHistory:
    """The true biases in effect at each emitted IMU sample (scoring and tests only)."""

    t: np.ndarray  # (N,)
    accel: np.ndarray  # (N, 3) m/s², body FRD
    gyro: np.ndarray  # (N, 3) rad/s, body FRD


def _error_matrix(z: np.ndarray, scale_sigma: float, misalignment_sigma: float) -> np.ndarray:
    """I + diag(scale errors) + off-diagonal misalignment, from 9 standard normals."""
    m = np.eye(3) + np.diag(z[:3] * scale_sigma)
    off = ~np.eye(3, dtype=bool)
    m[off] += z[3:9] * misalignment_sigma
    return m


def _apply_matrix(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rows of v times m^T, elementwise (BLAS may round a 1-row and an N-row product differently)."""
    return v[:, 0:1] * m[:, 0] + v[:, 1:2] * m[:, 1] + v[:, 2:3] * m[:, 2]


class ImuSensor(_ClockedSensor):
    """Accelerometer + gyroscope: f_meas = M_a f + b_a + n_a, w_meas = M_g w + b_g + n_g.

    The biases start from a turn-on draw (`*_bias_sigma`) and random-walk per sample with step
    sigma random_walk / sqrt(rate); white noise has sigma density * sqrt(rate) (Kalibr, from
    `nav.imu_model.ImuNoise`). M_a, M_g hold scale-factor and misalignment errors, fixed per run."""

    config_type, normals_width = ImuConfig, 12

    def __init__(self, config: ImuConfig, seed: int, name: str = "imu", record_bias: bool = True) -> None:
        super().__init__(config, seed, name)
        nz, rate = config.noise, config.rate_hz
        # Fixed per-run errors first, always the same number of draws whatever the config.
        z = self._rng.standard_normal(24)
        # current true biases (accel xyz, gyro xyz) as Python floats: the state of the walk
        self._bias: list[float] = [*(z[0:3] * nz.accelerometer_bias_sigma).tolist(), *(z[3:6] * nz.gyroscope_bias_sigma).tolist()]
        self.accel_matrix = _error_matrix(z[6:15], nz.scale_factor_sigma, nz.misalignment_sigma)
        self.gyro_matrix = _error_matrix(z[15:24], nz.scale_factor_sigma, nz.misalignment_sigma)
        self._ideal_axes = nz.scale_factor_sigma == 0 and nz.misalignment_sigma == 0
        self._sigma = np.repeat([nz.accel_sigma(rate), nz.gyro_sigma(rate)], 3)
        self._step = np.repeat([nz.accel_bias_step_sigma(rate), nz.gyro_bias_step_sigma(rate)], 3)
        self._sigma_l, self._step_l = self._sigma.tolist(), self._step.tolist()
        self._matrices_l = (self.accel_matrix.ravel().tolist(), self.gyro_matrix.ravel().tolist())
        self._record = record_bias
        self._hist = array("d")  # (t, bias x 6) per emitted sample, flat

    @property
    def accel_bias(self) -> np.ndarray:
        """True accelerometer bias now (m/s², body FRD)."""
        return np.array(self._bias[:3])

    @property
    def gyro_bias(self) -> np.ndarray:
        """True gyroscope bias now (rad/s, body FRD)."""
        return np.array(self._bias[3:])

    def sample(self, truth: TruthState) -> ImuSample:
        """One sample in scalar float math, operation for operation as `_measure` (so the same
        numbers as `simulate`): numpy on 1-row arrays cost ~20 us per sample at 200 Hz."""
        t = self.clock.take(truth.t)
        z = self._normals.row()
        b = self._bias
        f0, f1, f2 = truth.specific_force.tolist()
        w0, w1, w2 = truth.angular_rate.tolist()
        if not self._ideal_axes:
            (a00, a01, a02, a10, a11, a12, a20, a21, a22), (g00, g01, g02, g10, g11, g12, g20, g21, g22) = self._matrices_l
            f0, f1, f2 = f0 * a00 + f1 * a01 + f2 * a02, f0 * a10 + f1 * a11 + f2 * a12, f0 * a20 + f1 * a21 + f2 * a22
            w0, w1, w2 = w0 * g00 + w1 * g01 + w2 * g02, w0 * g10 + w1 * g11 + w2 * g12, w0 * g20 + w1 * g21 + w2 * g22
        s = self._sigma_l
        f = np.array((f0 + b[0] + z[0] * s[0], f1 + b[1] + z[1] * s[1], f2 + b[2] + z[2] * s[2]))
        w = np.array((w0 + b[3] + z[3] * s[3], w1 + b[4] + z[4] * s[4], w2 + b[5] + z[5] * s[5]))
        if self._record:
            self._hist.append(t)
            self._hist.extend(b)
        st = self._step_l
        self._bias = [b[0] + z[6] * st[0], b[1] + z[7] * st[1], b[2] + z[8] * st[2],
                      b[3] + z[9] * st[3], b[4] + z[10] * st[4], b[5] + z[11] * st[5]]  # fmt: skip
        return trusted(ImuSample, t=t, specific_force=f, angular_rate=w, dt=self.clock.period)

    def simulate(self, specific_force: np.ndarray, angular_rate: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised run over N consecutive stamps from the next one: truth (N, 3) arrays in,
        (t, f_meas, w_meas) out. Same numbers as N calls of `sample` (for long offline runs)."""
        f = np.asarray(specific_force, float)
        w = np.asarray(angular_rate, float)
        if f.ndim != 2 or f.shape[1] != 3 or w.shape != f.shape or not (np.isfinite(f).all() and np.isfinite(w).all()):
            raise SimError(f"{self.name}.simulate: expected finite (N, 3) arrays of equal shape, got {f.shape} and {w.shape}")
        t = (self.clock.index + np.arange(len(f))) / self.clock.rate_hz
        self.clock.index += len(f)
        fm, wm, _ = self._measure(t, f, w)
        return t, fm, wm

    def _measure(self, t: np.ndarray, f: np.ndarray, w: np.ndarray):
        n = len(t)
        z = self._normals.take(n)
        # Bias in effect at sample k = state + steps 0..k-1, summed in sample order so batch
        # and one-by-one runs round identically.
        state = np.array(self._bias)[None, :]
        walk = np.cumsum(np.concatenate([state, z[:, 6:12] * self._step]), axis=0)
        bias = walk[:-1]
        self._bias = walk[-1].tolist()
        if not self._ideal_axes:
            f, w = _apply_matrix(self.accel_matrix, f), _apply_matrix(self.gyro_matrix, w)
        noise = z[:, :6] * self._sigma
        if self._record:
            self._hist.frombytes(np.column_stack([t, bias]).tobytes())
        return f + bias[:, :3] + noise[:, :3], w + bias[:, 3:] + noise[:, 3:], bias

    def bias_history(self) -> ImuBiasHistory:
        h = np.frombuffer(self._hist, dtype=np.float64).reshape(-1, 7).copy()  # copy: the buffer keeps growing
        return ImuBiasHistory(h[:, 0], h[:, 1:4], h[:, 4:])


# -- GPS -----------------------------------------------------------------------------------


def _denial_windows(value: Any, field: str) -> tuple[tuple[float, float], ...]:
    try:
        windows = [tuple(w) for w in value]
    except TypeError:
        raise ConfigError(f"{field}: expected a list of (t_start, t_end) pairs, got {value!r}") from None
    out: list[tuple[float, float]] = []
    for i, w in enumerate(windows):
        if len(w) != 2:
            raise ConfigError(f"{field}[{i}]: expected (t_start, t_end), got {w!r}")
        t0, t1 = finite(w[0], f"{field}[{i}].t_start", ConfigError), finite(w[1], f"{field}[{i}].t_end", ConfigError)
        if not t0 < t1:
            raise ConfigError(f"{field}[{i}]: t_start ({t0}) must be before t_end ({t1})")
        if out and t0 < out[-1][1]:
            raise ConfigError(f"{field}[{i}]: windows must be in time order and not overlap; starts at {t0} before the previous one ends at {out[-1][1]}")
        out.append((t0, t1))
    return tuple(out)


@dataclass(frozen=True)
class GpsConfig:
    """GNSS fixes in the local frame. Position error is white, or first-order Gauss–Markov with
    `correlation_time_s` > 0 (same steady-state sigma, as real receivers wander). No fix is
    produced for stamps t with t_start <= t < t_end of any `denial` window."""

    rate_hz: float = 5.0
    sigma_horizontal_m: float = 1.5
    sigma_vertical_m: float = 3.0
    sigma_velocity_mps: float = 0.1
    correlation_time_s: float = 0.0
    denial: tuple[tuple[float, float], ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate_hz", positive(self.rate_hz, "gps.rate_hz", ConfigError))
        for name in ("sigma_horizontal_m", "sigma_vertical_m", "sigma_velocity_mps", "correlation_time_s"):
            object.__setattr__(self, name, non_negative(getattr(self, name), f"gps.{name}", ConfigError))
        object.__setattr__(self, "denial", _denial_windows(self.denial, "gps.denial"))

    def denied(self, t: float) -> bool:
        return any(t0 <= t < t1 for t0, t1 in self.denial)


class GpsSensor(_ClockedSensor):
    """Position/velocity fixes with the configured covariance. Noise is drawn for every stamp,
    denied or not, so a denial window does not change the errors after it."""

    config_type, normals_width = GpsConfig, 6

    def __init__(self, config: GpsConfig, seed: int, name: str = "gps") -> None:
        super().__init__(config, seed, name)
        c = config
        self._sigma_pos = np.array([c.sigma_horizontal_m, c.sigma_horizontal_m, c.sigma_vertical_m])
        self._decay = math.exp(-self.clock.period / c.correlation_time_s) if c.correlation_time_s > 0 else 0.0
        self.cov_position = np.diag(self._sigma_pos**2)
        self.cov_velocity = np.eye(3) * c.sigma_velocity_mps**2
        self.position_error: np.ndarray | None = None  # true current error (scoring/tests)

    def sample(self, truth: TruthState) -> GpsFix | None:
        t = self.clock.take(truth.t)
        z = self._normals.take(1)[0]
        if self.position_error is None:
            self.position_error = z[:3] * self._sigma_pos  # stationary start
        else:
            a = self._decay
            self.position_error = a * self.position_error + math.sqrt(1.0 - a * a) * z[:3] * self._sigma_pos
        if self.config.denied(t):
            return None
        vel = truth.velocity_ned + z[3:] * self.config.sigma_velocity_mps
        # fields built here from checked truth and finite noise: no re-validation
        return trusted(GpsFix, t=t, position_ned=truth.position_ned + self.position_error, velocity_ned=vel,
                       cov_position=self.cov_position, cov_velocity=self.cov_velocity)


# -- Barometer -----------------------------------------------------------------------------

BARO_BIAS_MODELS = ("none", "random_walk", "gauss_markov")


@dataclass(frozen=True)
class BaroConfig:
    """Barometric height = -down + bias + white noise. The bias starts from a turn-on draw and
    drifts as a random walk (`bias_random_walk`, m/sqrt(s)) or a first-order Gauss–Markov
    process (steady-state `bias_sigma_m`, correlation time `bias_tau_s`)."""

    rate_hz: float = 20.0
    sigma_m: float = 0.3
    bias_initial_sigma_m: float = 0.0
    bias_model: str = "random_walk"
    bias_random_walk: float = BARO_BIAS_RANDOM_WALK  # the estimators' default too
    bias_sigma_m: float = 1.0
    bias_tau_s: float = 300.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate_hz", positive(self.rate_hz, "baro.rate_hz", ConfigError))
        for name in ("sigma_m", "bias_initial_sigma_m", "bias_random_walk", "bias_sigma_m"):
            object.__setattr__(self, name, non_negative(getattr(self, name), f"baro.{name}", ConfigError))
        object.__setattr__(self, "bias_tau_s", positive(self.bias_tau_s, "baro.bias_tau_s", ConfigError))
        if self.bias_model not in BARO_BIAS_MODELS:
            raise ConfigError(f"baro.bias_model: expected one of {BARO_BIAS_MODELS}, got {self.bias_model!r}")


class BaroSensor(_ClockedSensor):
    config_type, normals_width = BaroConfig, 2

    def __init__(self, config: BaroConfig, seed: int, name: str = "baro") -> None:
        super().__init__(config, seed, name)
        self.bias_m = float(self._rng.standard_normal()) * config.bias_initial_sigma_m  # true current bias
        dt = self.clock.period
        if config.bias_model == "random_walk":
            self._decay, self._drive = 1.0, config.bias_random_walk * math.sqrt(dt)
        elif config.bias_model == "gauss_markov":
            a = math.exp(-dt / config.bias_tau_s)
            self._decay, self._drive = a, config.bias_sigma_m * math.sqrt(1.0 - a * a)
        else:
            self._decay, self._drive = 1.0, 0.0
        self._sigma_report = max(config.sigma_m, SIGMA_FLOOR)

    def sample(self, truth: TruthState) -> BaroSample:
        t = self.clock.take(truth.t)
        z = self._normals.row()
        height = -float(truth.position_ned[2]) + self.bias_m + z[0] * self.config.sigma_m
        self.bias_m = self._decay * self.bias_m + self._drive * z[1]
        return trusted(BaroSample, t=t, height_m=height, sigma_m=self._sigma_report)


# -- Heading -------------------------------------------------------------------------------


@dataclass(frozen=True)
class HeadingConfig:
    """Heading (magnetometer/compass after declination): true yaw + bias + noise. The bias is
    `bias_rad`, plus `disturbance_bias_rad` inside `disturbance_window_s` (start, end; a
    magnetic disturbance such as flying past a power line or a steel structure)."""

    rate_hz: float = 10.0
    sigma_rad: float = math.radians(2.0)
    bias_rad: float = 0.0
    disturbance_bias_rad: float = 0.0
    disturbance_window_s: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate_hz", positive(self.rate_hz, "heading.rate_hz", ConfigError))
        object.__setattr__(self, "sigma_rad", non_negative(self.sigma_rad, "heading.sigma_rad", ConfigError))
        for name in ("bias_rad", "disturbance_bias_rad"):
            bias = finite(getattr(self, name), f"heading.{name}", ConfigError)
            if abs(bias) > math.pi:
                raise ConfigError(f"heading.{name}: expected a bias in [-pi, pi] rad, got {bias}")
            object.__setattr__(self, name, bias)
        window = tuple(float(finite(v, "heading.disturbance_window_s", ConfigError)) for v in self.disturbance_window_s)
        if len(window) != 2 or window[1] < window[0]:
            raise ConfigError(f"heading.disturbance_window_s: expected [start, end] with end >= start, got "
                              f"{list(self.disturbance_window_s)}")
        object.__setattr__(self, "disturbance_window_s", window)

    def bias_at(self, t: float) -> float:
        """The compass bias at time `t` (rad)."""
        t0, t1 = self.disturbance_window_s
        return self.bias_rad + (self.disturbance_bias_rad if t0 <= t < t1 else 0.0)


class HeadingSensor(_ClockedSensor):
    config_type, normals_width = HeadingConfig, 1

    def __init__(self, config: HeadingConfig, seed: int, name: str = "heading") -> None:
        super().__init__(config, seed, name)
        self._sigma_report = max(config.sigma_rad, SIGMA_FLOOR)

    def sample(self, truth: TruthState) -> HeadingSample:
        t = self.clock.take(truth.t)
        yaw = euler_from_quat_floats(*truth.attitude.tolist())[2]
        z = self._normals.row()[0]
        yaw_meas = float(wrap_angle(yaw + self.config.bias_at(t) + z * self.config.sigma_rad))
        return trusted(HeadingSample, t=t, yaw_rad=yaw_meas, sigma_rad=self._sigma_report)


# -- Scheduling ----------------------------------------------------------------------------


def interpolate_truth(a: TruthState, b: TruthState, t: float) -> TruthState:
    """Truth at `t` between consecutive states `a` and `b`: linear in every vector and scalar,
    normalised linear interpolation of the attitude (steps are short, so nlerp ~ slerp)."""
    span = b.t - a.t
    s = 1.0 if span <= 0 else min(max((t - a.t) / span, 0.0), 1.0)
    if s >= 1.0:
        return replace(b, t=t)

    def lerp(x, y):
        return x + (y - x) * s

    qa, qb = a.attitude, b.attitude
    if float(qa @ qb) < 0:
        qb = -qb
    return TruthState(
        t=t,
        position_ned=lerp(a.position_ned, b.position_ned),
        velocity_ned=lerp(a.velocity_ned, b.velocity_ned),
        attitude=quat_normalize(lerp(qa, qb)),
        angular_rate=lerp(a.angular_rate, b.angular_rate),
        specific_force=lerp(a.specific_force, b.specific_force),
        lat_deg=lerp(a.lat_deg, b.lat_deg),
        lon_deg=lerp(a.lon_deg, b.lon_deg),
        height_m=lerp(a.height_m, b.height_m),
        height_agl_m=lerp(a.height_agl_m, b.height_agl_m),
        airspeed_mps=lerp(a.airspeed_mps, b.airspeed_mps),
        extra=b.extra,
    )


def _time_then_order(item: tuple) -> tuple[float, int]:
    return item[0], item[1]


class SensorSuite:
    """Runs sensors at their own exact rates from truth given at any physics rate.

    `step(truth)` returns, in time order, every measurement whose stamp lies in
    (previous truth time, truth.t], each sampled from truth interpolated to its stamp. The first
    call starts every clock at that truth's time."""

    def __init__(self, sensors: Sequence[Sensor]) -> None:
        names = [s.name for s in sensors]
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise ConfigError(f"sensors: names must be unique (each names its random stream); repeated: {dupes}")
        self.sensors = list(sensors)
        self._prev: TruthState | None = None

    @classmethod
    def build(
        cls,
        seed: int,
        *,
        imu: ImuConfig | None = ImuConfig(),
        gps: GpsConfig | None = GpsConfig(),
        baro: BaroConfig | None = BaroConfig(),
        heading: HeadingConfig | None = HeadingConfig(),
        extra: Sequence[Sensor] = (),
    ) -> SensorSuite:
        """The standard suite (pass None to leave a sensor out; `extra` adds e.g. a camera)."""
        sensors: list[Sensor] = []
        if imu is not None:
            sensors.append(ImuSensor(imu, seed))
        if gps is not None:
            sensors.append(GpsSensor(gps, seed))
        if baro is not None:
            sensors.append(BaroSensor(baro, seed))
        if heading is not None:
            sensors.append(HeadingSensor(heading, seed))
        return cls([*sensors, *extra])

    def __getitem__(self, name: str) -> Sensor:
        for s in self.sensors:
            if s.name == name:
                return s
        raise KeyError(f"no sensor named {name!r}; have {[s.name for s in self.sensors]}")

    def step(self, truth: TruthState) -> list:
        """The measurements due up to `truth.t`, in time order (then in sensor order)."""
        return [item[3] for item in self._collect(truth)]

    def step_named(self, truth: TruthState) -> list[tuple[str, Any]]:
        """Like `step`, with the name of the sensor that produced each message."""
        return [(name, msg) for _, _, name, msg in self._collect(truth)]

    def _collect(self, truth: TruthState) -> list[tuple[float, int, str, Any]]:
        """(stamp, sensor index, name, message) of the measurements due up to `truth.t`, sorted."""
        prev = self._prev
        if prev is None:
            for s in self.sensors:
                s.clock.start_at(truth.t)
        elif truth.t <= prev.t:
            raise SimError(f"sensors: truth time must increase; got t={truth.t} after t={prev.t}")
        out = []
        between: dict[float, TruthState] = {}  # interpolated states, shared by sensors with the same stamp
        t = truth.t
        for order, s in enumerate(self.sensors):
            clock = s.clock
            while clock.due(t):
                stamp = clock.next_time
                # Within TIME_TOL_S of a stamp the truth itself serves (the sensor stamps its
                # message with the exact stamp from its clock).
                if prev is None or abs(stamp - t) <= TIME_TOL_S:
                    state = truth
                else:
                    state = between.get(stamp) or between.setdefault(stamp, interpolate_truth(prev, truth, stamp))
                msg = s.sample(state)
                if msg is not None:
                    out.append((stamp, order, s.name, msg))
        self._prev = truth
        if len(out) > 1:
            out.sort(key=_time_then_order)
        return out
