"""Training and evaluation pairs cut from the shipped orthophotos, with homography ground truth.

Image 0 is a map crop exactly as the localizer cuts it (`OrthoMap.crop`: centre, heading, GSD,
size). Image 1 simulates the UAV frame: a pinhole camera above the same ground with a residual
heading error, a scale change (height), roll/pitch (perspective) and an offset, rendered
straight from the map pyramid with one cv2.warpPerspective (no double interpolation). Each
image then gets its own random camera effects from `sim.effects` (the one module of `sim`
that training may use) and is converted to gray, as the matcher sees it. `H` maps image-0
continuous pixels to image-1 continuous pixels (origin at the top-left pixel's corner).

Hold-out: the southern `holdout_fraction` of every map (by north coordinate) is never touched
by a training pair: the ground footprint of both images, grown by the resampling support of
the pyramid level they are read from, must lie north of the split. Validation/test pairs lie
entirely south of it. A split that cannot hold a crop of the requested size and GSD drops
that map from the split (`PairSampler.regions` says which maps remain).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import cv2
import numpy as np

from orthonav.matcher.training.config import DataConfig
from orthonav.nav.camera import to_cv_index
from orthonav.nav.errors import ConfigError, MapError
from orthonav.nav.orthomap import OrthoMap
from orthonav.sim.effects import EffectRanges, EffectsConfig, effects_preset, epoch_effects, epoch_strength, random_effects

SPLITS = ("train", "holdout")
SUPPORT_PX = 4.0  # resampling support of a pyramid level, in its pixels (pyrDown 5-tap + bilinear)


@dataclass(frozen=True)
class Pair:
    """One training/evaluation pair (uint8 gray images, bool validity masks, H: 0 -> 1). A mask is
    where the image shows the scene H describes: inside the view, and not changed by a preset
    (new content, moved relief), so supervision and scoring leave the rest out."""

    image0: np.ndarray
    image1: np.ndarray
    valid0: np.ndarray
    valid1: np.ndarray
    H: np.ndarray  # 3x3 float64, image-0 continuous pixels -> image-1 continuous pixels
    map_name: str
    gsd: float  # image-0 GSD, m/px
    footprint_ne: np.ndarray  # (8, 2): image-0 then image-1 corners on the ground, north/east m
    swapped: bool  # True when the warped (UAV) view is image 0


@dataclass(frozen=True)
class Region:
    """The part of a map one split may use: north in [north_lo, north_hi] (m), and the GSD
    range (m/px) at which a crop still fits in it."""

    ortho: OrthoMap
    north_lo: float
    north_hi: float
    gsd_lo: float
    gsd_hi: float

    @property
    def area_m2(self) -> float:
        _, _, e0, e1 = self.ortho.bounds_ne
        return (self.north_hi - self.north_lo) * (e1 - e0)


def holdout_split_north(ortho: OrthoMap, fraction: float) -> float:
    """North coordinate (m) below which the map is held out (the southern `fraction`)."""
    n0, n1, _, _ = ortho.bounds_ne
    return n0 + fraction * (n1 - n0)


def flight_homography(size: int, yaw: float, scale: float, roll: float, pitch: float,
                      shift: tuple[float, float], hfov_deg: float) -> np.ndarray:
    """H (image 0 -> image 1) of a pinhole camera viewing image 0's ground plane.

    Image 0 is an orthographic (nadir) view: its pixels are ground coordinates, x right, y down,
    z into the ground. The camera (focal from `hfov_deg`, principal point at the centre) is
    rotated by yaw about its optical axis, then pitched/rolled, and its centre ray meets the
    ground at image 0's centre + `shift` (px) at a range where one image-0 pixel spans `scale`
    image-1 pixels there."""
    s = float(size)
    f = (s / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    k = np.array([[f, 0.0, s / 2.0], [0.0, f, s / 2.0], [0.0, 0.0, 1.0]])
    cy, sy = math.cos(yaw), math.sin(yaw)
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cr, 0.0, sr], [0.0, 1.0, 0.0], [-sr, 0.0, cr]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])
    r = rx @ ry @ rz  # world -> camera
    axis = r.T @ np.array([0.0, 0.0, 1.0])  # optical axis in the world
    g = np.array([s / 2.0 + shift[0], s / 2.0 + shift[1], 0.0])
    c = g - (f / scale) * axis
    h = k @ r @ np.array([[1.0, 0.0, -c[0]], [0.0, 1.0, -c[1]], [0.0, 0.0, -c[2]]])
    return h / h[2, 2]


def warp_points(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(N, 2) points through a 3x3 homography (NaN where they map to infinity)."""
    p = np.c_[pts, np.ones(len(pts))] @ h.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / np.where(np.abs(p[:, 2:]) > 1e-12, p[:, 2:], np.nan)


def _corners(size: int) -> np.ndarray:
    return np.array([[0.0, 0.0], [size, 0.0], [size, size], [0.0, size]])


def _min_scale(h_1to0: np.ndarray, size: int) -> float:
    """Smallest local linear scale of the map 1 -> 0 over image 1's corners (sqrt |det J|)."""
    pts = _corners(size)
    p = np.c_[pts, np.ones(4)] @ h_1to0.T
    w = p[:, 2]
    # det of the Jacobian of a homography at x: det(H) / w(x)^3
    det = np.linalg.det(h_1to0) / w**3
    return float(np.sqrt(np.abs(det)).min())


def _valid_perspective(m: np.ndarray, lw: int, lh: int, size: int) -> np.ndarray:
    """Pixels of an output image whose centres map (through m, image -> level px) onto the level."""
    u = (np.arange(size) + 0.5)[None, :]
    v = (np.arange(size) + 0.5)[:, None]
    den = m[2, 0] * u + m[2, 1] * v + m[2, 2]
    ok = den > 1e-12
    den = np.where(ok, den, 1.0)
    x = (m[0, 0] * u + m[0, 1] * v + m[0, 2]) / den
    y = (m[1, 0] * u + m[1, 1] * v + m[1, 2]) / den
    return ok & (x >= 0) & (x <= lw) & (y >= 0) & (y <= lh)


def difficulty(step: int, cfg: DataConfig) -> float:
    """Curriculum difficulty in [0, 1] at a training step: curriculum_start at step 0, rising
    linearly to 1 at cfg.curriculum_steps (1 throughout when the curriculum is off).

    Why: from scratch, the coarse dual softmax collapses to uniform within ~200 steps on the
    full flight distribution (every token alike: the loss's easiest minimum, and a stationary
    point) and stays there for thousands of steps on a CPU budget; near-identical views reward
    distinct tokens from the first step."""
    if not isinstance(step, (int, np.integer)) or step < 0:
        raise ConfigError(f"curriculum difficulty: step must be a non-negative integer, got {step!r}")
    if cfg.curriculum_steps == 0:
        return 1.0
    t = min(1.0, float(step) / cfg.curriculum_steps)
    return cfg.curriculum_start + (1.0 - cfg.curriculum_start) * t


def eased_effects(ranges: EffectRanges, d: float) -> EffectRanges:
    """Effect ranges with every probability p_* scaled by difficulty d (strengths unchanged)."""
    return replace(ranges, **{f.name: getattr(ranges, f.name) * d for f in fields(ranges) if f.name.startswith("p_")})


def preset_draw(name: str, rng: np.random.Generator, difficulty: float = 1.0) -> EffectsConfig:
    """`data.effects1_preset` for one pair: an "epoch:S" preset at a strength uniform in
    [0, S x difficulty] (every gap up to S is seen), any other preset as it is."""
    strength = epoch_strength(name)
    if strength is None:
        return effects_preset(name)
    return epoch_effects(float(rng.uniform(0.0, strength * difficulty)))


def _appearance(rgb: np.ndarray, valid: np.ndarray, ranges: EffectRanges, rng: np.random.Generator,
                preset: EffectsConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """`preset`, then random sim effects on an RGB image, then gray (what the matcher sees;
    invalid pixels stay 0), and where the preset changed the scene itself (new content, moved
    relief: `EffectsConfig.apply_with_change`), which supervision must leave out."""
    changed = np.zeros(valid.shape, bool)
    if preset is not None and preset.active:
        rgb, changed = preset.apply_with_change(rgb, rng)
    fx = random_effects(rng, ranges)
    out = fx.apply(rgb, rng) if fx.active else rgb
    gray = cv2.cvtColor(out, cv2.COLOR_RGB2GRAY)
    gray[~valid] = 0
    return gray, changed


class PairSampler:
    """Draws pairs from the train or hold-out region of a set of maps (see module docstring)."""

    def __init__(self, maps: list[OrthoMap], cfg: DataConfig, split: str = "train") -> None:
        if split not in SPLITS:
            raise ConfigError(f"pair sampler split: expected one of {SPLITS}, got {split!r}")
        if not maps or not all(isinstance(m, OrthoMap) for m in maps):
            raise ConfigError("pair sampler maps: expected a non-empty list of OrthoMap")
        self.cfg, self.split = cfg, split
        self.ranges0, self.ranges1 = cfg.effects0.to_ranges(), cfg.effects1.to_ranges()
        self.regions: list[Region] = []
        self.dropped: dict[str, str] = {}
        for m in maps:
            region = self._region(m)
            if isinstance(region, str):
                self.dropped[m.name] = region
            else:
                self.regions.append(region)
        if not self.regions:
            raise ConfigError(f"no map can hold a {cfg.size} px crop at GSD >= {cfg.gsd_range[0]} m/px in the "
                              f"{split} region: {self.dropped}")
        area = np.array([r.area_m2 for r in self.regions])
        self._weights = area / area.sum()

    def _region(self, m: OrthoMap) -> Region | str:
        cfg = self.cfg
        n0, n1, _, _ = m.bounds_ne
        split = holdout_split_north(m, cfg.holdout_fraction)
        lo, hi = (split, n1) if self.split == "train" else (n0, split)
        # image 0 fits at any heading: its diagonal (plus support) spans at most the region height.
        gsd_lo = max(cfg.gsd_range[0], m.gsd)
        gsd_hi = min(cfg.gsd_range[1], (hi - lo) / (cfg.size * math.sqrt(2.0) * 1.1))
        if gsd_hi < gsd_lo:
            return (f"the {self.split} strip is {hi - lo:.0f} m tall: a {cfg.size} px crop needs GSD <= {gsd_hi:.2f} m/px, "
                    f"below the minimum {gsd_lo:.2f}")
        return Region(m, lo, hi, gsd_lo, gsd_hi)

    # -- drawing ----------------------------------------------------------------------------
    def sample(self, rng: np.random.Generator, difficulty: float = 1.0) -> Pair:
        """One pair; draws are repeated (up to cfg.max_tries) until the pair fits its region
        and at least cfg.min_overlap of image 0's cells see valid image-1 content.
        `difficulty` in [0, 1] scales heading error, tilt, log scale range and effect
        probabilities (the curriculum); the random draws are the same at any difficulty."""
        if not isinstance(rng, np.random.Generator):
            raise ConfigError(f"PairSampler.sample: expected a numpy Generator, got {type(rng).__name__}")
        if not isinstance(difficulty, (int, float)) or not 0.0 <= difficulty <= 1.0:
            raise ConfigError(f"PairSampler.sample: difficulty must be in [0, 1], got {difficulty!r}")
        d = float(difficulty)
        geo, fx0, fx1 = (np.random.default_rng(int(s)) for s in rng.integers(0, 2**63, size=3))
        ranges0, ranges1 = eased_effects(self.ranges0, d), eased_effects(self.ranges1, d)
        last = ""
        for _ in range(self.cfg.max_tries):
            pair = self._try(geo, fx0, fx1, d, ranges0, ranges1)
            if isinstance(pair, Pair):
                return pair
            last = pair
        raise MapError(f"no valid {self.split} pair in {self.cfg.max_tries} draws (last: {last}); "
                       "lower data.min_overlap / max_shift or raise data.max_tries")

    def _try(self, geo: np.random.Generator, fx0: np.random.Generator, fx1: np.random.Generator, d: float,
             ranges0: EffectRanges, ranges1: EffectRanges) -> Pair | str:
        cfg, size = self.cfg, self.cfg.size
        region = self.regions[int(geo.choice(len(self.regions), p=self._weights))]
        m = region.ortho
        u = geo.random(9)
        gsd = float(math.exp(math.log(region.gsd_lo) + u[0] * (math.log(region.gsd_hi) - math.log(region.gsd_lo))))
        heading = 2.0 * math.pi * u[1]
        yaw = d * math.radians(cfg.heading_error_deg) * (2.0 * u[2] - 1.0)
        lo_s, hi_s = (d * math.log(v) for v in cfg.scale_range)
        scale = math.exp(lo_s + u[3] * (hi_s - lo_s))
        roll, pitch = (d * math.radians(cfg.tilt_deg) * (2.0 * x - 1.0) for x in u[4:6])
        shift = (cfg.max_shift * size * (2.0 * u[6] - 1.0), cfg.max_shift * size * (2.0 * u[7] - 1.0))
        h01 = flight_homography(size, yaw, scale, roll, pitch, shift, cfg.hfov_deg)
        h10 = np.linalg.inv(h01)

        # Centre: image 0 inside the region (north) and on the map (east).
        half = 0.5 * size * gsd * math.sqrt(2.0)
        _, _, e0, e1 = m.bounds_ne
        c_n = region.north_lo + half + u[8] * max(region.north_hi - region.north_lo - 2 * half, 0.0)
        c_e = e0 + half + geo.random() * max(e1 - e0 - 2 * half, 0.0)
        crop_to_ne = m.crop_transform((c_n, c_e), heading, gsd, (size, size))
        foot0 = warp_points(crop_to_ne, _corners(size))
        img1_to_ne = crop_to_ne @ h10
        foot1 = warp_points(img1_to_ne, _corners(size))
        if not np.all(np.isfinite(foot1)):
            return "image 1 sees the horizon"
        level0 = m.level_for_gsd(gsd)
        level1 = m.level_for_gsd(gsd * _min_scale(h10, size))
        margin = SUPPORT_PX * m.level_gsd(max(level0, level1))
        if not self._inside(region, foot0, margin) or not self._inside(region, foot1, margin):
            return "footprint leaves the region"

        crop = m.crop((c_n, c_e), heading, gsd, (size, size), gray=False)
        i2l = m.level_transform(level1) @ m.ne_to_pixel @ img1_to_ne
        i2l = i2l / np.linalg.norm(i2l[2])
        src = m.levels[level1]
        rgb1 = cv2.warpPerspective(src, to_cv_index(i2l), (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                   borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        valid1 = _valid_perspective(i2l, src.shape[1], src.shape[0], size)
        valid0 = crop.valid
        if _overlap(h01, valid0, valid1, size) < cfg.min_overlap:
            return "too little overlap"
        img0, _ = _appearance(crop.image, valid0, ranges0, fx0)
        preset = preset_draw(cfg.effects1_preset, fx1, d) if cfg.effects1_preset else None
        img1, changed1 = _appearance(rgb1, valid1, ranges1, fx1, preset)
        valid1 = valid1 & ~changed1  # the pixels exist, but no longer show what the geometry says: not supervised
        swapped = bool(geo.random() < cfg.swap_prob)
        foot = np.vstack([foot0, foot1])
        if swapped:
            return Pair(img1, img0, valid1, valid0, h10 / h10[2, 2], m.name, gsd, foot, True)
        return Pair(img0, img1, valid0, valid1, h01, m.name, gsd, foot, False)

    def _inside(self, region: Region, foot: np.ndarray, margin: float) -> bool:
        n = foot[:, 0]
        if self.split == "train":  # must stay north of the hold-out strip; other sides are map edges
            return bool(n.min() >= region.north_lo + margin)
        return bool(n.max() <= region.north_hi - margin)

    def batch(self, rng: np.random.Generator, n: int, difficulty: float = 1.0) -> list[Pair]:
        """`n` pairs, each from its own child stream of `rng` (item k never depends on n)."""
        seeds = rng.integers(0, 2**63, size=n)
        return [self.sample(np.random.default_rng(int(s)), difficulty) for s in seeds]


def _overlap(h01: np.ndarray, valid0: np.ndarray, valid1: np.ndarray, size: int, stride: int = 8) -> float:
    """Share of image-0 coarse cells whose centre is valid and lands on valid image-1 pixels."""
    c = (np.arange(size // stride) + 0.5) * stride
    xx, yy = np.meshgrid(c, c)
    p0 = np.c_[xx.ravel(), yy.ravel()]
    p1 = warp_points(h01, p0)
    ok = np.all(np.isfinite(p1), axis=1)
    col = np.floor(np.where(ok, p1[:, 0], -1)).astype(int)
    row = np.floor(np.where(ok, p1[:, 1], -1)).astype(int)
    ok &= (col >= 0) & (col < size) & (row >= 0) & (row < size)
    ok[ok] &= valid1[row[ok], col[ok]]
    ok &= valid0[(p0[:, 1]).astype(int), (p0[:, 0]).astype(int)]
    return float(ok.mean())


def load_maps(names: list[str]) -> list[OrthoMap]:
    """The maps a config names (all shipped maps when the list is empty)."""
    from orthonav.nav.maps import load_map, shipped_maps

    return [load_map(n) for n in (names or shipped_maps())]


def pairs_to_batch(pairs: list[Pair]):
    """Stack pairs into the model's training batch: image0/image1 (B, 1, S, S) float in [0, 1],
    valid0/valid1 (B, S, S) bool, H_0to1 (B, 3, 3) float64 (torch tensors, CPU)."""
    import torch

    def stack(name: str) -> np.ndarray:
        return np.stack([getattr(p, name) for p in pairs])

    return {
        "image0": torch.from_numpy(stack("image0")).unsqueeze(1).float().div_(255.0),
        "image1": torch.from_numpy(stack("image1")).unsqueeze(1).float().div_(255.0),
        "valid0": torch.from_numpy(stack("valid0")),
        "valid1": torch.from_numpy(stack("valid1")),
        "H_0to1": torch.from_numpy(stack("H")),
    }
