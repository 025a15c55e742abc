"""Relocalization: a fix from a prior that is off by more than one map crop can hold.

The first fix after a take-off without GPS, or the first after a long outage, comes with a
prior whose 3σ is hundreds of metres. One crop covering that region would have to be so
coarse that the frame no longer matches it, so the region is searched instead:

1. Windows. The prior footprint (`CropLocalizer.footprint`: the frame's corners on the ground,
   widened by ±nσ of heading) fixes the window orientation (image-up along the frame's) and
   the search GSD: the frame is shrunk so its long side is `search_frame_px` (default: the
   matcher's own, `Matcher.search_frame_px`: 192 px for keypoint matchers, which need the
   pixels, 128 for LiteSAM, whose coarse level finds the place at that size; never finer than
   the map or the frame, and never coarser than `max_search_gsd_ratio` x the map's GSD, so a
   frame from high up keeps more pixels: beyond ~3x the texture frame and map share is gone;
   at 150 m AGL a 128 px frame at 4.5x found only one of two identical copies of a place).
   Windows of (at most) `window_px` (at least twice the footprint) are laid on a grid whose cells
   ("cores") are window minus footprint, so every camera position in a core sees its whole
   footprint inside that core's window; cores that miss the prior's ±nσ ellipse, and windows
   whose on-map area is below `min_footprint_on_map` of one frame footprint (no frame could see
   enough map there), are skipped; a core the ellipse only partly covers is cut to the bounding
   box of its part inside, and its window with it (camera positions outside ±nσ are not
   searched anyway; 12 % fewer window pixels for 600 m 3σ priors on Autzen, whose edges already
   clip most of such a disc). Cost: windows ≈ ellipse area ∩ map / core area, each one matcher
   call on at most a `window_px`² window (trimmed to its on-map rows and columns) and
   the shrunk frame — linear in the searched area (2-D: quadratic in the search radius) until
   the map edge caps it.
2. Scores. Each window is matched against the shrunk frame with the localizer's own matcher
   (the same appearance model the refine trusts, so no second descriptor has to generalize),
   through its `search_match` pass: `match` itself for SIFT, ORB and ALIKED; LiteSAM's coarse
   level only (cell centres, no fine stage: ~1/3 of a forward). A fit frame -> window gives
   the score (inlier count) and the candidate position (where the frame centre lands): a
   MAGSAC homography for exact points, a 4-DOF similarity (RANSAC, threshold widened by the
   matcher's `search_point_error_px`) for quantized ones, which cannot resolve perspective.
   Fits that mirror, rescale beyond `max_scale_ratio` (times the largest zoom of scale
   hypotheses) or rotate beyond ±nσ heading +
   `rotation_margin_deg` are dropped.
3. Candidates. Scores are sorted; a candidate within `ambiguity_distance_m` of a better one is
   the same place seen from an overlapping window and is merged into it. No candidate with
   `min_candidate_inliers` -> NO_CANDIDATE. A second place scoring ≥ `ambiguity_ratio` of the
   best is a tie the coarse scores cannot break: the places that tie (up to `resolve_candidates`)
   are each refined at full resolution (step 4) and compared there, with the same ratio on the
   refine's inliers; fixes within `ambiguity_distance_m` are one place. One place -> its fix;
   two that still score alike, none that refines, or a place the refine could not look at (off
   the map, a matcher error) -> AMBIGUOUS (a repeated texture, or nothing distinctive: picking
   one would be a guess). The coarse scores are few and quantized (avl-bench Vienna hard, seed 0,
   frame 26: 14 vs 12 coarse inliers, 317 vs 7 at full resolution; seed 1, frame 2, over
   repeated flower beds, ranked a copy 64 m off first, 89 vs 84, and its refine alone gives a
   fix there with 80 inliers, against the true place's 455). `resolve_candidates` 1 rejects a
   coarse tie as AMBIGUOUS outright (saving its up to 2 x resolve_candidates localize calls).
   NO_CANDIDATE is retried once: steps 1-3 again with a `retry_frame_px` (192) frame where that
   searches finer. LiteSAM's 128 px coarse pass is fast but keeps too little texture around
   clouds (Vienna hard band, sim's "harsh" preset: 54 % hits at 128 px, 96 % at 192 px, SIFT
   90 %; the same preset without its clouds 100 % at 128 px); only frames that found nothing
   pay (~2.25x the window pixels of the first pass on top of it). AMBIGUOUS is never retried
   (a finer look at a repeated texture is still two places).
4. Refine. The best candidate becomes a tight prior (σ `candidate_sigma_m`, the prior's
   attitude and height) and goes through the one-crop pipeline (`CropLocalizer`) at full
   resolution (crop centred on the candidate, match, homography, PnP, covariance). Its crop
   holds the footprint ± (search_sigma·σ + crop margin), so the full-resolution match can land
   away from the candidate (a coarse fit on a few cells was off: a Vienna frame over repeated
   flower beds had its candidate 64 m out, and the refine found the true place, 0.9 m off):
   such a fix is followed once, the refine re-run centred where it landed, and taken only if
   the second fix is within the gate of the first (their covariances combined). If the refine
   is rejected the next candidate is tried (up to `refine_candidates`; after a coarse tie the
   tied places are the ones refined, step 3, and no other). Every fix must pass the Mahalanobis
   gate against the original prior.

The fix's covariance is the refine's (PnP Jacobian, inflated, floored); the search only picks
where to look.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from orthonav.matcher.base import Matcher, fit_similarity, resample
from orthonav.matcher.crop_localizer import (
    CropLocalizer,
    FixRejection,
    Footprint,
    Localization,
    LocalizerConfig,
    NavPrior,
    Reject,
    RejectReason,
    Trace,
    check_inputs,
    check_prior_inputs,
    ground_down_near,
    mahalanobis,
    outside_gate,
    prior_mahalanobis,
    timed,
    usable_matches,
)
from orthonav.nav.camera import PinholeCamera, camera_pose, image_to_ground
from orthonav.nav.errors import ConfigError
from orthonav.nav.messages import AbsoluteFix, CameraFrame
from orthonav.nav.orthomap import OrthoMap
from orthonav.nav.validate import positive


@dataclass(frozen=True)
class RelocalizerConfig:
    """Search settings (units in the names); see the module docstring for the steps."""

    search_frame_px: int | None = None  # long side of the shrunk frame at the search GSD (None: the matcher's own)
    retry_frame_px: int | None = 192  # no candidate -> search once more with this frame size (if finer); None: never
    max_search_gsd_ratio: float = 3.0  # ... but the search GSD at most this times the map's
    window_px: int = 768  # search window side (grown to twice the footprint if smaller)
    min_footprint_on_map: float = 0.25  # skip windows with less map than this share of a footprint
    max_windows: int = 400  # more -> SEARCH_TOO_LARGE (bounds the cost of a huge prior; per search pass)
    min_candidate_inliers: int = 12  # best window's fit inliers below this -> NO_CANDIDATE
    ambiguity_ratio: float = 0.8  # second place scoring ≥ this fraction of the best: a tie (AMBIGUOUS if it holds at full resolution)
    ambiguity_distance_m: float = 30.0  # candidates closer than this are the same place
    keep_candidates: int = 5  # candidates kept in the report (best first)
    refine_candidates: int = 2  # candidates tried at full resolution before giving up (no tie; a tie: resolve_candidates)
    resolve_candidates: int = 3  # a coarse tie: its places refined and compared at full resolution (1: reject it)
    candidate_sigma_m: float = 5.0  # 1σ horizontal of the refine prior (floor; ≥ 3 search pixels)
    max_scale_ratio: float = 1.5  # window/frame scale of a candidate fit within [1/r, r]
    rotation_margin_deg: float = 10.0  # candidate rotation within ±(nσ heading + this)

    def __post_init__(self) -> None:
        for name in ("search_frame_px", "retry_frame_px"):
            if getattr(self, name) is not None:
                _int_at_least(getattr(self, name), 32, f"relocalizer.{name}")
        for name, lo in (("window_px", 64), ("max_windows", 1), ("min_candidate_inliers", 6),
                         ("keep_candidates", 1), ("refine_candidates", 1), ("resolve_candidates", 1)):
            _int_at_least(getattr(self, name), lo, f"relocalizer.{name}")
        if self.window_px > 8192:
            raise ConfigError(f"relocalizer.window_px: expected at most 8192 (OrthoMap.crop's limit), got {self.window_px}")
        for name in ("min_footprint_on_map", "ambiguity_ratio"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
                raise ConfigError(f"relocalizer.{name}: expected a fraction in [0, 1], got {v!r}")
        if isinstance(self.max_search_gsd_ratio, bool) or positive(self.max_search_gsd_ratio, "relocalizer.max_search_gsd_ratio",
                                                                    ConfigError) < 1.0:
            raise ConfigError(f"relocalizer.max_search_gsd_ratio: expected a ratio >= 1, got {self.max_search_gsd_ratio}")
        for name in ("ambiguity_distance_m", "candidate_sigma_m", "rotation_margin_deg"):
            positive(getattr(self, name), f"relocalizer.{name}", ConfigError)
        if positive(self.max_scale_ratio, "relocalizer.max_scale_ratio", ConfigError) <= 1.0:
            raise ConfigError(f"relocalizer.max_scale_ratio: expected a ratio > 1, got {self.max_scale_ratio}")


@dataclass(frozen=True)
class SearchWindow:
    """One window of the search grid: centre (N, E m), image-up heading (rad), GSD (m/px),
    size (width, height px), the share of its pixels on the map, and the ground area of its core
    (the camera positions it stands for, m²)."""

    center_ne: np.ndarray
    heading: float
    gsd: float
    size: tuple[int, int]
    on_map: float
    core_m2: float


@dataclass(frozen=True)
class Candidate:
    """A place the search found: the vehicle's north/east if the frame was taken there, the
    fit's inliers (the score) and matches at the search GSD, the window it came from, and the
    fit's rotation (deg, frame -> window) and scale."""

    position_ne: np.ndarray
    score: int
    n_matches: int
    window: int
    rotation_deg: float
    scale: float


@dataclass(frozen=True)
class RelocalizationDetail:
    """Everything one relocalization learned. `localization` is the `Localization` the
    Localizer returns (the refine's diagnostics, timings of search and refine, and in `search`
    this detail without that back-reference);
    `windows` the scored windows, `n_skipped` the grid cells skipped (off the map or outside the
    ellipse), `candidates` best first (merged, at most `keep_candidates`), `search_gsd` m/px,
    `area_m2` the searched area (scored windows' cores), `refine_runs` the refine's full-resolution
    localize calls (more than one per candidate tried: a fix it followed, `Relocalizer._refine_at`);
    windows, candidates and GSD are those of the last search pass whose windows were laid out
    (`passes`: 2 after a retry with the larger `retry_frame_px` frame), timings summed over the passes."""

    result: AbsoluteFix | FixRejection
    localization: Localization
    windows: list[SearchWindow]
    n_skipped: int
    candidates: list[Candidate]
    search_gsd: float
    area_m2: float
    timings: dict[str, float] = field(default_factory=dict)
    refine_runs: int = 0  # full-resolution localize calls of the refine (2 per candidate it followed)
    search_frame_px: int = 0  # the search frame's long side of the pass that decided (0: no pass ran)
    passes: int = 0  # search passes run (2 where the first found no candidate and `retry_frame_px` ran)
    tied: int = 0  # places tied at the search GSD that were refined to break the tie (0: none refined)


@dataclass
class _SearchState:
    """What the search passes left for the refine and the report (the last pass's layout)."""

    grid: _Grid | None = None
    windows: list[SearchWindow] = field(default_factory=list)
    candidates: list[Candidate] = field(default_factory=list)
    tied: list[Candidate] = field(default_factory=list)  # the places tied for first (the best alone: no tie)
    passes: int = 0
    frame_px: int = 0


@dataclass(frozen=True)
class _Grid:
    """The search layout: footprint, GSD, full window size (px), and the kept cores trimmed to
    the ellipse (centres and half sizes)."""

    foot: Footprint
    gsd: float
    size: tuple[int, int]
    centers_local: np.ndarray  # (K, 2) trimmed core centres, (right, forward) m from the prior nadir
    halves_local: np.ndarray  # (K, 2) their half sizes (m), at most half a full core (window - extent)
    extent_m: np.ndarray  # (right, forward) footprint + 2 crop margins: a window is core + this
    n_cells: int
    centre_ground_ne: np.ndarray  # where the frame centre's ray meets the ground under the prior
    footprint_m2: float  # ground area of the frame under the prior pose


class Relocalizer:
    """Searches a large prior region for the frame (see the module docstring)."""

    def __init__(self, matcher, config: RelocalizerConfig | None = None, localizer_config: LocalizerConfig | None = None) -> None:
        if config is not None and not isinstance(config, RelocalizerConfig):
            raise ConfigError(f"relocalizer.config: expected a RelocalizerConfig, got {type(config).__name__}")
        if localizer_config is not None and not isinstance(localizer_config, LocalizerConfig):
            raise ConfigError(f"relocalizer.localizer_config: expected a LocalizerConfig, got {type(localizer_config).__name__}")
        self.config = config or RelocalizerConfig()
        # The refine is the one-crop pipeline: it must never search again (its prior is the
        # candidate, a few metres wide), and a search is one attempt, not a step of the frame
        # sequence: the Localizer that dispatched here applies the time-correlation factor to
        # what comes back, so the refine does not. Its own gate would be against the candidate's
        # tight prior, which is only where to look: it is off, and the refine gates against the
        # search's prior itself (`_refine_at`).
        self.localizer = CropLocalizer(matcher, localizer_config, gate_prior=False)
        self.matcher = self.localizer.matcher

    def relocalize(self, frame: CameraFrame, camera: PinholeCamera, prior: NavPrior, ortho: OrthoMap) -> AbsoluteFix | FixRejection:
        """A fix for `frame` anywhere in the prior's ±nσ region, or why there is none."""
        return self.relocalize_detailed(frame, camera, prior, ortho).result

    def relocalize_detailed(self, frame: CameraFrame, camera: PinholeCamera, prior: NavPrior, ortho: OrthoMap) -> RelocalizationDetail:
        """`relocalize` with the windows, candidates, refine diagnostics and timings."""
        check_inputs(frame, camera, prior, ortho)
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        st, refine, runs = _SearchState(), None, 0
        try:
            self._search(frame, camera, prior, ortho, timings, st)
            tie = len(st.tied) > 1
            with timed(timings, "refine"):
                if tie:
                    refine, runs = self._resolve(frame, camera, prior, ortho, st.tied, st.grid)
                else:
                    refine, runs = self._refine(frame, camera, prior, ortho, st.candidates, st.grid)
            result = refine.result
            if isinstance(result, FixRejection):
                raise Reject(result.reason, result.detail if tie else f"refining the best candidate: {result.detail}")
        except Reject as rej:
            best = st.candidates[0] if st.candidates else None
            result = FixRejection(frame.t, rej.reason, rej.detail, best.n_matches if best else 0, best.score if best else 0)
        timings["total"] = time.perf_counter() - t0
        if refine is not None:
            timings.update({f"refine_{k}": v for k, v in refine.timings.items()})
        if isinstance(result, FixRejection):
            result = dataclasses.replace(result, timings=dict(timings))
        grid = st.grid
        detail = RelocalizationDetail(
            result, Localization(result, dict(timings)), st.windows, grid.n_cells - len(st.windows) if grid else 0,
            st.candidates[: self.config.keep_candidates], grid.gsd if grid else math.nan,
            sum((w.core_m2 for w in st.windows), 0.0), dict(timings), runs, st.frame_px, st.passes,
            len(st.tied) if len(st.tied) > 1 else 0)
        # The Localization the Localizer hands out: the refine's diagnostics, all timings, the search.
        base = refine if refine is not None else detail.localization
        return dataclasses.replace(detail, localization=dataclasses.replace(base, result=result, timings=dict(timings), search=detail))

    def plan(self, camera: PinholeCamera, prior: NavPrior, ortho: OrthoMap) -> tuple[list[SearchWindow], int]:
        """The windows a search's first pass would score and how many grid cells it skips (no
        matching; a pass that finds no candidate is followed by the `retry_frame_px` grid's).
        Raises OrthonavError on bad arguments; a prior that cannot be searched (off the map,
        degenerate geometry, too many windows) gives no windows."""
        check_prior_inputs(camera, prior, ortho)
        try:
            grid = self.grid(camera, prior, ortho)
            windows = self._windows(grid, ortho)
        except Reject:
            return [], 0
        return windows, grid.n_cells - len(windows)

    # -- steps ------------------------------------------------------------------------------
    def _search(self, frame: CameraFrame, camera: PinholeCamera, prior: NavPrior, ortho: OrthoMap,
                timings: dict[str, float], st: _SearchState) -> None:
        """The search passes: windows, scores, candidate checks; a pass that finds no candidate
        is followed by one with the larger `retry_frame_px` frame (a finer search GSD: around
        clouds a 128 px frame keeps too little texture for LiteSAM's coarse level).
        Fills `st` (the last pass whose windows were laid), adds to `timings`; raises Reject."""
        sizes, first_rej = self._frame_sizes(), None
        for frame_px in sizes:
            with timed(timings, "search_windows"):
                try:
                    grid = self.grid(camera, prior, ortho, frame_px)
                    if first_rej is not None and grid.gsd >= st.grid.gsd * (1.0 - 1e-9):
                        raise first_rej  # the same GSD as the first pass (already the map's or the frame's)
                    windows = self._windows(grid, ortho)
                except (Reject, ConfigError) as exc:
                    if first_rej is None or exc is first_rej:
                        raise
                    # The region was searched and nothing found: a retry that cannot be laid out
                    # (too many windows at the finer GSD, windows over 8192 px) changes nothing.
                    raise Reject(first_rej.reason, f"{first_rej.detail}; the {frame_px} px retry was not run: {exc}") from None
            st.grid, st.windows, st.candidates, st.passes, st.frame_px = grid, windows, [], st.passes + 1, frame_px
            try:
                with timed(timings, "search_match"):
                    st.candidates = _merge(self._score(frame, grid, windows, prior, ortho), self.config.ambiguity_distance_m)
                st.tied = self._check_candidates(st.candidates)
                return
            except Reject as rej:
                if first_rej is not None:
                    raise Reject(rej.reason, f"{first_rej.detail} with a {sizes[0]} px search frame; "
                                             f"with {frame_px} px: {rej.detail}") from None
                if rej.reason is not RejectReason.NO_CANDIDATE:
                    raise
                first_rej = rej
        raise first_rej  # the last pass found no candidate (a pass with one returns, any other rejection raised)

    def _frame_sizes(self) -> list[int]:
        """The search frame's long side per pass: the first, then `retry_frame_px` where it is larger."""
        first, retry = search_frame_px(self.config, self.matcher), self.config.retry_frame_px
        return [first] + ([retry] if retry is not None and retry > first else [])

    def grid(self, camera: PinholeCamera, prior: NavPrior, ortho: OrthoMap, frame_px: int | None = None) -> _Grid:
        """The window grid over the prior's ±nσ ellipse (before the map is consulted) for a
        search frame of long side `frame_px` (default: the first pass's)."""
        cfg, lcfg = self.config, self.localizer.config
        down = ground_down_near(prior, ortho)
        foot = self.localizer.footprint(camera, prior, down)
        extent = foot.hi - foot.lo + 2 * lcfg.crop_margin_m  # (right, forward) m
        long_m = max(camera.width, camera.height) * foot.frame_gsd
        frame_px = frame_px or search_frame_px(cfg, self.matcher)
        gsd = max(ortho.gsd, foot.frame_gsd, min(long_m / frame_px, cfg.max_search_gsd_ratio * ortho.gsd))
        window_m = np.maximum(cfg.window_px * gsd, 2.0 * extent)
        size = (int(math.ceil(window_m[0] / gsd)), int(math.ceil(window_m[1] / gsd)))
        if max(size) > 8192:  # a footprint this long (a steep bank, a nadir camera near the horizon): no search
            raise Reject(RejectReason.SEARCH_TOO_LARGE, f"the frame's footprint ({extent[0]:.0f} x {extent[1]:.0f} m) needs "
                                                        f"{max(size)} px search windows (max 8192)")
        window_m = np.array(size, float) * gsd
        core = window_m - extent
        right, fwd = foot.axes
        rot = np.array([right, fwd])  # NE -> (right, forward)
        cov = rot @ prior.cov_position[:2, :2] @ rot.T
        k = lcfg.search_sigma
        half = k * np.sqrt(np.maximum(np.diag(cov), 0.0))
        n = np.ceil(np.maximum(half - core / 2, 0.0) / core).astype(int)
        if np.prod(2 * n + 1) > 50 * cfg.max_windows:
            raise Reject(RejectReason.SEARCH_TOO_LARGE, f"the prior's ±{k:g}σ region ({2 * half[0]:.0f} x {2 * half[1]:.0f} m) "
                                                        f"spans {int(np.prod(2 * n + 1))} grid cells (max_windows {cfg.max_windows})")
        ii, jj = np.meshgrid(np.arange(-n[0], n[0] + 1), np.arange(-n[1], n[1] + 1), indexing="ij")
        centers = np.c_[ii.ravel(), jj.ravel()] * core
        keep = np.array([_box_meets_ellipse(c, core / 2, cov, k) for c in centers])
        trimmed = [_trim_to_ellipse(c, core / 2, cov, k) for c in centers[keep]]
        pose = camera_pose(camera, prior.position_ned, prior.attitude)
        w, h = camera.width, camera.height
        ground = image_to_ground(camera, pose, np.array([[w / 2, h / 2], [0, 0], [w, 0], [w, h], [0, h]], float), down)
        x, y = ground[1:, 0], ground[1:, 1]
        area = 0.5 * abs(float(x @ np.roll(y, -1) - y @ np.roll(x, -1)))
        return _Grid(foot, gsd, size, np.array([c for c, _ in trimmed]).reshape(-1, 2),
                     np.array([h for _, h in trimmed]).reshape(-1, 2), extent, len(centers), ground[0], area)

    def _windows(self, grid: _Grid, ortho: OrthoMap) -> list[SearchWindow]:
        """The grid's windows with enough map in them. The on-map share is the exact overlap of
        the window's rectangle with the map's (convex polygons in map pixels), so nothing is
        cut from the map until a window is scored."""
        cfg = self.config
        foot = grid.foot
        offset = (foot.lo + foot.hi) / 2  # footprint centre relative to the nadir
        map_poly = np.array([[0, 0], [ortho.width_px, 0], [ortho.width_px, ortho.height_px], [0, ortho.height_px]], np.float32)
        need_m2 = cfg.min_footprint_on_map * grid.footprint_m2
        windows = []
        for c, half in zip(grid.centers_local, grid.halves_local):
            center = foot.to_ne(c + offset)
            # the trimmed core plus the footprint extent, never more than the full window
            w, h = (min(full, int(math.ceil(m / grid.gsd - 1e-9))) for full, m in zip(grid.size, 2.0 * half + grid.extent_m))
            to_map = ortho.ne_to_pixel @ ortho.crop_transform(center, foot.heading, grid.gsd, (w, h))
            box = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
            poly = (box @ to_map[:2, :2].T + to_map[:2, 2]).astype(np.float32)
            overlap_px, _ = cv2.intersectConvexConvex(poly, map_poly)
            on_map = float(overlap_px) / max(abs(float(np.linalg.det(to_map[:2, :2]))) * w * h, 1e-12)
            if on_map * w * h * grid.gsd**2 >= need_m2:
                windows.append(SearchWindow(center, foot.heading, grid.gsd, (w, h), min(on_map, 1.0), 4.0 * float(np.prod(half))))
        if not windows:
            n0, n1, e0, e1 = ortho.bounds_ne
            raise Reject(RejectReason.OFF_MAP, f"the prior's ±{self.localizer.config.search_sigma:g}σ region does not "
                                               f"reach the map {ortho.name!r} (N {n0:.0f}..{n1:.0f}, E {e0:.0f}..{e1:.0f} m)")
        if len(windows) > cfg.max_windows:
            raise Reject(RejectReason.SEARCH_TOO_LARGE,
                         f"the prior's region needs {len(windows)} search windows on the map (max_windows {cfg.max_windows})")
        return windows

    def _score(self, frame: CameraFrame, grid: _Grid, windows: list[SearchWindow], prior: NavPrior,
               ortho: OrthoMap) -> list[Candidate]:
        """One candidate per window whose fit is plausible, best first (each window is
        cut from the map just before it is matched: one crop in memory at a time)."""
        cfg, loc = self.config, self.localizer
        scale = min(1.0, grid.foot.frame_gsd / grid.gsd)
        small = resample(frame.gray, scale)
        h, w = frame.gray.shape
        centre_small = np.array([w / 2.0, h / 2.0]) * scale
        max_rot = math.degrees(loc.config.search_sigma * prior.heading_sigma_rad) + cfg.rotation_margin_deg
        if loc.heading_free:  # the matcher does not rely on the prior heading: any window rotation is plausible
            max_rot = 180.0
        max_scale = cfg.max_scale_ratio * loc.footprint_growth  # zoom hypotheses widen the scales a fit may have
        search, coarse = _search_pass(self.matcher)
        threshold = loc.config.homography_threshold_px + coarse
        out, errors = [], []
        for i, win in enumerate(windows):
            crop = ortho.crop(win.center_ne, win.heading, win.gsd, win.size)
            (r0, r1), (c0, c1) = _on_map_box(crop.valid, small.shape)
            try:
                matches = search(small, np.ascontiguousarray(crop.image[r0:r1, c0:c1]))
            except Exception as exc:  # one failing window must not end the search
                errors.append(f"{loc.matcher_name}: {type(exc).__name__}: {exc}")
                continue
            pts_frame, pts_crop = usable_matches(matches, small.shape, scale, frame.valid, crop.valid[r0:r1, c0:c1])
            pts_crop = pts_crop + np.array([c0, r0], float)
            if len(pts_frame) < loc.config.min_matches:
                continue
            try:
                if coarse > 0:
                    hom, inliers = _similarity_inliers(pts_frame * scale, pts_crop, threshold, loc.config.min_inliers)
                else:
                    hom, inliers = loc.homography_inliers(pts_frame * scale, pts_crop, Trace(n_matches=len(pts_frame)), threshold)
            except Reject:
                continue
            a = hom[:2, :2] / hom[2, 2]
            rot = math.degrees(math.atan2(a[1, 0] - a[0, 1], a[0, 0] + a[1, 1]))
            s = math.sqrt(abs(np.linalg.det(a)))
            if abs(rot) > max_rot or not 1.0 / max_scale <= s <= max_scale:
                continue
            p = hom @ np.r_[centre_small, 1.0]
            centre_ne = crop.pixel_to_ne[:2, :2] @ (p[:2] / p[2]) + crop.pixel_to_ne[:2, 2]
            position = prior.position_ned[:2] + centre_ne - grid.centre_ground_ne
            out.append(Candidate(position, int(inliers.sum()), len(pts_frame), i, rot, s))
        if errors and len(errors) == len(windows):
            raise Reject(RejectReason.MATCHER_ERROR, f"every search window failed: {errors[0]}")
        return sorted(out, key=lambda c: (-c.score, -c.n_matches, c.window))

    def _check_candidates(self, candidates: list[Candidate]) -> list[Candidate]:
        """The places tied for first (score ≥ `ambiguity_ratio` of the best; at most
        `resolve_candidates`), the best alone where none ties. Raises Reject: NO_CANDIDATE, or
        AMBIGUOUS for a tie where `resolve_candidates` is 1."""
        cfg = self.config
        if not candidates or candidates[0].score < cfg.min_candidate_inliers:
            best = f"best {candidates[0].score} inliers" if candidates else "no plausible fit in any window"
            raise Reject(RejectReason.NO_CANDIDATE, f"no search window matched confidently ({best}; need {cfg.min_candidate_inliers})")
        tied = [c for c in candidates if c.score >= cfg.ambiguity_ratio * candidates[0].score]
        if len(tied) > 1 and cfg.resolve_candidates == 1:
            raise Reject(RejectReason.AMBIGUOUS, _alike("", tied[0].position_ne, tied[0].score, tied[1].position_ne,
                                                        tied[1].score, cfg.ambiguity_ratio))
        return tied[: cfg.resolve_candidates]

    def _resolve(self, frame, camera, prior: NavPrior, ortho, tied: list[Candidate],
                 grid: _Grid) -> tuple[Localization, int]:
        """A coarse tie broken at full resolution: every tied place refined (`_refine_at`; a place
        below `min_candidate_inliers` too: it is a rival, and its refine is the check), fixes
        within `ambiguity_distance_m` one place (the one with most inliers stands for it), the
        best place taken unless a second scores ≥ `ambiguity_ratio` of its inliers. A place whose
        refine could not look (off the map, the matcher failed) is not ruled out: AMBIGUOUS. Returns
        the winner's Localization (timings summed over every refine), or one whose result is
        AMBIGUOUS, and the localize calls made."""
        cfg = self.config
        sigma = self._refine_sigma(grid)
        tried, runs = [], 0
        for cand in tied:
            loc, n = self._refine_at(frame, camera, prior, ortho, cand.position_ne, sigma)
            tried.append((cand, loc))
            runs += n
        timings = _sum_timings(loc.timings for _, loc in tried)
        a, b = tied[0], tied[1]
        coarse = _alike("at the search GSD ", a.position_ne, a.score, b.position_ne, b.score, cfg.ambiguity_ratio)
        unchecked = [(c, loc) for c, loc in tried if isinstance(loc.result, FixRejection) and loc.result.reason in _UNCHECKED]
        if unchecked:
            c, loc = unchecked[0]
            return _rejected(loc, RejectReason.AMBIGUOUS, f"{coarse}; the place at N {c.position_ne[0]:.0f} E "
                                                          f"{c.position_ne[1]:.0f} m could not be checked at full "
                                                          f"resolution ({loc.result.reason.value}: {loc.result.detail})",
                             timings), runs
        fixes = [loc for _, loc in tried if isinstance(loc.result, AbsoluteFix)]
        if not fixes:
            best = tried[0][1]
            return _rejected(best, RejectReason.AMBIGUOUS, f"{coarse}; none of the {len(tied)} refined at full resolution "
                                                           f"(the best: {best.result.detail})", timings), runs
        places = _merge(sorted(fixes, key=lambda loc: -loc.result.n_inliers), cfg.ambiguity_distance_m,
                        lambda loc: loc.result.position_ned[:2])
        if len(places) > 1 and places[1].result.n_inliers >= cfg.ambiguity_ratio * places[0].result.n_inliers:
            fa, fb = places[0].result, places[1].result
            fine = _alike("at full resolution ", fa.position_ned[:2], fa.n_inliers, fb.position_ned[:2], fb.n_inliers,
                          cfg.ambiguity_ratio)
            return _rejected(places[0], RejectReason.AMBIGUOUS, f"{coarse}; {fine}", timings), runs
        return dataclasses.replace(places[0], timings=timings), runs

    def _refine_sigma(self, grid: _Grid) -> float:
        """The refine prior's 1σ: `candidate_sigma_m`, at least 3 search pixels."""
        return max(self.config.candidate_sigma_m, 3.0 * grid.gsd)

    def _refine(self, frame, camera, prior: NavPrior, ortho, candidates: list[Candidate],
                grid: _Grid) -> tuple[Localization, int]:
        """The normal localize path on a tight prior at each candidate, best first (followed
        once where it lands off the candidate, `_refine_at`); the first fix that passes the
        gate against the original prior wins. Also returns the localize calls made."""
        sigma = self._refine_sigma(grid)
        first, runs = None, 0
        for cand in candidates[: self.config.refine_candidates]:
            if cand.score < self.config.min_candidate_inliers:
                break
            loc, n = self._refine_at(frame, camera, prior, ortho, cand.position_ne, sigma)
            runs += n
            if isinstance(loc.result, AbsoluteFix):
                return loc, runs
            first = first or loc
        return first, runs

    def _refine_at(self, frame, camera, prior: NavPrior, ortho, position_ne: np.ndarray,
                   sigma: float) -> tuple[Localization, int]:
        """The refine on a prior of σ `sigma` at `position_ne` (the prior's attitude and height).
        Its crop holds the footprint ± (search_sigma·σ + crop margin), so the full-resolution
        match may land away from the candidate (a coarse fit on a few cells put it off): a fix
        outside the tight prior's gate is followed once — the refine re-run centred where it
        landed must give a fix within the gate of the first (the two fixes' covariances: two
        crops, one place). Every fix passes the gate against `prior`. The timings are summed
        over the runs; returns the result and the runs (1 or 2)."""
        gate = self.localizer.config.gate_sigma
        tight = _tight_prior(prior, position_ne, sigma)
        loc = self.localizer.localize_detailed(frame, camera, tight, ortho)
        fix = loc.result
        if not isinstance(fix, AbsoluteFix):
            return loc, 1
        if why := outside_gate(fix.position_ned, fix.cov_position, camera, prior, gate):
            return _rejected(loc, RejectReason.IMPLAUSIBLE, why, loc.timings), 1
        m, dist = prior_mahalanobis(fix.position_ned, fix.cov_position, camera, tight)
        if m <= gate:
            return loc, 1
        again = self.localizer.localize_detailed(frame, camera, _tight_prior(prior, loc.vehicle_position_ned[:2], sigma), ortho)
        timings = _sum_timings((loc.timings, again.timings))
        where = f"the refine landed {dist:.1f} m from the candidate ({m:.1f} σ); re-run centred there"
        second = again.result
        if not isinstance(second, AbsoluteFix):
            return _rejected(again, second.reason, f"{where}: {second.detail}", timings), 2
        d = second.position_ned - fix.position_ned
        m2 = mahalanobis(d, fix.cov_position + second.cov_position)
        if m2 > gate:
            return _rejected(again, RejectReason.IMPLAUSIBLE, f"{where}, the fix moved {np.linalg.norm(d):.1f} m "
                                                             f"({m2:.1f} σ of the two fixes, gate {gate} σ)", timings), 2
        if why := outside_gate(second.position_ned, second.cov_position, camera, prior, gate):
            return _rejected(again, RejectReason.IMPLAUSIBLE, why, timings), 2
        return dataclasses.replace(again, timings=timings), 2


def _tight_prior(prior: NavPrior, position_ne: np.ndarray, sigma: float) -> NavPrior:
    """The refine's prior: σ `sigma` horizontally at `position_ne`, the prior's attitude and height."""
    return NavPrior(np.r_[np.asarray(position_ne, float)[:2], prior.position_ned[2]], prior.attitude,
                    np.diag([sigma**2, sigma**2, prior.cov_position[2, 2]]), prior.heading_sigma_rad, prior.ground_down)


def _sum_timings(parts) -> dict[str, float]:
    """Stage timings of several localize calls added stage by stage."""
    out: dict[str, float] = {}
    for timings in parts:
        for k, v in timings.items():
            out[k] = out.get(k, 0.0) + v
    return out


def _rejected(loc: Localization, reason: RejectReason, detail: str, timings: dict[str, float]) -> Localization:
    """`loc` with its result replaced by a rejection (its matches and inliers kept) and `timings`."""
    r = loc.result
    return dataclasses.replace(loc, result=FixRejection(r.t, reason, detail, r.n_matches, r.n_inliers, dict(timings)),
                               timings=dict(timings))


def _int_at_least(v, lo: int, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ConfigError(f"{name}: expected an integer >= {lo}, got {v!r}")
    return int(v)


def search_frame_px(config: RelocalizerConfig, m) -> int:
    """The search frame's long side: the config's, else the matcher's (`Matcher.search_frame_px`;
    the base class's for an object without one)."""
    if config.search_frame_px is not None:
        return config.search_frame_px
    return _int_at_least(getattr(m, "search_frame_px", Matcher.search_frame_px), 32, f"{type(m).__name__}.search_frame_px")


def _search_pass(m) -> tuple:
    """The matcher's search pass and its point error (px): `search_match` where it has one (any
    object with `match` is a matcher to the Localizer), else `match` with no extra error."""
    err = getattr(m, "search_point_error_px", 0.0)
    if isinstance(err, bool) or not isinstance(err, (int, float)) or not math.isfinite(err) or err < 0:
        raise ConfigError(f"{type(m).__name__}.search_point_error_px: expected a non-negative number of pixels, got {err!r}")
    return getattr(m, "search_match", m.match), float(err)


# A tied place whose refine failed for these reasons was not looked at (so not ruled out).
_UNCHECKED = (RejectReason.OFF_MAP, RejectReason.MATCHER_ERROR)

# Trimmed windows are grown to whole multiples of this (LiteSAM matches whole 32 px blocks: a
# ragged edge would lose up to 31 px of real map).
TRIM_MULTIPLE_PX = 32


def _on_map_box(valid: np.ndarray, min_shape: tuple[int, int]) -> tuple[tuple[int, int], tuple[int, int]]:
    """Rows and columns [start, stop) of the window that hold map pixels, grown to at least
    `min_shape` (the search frame) and to a multiple of TRIM_MULTIPLE_PX, inside the window: a
    window on the map's edge is matched only where the map is (the rest is padding the matcher
    would still pay for; edge windows are ~1/3 of a search)."""
    out = []
    for axis, need in ((1, min_shape[0]), (0, min_shape[1])):
        idx = np.flatnonzero(valid.any(axis=axis))
        n = valid.shape[0 if axis == 1 else 1]
        lo, hi = (int(idx[0]), int(idx[-1]) + 1) if len(idx) else (0, n)
        size = min(n, -(-max(need, hi - lo) // TRIM_MULTIPLE_PX) * TRIM_MULTIPLE_PX)
        lo = max(0, min(lo - (size - (hi - lo)) // 2, n - size))
        out.append((lo, lo + size))
    return out[0], out[1]


def _similarity_inliers(pts_small: np.ndarray, pts_crop: np.ndarray, threshold_px: float,
                        min_inliers: int) -> tuple[np.ndarray, np.ndarray]:
    """Rotation + scale + translation frame -> window (as a 3x3) and its RANSAC inliers, for
    coarse search points: quantized to a cell of a ~128 px frame, they cannot resolve
    perspective, and a homography's 8 DOF then fit distorted consensus (an AVL frame whose true
    window had 48 homography inliers at scale 1.2 x 2.0, dropped, and no other candidate).
    Raises Reject."""
    a, mask = fit_similarity(pts_small, pts_crop, threshold_px)
    if a is None or int(mask.sum()) < min_inliers:
        raise Reject(RejectReason.TOO_FEW_INLIERS, "no similarity consensus among the search matches")
    return a, mask


def _merge(items: list, distance_m: float, where=lambda c: c.position_ne) -> list:
    """Non-maximum suppression over items best first: one near a better one (`where`: its north,
    east in m) is the same place."""
    kept: list = []
    for c in items:
        if all(np.linalg.norm(where(c) - where(k)) >= distance_m for k in kept):
            kept.append(c)
    return kept


def _alike(where: str, a_ne: np.ndarray, a_score: int, b_ne: np.ndarray, b_score: int, ratio: float) -> str:
    """The words of an AMBIGUOUS rejection: two places, how far apart, their inliers."""
    d = float(np.linalg.norm(np.asarray(a_ne) - np.asarray(b_ne)))
    return (f"{where}two places {d:.0f} m apart score alike: {a_score} inliers at N {a_ne[0]:.0f} E {a_ne[1]:.0f} m "
            f"and {b_score} at N {b_ne[0]:.0f} E {b_ne[1]:.0f} m (ambiguity_ratio {ratio})")


def _trim_to_ellipse(center: np.ndarray, half: np.ndarray, cov: np.ndarray, k: float,
                     sides: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """(centre, half sizes) of the bounding box of box ∩ {xᵀ cov⁻¹ x ≤ k²}, within the box:
    the part of a search core the prior's ±kσ ellipse covers. Conservative (the ellipse as a
    circumscribed `sides`-gon, ~1e-4 larger, clipped to the box in float64); the whole box when
    the prior is degenerate or the two do not overlap."""
    w, v = np.linalg.eigh(cov)
    if w.min() <= 1e-12 * max(w.max(), 1e-300):
        return center, half
    corners = center + half * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    if np.all(np.einsum("ij,jk,ik->i", corners, (v / w) @ v.T, corners) <= k * k):
        return center, half  # inside the ellipse (convex): nothing to cut; most cells of a large prior
    t = np.linspace(0.0, 2.0 * math.pi, sides, endpoint=False)
    p = np.c_[np.cos(t), np.sin(t)] * (k / math.cos(math.pi / sides)) * np.sqrt(w) @ v.T - center
    for axis in (0, 1):  # Sutherland-Hodgman against the box's four sides, box-centred
        for sign in (1.0, -1.0):
            p = _clip_half_plane(p, axis, sign, half[axis])
            if len(p) == 0:
                return center, half
    lo, hi = np.maximum(p.min(axis=0), -half), np.minimum(p.max(axis=0), half)
    return center + (lo + hi) / 2.0, (hi - lo) / 2.0


def _clip_half_plane(poly: np.ndarray, axis: int, sign: float, limit: float) -> np.ndarray:
    """The part of a closed polygon (N, 2) with sign * x[axis] <= limit: each vertex inside,
    then where its edge to the next vertex crosses the line (in order; vectorized, as the trim
    runs for every kept grid cell, thousands for a prior `max_windows` then refuses)."""
    d = sign * poly[:, axis] - limit  # <= 0 inside
    inside = d <= 0
    d_next, p_next = np.roll(d, -1), np.roll(poly, -1, axis=0)
    cross = inside != (d_next <= 0)
    t = d / np.where(cross, d - d_next, 1.0)
    seq = np.stack([poly, poly + (p_next - poly) * t[:, None]], axis=1).reshape(-1, 2)
    return seq[np.stack([inside, cross], axis=1).ravel()]


def _box_meets_ellipse(center: np.ndarray, half: np.ndarray, cov: np.ndarray, k: float) -> bool:
    """Does the axis-aligned box (centre, half sizes) meet the ellipse xᵀ cov⁻¹ x ≤ k² (centre 0)?
    Exact: in whitened coordinates the box is a parallelogram and the ellipse the disc of
    radius k; they meet iff the origin is inside the parallelogram or an edge is within k."""
    corners = center + half * np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float)
    if np.all(np.abs(center) <= half):
        return True
    w, v = np.linalg.eigh(cov)
    if w.min() <= 1e-12 * max(w.max(), 1e-300):  # degenerate prior: a segment; sample it
        t = np.linspace(-k, k, 201)[:, None] * np.sqrt(max(w.max(), 0.0)) * v[:, -1]
        return bool(np.any(np.all(np.abs(t - center) <= half, axis=1)))
    whiten = (v / np.sqrt(w)).T
    p = corners @ whiten.T
    for a, b in zip(p, np.roll(p, -1, axis=0)):
        ab = b - a
        t = np.clip(-(a @ ab) / max(ab @ ab, 1e-300), 0.0, 1.0)
        if np.linalg.norm(a + t * ab) <= k:
            return True
    return False
