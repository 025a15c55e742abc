"""Frame -> absolute position fix: the localizer the closed loop and the benchmarks use.

`Localizer` turns a camera frame, its intrinsics, the navigation prior (the estimator's
belief, never the truth) and the georeferenced map into an `AbsoluteFix`. Steps 1-5 (footprint,
match, homography, PnP, covariance) are the one-crop pipeline of `matcher.crop_localizer`,
whose docstring has them; the Localizer adds:

6. Time correlation: in the closed loop consecutive fixes' errors are correlated (SIFT on the
   shipped racetracks: lag-1 autocorrelation 0.1-0.5 at 1 Hz, largest through the turns; at
   25 m/s and 150 m up consecutive frames share ~80 % of their ground), while the estimator
   fuses fixes as independent and so averages its covariance below the real error. Modelling
   the error as first-order Gauss-Markov with correlation time τ (`fix_correlation_time_s`),
   the stated covariance of a fix made dt after this localizer's previous fix is multiplied by
   (1 + ρ)/(1 − ρ), ρ = exp(−dt/τ): the AR(1) variance factor, with which the average of a
   long run of such fixes gets the variance it really has. The gate against the prior uses
   the single-fix covariance (the marginal error). τ defaults to the matcher's entry in
   `FIX_CORRELATION_TIME_S`, measured by benchmarks/calibrate_fix_covariance.py on closed-loop
   flights (25 m/s, 150 m AGL, 1 Hz); slower flight or a faster camera overlaps more than that
   τ assumes.

When the prior's ±nσ region does not fit one crop at the matching GSD (`needs_search`), the
localizer hands the frame to `matcher.relocalize.Relocalizer`, which searches the region with
windows at a coarser GSD and refines the best candidate with the one-crop pipeline
(`LocalizerConfig.relocalize`; off -> the one crop is coarsened instead, as before).

Anything that goes wrong at run time is a `FixRejection` with a reason and the stage timings;
malformed arguments raise. The types and settings of the pipeline (`NavPrior`, `LocalizerConfig`,
`FixRejection`, `Localization`, the calibration tables) are defined in `matcher.crop_localizer`
and imported from here.
"""

from __future__ import annotations

import dataclasses
import math

from orthonav.matcher.crop_localizer import (
    FIX_CORRELATION_TIME_S,
    FIX_COV_CALIBRATION,
    UNCALIBRATED_FIX_CORRELATION_TIME_S,
    UNCALIBRATED_FIX_COV,
    CropLocalizer,
    FixQuality,
    FixRejection,
    Localization,
    LocalizerConfig,
    NavPrior,
    Reject,
    RejectReason,
    check_inputs,
    ground_down_near,
)
from orthonav.matcher.relocalize import Relocalizer, RelocalizerConfig
from orthonav.nav.camera import PinholeCamera
from orthonav.nav.messages import AbsoluteFix, CameraFrame
from orthonav.nav.metrics import horizontal_sigma
from orthonav.nav.orthomap import OrthoMap

__all__ = [
    "FIX_CORRELATION_TIME_S", "FIX_COV_CALIBRATION", "MAX_CORRELATION_FACTOR", "UNCALIBRATED_FIX_CORRELATION_TIME_S",
    "UNCALIBRATED_FIX_COV", "FixQuality", "FixRejection", "Localization", "Localizer", "LocalizerConfig", "NavPrior",
    "RejectReason", "correlation_factor",
]

MAX_CORRELATION_FACTOR = 100.0  # fixes dt -> 0 apart carry (almost) nothing new: cap (1+ρ)/(1-ρ)


def correlation_factor(dt: float, tau: float) -> float:
    """AR(1) variance factor (1 + ρ)/(1 − ρ), ρ = exp(−dt/τ), for a fix `dt` seconds after
    the previous one (1 with no previous fix, dt <= 0 or τ = 0; capped at MAX_CORRELATION_FACTOR)."""
    if tau <= 0.0 or not math.isfinite(dt) or dt <= 0.0:
        return 1.0
    rho = math.exp(-dt / tau)
    return min((1.0 + rho) / (1.0 - rho), MAX_CORRELATION_FACTOR) if rho < 1.0 else MAX_CORRELATION_FACTOR


class Localizer(CropLocalizer):
    """Turns camera frames into `AbsoluteFix`es with a `Matcher` (see the module docstring):
    the one-crop pipeline, the relocalizer where the prior outgrows one crop, and the time
    correlation of consecutive fixes."""

    def __init__(self, matcher, config: LocalizerConfig | None = None, search: RelocalizerConfig | None = None,
                 *, gate_prior: bool = True) -> None:
        """`search`: the relocalizer's settings (None: its defaults). `gate_prior` False skips
        the gate of the fix against the prior (the relocalizer's refine, whose prior is only a
        candidate: it gates against the search's prior itself, see matcher.relocalize)."""
        super().__init__(matcher, config, gate_prior=gate_prior)
        self.correlation_time_s = self.config.fix_correlation_time(self.matcher_name)
        self._last_fix_t = -math.inf  # capture time of the previous fix made (step 6)
        self._search_config = search
        self._relocalizer = None
        if search is not None:
            self.relocalizer  # noqa: B018 - validates `search` now, not at the first far-off prior

    def localize_detailed(self, frame: CameraFrame, camera: PinholeCamera, prior: NavPrior, ortho: OrthoMap) -> Localization:
        """`localize` with its diagnostics (quality, timings, recovered attitude, the crop; the
        search's candidates and windows in `search` when the frame was relocalized)."""
        return self._correlated(self._one_crop_or_search(frame, camera, prior, ortho))

    def _correlated(self, out: Localization) -> Localization:
        """Step 6: inflate a fix by the AR(1) factor for the time since the previous fix.
        A frame earlier than the previous fix (a restarted sequence) counts as independent."""
        fix = out.result
        if not isinstance(fix, AbsoluteFix):
            return out
        g = correlation_factor(fix.t - self._last_fix_t, self.correlation_time_s)
        self._last_fix_t = fix.t
        if g == 1.0:
            return out
        return dataclasses.replace(out, result=dataclasses.replace(fix, cov_position=fix.cov_position * g,
                                                                   yaw_sigma_rad=fix.yaw_sigma_rad * math.sqrt(g)))

    def _one_crop_or_search(self, frame: CameraFrame, camera: PinholeCamera, prior: NavPrior, ortho: OrthoMap) -> Localization:
        """The one-crop pipeline, or the relocalizer where the prior's region outgrows one crop
        or the one crop is mostly off the map."""
        check_inputs(frame, camera, prior, ortho)
        if self.config.relocalize and self.needs_search(camera, prior, ortho):
            return self.relocalizer.relocalize_detailed(frame, camera, prior, ortho).localization
        out = super().localize_detailed(frame, camera, prior, ortho)
        rejection = out.result
        if self.config.relocalize and isinstance(rejection, FixRejection) and rejection.reason == RejectReason.OFF_MAP:
            return self._search_on_map_part(frame, camera, prior, ortho, out)
        return out

    def _search_on_map_part(self, frame, camera, prior, ortho, one_crop: Localization) -> Localization:
        """The one crop is mostly off the map, but its part on the map may hold the frame (a
        prior beyond the map edge): search that part; without a fix the off-map rejection stands."""
        searched = self.relocalizer.relocalize_detailed(frame, camera, prior, ortho)
        if isinstance(searched.result, AbsoluteFix):
            return searched.localization
        rej = one_crop.result
        detail = f"{rej.detail}; searching its part on the map: {searched.result.reason.value}: {searched.result.detail}"
        timings = {**one_crop.timings, **{f"search_{k}": v for k, v in searched.timings.items()}}
        return dataclasses.replace(one_crop, result=dataclasses.replace(rej, detail=detail, timings=timings),
                                   timings=timings, search=searched)

    @property
    def relocalizer(self) -> Relocalizer:
        """The `Relocalizer` this localizer dispatches to (built on first use)."""
        if self._relocalizer is None:
            self._relocalizer = Relocalizer(self.matcher, self._search_config, self.config)
        return self._relocalizer

    def needs_search(self, camera: PinholeCamera, prior: NavPrior, ortho: OrthoMap) -> bool:
        """Does the prior's ±nσ region (plus the footprint) outgrow one crop of `max_crop_px` at
        the matching GSD (the frame's nadir GSD, or the map's when finer)? A prior whose
        geometry is degenerate answers False (the one-crop path rejects it with the reason)."""
        try:
            foot = self.footprint(camera, prior, ground_down_near(prior, ortho))
        except Reject:
            return False
        extent = foot.hi - foot.lo + 2 * (self.config.search_sigma * horizontal_sigma(prior.cov_position) + self.config.crop_margin_m)
        return float(extent.max()) / self.config.max_crop_px > max(foot.frame_gsd, ortho.gsd) * (1 + 1e-9)
