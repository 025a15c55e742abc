"""The processing engine both estimators share: validation, time ordering behind a latency
horizon, gating, counters, status, and the IMU-rate head prediction.

Measurements are fused in capture-time order `max_latency_s` behind the newest IMU sample, so
a fix that arrives late (AbsoluteFix.t_arrival > t) still lands at its capture time: the
backend (factor graph or filter) is propagated exactly to that time, splitting the IMU
sample that spans it. `estimate(t)` forks the backend at the horizon and IMU-predicts the
buffered samples up to t (cached, so a call per IMU sample costs one step).

A backend implements the `Backend` protocol; any exception it raises (a GTSAM
RuntimeError, a LinAlgError) turns the estimator `failed` with the message, it never
escapes `push` or `estimate`.

Relocalization fixes (`AbsoluteFix.prior_sigma_m` > 0) go through the same chi-square gate as
any fix, but against the covariance widened to that 1σ horizontally: after a long time without
a fix the estimator's own covariance can be far too small (unmodelled drift), so a correct fix
hundreds of metres from it would be gated out and the estimator could never recover. The gate
still rejects a fix outside the widened region. Only when the fix passes does the widening
take effect: the backend is restarted from its prediction at the fix time with the widened
covariance (process noise for the drift it did not model; the barometer bias is carried over),
then the fix is fused as usual (`widenings` lists each (t, sigma)).

A fix's heading (`AbsoluteFix.yaw_rad`) is gated with its position (one NIS, dof 4). A fix whose
heading was found without the prior's (`prior_yaw_sigma_rad` > 0: the localizer tried every
heading) and that disagrees with the prior's heading beyond the 1-dof gate is evidence that the
prior heading is wrong: the heading and the compass bias are widened to that 1σ in the same
way before the joint gate. When every compass sample for `heading_reject_widen_s` was gated out,
the compass bias alone is widened (`bias_widenings` lists the times), so a compass whose bias
changed is re-learnt rather than ignored for ever or let to turn the estimate.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import math
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass

import numpy as np

from orthonav.nav.errors import EstimatorError
from orthonav.nav.estimators import base
from orthonav.nav.estimators.base import (
    Estimator,
    EstimatorConfig,
    MeasurementLog,
    NisRecord,
    PriorInit,
    Relocalization,
)
from orthonav.nav.estimators.initialization import GpsAligner, InitialState, from_prior
from orthonav.nav.estimators.measurements import (
    HEADING_BIAS,
    N_AUGMENTED,
    Checked,
    Innovation,
    Rejected,
    check,
    gate_threshold,
    innovation,
    kind_of,
)
from orthonav.nav.estimators.strapdown import ATT, Mechanization, NominalState, yaw_of
from orthonav.nav.messages import UNKNOWN_YAW_SIGMA, EstimatorStatus, NavEstimate
from orthonav.nav.metrics import horizontal_sigma
from orthonav.nav.rotation import dcm_to_quat

_EPS_T = 1e-9
UNINITIALIZED_SIGMA = 1e4  # reported sigma (m, m/s, rad-ish) before there is a state


class Predictor(ABC):
    """Something that can be IMU-propagated and asked for its state; `fork` copies it."""

    t: float

    @abstractmethod
    def propagate(self, t_end: float, f: np.ndarray, w: np.ndarray) -> None:
        """Integrate one constant IMU sample from `self.t` to `t_end`."""

    @abstractmethod
    def prediction(self) -> tuple[NominalState, np.ndarray]:
        """Nominal state and 15x15 covariance (STATE_ORDER) at `self.t`."""

    @abstractmethod
    def fork(self) -> Predictor:
        """An independent copy for look-ahead (never fed measurements)."""


class Backend(Predictor):
    """A fusion backend; `version` changes whenever its estimate changes (not on pure
    IMU propagation), which invalidates the cached head prediction."""

    version: int = 0

    @abstractmethod
    def fuse(self, m: Checked, inn: Innovation) -> None:
        """Fuse a gated measurement at `self.t` (== m.t)."""

    def keyframes(self) -> int:
        return 0

    def innovation(self, m: Checked) -> Innovation:
        """Innovation of `m` against the prediction at `self.t` (backends with extra states,
        e.g. the barometer bias, override this to include them)."""
        s, p = self.prediction()
        return innovation(m, s, p)

    def sensor_biases(self) -> tuple[np.ndarray, np.ndarray]:
        """(barometer m, compass rad) bias estimates and their 1σ; NaN sigmas when not modelled."""
        return np.zeros(2), np.full(2, math.nan)

    def prediction_augmented(self) -> tuple[NominalState, np.ndarray]:
        """Nominal state and the 17x17 covariance (STATE_ORDER, then the barometer and compass
        biases) at `self.t`."""
        s, p = self.prediction()
        _, sig = self.sensor_biases()
        full = np.zeros((N_AUGMENTED, N_AUGMENTED))
        full[:15, :15] = p
        full[15:, 15:] = np.diag(np.nan_to_num(sig) ** 2)
        return s, full

    def take_pending(self, old: Backend) -> None:
        """Adopt what `old` accepted but has not yet put into its estimate (a restart at the
        same time and nominal state); nothing to adopt by default."""


@dataclass(frozen=True)
class Widening:
    """How a restart widens the covariance: the horizontal position (2x2 m² to add, None: not),
    the heading (rad² about down) and the compass bias (rad²)."""

    position: np.ndarray | None = None
    yaw_var: float = 0.0
    bias_var: float = 0.0
    yaw_to: float | None = None  # with yaw_var: turn the nominal heading to this (rad) first

    @property
    def any(self) -> bool:
        return self.position is not None or self.yaw_var > 0 or self.bias_var > 0

    def describe(self, m: Checked) -> str:
        parts = ([f"covariance widened to {m.prior_sigma:.0f} m"] if self.position is not None else []) + \
                ([f"heading widened to {math.degrees(m.prior_yaw_sigma):.0f} deg"] if self.yaw_var > 0 else [])
        return f" ({', '.join(parts)})" if parts else ""


class FusionEstimator(Estimator):
    """Shared engine; subclasses only build their backend."""

    name = "fusion"

    def __init__(self, config: EstimatorConfig) -> None:
        if not isinstance(config, EstimatorConfig):
            raise EstimatorError(f"config: expected an EstimatorConfig, got {type(config).__name__}")
        self.cfg = config
        self.mech = Mechanization(np.array([0.0, 0.0, config.gravity_mps2]), np.array(config.earth_rate_ned))
        self.log = MeasurementLog()
        self.imu_gaps = 0
        self._imu: deque[tuple[float, float, np.ndarray, np.ndarray]] = deque()  # (t0, t1, f, w), beyond horizon
        self._pending: list[tuple[float, int, Checked]] = []
        self._seq = itertools.count()
        self._last_imu_t: float | None = None
        self._last_fw: tuple[np.ndarray, np.ndarray] | None = None
        self._t_proc: float = -math.inf  # everything up to here is consumed
        self._backend: Backend | None = None
        self._failed: str | None = None
        self._last_fix_t = -math.inf
        self._head: Predictor | None = None
        self._head_version = -1
        self._last_good: tuple[NominalState, np.ndarray] | None = None
        self._aligner = GpsAligner(config.init, config) if not isinstance(config.init, PriorInit) else None
        self.widenings: list[tuple[float, float]] = []  # (t, horizontal 1σ) of relocalization restarts
        self.heading_widenings: list[tuple[float, float]] = []  # (t, heading 1σ) of heading restarts
        self.bias_widenings: list[float] = []  # times the compass bias was widened after persistent rejection
        self._heading_rejected_since: float | None = None  # first of the current run of gated compass samples
        if isinstance(config.init, PriorInit) and config.init.t is not None:
            self._start(from_prior(config.init, config.init.t, config))

    # ----------------------------------------------------------------- backend hooks
    @abstractmethod
    def _make_backend(self, init: InitialState) -> Backend:
        """Build the backend at the initial state."""

    # ----------------------------------------------------------------- public API
    @property
    def initialized(self) -> bool:
        return self._backend is not None

    @property
    def failed(self) -> str | None:
        """The failure message, or None while running."""
        return self._failed

    @property
    def horizon(self) -> float:
        """Time up to which measurements have been fused."""
        return self._t_proc

    def keyframes(self) -> int:
        return self._backend.keyframes() if self._backend is not None else 0

    @property
    def baro_bias(self) -> tuple[float, float]:
        """The barometer bias estimate and 1-sigma (m) at the fused horizon (it is not part of
        NavEstimate, whose covariance stays 15x15 in STATE_ORDER); (0, NaN) before init."""
        return self._sensor_bias(0)

    @property
    def heading_bias(self) -> tuple[float, float]:
        """The compass bias estimate and 1-sigma (rad) at the fused horizon (compass = yaw +
        bias + noise); (0, NaN) before init."""
        return self._sensor_bias(1)

    def _sensor_bias(self, i: int) -> tuple[float, float]:
        if self._backend is None:
            return 0.0, math.nan
        means, sigmas = self._backend.sensor_biases()
        return float(means[i]), float(sigmas[i])

    def push(self, measurement) -> bool:
        t = _safe_time(measurement)
        try:
            kind = kind_of(measurement)
        except Rejected as r:
            self.log.reject(t, type(measurement).__name__, r.code, r.message)
            return False
        if self._failed is not None:
            self.log.reject(t, kind, base.FAILED, f"estimator failed earlier: {self._failed}")
            return False
        try:
            m = check(measurement, self.cfg)
        except Rejected as r:
            self.log.reject(t, kind, r.code, r.message)
            return False
        if kind == "imu":
            return self._push_imu(m)
        if m.t < self._t_proc - _EPS_T:
            self.log.reject(m.t, kind, base.TOO_LATE,
                            f"{type(measurement).__name__} at t={m.t:.3f} is older than the fused horizon "
                            f"{self._t_proc:.3f} (latency above max_latency_s={self.cfg.max_latency_s})")
            return False
        if self._last_imu_t is not None and m.t > self._last_imu_t + self.cfg.max_lead_s:
            self.log.reject(m.t, kind, base.AHEAD, f"{type(measurement).__name__} at t={m.t:.3f} is more than "
                                                   f"max_lead_s={self.cfg.max_lead_s} ahead of the newest IMU sample "
                                                   f"(t={self._last_imu_t:.3f})")
            return False
        heapq.heappush(self._pending, (m.t, next(self._seq), m))
        self._advance()
        return True

    def estimate(self, t: float | None = None) -> NavEstimate:
        if t is None:
            t = self._last_imu_t if self._last_imu_t is not None else self._t_proc
        t = float(t)
        if not math.isfinite(t):
            raise EstimatorError(f"estimate(t={t}): expected a finite time")
        if self._backend is None:
            why = self._aligner.waiting_for() if self._aligner is not None else "waiting for the first IMU sample"
            return _blank(t if math.isfinite(t) else 0.0, f"not initialized: {why}")
        if self._failed is None:
            try:
                s, p = self._predict_at(t)
                _check_finite(s, p)
                self._last_good = (s, p)
            except EstimatorError:
                raise
            except Exception as exc:
                self._fail(exc)
        if self._failed is not None:
            s, p = self._last_good if self._last_good is not None else (None, None)
            if s is None:
                return _blank(t, f"failed: {self._failed}")
            return _nav_estimate(t, s, p, EstimatorStatus.FAILED, f"failed: {self._failed}")
        status, reason = self._status(t, p)
        return _nav_estimate(t, s, p, status, reason)

    def relocalization(self, t: float | None = None) -> Relocalization:
        est = self.estimate(t)
        sigma = horizontal_sigma(est.covariance)
        since = est.t - self._last_fix_t
        reasons = self._degraded_reasons(sigma, since)
        if est.status == EstimatorStatus.FAILED:
            reasons.insert(0, est.reason)
        return Relocalization(bool(reasons), sigma, since, "; ".join(reasons))

    # ----------------------------------------------------------------- internals
    def _push_imu(self, m: Checked) -> bool:
        if self._last_imu_t is not None and m.t <= self._last_imu_t:
            self.log.reject(m.t, "imu", base.TIME_NOT_INCREASING,
                            f"ImuSample at t={m.t} is not after the previous one (t={self._last_imu_t})")
            return False
        t0 = self._last_imu_t if self._last_imu_t is not None else m.t - m.dt
        if m.t - t0 > self.cfg.max_imu_gap_s:
            self.imu_gaps += 1  # integrated over the gap with the new sample held constant
        self._last_imu_t = m.t
        f, w = rotation_compensated(m.z[:3], m.z[3:], m.t - t0)
        self._last_fw = (f, w)
        self.log.accept("imu")
        if self._backend is None and self._aligner is None:
            self._start(from_prior(self.cfg.init, t0, self.cfg))
        self._imu.append((t0, m.t, f, w))
        self._advance()
        return True

    def _start(self, init: InitialState) -> None:
        try:
            self._backend = self._make_backend(init)
        except EstimatorError:
            raise
        except Exception as exc:
            self._fail(exc)
            return
        self._t_proc = max(self._t_proc, init.t)
        self._last_fix_t = init.t

    def _fail(self, exc: Exception) -> None:
        self._failed = f"{type(exc).__name__}: {exc}".strip()

    def _consume_imu(self, t_stop: float) -> None:
        """Feed buffered IMU up to t_stop to the backend (or the aligner)."""
        while self._imu and self._failed is None:
            t0, t1, f, w = self._imu[0]
            end = min(t1, t_stop)
            if end <= t0:
                break
            if self._backend is not None:
                if end > self._backend.t:
                    try:
                        self._backend.propagate(end, f, w)
                    except Exception as exc:
                        self._fail(exc)
                        return
            elif self._aligner is not None:
                self._aligner.add_imu(t0, end, f)
            if end >= t1:
                self._imu.popleft()
            else:
                self._imu[0] = (end, t1, f, w)
                break
        self._t_proc = max(self._t_proc, t_stop)

    def _advance(self) -> None:
        if self._last_imu_t is None:
            return
        horizon = self._last_imu_t - self.cfg.max_latency_s
        while self._failed is None:
            if self._pending and self._pending[0][0] <= horizon:
                t_next = self._pending[0][0]
                self._consume_imu(t_next)
                _, _, m = heapq.heappop(self._pending)
                self._handle(m)
            else:
                if horizon > self._t_proc:
                    self._consume_imu(horizon)
                break

    def _handle(self, m: Checked) -> None:
        if self._failed is not None:
            self.log.reject(m.t, m.kind, base.FAILED, f"estimator failed earlier: {self._failed}")
            return
        if self._backend is None:
            if self._aligner is not None and self._aligner.add(m):
                self.log.accept(m.kind)
                init = self._aligner.initial_state()
                if init is not None:
                    self._start(init)
            else:
                self.log.reject(m.t, m.kind, base.NOT_INITIALIZED, f"{m.kind} at t={m.t:.3f} arrived before initialization")
            return
        widening = Widening()
        try:
            inn = self._backend.innovation(m)
            if m.prior_sigma > 0 or m.prior_yaw_sigma > 0:
                inn, widening = self._widened(inn, m)
        except Rejected as r:
            self.log.reject(m.t, m.kind, r.code, r.message)
            return
        except Exception as exc:
            self._fail(exc)
            return
        threshold = gate_threshold(self.cfg.gate.probability, inn.dof)
        if not inn.nis <= threshold:
            relearn = self._compass_relearn(m)
            if relearn is None or not relearn.any:
                self.log.reject(m.t, m.kind, base.GATE, f"{m.kind} at t={m.t:.3f}: NIS {inn.nis:.1f} above the "
                                                        f"{self.cfg.gate.probability} gate {threshold:.1f} (dof {inn.dof})"
                                                        + widening.describe(m))
                return
            widening = relearn
        try:
            if widening.any:
                self._restart_widened(widening)
                if widening.position is not None:
                    self.widenings.append((m.t, m.prior_sigma))
                if widening.yaw_var > 0:
                    self.heading_widenings.append((m.t, m.prior_yaw_sigma))
                elif widening.bias_var > 0:
                    self.bias_widenings.append(m.t)
                inn = self._backend.innovation(m)
            self._backend.fuse(m, inn)
        except Exception as exc:
            self._fail(exc)
            return
        if m.kind == "heading":
            self._heading_rejected_since = None
        self.log.accept(m.kind)
        if m.kind in ("fix", "gps"):
            self.log.nis.append(NisRecord(m.t, m.kind, inn.nis, inn.dof))
            self._last_fix_t = max(self._last_fix_t, m.t)

    def _widened(self, inn: Innovation, m: Checked) -> tuple[Innovation, Widening]:
        """The fix's innovation against the prediction widened as the fix asks: the horizontal
        position covariance to `m.prior_sigma` (when it is smaller), the heading and the compass
        bias to `m.prior_yaw_sigma` (only when the fix's heading fails the 1-dof gate as it is)."""
        _, p = self._backend.prediction_augmented()
        position = horizontal_widening(p[:2, :2], m.prior_sigma) if m.prior_sigma > 0 else None
        yaw_var = 0.0
        if m.has_yaw and m.prior_yaw_sigma > 0:
            row = inn.dof - 1
            if inn.y[row] ** 2 / inn.s[row, row] > gate_threshold(self.cfg.gate.probability, 1):
                yaw_var = max(m.prior_yaw_sigma**2 - float(inn.s[row, row] - inn.r[row, row]), 0.0)
        widening = Widening(position, yaw_var, max(m.prior_yaw_sigma**2 - p[HEADING_BIAS, HEADING_BIAS], 0.0)
                            if yaw_var > 0 else 0.0, float(m.z[3]) if yaw_var > 0 else None)
        if not widening.any:
            return inn, widening
        s = inn.s.copy()
        if position is not None:
            s[:2, :2] += position
        if yaw_var > 0:
            s[inn.dof - 1, inn.dof - 1] += yaw_var
        return dataclasses.replace(inn, s=s, nis=float(inn.y @ np.linalg.solve(s, inn.y))), widening

    def _compass_relearn(self, m: Checked) -> Widening | None:
        """For a compass sample that failed the gate: the compass-bias widening to an unknown
        heading once `heading_reject_widen_s` passed with nothing but failures (the sample is
        then taken), else None (it is rejected)."""
        if m.kind != "heading":
            return None
        if self._heading_rejected_since is None:
            self._heading_rejected_since = m.t
        window = self.cfg.heading_reject_widen_s
        if window <= 0 or m.t - self._heading_rejected_since < window:
            return None
        _, p = self._backend.prediction_augmented()
        return Widening(bias_var=max(UNKNOWN_YAW_SIGMA**2 - p[HEADING_BIAS, HEADING_BIAS], 0.0))

    def _restart_widened(self, widening: Widening) -> None:
        """A new backend at the current one's time and prediction with the covariance widened
        (horizontal position by a 2x2 m², heading by rad² about down, the compass bias by
        rad²), the sensor biases carried over."""
        b = self._backend
        s, p = b.prediction()
        p = 0.5 * (p + p.T)
        if widening.position is not None:
            p[:2, :2] += widening.position
        p[ATT.stop - 1, ATT.stop - 1] += widening.yaw_var  # about down
        if widening.yaw_to is not None:
            # The heading was wrong by far more than a linearization can turn in one step: start
            # from the fix's, and let the velocity, integrated along the wrong heading, be unknown
            # up to the horizontal speed (the fixes that follow pin it down again).
            d = math.remainder(widening.yaw_to - yaw_of(s.c_nb), 2 * math.pi)
            c, sn = math.cos(d), math.sin(d)
            s.c_nb = np.array([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]]) @ s.c_nb
            p[3:5, 3:5] += np.eye(2) * float(s.v[0] ** 2 + s.v[1] ** 2)
        means, sigmas = b.sensor_biases()
        sigmas = np.where(np.isfinite(sigmas), sigmas, [self.cfg.baro_bias_sigma_m, self.cfg.heading_bias_sigma_rad])
        sigmas[1] = math.sqrt(sigmas[1] ** 2 + widening.bias_var)
        self._backend = self._make_backend(InitialState(b.t, s.copy(), p, means, sigmas))
        self._backend.take_pending(b)
        self._head, self._head_version = None, -1

    def _predict_at(self, t: float) -> tuple[NominalState, np.ndarray]:
        b = self._backend
        newest = self._last_imu_t if self._last_imu_t is not None else b.t
        if t < b.t - _EPS_T or t > newest + self.cfg.max_extrapolation_s + _EPS_T:
            raise EstimatorError(f"estimate(t={t}): t must lie between the fused horizon {b.t:.6f} and the newest "
                                 f"IMU time {newest:.6f} + max_extrapolation_s={self.cfg.max_extrapolation_s}")
        head_stale = self._head is None or self._head_version != b.version or self._head.t < b.t - _EPS_T
        if head_stale or self._head.t > t + _EPS_T:
            self._head, self._head_version = b.fork(), b.version
        head = self._head
        for _, t1, f, w in self._imu:
            end = min(t1, t)
            if end > head.t + _EPS_T:
                head.propagate(end, f, w)
            if t1 >= t:
                break
        if t > head.t + _EPS_T and self._last_fw is not None:  # beyond the newest sample: hold it
            ahead = head.fork()
            ahead.propagate(t, *self._last_fw)
            return ahead.prediction()
        return head.prediction()

    def _degraded_reasons(self, sigma: float, since: float) -> list[str]:
        out = []
        if sigma > self.cfg.max_horizontal_sigma_m:
            out.append(f"horizontal sigma {sigma:.1f} m above {self.cfg.max_horizontal_sigma_m} m")
        if since > self.cfg.fix_timeout_s:
            out.append(f"no absolute fix accepted for {since:.1f} s (timeout {self.cfg.fix_timeout_s} s)")
        return out

    def _status(self, t: float, p: np.ndarray) -> tuple[EstimatorStatus, str]:
        reasons = self._degraded_reasons(horizontal_sigma(p), t - self._last_fix_t)
        if reasons:
            return EstimatorStatus.DEGRADED, "; ".join(reasons)
        return EstimatorStatus.HEALTHY, ""


def rotation_compensated(f: np.ndarray, w: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Specific force expressed in the mid-interval body axes, f + (dt/2) w x f.

    Both backends (GTSAM's preintegration and the EKF mechanization) rotate a constant
    sample by the attitude at the *start* of its interval; for a sample that represents the
    interval (a mean, as ImuSample.dt says) that leaves an acceleration error of
    |w x f| dt / 2 -- about 5e-3 m/s² at 100 Hz in a 0.1 rad/s manoeuvre, as large as a
    converged accelerometer-bias sigma, which made long runs overconfident."""
    h = 0.5 * dt
    return np.array([f[0] + h * (w[1] * f[2] - w[2] * f[1]),
                     f[1] + h * (w[2] * f[0] - w[0] * f[2]),
                     f[2] + h * (w[0] * f[1] - w[1] * f[0])]), w


def _safe_time(m) -> float:
    try:
        t = float(m.t)
    except (TypeError, ValueError, AttributeError):
        return math.nan
    return t


def horizontal_widening(p_h: np.ndarray, sigma: float) -> np.ndarray | None:
    """The isotropic 2x2 covariance to add to the horizontal block `p_h` (m²) so that every
    horizontal axis has at least `sigma` (m) 1σ; None when it already has."""
    add = float(sigma) ** 2 - float(np.linalg.eigvalsh(0.5 * (p_h + p_h.T))[0])
    return np.eye(2) * add if add > 0 else None


def _check_finite(s: NominalState, p: np.ndarray) -> None:
    arrays = (s.p, s.v, s.c_nb, s.ba, s.bg, p)
    if not all(np.all(np.isfinite(a)) for a in arrays):
        raise FloatingPointError("the estimate became non-finite")


def _nav_estimate(t: float, s: NominalState, p: np.ndarray, status: EstimatorStatus, reason: str) -> NavEstimate:
    cov = 0.5 * (p + p.T)
    return NavEstimate(t, s.p, s.v, dcm_to_quat(s.c_nb), s.ba, s.bg, cov, status, reason)


def _blank(t: float, reason: str) -> NavEstimate:
    z = np.zeros(3)
    return NavEstimate(t, z, z, np.array([1.0, 0.0, 0.0, 0.0]), z, z, np.eye(15) * UNINITIALIZED_SIGMA**2,
                       EstimatorStatus.FAILED, reason)
