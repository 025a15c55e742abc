"""The simulated camera: renders what a body-mounted pinhole camera sees of the orthophoto.

Flat ground (maps without a DEM, or `terrain="flat"`): the ground plane down = d maps to the
image by a homography (`nav.camera.ground_to_image`); composed with the map's NE -> pixel
affine and the pyramid level's pixel mapping it gives one 3x3 image -> level-pixel matrix,
and cv2.warpPerspective renders the frame in one call.
With a DEM: each pixel's ray is intersected with the terrain (fixed-point iterations ray <->
DEM height, on a coarse pixel grid, bilinearly upsampled) and cv2.remap samples the ortho.
The DEM is resampled once onto a north/east grid so that each iteration is a cheap lookup.

The level is the coarsest pyramid level not coarser than the finest ground sample distance
in the footprint (no blur anywhere, least work). Pixels whose ground point is off the map
(or whose ray misses the ground) are 0 in the image and False in `CameraFrame.valid`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from orthonav.nav.camera import CameraPose, PinholeCamera, camera_pose, ground_to_image, image_to_ground, to_cv_index
from orthonav.nav.errors import ConfigError, MapError
from orthonav.nav.messages import CameraFrame, TruthState
from orthonav.nav.orthomap import OrthoMap
from orthonav.nav.rng import rng_for
from orthonav.nav.validate import as_vector, positive
from orthonav.sim.effects import EffectsConfig
from orthonav.sim.sensors import SampleClock

TERRAIN_MODES = ("auto", "flat", "dem")


@dataclass(frozen=True)
class CameraConfig:
    """How frames are rendered. `terrain`: "auto" (DEM when the map has one), "flat" (the
    plane at the terrain height under the camera), or "dem". `dem_grid_step_px`: spacing of
    the ray-casting grid (1 = every pixel). `dem_cache_gsd_m`: spacing of the north/east DEM
    resampling used for the ray casts."""

    rate_hz: float = 1.0
    gray: bool = False
    terrain: str = "auto"
    dem_grid_step_px: int = 8
    dem_iterations: int = 8
    dem_tolerance_m: float = 1e-3
    dem_cache_gsd_m: float = 1.0
    effects: EffectsConfig = field(default_factory=EffectsConfig)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rate_hz", positive(self.rate_hz, "camera.rate_hz", ConfigError))
        if self.terrain not in TERRAIN_MODES:
            raise ConfigError(f"camera.terrain: expected one of {TERRAIN_MODES}, got {self.terrain!r}")
        for name, lo, hi in (("dem_grid_step_px", 1, 64), ("dem_iterations", 1, 100)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not lo <= v <= hi:
                raise ConfigError(f"camera.{name}: expected an integer in [{lo}, {hi}], got {v!r}")
        positive(self.dem_tolerance_m, "camera.dem_tolerance_m", ConfigError)
        positive(self.dem_cache_gsd_m, "camera.dem_cache_gsd_m", ConfigError)
        if not isinstance(self.effects, EffectsConfig):
            raise ConfigError(f"camera.effects: expected an EffectsConfig, got {type(self.effects).__name__}")


@dataclass(frozen=True)
class Rendered:
    """A rendered frame and how it was made. `image_to_level` (flat only) maps image
    continuous pixels to continuous pixels of pyramid `level`; `ground_to_image` (flat only)
    maps (north, east, 1) on the plane down = `ground_down` to image pixels. For DEM renders
    `level_xy` holds each pixel's level-pixel sample position (HxWx2, continuous)."""

    frame: CameraFrame
    pose: CameraPose
    level: int
    gsd: float
    terrain: str
    ground_down: float | None = None
    ground_to_image: np.ndarray | None = None
    image_to_level: np.ndarray | None = None
    level_xy: np.ndarray | None = None


class _NeDemGrid:
    """The map's DEM resampled onto the pixel grid of a map pyramid level (a north/east grid),
    so ray casting needs only an affine transform and a bilinear lookup per iteration."""

    def __init__(self, ortho: OrthoMap, gsd_m: float) -> None:
        level = ortho.level_for_gsd(max(gsd_m, ortho.gsd))
        h, w = ortho.levels[level].shape[:2]
        self.ne_to_grid = ortho.level_transform(level) @ ortho.ne_to_pixel  # NE -> grid continuous px
        grid_to_ne = np.linalg.inv(self.ne_to_grid)
        # Pad one cell so lookups near the map edge interpolate instead of clamping.
        cols, rows = np.meshgrid(np.arange(-1, w + 1) + 0.5, np.arange(-1, h + 1) + 0.5)
        n = grid_to_ne[0, 0] * cols + grid_to_ne[0, 1] * rows + grid_to_ne[0, 2]
        e = grid_to_ne[1, 0] * cols + grid_to_ne[1, 1] * rows + grid_to_ne[1, 2]
        self.down = ortho.ground_down(n, e).astype(np.float32)

    def lookup(self, north: np.ndarray, east: np.ndarray) -> np.ndarray:
        a = self.ne_to_grid
        # continuous px -> index into the padded grid (centre of cell 0 at index 1)
        x = (a[0, 0] * north + a[0, 1] * east + a[0, 2] + 0.5).astype(np.float32)
        y = (a[1, 0] * north + a[1, 1] * east + a[1, 2] + 0.5).astype(np.float32)
        return cv2.remap(self.down, x, y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)


class CameraRenderer:
    """Renders `CameraFrame`s from an `OrthoMap` for a camera on the vehicle. Also a scheduled
    sensor (`clock`, `sample(truth)`) so a `SensorSuite` can run it at `config.rate_hz`."""

    def __init__(
        self,
        ortho: OrthoMap,
        camera: PinholeCamera | None = None,
        config: CameraConfig | None = None,
        seed: int = 0,
        name: str = "camera",
    ) -> None:
        if not isinstance(ortho, OrthoMap):
            raise ConfigError(f"{name}: expected an OrthoMap, got {type(ortho).__name__}")
        self.map = ortho
        self.camera = camera if camera is not None else PinholeCamera()
        self.config = config if config is not None else CameraConfig()
        if not isinstance(self.camera, PinholeCamera) or not isinstance(self.config, CameraConfig):
            raise ConfigError(f"{name}: expected a PinholeCamera and a CameraConfig")
        if self.config.terrain == "dem" and not ortho.has_dem:
            raise ConfigError(f"camera.terrain: 'dem' needs a map with a DEM; map {ortho.name!r} has none")
        self.terrain = "dem" if self.config.terrain == "dem" or (self.config.terrain == "auto" and ortho.has_dem) else "flat"
        self.name = name
        self.clock = SampleClock(self.config.rate_hz, name)
        self._effects_rng = rng_for(seed, f"{name}.effects")
        self._frames = 0
        self.last: Rendered | None = None
        w, h = self.camera.width, self.camera.height
        self._corners = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
        self._dem = _NeDemGrid(ortho, self.config.dem_cache_gsd_m) if self.terrain == "dem" or ortho.has_dem else None
        if self.terrain == "dem":
            self._setup_ray_grid()

    # -- scheduled sensor ------------------------------------------------------------------
    def sample(self, truth: TruthState) -> CameraFrame:
        t = self.clock.take(truth.t)
        return self.render(truth.position_ned, truth.attitude, t).frame

    # -- rendering -------------------------------------------------------------------------
    def render(self, position_ned, attitude, t: float = 0.0) -> Rendered:
        """Render the view from a vehicle at `position_ned` with body->NED quaternion `attitude`."""
        pos = as_vector(position_ned, 3, f"{self.name}.position_ned", ConfigError)
        att = as_vector(attitude, 4, f"{self.name}.attitude", ConfigError)
        pose = camera_pose(self.camera, pos, att / np.linalg.norm(att))
        below = self._ground_down_at(pose.position_ned[:2])
        if pose.position_ned[2] >= below:
            raise MapError(f"{self.name}: camera at down={pose.position_ned[2]:.2f} m is not above the terrain (down={below:.2f} m)")
        result = self._render_dem(pose, t) if self.terrain == "dem" else self._render_flat(pose, t, below)
        self.last = result
        return result

    def _ground_down_at(self, ne: np.ndarray) -> float:
        if self._dem is None:
            return float(self.map.ground_down(ne[0], ne[1]))
        return float(self._dem.lookup(np.array([[ne[0]]]), np.array([[ne[1]]]))[0, 0])

    def _level_for(self, pose: CameraPose, ground_down: float) -> tuple[int, float]:
        """Finest GSD (sqrt of the ground area of one pixel) over a 3x3 grid of the image."""
        w, h = self.camera.width, self.camera.height
        uu, vv = np.meshgrid([0.5, w / 2.0, w - 0.5], [0.5, h / 2.0, h - 0.5])
        p = np.c_[uu.ravel(), vv.ravel()]
        g0 = image_to_ground(self.camera, pose, p, ground_down)
        gx = image_to_ground(self.camera, pose, p + [1.0, 0.0], ground_down) - g0
        gy = image_to_ground(self.camera, pose, p + [0.0, 1.0], ground_down) - g0
        area = np.abs(gx[:, 0] * gy[:, 1] - gx[:, 1] * gy[:, 0])
        area = area[np.isfinite(area) & (area > 0)]
        gsd = float(np.sqrt(area.min())) if len(area) else self.map.gsd
        return self.map.level_for_gsd(gsd), gsd

    def _source(self, level: int) -> np.ndarray:
        return self.map.gray(level) if self.config.gray else self.map.levels[level]

    def _finish(self, image: np.ndarray, valid: np.ndarray, t: float) -> CameraFrame:
        if self.config.effects.active:
            image = self.config.effects.apply(image, self._effects_rng)
        if not valid.all():
            image[~valid] = 0
        frame = CameraFrame(t, image, self._frames, valid)
        self._frames += 1
        return frame

    def _render_flat(self, pose: CameraPose, t: float, ground_down: float) -> Rendered:
        w, h = self.camera.width, self.camera.height
        level, gsd = self._level_for(pose, ground_down)
        g2i = ground_to_image(self.camera, pose, ground_down)
        i2l = self.map.level_transform(level) @ self.map.ne_to_pixel @ np.linalg.inv(g2i)
        # Positive rescale only: w = i2l[2] @ (u, v, 1) stays > 0 exactly for rays that hit the ground.
        i2l = i2l / np.linalg.norm(i2l[2])
        src = self._source(level)
        image = cv2.warpPerspective(
            src, to_cv_index(i2l), (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT, borderValue=0
        )
        valid = self._flat_valid(i2l, src.shape[1], src.shape[0])
        frame = self._finish(image, valid, t)
        return Rendered(frame, pose, level, gsd, "flat", ground_down, g2i, i2l)

    def _flat_valid(self, i2l: np.ndarray, lw: int, lh: int) -> np.ndarray:
        """Pixels whose ray hits the ground on the map. If the four image corners do, so does
        every pixel (the footprint of a convex image under a projective map is convex)."""
        w, h = self.camera.width, self.camera.height
        c = np.c_[self._corners, np.ones(4)] @ i2l.T
        if np.all(c[:, 2] > 1e-12):
            x, y = c[:, 0] / c[:, 2], c[:, 1] / c[:, 2]
            if np.all((x >= 0) & (x <= lw) & (y >= 0) & (y <= lh)):
                return np.ones((h, w), bool)
        u = (np.arange(w) + 0.5)[None, :]
        v = (np.arange(h) + 0.5)[:, None]
        den = i2l[2, 0] * u + i2l[2, 1] * v + i2l[2, 2]
        x = (i2l[0, 0] * u + i2l[0, 1] * v + i2l[0, 2]) / np.where(den > 1e-12, den, np.nan)
        y = (i2l[1, 0] * u + i2l[1, 1] * v + i2l[1, 2]) / np.where(den > 1e-12, den, np.nan)
        return (x >= 0) & (x <= lw) & (y >= 0) & (y <= lh)

    # -- DEM -------------------------------------------------------------------------------
    def _setup_ray_grid(self) -> None:
        """Grid pixels at step*(i + 0.5) - step, one cell beyond each image edge, so that
        cv2.resize by `step` (pixel-centre aligned) interpolates every image pixel."""
        s = self.config.dem_grid_step_px
        w, h = self.camera.width, self.camera.height
        self._gw, self._gh = -(-w // s) + 2, -(-h // s) + 2
        u = s * (np.arange(self._gw) + 0.5) - s
        v = s * (np.arange(self._gh) + 0.5) - s
        uu, vv = np.meshgrid(u, v)
        self._rays_cam = np.stack([uu, vv, np.ones_like(uu)], axis=-1) @ np.linalg.inv(self.camera.K).T

    def _render_dem(self, pose: CameraPose, t: float) -> Rendered:
        cfg, s = self.config, self.config.dem_grid_step_px
        w, h = self.camera.width, self.camera.height
        p = pose.position_ned
        rays = self._rays_cam @ pose.r_cam_ned  # (gh, gw, 3) NED directions
        dz = rays[..., 2]
        hits = dz > 1e-9
        if not hits.any():
            raise MapError(f"{self.name}: no pixel ray points below the horizon; cannot render the ground")
        dz = np.where(hits, dz, np.nan)
        down = np.full(dz.shape, self._ground_down_at(p[:2]))
        for _ in range(cfg.dem_iterations):
            scale = (down - p[2]) / dz
            n, e = p[0] + scale * rays[..., 0], p[1] + scale * rays[..., 1]
            new = self._dem.lookup(np.nan_to_num(n), np.nan_to_num(e))
            done = np.nanmax(np.abs(new - down)) < cfg.dem_tolerance_m
            down = new
            if done:
                break
        scale = (down - p[2]) / dz
        n, e = p[0] + scale * rays[..., 0], p[1] + scale * rays[..., 1]
        hits &= scale > 0
        # Level from the GSD at the mean terrain of the footprint.
        mean_down = float(np.nanmean(np.where(hits, down, np.nan)))
        level, gsd = self._level_for(pose, mean_down)
        a = self.map.level_transform(level) @ self.map.ne_to_pixel
        gx = a[0, 0] * n + a[0, 1] * e + a[0, 2]
        gy = a[1, 0] * n + a[1, 1] * e + a[1, 2]
        src = self._source(level)
        lh, lw = src.shape[:2]
        # Index convention for cv2 (pixel centres at integers); the shift commutes with resizing.
        grid = np.stack([gx - 0.5, gy - 0.5], axis=-1).astype(np.float32)
        inside = hits & (grid[..., 0] >= -0.5) & (grid[..., 0] <= lw - 0.5) & (grid[..., 1] >= -0.5) & (grid[..., 1] <= lh - 0.5)
        grid[~hits] = np.nan
        full = cv2.resize(grid, (self._gw * s, self._gh * s), interpolation=cv2.INTER_LINEAR)[s : s + h, s : s + w]
        mx, my = full[..., 0], full[..., 1]
        if inside.all():
            # Bilinear interpolation stays inside the hull of its grid points: all pixels on the map.
            valid = np.ones((h, w), bool)
        else:
            valid = (mx >= -0.5) & (mx <= lw - 0.5) & (my >= -0.5) & (my <= lh - 0.5)  # NaN compares False
            if not hits.all():
                full = np.nan_to_num(full, nan=-1e4)
        # One two-channel map: faster than separate x/y maps (no strided copies).
        image = cv2.remap(src, full, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        frame = self._finish(image, valid, t)
        return Rendered(frame, pose, level, gsd, "dem", level_xy=full + np.float32(0.5))
