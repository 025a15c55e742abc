"""Where a run's absolute fixes come from, and the faults injected into them.

A `FixSource` turns one camera trigger into a `FixAttempt`: an `AbsoluteFix` (capture time
`t`, arrival `t_arrival`) or the reason there is none.

- `MatcherFixSource`: the real pipeline. The rendered frame is matched against the map around
  the navigation ESTIMATE at capture time (`NavPrior.from_estimate`); it never sees the truth.
- `OracleFixSource`: the true camera centre plus Gaussian noise (its own stream,
  "fix_source.oracle") and the true heading plus noise ("fix_source.oracle.yaw"), for
  isolating fusion from matching.

`RelocalizationPolicy` (scenario `[relocalization]`, matcher source only) turns the estimator's
relocalization signal into the prior the localizer searches around: after a fix timeout the
estimate's horizontal covariance is widened to the search sigma, and the fix made from it says
so (`AbsoluteFix.prior_sigma_m`), so that the estimator's gate is widened the same way.

`FaultInjector` then applies the scenario's faults to every attempt, whatever its source:
dropouts (per-fix probability, fixed windows, random bursts), outliers, a constant bias and
extra latency. Each fault has its own named stream and draws the same numbers for every
attempt, fix or not, so changing one fault never moves another's randomness.
"""

from __future__ import annotations

import dataclasses
import math
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from orthonav.matcher.localizer import FixRejection, Localizer, NavPrior
from orthonav.matcher.overlay import draw_matches
from orthonav.nav.camera import PinholeCamera, camera_pose
from orthonav.nav.errors import ConfigError
from orthonav.nav.estimators import Estimator, horizontal_widening
from orthonav.nav.messages import AbsoluteFix, CameraFrame, EstimatorStatus, NavEstimate, TruthState
from orthonav.nav.metrics import horizontal_sigma
from orthonav.nav.orthomap import OrthoMap
from orthonav.nav.rng import rng_for
from orthonav.nav.rotation import euler_from_quat
from orthonav.nav.validate import non_negative, positive

MIN_REPORTED_SIGMA_M = 0.01  # a perfect oracle still states a positive covariance


@dataclass(frozen=True)
class FixAttempt:
    """One camera trigger's outcome. `reason` is empty when there is a fix; `fault` names an
    injected fault that changed it ("dropout", "outlier"); timings are wall seconds by stage."""

    t: float
    fix: AbsoluteFix | None
    reason: str = ""
    detail: str = ""
    n_matches: int = 0
    n_inliers: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    fault: str = ""
    overlay: np.ndarray | None = None  # match picture (RGB) when the source was asked for one
    searched: bool = False  # the localizer searched the prior's region (matcher.relocalize)
    search_windows: int = 0  # windows it scored


class FixSource(ABC):
    """Makes fixes from camera triggers (see the module docstring)."""

    name: str = "fix_source"
    needs_frame: bool = False

    @abstractmethod
    def attempt(self, t: float, estimate: NavEstimate, frame: CameraFrame | None, truth: TruthState) -> FixAttempt:
        """The fix for the trigger at `t`. `truth` is the state at `t`: only an oracle may
        read it; a real source works from `frame` and `estimate` alone."""


class MatcherFixSource(FixSource):
    """Localizer + matcher on the rendered frame, searched around the estimate."""

    needs_frame = True

    def __init__(self, localizer: Localizer, camera: PinholeCamera, nav_map: OrthoMap) -> None:
        if not isinstance(localizer, Localizer):
            raise ConfigError(f"fix_source.localizer: expected a matcher.Localizer, got {type(localizer).__name__}")
        self.localizer, self.camera, self.map = localizer, camera, nav_map
        self.name = f"matcher:{localizer.matcher_name}"
        self.make_overlays = False  # the runner turns this on when it records match overlays

    def attempt(self, t: float, estimate: NavEstimate, frame: CameraFrame | None, truth: TruthState) -> FixAttempt:
        if frame is None:
            return FixAttempt(t, None, "no_frame", "the camera produced no frame")
        if estimate.status == EstimatorStatus.FAILED:
            return FixAttempt(t, None, "no_prior", f"the estimate cannot serve as a prior: {estimate.reason}")
        result = self.localizer.localize_detailed(frame, self.camera, NavPrior.from_estimate(estimate), self.map)
        out = result.result
        overlay = None
        if self.make_overlays and result.matches is not None and result.crop is not None:
            overlay = draw_matches(frame.gray, result.crop.image, *result.matches)
        search = {"searched": result.search is not None,
                  "search_windows": len(result.search.windows) if result.search is not None else 0}
        if isinstance(out, FixRejection):
            return FixAttempt(t, None, str(out.reason.value), out.detail, out.n_matches, out.n_inliers, result.timings,
                              overlay=overlay, **search)
        return FixAttempt(t, out, "", "", out.n_matches, out.n_inliers, result.timings, overlay=overlay, **search)


@dataclass(frozen=True)
class RelocalizationRequest:
    """The estimator asked for a relocalization at `t`: why (its reason), the prior the
    localizer gets (the estimate, covariance widened when `widened`) and its horizontal 1σ."""

    t: float
    reason: str
    prior: NavEstimate
    sigma_m: float
    widened: bool


class RelocalizationPolicy:
    """When the estimator signals (`Estimator.relocalization`), hand the localizer a prior that
    reflects the real uncertainty: after `fix_timeout_s` without a fix, the estimate's
    horizontal covariance widened to at least `search_sigma_m` (1σ); when its sigma itself is
    what outgrew the crop, the estimate as it is (its covariance already says so)."""

    def __init__(self, search_sigma_m: float, fix_timeout_s: float) -> None:
        self.search_sigma_m = positive(search_sigma_m, "relocalization.search_sigma_m", ConfigError)
        self.fix_timeout_s = positive(fix_timeout_s, "estimator.fix_timeout_s", ConfigError)

    def request(self, estimator: Estimator, t: float, estimate: NavEstimate) -> RelocalizationRequest | None:
        """The request for the camera trigger at `t` (`estimate`: the estimator's at `t`), or
        None when the estimator does not ask for one (or has no usable state)."""
        if estimate.status == EstimatorStatus.FAILED:
            return None
        signal = estimator.relocalization(t)
        if not signal.needed:
            return None
        cov = estimate.covariance
        delta = None
        if signal.seconds_since_fix > self.fix_timeout_s:
            delta = horizontal_widening(cov[:2, :2], self.search_sigma_m)
        if delta is not None:
            cov = cov.copy()
            cov[:2, :2] += delta
            estimate = dataclasses.replace(estimate, covariance=cov)
        return RelocalizationRequest(t, signal.reason, estimate, horizontal_sigma(cov), delta is not None)

    @staticmethod
    def stamp(attempt: FixAttempt, request: RelocalizationRequest | None) -> FixAttempt:
        """Mark a fix made from a widened prior with that prior's sigma (the estimator widens
        its gate to it); other attempts pass unchanged."""
        if request is None or not request.widened or attempt.fix is None:
            return attempt
        return dataclasses.replace(attempt, fix=dataclasses.replace(attempt.fix, prior_sigma_m=request.sigma_m))


def relocalization_event(attempt: FixAttempt, request: RelocalizationRequest | None) -> dict | None:
    """The "relocalization" event of a camera trigger (None when it was no relocalization
    attempt: the estimator did not ask and the localizer did not search)."""
    if request is None and not attempt.searched:
        return None
    return {"trigger": request.reason if request is not None else "", "widened": bool(request and request.widened),
            "prior_sigma_m": request.sigma_m if request is not None else None, "searched": attempt.searched,
            "search_windows": attempt.search_windows, "outcome": attempt.reason or "fix", "detail": attempt.detail,
            "fault": attempt.fault}


@dataclass(frozen=True)
class CameraStep:
    """What one camera trigger produced, and its wall-clock costs (estimate + relocalization
    request; fix source + faults)."""

    attempt: FixAttempt
    event: dict | None  # the "relocalization" event, None when it was no relocalization attempt
    estimate_s: float
    localize_s: float


def localize_trigger(estimator: Estimator, fix_source: FixSource, reloc: RelocalizationPolicy | None,
                     faults: FaultInjector, t: float, frame: CameraFrame | None, truth: TruthState) -> CameraStep:
    """The camera-trigger sequence the live runner and replay share: the estimate at `t`, a
    relocalization request when the policy asks, the fix source on the (possibly widened)
    prior, the widened-prior stamp, then the scenario's faults."""
    a = time.perf_counter()
    prior = estimator.estimate(t)
    request = reloc.request(estimator, t, prior) if reloc is not None else None
    b = time.perf_counter()
    attempt = fix_source.attempt(t, request.prior if request is not None else prior, frame, truth)
    attempt = faults.apply(RelocalizationPolicy.stamp(attempt, request))
    c = time.perf_counter()
    return CameraStep(attempt, relocalization_event(attempt, request), b - a, c - b)


class OracleFixSource(FixSource):
    """The true camera centre + N(0, diag(σh², σh², σv²)), reported with covariance
    (scale·σ)² (floored at 1 cm), arriving `latency_s` after capture; no fix when the
    camera is off the map."""

    name = "oracle"

    def __init__(self, sigma_horizontal_m: float, sigma_vertical_m: float, reported_sigma_scale: float, latency_s: float,
                 camera: PinholeCamera, nav_map: OrthoMap, seed: int, sigma_yaw_rad: float = 0.0) -> None:
        self.sigma_yaw = non_negative(sigma_yaw_rad, "oracle.sigma_yaw_deg", ConfigError)
        self._yaw_rng = rng_for(seed, "fix_source.oracle.yaw")
        self.sigma = np.array([non_negative(sigma_horizontal_m, "oracle.sigma_horizontal_m", ConfigError)] * 2
                              + [non_negative(sigma_vertical_m, "oracle.sigma_vertical_m", ConfigError)])
        scale = positive(reported_sigma_scale, "oracle.reported_sigma_scale", ConfigError)
        self.cov = np.diag(np.maximum(self.sigma * scale, MIN_REPORTED_SIGMA_M) ** 2)
        self.latency = non_negative(latency_s, "fix_source.latency_s", ConfigError)
        self.camera, self.map = camera, nav_map
        self._rng = rng_for(seed, "fix_source.oracle")

    def attempt(self, t: float, estimate: NavEstimate, frame: CameraFrame | None, truth: TruthState) -> FixAttempt:
        z = self._rng.standard_normal(3)  # drawn for every trigger (stream stays aligned to frames)
        z_yaw = float(self._yaw_rng.standard_normal())
        centre = camera_pose(self.camera, truth.position_ned, truth.attitude).position_ned
        if not self.map.contains(centre[0], centre[1]):
            return FixAttempt(t, None, "off_map", f"camera (N {centre[0]:.0f}, E {centre[1]:.0f}) m is off the map")
        yaw = math.remainder(euler_from_quat(truth.attitude)[2] + z_yaw * self.sigma_yaw, 2 * math.pi)
        fix = AbsoluteFix(t, centre + z * self.sigma, self.cov, t + self.latency, source="oracle",
                          yaw_rad=yaw if self.sigma_yaw > 0 else 0.0, yaw_sigma_rad=max(self.sigma_yaw, 1e-4)
                          if self.sigma_yaw > 0 else 0.0)
        return FixAttempt(t, fix)


def _bursts(rate_per_min: float, duration_s: float, run_s: float, seed: int) -> list[tuple[float, float]]:
    """Random dropout bursts: a Poisson process of starts at `rate_per_min` over the run."""
    if rate_per_min <= 0 or duration_s <= 0:
        return []
    rng = rng_for(seed, "faults.bursts")
    out, t = [], 0.0
    while True:
        t += rng.exponential(60.0 / rate_per_min)
        if t >= run_s:
            return out
        out.append((t, t + duration_s))


class FaultInjector:
    """Applies `scenarios.schema.Faults` to fix attempts (see the module docstring)."""

    def __init__(self, faults, seed: int, run_s: float, dropout_windows: list[tuple[float, float]]) -> None:
        self.f = faults
        self.windows = list(dropout_windows) + _bursts(faults.burst_rate_per_min, faults.burst_duration_s, run_s, seed)
        self._dropout = rng_for(seed, "faults.dropout")
        self._outliers = rng_for(seed, "faults.outliers")
        self._latency = rng_for(seed, "faults.latency")
        self.bias = np.array([*faults.fix_bias_ne_m, 0.0])

    @property
    def active(self) -> bool:
        f = self.f
        return bool(self.windows or f.dropout_probability or f.outlier_rate or np.any(self.bias) or f.extra_latency_s
                    or f.latency_jitter_s)

    def apply(self, a: FixAttempt) -> FixAttempt:
        f = self.f
        u_drop = float(self._dropout.random())
        u_out, angle = (float(x) for x in self._outliers.random(2))
        u_lat = float(self._latency.random())
        if a.fix is None:
            return a
        if u_drop < f.dropout_probability or any(t0 <= a.t < t1 for t0, t1 in self.windows):
            return dataclasses.replace(a, fix=None, reason="dropout", detail="dropped by faults", fault="dropout")
        fix, fault = a.fix, ""
        offset = self.bias.copy()
        if u_out < f.outlier_rate:
            a2 = 2.0 * math.pi * angle
            offset += f.outlier_magnitude_m * np.array([math.cos(a2), math.sin(a2), 0.0])
            fault = "outlier"
        delay = f.extra_latency_s + f.latency_jitter_s * u_lat
        if np.any(offset) or delay:
            fix = dataclasses.replace(fix, position_ned=fix.position_ned + offset, t_arrival=fix.t_arrival + delay)
        return dataclasses.replace(a, fix=fix, fault=fault)
