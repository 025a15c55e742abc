"""One map crop -> absolute position fix: cut the map around the prior, match, fit, solve PnP.

`CropLocalizer` is the pipeline for a prior whose ±nσ region fits one map crop. The
`matcher.localizer.Localizer` runs it for such priors (adding the time correlation of its
fixes and the relocalizer for larger priors), and the relocalizer's refine
(`matcher.relocalize`) runs it at each candidate: it lives below both, so that neither module
has to import the other back. The steps the search shares with it (`check_inputs`, `Trace`,
`timed`, `Reject`, `usable_matches`, the prior gate) are here for the same reason.

The localizer only ever sees what a real system sees: the camera frame, its intrinsics, the
navigation prior (the estimator's belief, never the truth) and the georeferenced map. Steps:

1. Footprint: the frame's corners are cast onto the ground (map height under the prior) from
   the prior pose, rotated by ±3σ of the heading prior and grown by 3σ of the position prior;
   the map crop is that box, rotated so that image-up matches the frame's and sampled at the
   frame's nadir GSD so both images have the same scale (the frame is downsampled instead
   when the crop would be finer than the map or larger than `max_crop_px`).
2. The matcher registers frame and crop; matches on invalid (off-map) pixels are dropped. With
   `rotation_hypotheses` > 1 the matcher is `matcher.rotation_search.RotationSearch` around it
   (the frame tried at n turns) and the crop of step 1 covers the footprint at every turn; with
   `scale_hypotheses` > 1 likewise at zooms (a height error), the crop grown to the largest
   zoom out.
3. A MAGSAC homography frame -> crop rejects outliers (the ground is nearly planar at this
   scale); inlier crop points become ground points (north, east, map down).
4. PnP (SQPnP, then Levenberg-Marquardt) with the frame intrinsics gives the camera centre in
   NED and its attitude; inliers are re-selected by reprojection error over all matches, so
   points off the plane (relief from a DEM) can rejoin.
5. Covariance from the PnP Jacobian: σ² (JᵀJ)⁻¹ with σ² the inlier residual variance,
   propagated to the camera centre, multiplied by `cov_inflation` (matches are correlated and
   the map has its own error, which the residual spread does not see) plus a floor
   `sigma_floor_m` in quadrature. Both default to the matcher's entry in
   `FIX_COV_CALIBRATION`, measured by benchmarks/calibrate_fix_covariance.py (fix error vs
   truth on rendered frames: mean NEES ≈ dof, ≤ 10 % beyond the 95 % χ² bound); a matcher
   not in the table gets the conservative `UNCALIBRATED_FIX_COV`. Frames rendered from the
   map itself carry no georeferencing error: against a real map with its own error, set
   `sigma_floor_m` to that error. The vehicle heading the PnP attitude implies goes into the
   fix too (`AbsoluteFix.yaw_rad`), its σ from the same Jacobian (inflated alike, with the
   floor `yaw_sigma_floor_deg`); the fix's tilt is gated against the prior's by
   `max_attitude_error_deg`, its heading against the prior's heading σ (`gate_sigma`), and not
   at all when the heading owes nothing to the prior's (rotation hypotheses, or a
   rotation-invariant matcher: SIFT, ORB), which the fix then says (`prior_yaw_sigma_rad`).

Step 6 (time correlation of consecutive fixes) and the hand-over to the relocalizer are the
Localizer's: see `matcher.localizer`.

Anything that goes wrong at run time is a `FixRejection` with a reason and the stage timings;
malformed arguments raise.
"""

from __future__ import annotations

import contextlib
import enum
import math
import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import cv2
import numpy as np

from orthonav.matcher.base import resample
from orthonav.matcher.rotation_search import (
    DEFAULT_ZOOM_STEP,
    MAX_ROTATION_HYPOTHESES,
    RotationSearch,
    check_scale_hypotheses,
)
from orthonav.nav.camera import PinholeCamera, camera_pose, image_to_ground
from orthonav.nav.errors import ConfigError, MatcherError
from orthonav.nav.messages import UNKNOWN_YAW_SIGMA, AbsoluteFix, CameraFrame, NavEstimate
from orthonav.nav.metrics import horizontal_sigma
from orthonav.nav.orthomap import Crop, OrthoMap
from orthonav.nav.rotation import dcm_to_quat, euler_from_quat, quat_to_dcm
from orthonav.nav.validate import as_covariance, as_vector, non_negative, positive

if TYPE_CHECKING:  # for one annotation (Localization.search): the relocalizer attaches its detail
    from orthonav.matcher.relocalize import RelocalizationDetail


@dataclass(frozen=True)
class NavPrior:
    """The navigation estimate the localizer searches around.

    `position_ned` the vehicle (m), `attitude` body->NED quaternion, `cov_position` 3x3 NED m²,
    `heading_sigma_rad` the 1σ yaw uncertainty. `ground_down`: NED down of the terrain below, if
    the caller knows better than the map (else the map's terrain/DEM under the prior is used)."""

    position_ned: np.ndarray
    attitude: np.ndarray
    cov_position: np.ndarray
    heading_sigma_rad: float = math.radians(3.0)
    ground_down: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "position_ned", as_vector(self.position_ned, 3, "prior.position_ned", MatcherError))
        q = as_vector(self.attitude, 4, "prior.attitude", MatcherError)
        if not 0.99 < np.linalg.norm(q) < 1.01:
            raise MatcherError(f"prior.attitude: expected a unit quaternion (w, x, y, z), got norm {np.linalg.norm(q):.4f}")
        object.__setattr__(self, "attitude", q / np.linalg.norm(q))
        object.__setattr__(self, "cov_position", as_covariance(self.cov_position, 3, "prior.cov_position", MatcherError))
        object.__setattr__(self, "heading_sigma_rad", non_negative(self.heading_sigma_rad, "prior.heading_sigma_rad", MatcherError))
        if self.ground_down is not None:
            object.__setattr__(self, "ground_down", float(as_vector([self.ground_down], 1, "prior.ground_down", MatcherError)[0]))

    @classmethod
    def from_estimate(cls, est: NavEstimate, ground_down: float | None = None) -> NavPrior:
        """Position, attitude and their uncertainty from an estimator's output (yaw σ from the
        attitude-error block, att_z)."""
        if not isinstance(est, NavEstimate):
            raise MatcherError(f"prior: expected a NavEstimate, got {type(est).__name__}")
        yaw_var = float(est.covariance[8, 8])
        return cls(est.position_ned, est.attitude, est.cov_position, math.sqrt(max(yaw_var, 0.0)), ground_down)

    @property
    def yaw(self) -> float:
        return float(euler_from_quat(self.attitude)[2])


class RejectReason(str, enum.Enum):
    TOO_FEW_MATCHES = "too_few_matches"
    TOO_FEW_INLIERS = "too_few_inliers"
    DEGENERATE_GEOMETRY = "degenerate_geometry"
    OFF_MAP = "off_map"
    MATCHER_ERROR = "matcher_error"
    IMPLAUSIBLE = "implausible"
    NO_CANDIDATE = "no_candidate"  # relocalization: no search window matched confidently
    AMBIGUOUS = "ambiguous"  # relocalization: two far-apart candidates score alike
    SEARCH_TOO_LARGE = "search_too_large"  # relocalization: more windows than allowed


@dataclass(frozen=True)
class FixRejection:
    """A frame that produced no fix: `reason` (a RejectReason, compares equal to its string),
    human-readable `detail`, what was counted before giving up, and the stage timings (s)."""

    t: float
    reason: RejectReason
    detail: str
    n_matches: int = 0
    n_inliers: int = 0
    timings: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class FixQuality:
    """How a fix was made. `reprojection_rms_px` in frame pixels over the final inliers;
    `inlier_spread` the inliers' convex-hull area as a fraction of the frame."""

    n_matches: int
    n_inliers: int
    inlier_ratio: float
    reprojection_rms_px: float
    inlier_spread: float


@dataclass(frozen=True)
class Localization:
    """Everything one `localize` call learned: the fix or rejection, and diagnostics.

    `attitude` (body->NED) and `vehicle_position_ned` come from PnP when it ran; `crop` is the
    map crop that was matched (for plots and debugging)."""

    result: AbsoluteFix | FixRejection
    timings: dict[str, float]
    quality: FixQuality | None = None
    attitude: np.ndarray | None = None
    vehicle_position_ned: np.ndarray | None = None
    crop: Crop | None = None
    frame_scale: float = 1.0
    search: RelocalizationDetail | None = None  # set when the frame went through the relocalizer
    # (frame points in frame pixels, crop points in crop pixels, inlier flags) once matching ran
    matches: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


# (cov_inflation, sigma_floor_m) per matcher name, from benchmarks/calibrate_fix_covariance.py
# (its docstring has the table): the most confident values on its grid for which every
# (map, effects) group of that matcher stays consistent (mean NEES ≤ dof, ≤ 10 % of fixes
# beyond the 95 % χ² bound, 3-D and horizontal). Measured on the closed-loop default camera
# (640x480, 60 deg) 100-200 m above Autzen (flat) and Vienna (DEM), `mild` and `harsh` effects.
FIX_COV_CALIBRATION: dict[str, tuple[float, float]] = {
    "sift": (1.0, 0.1),
    "orb": (2.0, 0.1),
    "aliked-lightglue": (2.0, 0.1),
}
UNCALIBRATED_FIX_COV = (4.0, 0.5)  # matchers not measured (LiteSAM): the old, conservative values
# Correlation time τ (s) of consecutive fixes' errors per matcher, from the same benchmark
# (docstring there): τ = -dt / ln ρ₁, ρ₁ the lag-1 autocorrelation of the σ-normalised errors of
# the fixes accepted in closed-loop flights (demo seeds 1-2, fixedwing_denied_10min 240 s
# seed 1; dt = 1 s): sift ρ₁ = 0.28 (409 pairs; demo 0.52 / 0.45, fixedwing 0.10), orb 0.20
# (411; 0.30 / 0.28, 0.13). Matchers not measured (aliked-lightglue, LiteSAM) assume the largest
# measured τ (conservative, like UNCALIBRATED_FIX_COV).
FIX_CORRELATION_TIME_S: dict[str, float] = {
    "sift": 0.79,
    "orb": 0.62,
}
UNCALIBRATED_FIX_CORRELATION_TIME_S = max(FIX_CORRELATION_TIME_S.values())


@dataclass(frozen=True)
class LocalizerConfig:
    """Localizer settings (units in the names). See the module docstring for the pipeline
    (steps 1-5) and matcher.localizer's for step 6 and the relocalizer."""

    latency_s: float = 0.2  # t_arrival = t_capture + latency
    search_sigma: float = 3.0  # crop covers the prior's ±n σ (position and heading)
    crop_margin_m: float = 5.0  # extra ground around the footprint
    max_crop_px: int = 1600  # longest crop side; beyond it crop and frame are downsampled
    min_valid_fraction: float = 0.3  # crop share on the map below which -> off_map
    min_matches: int = 12
    min_inliers: int = 12
    min_inlier_ratio: float = 0.1
    min_inlier_spread: float = 0.02  # inlier hull / frame area below which -> degenerate
    homography_threshold_px: float = 4.0  # MAGSAC threshold, crop pixels
    pnp_threshold_px: float = 3.0  # inlier reprojection error, frame pixels
    # variance factor on the PnP covariance and σ added in quadrature on each axis (documented
    # above); None -> the matcher's FIX_COV_CALIBRATION entry
    cov_inflation: float | None = None
    sigma_floor_m: float | None = None
    # correlation time of consecutive fixes' errors (matcher.localizer, step 6); 0 -> fixes are
    # independent (no AR(1) inflation); None -> the matcher's FIX_CORRELATION_TIME_S entry
    fix_correlation_time_s: float | None = None
    max_sigma_m: float = 50.0  # a fix less certain than this is degenerate
    gate_sigma: float = 5.0  # Mahalanobis gate of fix vs prior (combined covariance)
    max_attitude_error_deg: float = 25.0  # PnP tilt vs the prior's (the heading: see below)
    # the heading PnP gives goes into the fix (AbsoluteFix.yaw_rad) with its σ: the PnP variance
    # times the inflation above and this floor in quadrature
    fix_heading: bool = True
    yaw_sigma_floor_deg: float = 0.2
    min_height_agl_m: float = 5.0
    relocalize: bool = True  # search (matcher.relocalize) when the ±nσ region does not fit one crop
    # For a heading that cannot be trusted (matcher.rotation_search): the crop then covers the
    # footprint at any heading, the relocalizer accepts any window rotation, and
    # max_attitude_error_deg gates the tilt only.
    rotation_hypotheses: int = 1  # turns of the frame tried against the crop, 360/n apart (1 = off)
    # For a height that cannot be trusted (baro error, terrain above the map's): the crop then
    # covers the footprint at the largest zoom out.
    scale_hypotheses: int = 1  # zooms of the frame tried against the crop, scale_step^k about 1 (odd; 1 = off)
    scale_step: float = DEFAULT_ZOOM_STEP  # ratio between zoom hypotheses

    def __post_init__(self) -> None:
        for name in ("latency_s", "crop_margin_m"):
            non_negative(getattr(self, name), f"localizer.{name}", ConfigError)
        for name in ("search_sigma", "homography_threshold_px", "pnp_threshold_px",
                     "max_sigma_m", "gate_sigma", "max_attitude_error_deg", "min_height_agl_m"):
            positive(getattr(self, name), f"localizer.{name}", ConfigError)
        if self.cov_inflation is not None:
            positive(self.cov_inflation, "localizer.cov_inflation", ConfigError)
        if self.sigma_floor_m is not None:
            non_negative(self.sigma_floor_m, "localizer.sigma_floor_m", ConfigError)
        if self.fix_correlation_time_s is not None:
            non_negative(self.fix_correlation_time_s, "localizer.fix_correlation_time_s", ConfigError)
        for name in ("min_valid_fraction", "min_inlier_ratio", "min_inlier_spread"):
            v = non_negative(getattr(self, name), f"localizer.{name}", ConfigError)
            if v > 1.0:
                raise ConfigError(f"localizer.{name}: expected a fraction in [0, 1], got {v}")
        for name, lo in (("min_matches", 4), ("min_inliers", 6), ("max_crop_px", 64)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ConfigError(f"localizer.{name}: expected an integer >= {lo}, got {v!r}")
        if self.max_crop_px > 8192:
            raise ConfigError(f"localizer.max_crop_px: expected at most 8192 (OrthoMap.crop's limit), got {self.max_crop_px}")
        for name in ("relocalize", "fix_heading"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"localizer.{name}: expected true or false, got {getattr(self, name)!r}")
        non_negative(self.yaw_sigma_floor_deg, "localizer.yaw_sigma_floor_deg", ConfigError)
        n = self.rotation_hypotheses
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not (n == 1 or 2 <= n <= MAX_ROTATION_HYPOTHESES):
            raise ConfigError(f"localizer.rotation_hypotheses: expected 1 (off) or an integer in [2, {MAX_ROTATION_HYPOTHESES}], got {n!r}")
        object.__setattr__(self, "rotation_hypotheses", int(n))
        zooms, step = check_scale_hypotheses(self.scale_hypotheses, self.scale_step)
        object.__setattr__(self, "scale_hypotheses", zooms)
        object.__setattr__(self, "scale_step", step)

    @property
    def searches(self) -> bool:
        """Whether the matcher runs through matcher.rotation_search (turns or zooms tried)."""
        return self.rotation_hypotheses > 1 or self.scale_hypotheses > 1

    def fix_cov_terms(self, matcher_name: str) -> tuple[float, float]:
        """(cov_inflation, sigma_floor_m) for `matcher_name`: the configured values, else the
        matcher's calibration, else the conservative uncalibrated ones."""
        k, f = FIX_COV_CALIBRATION.get(matcher_name, UNCALIBRATED_FIX_COV)
        return (k if self.cov_inflation is None else self.cov_inflation,
                f if self.sigma_floor_m is None else self.sigma_floor_m)

    def fix_correlation_time(self, matcher_name: str) -> float:
        """τ (s) for `matcher_name`: the configured value, else the matcher's calibration, else
        the largest calibrated one."""
        if self.fix_correlation_time_s is not None:
            return float(self.fix_correlation_time_s)
        return FIX_CORRELATION_TIME_S.get(matcher_name, UNCALIBRATED_FIX_CORRELATION_TIME_S)


class Reject(Exception):
    """Raised by a pipeline step (here or in the relocalizer's search) to give up on a frame;
    whoever runs the steps turns it into a `FixRejection` with what `Trace` gathered."""

    def __init__(self, reason: RejectReason, detail: str) -> None:
        super().__init__(detail)
        self.reason, self.detail = reason, detail


@dataclass
class Trace:
    """What the pipeline learned so far (kept for the diagnostics when it rejects)."""

    timings: dict[str, float] = field(default_factory=dict)
    crop: Crop | None = None
    frame_scale: float = 1.0
    n_matches: int = 0
    n_inliers: int = 0
    quality: FixQuality | None = None
    matches: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


@contextlib.contextmanager
def timed(timings: dict[str, float], stage: str):
    """Add the block's seconds to `timings[stage]` (a stage may recur: the search's passes)."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0


@dataclass(frozen=True)
class Footprint:
    """Where the prior says the frame sees the ground: image-up `heading` (rad from north), the
    camera's nadir point `nadir_ne`, the box [`lo`, `hi`] (metres along (right, forward) of
    image-up, relative to the nadir) holding the frame's corners under ±nσ of heading, the
    frame's nadir GSD and the camera height above the ground."""

    heading: float
    nadir_ne: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    frame_gsd: float
    agl: float

    @property
    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit (right, forward) vectors in north/east."""
        return (np.array([-math.sin(self.heading), math.cos(self.heading)]),
                np.array([math.cos(self.heading), math.sin(self.heading)]))

    def to_ne(self, local: np.ndarray) -> np.ndarray:
        """(…, 2) (right, forward) offsets from the nadir -> north/east."""
        right, fwd = self.axes
        local = np.asarray(local, float)
        return self.nadir_ne + local[..., :1] * right + local[..., 1:2] * fwd


@dataclass(frozen=True)
class SearchWindow:
    center_ne: np.ndarray
    heading: float
    gsd: float
    size: tuple[int, int]
    frame_scale: float  # frame pixels are multiplied by this before matching (<= 1)


@dataclass(frozen=True)
class _Pnp:
    position_ned: np.ndarray  # camera centre
    r_cam_ned: np.ndarray
    cov: np.ndarray  # camera-centre covariance before inflation and floor, m²
    inliers: np.ndarray
    rms_px: float
    yaw_var: float = 0.0  # variance of the vehicle heading it implies before inflation and floor, rad²


class CropLocalizer:
    """Turns camera frames into `AbsoluteFix`es with a `Matcher` from one map crop around the
    prior (see the module docstring); `matcher.localizer.Localizer` is the one to use."""

    def __init__(self, matcher, config: LocalizerConfig | None = None, *, gate_prior: bool = True) -> None:
        """`gate_prior` False skips the gate of the fix against the prior (the relocalizer's
        refine, whose prior is only a candidate: it gates against the search's prior itself,
        see matcher.relocalize)."""
        if not callable(getattr(matcher, "match", None)):
            raise ConfigError(
                f"localizer.matcher: expected an object with a match(img0, img1) method, got {type(matcher).__name__}"
            )
        if config is not None and not isinstance(config, LocalizerConfig):
            raise ConfigError(f"localizer.config: expected a LocalizerConfig, got {type(config).__name__}")
        if not isinstance(gate_prior, bool):
            raise ConfigError(f"localizer.gate_prior: expected a bool, got {gate_prior!r}")
        self.gate_prior = gate_prior
        self.config = config or LocalizerConfig()
        cfg = self.config
        if cfg.searches and not isinstance(matcher, RotationSearch):  # the relocalizer hands on a wrapped one
            matcher = RotationSearch(matcher, cfg.rotation_hypotheses, zooms=cfg.scale_hypotheses, zoom_step=cfg.scale_step)
        self.matcher = matcher
        # The prior's heading is not trusted when the frame is searched over turns: the crop, the
        # attitude gate and the relocalizer's window rotations then allow any heading.
        self.heading_searched = isinstance(matcher, RotationSearch) and matcher.turns
        # A frame zoomed out against the prior's height shows more ground than its footprint.
        self.footprint_growth = matcher.largest_zoom_out() if isinstance(matcher, RotationSearch) else 1.0
        # The fix's heading owes nothing to the prior's (searched, or the matcher is invariant):
        # no heading gate here, and the fix says so (AbsoluteFix.prior_yaw_sigma_rad).
        self.heading_free = self.heading_searched or bool(getattr(matcher, "rotation_invariant", False))
        self.matcher_name = str(getattr(matcher, "name", type(matcher).__name__))
        self.cov_inflation, self.sigma_floor_m = self.config.fix_cov_terms(self.matcher_name)

    def localize(self, frame: CameraFrame, camera: PinholeCamera, prior: NavPrior, ortho: OrthoMap) -> AbsoluteFix | FixRejection:
        """A fix for `frame`, or the reason there is none."""
        return self.localize_detailed(frame, camera, prior, ortho).result

    def localize_detailed(self, frame: CameraFrame, camera: PinholeCamera, prior: NavPrior, ortho: OrthoMap) -> Localization:
        """`localize` with its diagnostics (quality, timings, recovered attitude, the crop, the matches)."""
        check_inputs(frame, camera, prior, ortho)
        trace = Trace()
        t0 = time.perf_counter()
        attitude = vehicle = rejection = None
        try:
            fix, attitude, vehicle = self._run(frame, camera, prior, ortho, trace)
        except Reject as rej:
            rejection = rej
        trace.timings["total"] = time.perf_counter() - t0
        timings = dict(trace.timings)
        if rejection is not None:
            fix = FixRejection(frame.t, rejection.reason, rejection.detail, trace.n_matches, trace.n_inliers, timings)
        return Localization(fix, timings, trace.quality, attitude, vehicle, trace.crop, trace.frame_scale,
                            matches=trace.matches)

    def _run(
        self, frame: CameraFrame, camera: PinholeCamera, prior: NavPrior, ortho: OrthoMap, trace: Trace
    ) -> tuple[AbsoluteFix, np.ndarray, np.ndarray]:
        """The fix, the camera-derived vehicle attitude and position; raises Reject."""
        cfg = self.config
        with timed(trace.timings, "crop"):
            # A prior just off the map edge may still have its window on the map.
            ground_down = ground_down_near(prior, ortho)
            window = self.search_window(camera, prior, ortho, ground_down)
            crop = ortho.crop(window.center_ne, window.heading, window.gsd, window.size)
            trace.crop, trace.frame_scale = crop, window.frame_scale
            valid_fraction = float(crop.valid.mean())
            if valid_fraction < cfg.min_valid_fraction:
                raise Reject(
                    RejectReason.OFF_MAP,
                    f"only {valid_fraction:.0%} of the search window is on the map (need {cfg.min_valid_fraction:.0%})"
                    + _off_map_note(prior, ortho),
                )
            small = resample(frame.gray, window.frame_scale)

        with timed(trace.timings, "match"):
            try:
                matches = self.matcher.match(small, crop.image)
            except Exception as exc:  # a matcher failure must never take the loop down
                raise Reject(RejectReason.MATCHER_ERROR, f"{self.matcher_name}: {type(exc).__name__}: {exc}") from None

        with timed(trace.timings, "geometry"):
            pts_frame, pts_crop = usable_matches(matches, small.shape, window.frame_scale, frame.valid, crop.valid)
            trace.n_matches = len(pts_frame)
            if trace.n_matches < cfg.min_matches:
                raise Reject(RejectReason.TOO_FEW_MATCHES, f"{trace.n_matches} usable matches (need {cfg.min_matches})")
            _, h_inliers = self.homography_inliers(pts_frame * window.frame_scale, pts_crop, trace)
            trace.matches = (pts_frame, pts_crop, h_inliers)
            ne = pts_crop @ crop.pixel_to_ne[:2, :2].T + crop.pixel_to_ne[:2, 2]
            down = np.full(len(ne), ground_down) if prior.ground_down is not None else ortho.ground_down(ne[:, 0], ne[:, 1])
            world = np.c_[ne, down]
            pnp = self._solve_pnp(camera, world, pts_frame, h_inliers, trace)
            trace.matches = (pts_frame, pts_crop, pnp.inliers)
            trace.quality = _quality(pnp, pts_frame, trace.n_matches, camera)
            self._check_fix(pnp, trace.quality, prior, camera, world)

        fix = AbsoluteFix(
            t=frame.t,
            position_ned=pnp.position_ned,
            cov_position=self._fix_covariance(pnp),
            t_arrival=frame.t + cfg.latency_s,
            source=f"matcher:{self.matcher_name}",
            n_matches=trace.n_matches,
            n_inliers=trace.quality.n_inliers,
            score=trace.quality.inlier_ratio,
            yaw_rad=vehicle_yaw(pnp.r_cam_ned, camera.r_cam_body) if cfg.fix_heading else 0.0,
            yaw_sigma_rad=self._yaw_sigma(pnp) if cfg.fix_heading else 0.0,
            prior_yaw_sigma_rad=UNKNOWN_YAW_SIGMA if cfg.fix_heading and self.heading_free else 0.0,
        )
        c_nb = pnp.r_cam_ned.T @ camera.r_cam_body
        return fix, dcm_to_quat(c_nb), pnp.position_ned - c_nb @ camera.lever_arm_body

    def _fix_covariance(self, pnp: _Pnp) -> np.ndarray:
        return self.cov_inflation * pnp.cov + np.eye(3) * self.sigma_floor_m**2

    def _yaw_sigma(self, pnp: _Pnp) -> float:
        """The fix heading's 1σ: the PnP variance times `cov_inflation`, with the configured
        floor (`yaw_sigma_floor_deg`) in quadrature."""
        return math.sqrt(self.cov_inflation * pnp.yaw_var + math.radians(self.config.yaw_sigma_floor_deg) ** 2)

    def search_window(self, camera: PinholeCamera, prior: NavPrior, ortho: OrthoMap, ground_down: float) -> SearchWindow:
        """Where to cut the map: the prior footprint (±n σ of heading and position), image-up
        along the frame's, at the frame's nadir GSD unless the map or `max_crop_px` forbid."""
        cfg = self.config
        foot = self.footprint(camera, prior, ground_down)
        extent = foot.hi - foot.lo + 2 * (cfg.search_sigma * horizontal_sigma(prior.cov_position) + cfg.crop_margin_m)  # (width, height), m
        gsd = max(foot.frame_gsd, ortho.gsd, float(extent.max()) / cfg.max_crop_px)
        size = (int(math.ceil(extent[0] / gsd)), int(math.ceil(extent[1] / gsd)))
        center = foot.to_ne((foot.lo + foot.hi) / 2)
        return SearchWindow(center, foot.heading, gsd, size, min(1.0, foot.frame_gsd / gsd))

    def footprint(self, camera: PinholeCamera, prior: NavPrior, ground_down: float) -> Footprint:
        """The frame's ground footprint under the prior pose, widened by ±nσ of heading about
        the nadir (see `Footprint`); raises Reject when the geometry is degenerate."""
        cfg = self.config
        pose = camera_pose(camera, prior.position_ned, prior.attitude)
        agl = ground_down - pose.position_ned[2]
        if agl < cfg.min_height_agl_m:
            raise Reject(RejectReason.DEGENERATE_GEOMETRY, f"prior is {agl:.1f} m above the ground (need {cfg.min_height_agl_m} m)")
        w, h = camera.width, camera.height
        px = np.array([[0, 0], [w, 0], [w, h], [0, h], [w / 2, h], [w / 2, 0]], float)
        ground = image_to_ground(camera, pose, px, ground_down)
        if not np.all(np.isfinite(ground)):
            raise Reject(RejectReason.DEGENERATE_GEOMETRY, "the prior attitude puts part of the frame at or above the horizon")
        up = ground[5] - ground[4]  # image-up direction on the ground
        heading = math.atan2(up[1], up[0])
        # Footprint corners rotated by the heading uncertainty about the camera's nadir point.
        nadir = pose.position_ned[:2]
        dpsi = cfg.search_sigma * prior.heading_sigma_rad
        corners = np.vstack([(ground[:4] - nadir) @ _rot2(a).T for a in (-dpsi, 0.0, dpsi)])
        fwd = np.array([math.cos(heading), math.sin(heading)])
        right = np.array([-math.sin(heading), math.cos(heading)])
        local = np.c_[corners @ right, corners @ fwd]  # (right, forward) offsets from the nadir
        lo, hi = local.min(axis=0), local.max(axis=0)
        if self.heading_searched:  # any heading: the disc the corners sweep about the nadir
            r = float(np.linalg.norm(ground[:4] - nadir, axis=1).max())
            lo, hi = np.minimum(lo, -r), np.maximum(hi, r)
        lo, hi = lo * self.footprint_growth, hi * self.footprint_growth
        return Footprint(heading, nadir.copy(), lo, hi, camera.gsd_at(agl), agl)

    def homography_inliers(self, pts_small: np.ndarray, pts_crop: np.ndarray, trace: Trace,
                            threshold_px: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The MAGSAC homography frame -> crop and its inlier mask (threshold default
        `homography_threshold_px`); raises Reject."""
        cfg = self.config
        thr = cfg.homography_threshold_px if threshold_px is None else threshold_px
        h, mask = cv2.findHomography(pts_small, pts_crop, cv2.USAC_MAGSAC, thr, maxIters=10000, confidence=0.9999)
        if h is None or mask is None:
            raise Reject(RejectReason.TOO_FEW_INLIERS, "no homography consensus among the matches")
        inliers = mask.ravel().astype(bool)
        trace.n_inliers = int(inliers.sum())
        if trace.n_inliers < cfg.min_inliers:
            raise Reject(
                RejectReason.TOO_FEW_INLIERS,
                f"{trace.n_inliers} homography inliers of {trace.n_matches} matches (need {cfg.min_inliers})",
            )
        # Frame and crop share scale and orientation up to the prior's errors: a homography
        # that mirrors or rescales a lot is a false consensus.
        a = h[:2, :2] / h[2, 2]
        sv = np.linalg.svd(a, compute_uv=False)
        if np.linalg.det(a) <= 0 or sv[1] <= 0 or sv[0] / sv[1] > 3.0 or not 1 / 3 < math.sqrt(sv[0] * sv[1]) < 3:
            raise Reject(
                RejectReason.DEGENERATE_GEOMETRY,
                f"homography frame->crop is implausible (singular values {sv.round(3).tolist()})",
            )
        return h, inliers

    def _solve_pnp(self, camera: PinholeCamera, world: np.ndarray, pts: np.ndarray, inliers: np.ndarray, trace: Trace) -> _Pnp:
        cfg = self.config
        origin = world[inliers].mean(axis=0)  # centred object points keep PnP well conditioned
        obj = world - origin
        k = camera.K
        ok, rvec, tvec = cv2.solvePnP(obj[inliers], pts[inliers], k, None, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            raise Reject(RejectReason.DEGENERATE_GEOMETRY, "PnP found no solution")
        for final in (False, False, True):  # refine, re-select inliers over all matches, refine
            rvec, tvec = cv2.solvePnPRefineLM(obj[inliers], pts[inliers], k, None, rvec, tvec)
            if final:
                break
            inliers = _reprojection(obj, pts, rvec, tvec, k) < cfg.pnp_threshold_px
            trace.n_inliers = int(inliers.sum())
            if trace.n_inliers < cfg.min_inliers:
                raise Reject(
                    RejectReason.TOO_FEW_INLIERS,
                    f"{trace.n_inliers} PnP inliers of {trace.n_matches} matches (need {cfg.min_inliers})",
                )
        r_cn = cv2.Rodrigues(rvec)[0]
        cov, cov_pose, rms = _pnp_covariance(obj[inliers], pts[inliers], rvec, tvec, k)
        if cov is None:
            raise Reject(RejectReason.DEGENERATE_GEOMETRY, "PnP is ill-conditioned (singular normal matrix)")
        return _Pnp(origin - r_cn.T @ tvec.ravel(), r_cn, cov, inliers, rms,
                    _yaw_variance(rvec, cov_pose, camera.r_cam_body))

    def _check_fix(self, pnp: _Pnp, quality: FixQuality, prior: NavPrior, camera: PinholeCamera, world: np.ndarray) -> None:
        cfg = self.config
        if quality.inlier_ratio < cfg.min_inlier_ratio:
            raise Reject(RejectReason.TOO_FEW_INLIERS, f"inlier ratio {quality.inlier_ratio:.2f} below {cfg.min_inlier_ratio}")
        if quality.inlier_spread < cfg.min_inlier_spread:
            raise Reject(
                RejectReason.DEGENERATE_GEOMETRY,
                f"inliers cover {quality.inlier_spread:.1%} of the frame (need {cfg.min_inlier_spread:.1%})",
            )
        sig = np.sqrt(np.diag(self.cov_inflation * pnp.cov))
        if sig.max() > cfg.max_sigma_m:
            raise Reject(
                RejectReason.DEGENERATE_GEOMETRY, f"fix σ (N, E, D) = {sig.round(1).tolist()} m exceeds {cfg.max_sigma_m} m"
            )
        if pnp.position_ned[2] > world[pnp.inliers, 2].max() - cfg.min_height_agl_m:
            raise Reject(
                RejectReason.IMPLAUSIBLE, f"PnP puts the camera at down = {pnp.position_ned[2]:.1f} m, on or below the ground"
            )
        why = outside_gate(pnp.position_ned, self._fix_covariance(pnp), camera, prior, cfg.gate_sigma) if self.gate_prior else None
        if why:
            raise Reject(RejectReason.IMPLAUSIBLE, why)
        c_nb = pnp.r_cam_ned.T @ camera.r_cam_body  # body -> NED from PnP
        tilt = math.degrees(math.acos(float(np.clip(quat_to_dcm(prior.attitude)[:, 2] @ c_nb[:, 2], -1.0, 1.0))))
        if tilt > cfg.max_attitude_error_deg:
            raise Reject(RejectReason.IMPLAUSIBLE, f"PnP tilt is {tilt:.1f} deg from the prior's (max {cfg.max_attitude_error_deg})")
        if self.heading_free:  # the fix's heading does not come from the prior's
            return
        # The heading against the prior's own uncertainty: a heading well outside it is evidence
        # that the prior is wrong only when the estimator says so (it gates the fix's heading too).
        d_yaw = math.degrees(abs(math.remainder(vehicle_yaw(pnp.r_cam_ned, camera.r_cam_body) - prior.yaw, 2 * math.pi)))
        allowed = max(cfg.max_attitude_error_deg,
                      cfg.gate_sigma * math.degrees(math.hypot(prior.heading_sigma_rad, self._yaw_sigma(pnp))))
        if d_yaw > allowed:
            raise Reject(RejectReason.IMPLAUSIBLE, f"PnP heading is {d_yaw:.1f} deg from the prior's (max {allowed:.1f}: "
                                                   f"{cfg.gate_sigma} σ of the prior's and the fix's, at least "
                                                   f"max_attitude_error_deg)")

# -- helpers ------------------------------------------------------------------------------------
def prior_mahalanobis(position_ned: np.ndarray, cov_position: np.ndarray, camera: PinholeCamera,
                      prior: NavPrior) -> tuple[float, float]:
    """(Mahalanobis distance, metres) of a camera-centre fix from the camera centre the prior
    implies, under the fix's and the prior's covariances combined: the gate of every fix."""
    d = np.asarray(position_ned, float) - camera_pose(camera, prior.position_ned, prior.attitude).position_ned
    return mahalanobis(d, prior.cov_position + cov_position), float(np.linalg.norm(d))


def mahalanobis(d: np.ndarray, cov: np.ndarray) -> float:
    """sqrt(dᵀ cov⁻¹ d)."""
    return math.sqrt(float(d @ np.linalg.solve(cov, d)))


def outside_gate(position_ned: np.ndarray, cov_position: np.ndarray, camera: PinholeCamera, prior: NavPrior,
                 gate: float) -> str | None:
    """Why a fix fails the `gate`-σ gate against its prior (`prior_mahalanobis`), or None if it passes."""
    m, dist = prior_mahalanobis(position_ned, cov_position, camera, prior)
    return f"fix is {dist:.1f} m from the prior ({m:.1f} σ, gate {gate} σ)" if m > gate else None


def check_inputs(frame, camera, prior, ortho) -> None:
    """Raise MatcherError unless the arguments of a localize call have the right types and the
    frame the camera's size (the localizer and the relocalizer take the same arguments)."""
    if not isinstance(frame, CameraFrame):
        raise MatcherError(f"localize.frame: expected a nav.messages.CameraFrame, got {type(frame).__name__}")
    check_prior_inputs(camera, prior, ortho)
    h, w = frame.image.shape[:2]
    if (w, h) != (camera.width, camera.height):
        raise MatcherError(f"localize.frame: image is {w}x{h} but the camera model is {camera.width}x{camera.height}")


def check_prior_inputs(camera, prior, ortho) -> None:
    """`check_inputs` without a frame (the relocalizer's `plan` has none)."""
    if not isinstance(camera, PinholeCamera):
        raise MatcherError(f"localize.camera: expected a nav.camera.PinholeCamera, got {type(camera).__name__}")
    if not isinstance(prior, NavPrior):
        raise MatcherError(
            f"localize.prior: expected a NavPrior (NavPrior.from_estimate converts a NavEstimate), got {type(prior).__name__}"
        )
    if not isinstance(ortho, OrthoMap):
        raise MatcherError(f"localize.map: expected a nav.orthomap.OrthoMap, got {type(ortho).__name__}")


def _off_map_note(prior: NavPrior, ortho: OrthoMap) -> str:
    n, e = prior.position_ned[:2]
    if ortho.contains(n, e):
        return ""
    return f"; the prior position (N {n:.1f}, E {e:.1f}) m is outside the map {ortho.name!r} {_fmt_bounds(ortho)}"


def ground_down_near(prior: NavPrior, ortho: OrthoMap) -> float:
    """Terrain down under the prior, or under the nearest map point when the prior is off the
    map (a far-off prior may lie beyond the map edge while its region still covers the map)."""
    if prior.ground_down is not None:
        return prior.ground_down
    px = ortho.ne_to_px(prior.position_ned[:2])[0]
    px = np.clip(px, 0.0, [ortho.width_px, ortho.height_px])
    n, e = ortho.px_to_ne(px)[0]
    return float(ortho.ground_down(n, e))


def _rot2(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])


def usable_matches(matches, small_shape, scale: float, frame_valid, crop_valid) -> tuple[np.ndarray, np.ndarray]:
    """Frame points (full-resolution pixels) and crop points of the matches on valid pixels."""
    k0 = np.asarray(matches.kpts0, float).reshape(-1, 2)
    k1 = np.asarray(matches.kpts1, float).reshape(-1, 2)
    keep = _on_mask(k1, crop_valid)
    if frame_valid is not None:
        keep &= _on_mask(k0 / scale, frame_valid)
    else:
        keep &= (k0[:, 0] >= 0) & (k0[:, 1] >= 0) & (k0[:, 0] <= small_shape[1]) & (k0[:, 1] <= small_shape[0])
    return k0[keep] / scale, k1[keep]


def _fmt_bounds(ortho: OrthoMap) -> str:
    n0, n1, e0, e1 = ortho.bounds_ne
    return f"(N {n0:.0f}..{n1:.0f}, E {e0:.0f}..{e1:.0f} m)"


def _on_mask(pts: np.ndarray, mask: np.ndarray) -> np.ndarray:
    h, w = mask.shape
    col = np.floor(pts[:, 0]).astype(np.int64)
    row = np.floor(pts[:, 1]).astype(np.int64)
    inside = (col >= 0) & (row >= 0) & (col < w) & (row < h)
    out = np.zeros(len(pts), bool)
    out[inside] = mask[row[inside], col[inside]]
    return out


def _reprojection(obj, pts, rvec, tvec, k) -> np.ndarray:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, k, None)
    return np.linalg.norm(proj.reshape(-1, 2) - pts, axis=1)


def _pnp_covariance(obj, pts, rvec, tvec, k) -> tuple[np.ndarray | None, np.ndarray | None, float]:
    """Camera-centre covariance (3x3) σ² J_C (JᵀJ)⁻¹ J_Cᵀ, the pose's σ² (JᵀJ)⁻¹ (6x6: rvec,
    tvec) and the residual RMS (px)."""
    proj, jac = cv2.projectPoints(obj, rvec, tvec, k, None)
    r = (proj.reshape(-1, 2) - pts).ravel()
    j = jac[:, :6]
    dof = max(len(r) - 6, 1)
    sigma2 = float(r @ r) / dof
    jtj = j.T @ j
    if np.linalg.cond(jtj) > 1e14:
        return None, None, math.sqrt(float(r @ r) / len(r))
    cov_p = sigma2 * np.linalg.inv(jtj)
    # C = -R(r)ᵀ t: derivative in r by central differences, in t exactly.
    t = tvec.ravel()
    jc = np.zeros((3, 6))
    for i in range(3):
        dr = np.zeros(3)
        dr[i] = 1e-6
        rp = cv2.Rodrigues(rvec.ravel() + dr)[0]
        rm = cv2.Rodrigues(rvec.ravel() - dr)[0]
        jc[:, i] = (-rp.T @ t + rm.T @ t) / 2e-6
    jc[:, 3:] = -cv2.Rodrigues(rvec)[0].T
    cov = jc @ cov_p @ jc.T
    return 0.5 * (cov + cov.T), cov_p, math.sqrt(float(r @ r) / len(r))


def vehicle_yaw(r_cam_ned: np.ndarray, r_cam_body: np.ndarray) -> float:
    """The vehicle heading (body x-axis from north, rad) of a camera attitude (NED -> camera)."""
    c_nb = r_cam_ned.T @ r_cam_body
    return math.atan2(c_nb[1, 0], c_nb[0, 0])


def _yaw_variance(rvec: np.ndarray, cov_pose: np.ndarray, r_cam_body: np.ndarray) -> float:
    """Variance of `vehicle_yaw` under the pose covariance (central differences in rvec)."""
    jy = np.zeros(6)
    for i in range(3):
        dr = np.zeros(3)
        dr[i] = 1e-6
        plus = vehicle_yaw(cv2.Rodrigues(rvec.ravel() + dr)[0], r_cam_body)
        minus = vehicle_yaw(cv2.Rodrigues(rvec.ravel() - dr)[0], r_cam_body)
        jy[i] = math.remainder(plus - minus, 2 * math.pi) / 2e-6
    return float(jy @ cov_pose @ jy)


def _quality(pnp: _Pnp, pts_frame: np.ndarray, n_matches: int, camera: PinholeCamera) -> FixQuality:
    n_in = int(pnp.inliers.sum())
    hull = cv2.convexHull(pts_frame[pnp.inliers].astype(np.float32))
    spread = float(cv2.contourArea(hull)) / (camera.width * camera.height)
    return FixQuality(n_matches, n_in, n_in / max(n_matches, 1), pnp.rms_px, spread)
