"""The georeferenced map: an orthophoto (and optional DEM) in the scenario's local NED frame.

Both the renderer (sim) and the localizer (matcher) read it, so it lives in `nav`.
Opening reads the whole raster once and builds an image pyramid (level k has GSD base·2^k);
maps are a few thousand pixels a side, so everything after opening is pure numpy/OpenCV.

Geometry: over a map of a few km the projected CRS -> local NED mapping is affine to
millimetres, so the map keeps one fitted affine `pixel_to_ne` (level-0 continuous pixels ->
north, east) and reports the fit's worst residual (`affine_residual_m`). Ground heights are
metres above the WGS84 ellipsoid.
"""

from __future__ import annotations

import copy
import math
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import rasterio
import rasterio.crs
import rasterio.errors
from rasterio.errors import NotGeoreferencedWarning, RasterioIOError

from orthonav.nav.camera import to_cv_index
from orthonav.nav.errors import MapError
from orthonav.nav.geo import LocalFrame, crs_to_wgs84, wgs84_to_crs
from orthonav.nav.validate import as_vector, positive


@dataclass(frozen=True)
class Crop:
    """A map crop: `image` (HxW uint8 gray, or HxWx3 RGB), `pixel_to_ne` (3x3, crop continuous
    pixels -> north/east metres) and `valid` (HxW bool, False off the map)."""

    image: np.ndarray
    pixel_to_ne: np.ndarray
    valid: np.ndarray
    gsd: float
    level: int


def _affine_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, float]:
    """Least-squares 2-D affine src->dst as a 3x3 matrix, and the max residual."""
    a = np.c_[src, np.ones(len(src))]
    coef, *_ = np.linalg.lstsq(a, dst, rcond=None)
    m = np.eye(3)
    m[:2, :] = coef.T
    resid = np.max(np.linalg.norm(a @ coef - dst, axis=1))
    return m, float(resid)


def _read_raster(path: Path, what: str, crs: str | None = None):
    if not path.exists():
        raise MapError(f"{what} file not found: {path}")
    if path.is_dir():
        raise MapError(f"{path}: is a folder; expected the {what} as a file (a GeoTIFF, or an image with a world file)")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", NotGeoreferencedWarning)
            ds = rasterio.open(path)
    except NotGeoreferencedWarning:
        raise MapError(f"{path}: {what} is not georeferenced (no CRS/transform in the file, no world file or .aux.xml)") from None
    except RasterioIOError as exc:
        raise MapError(f"{path}: cannot read {what}: {exc}") from None
    with ds:
        if ds.transform.is_identity:
            raise MapError(f"{path}: {what} is not georeferenced (identity transform; no world file or .aux.xml found)")
        file_crs = ds.crs
        if file_crs is None and crs is None:
            raise MapError(f"{path}: {what} has a geotransform but no CRS (a world file alone carries none): pass crs='EPSG:...'")
        try:
            the_crs = rasterio.crs.CRS.from_user_input(crs) if crs is not None else file_crs
        except rasterio.errors.CRSError as exc:
            raise MapError(f"{path}: crs {crs!r} is not a valid CRS: {exc}") from None
        if not the_crs.is_projected:
            raise MapError(f"{path}: {what} CRS {the_crs} is geographic; orthonav needs a projected CRS in metres (reproject with gdalwarp)")
        if abs(ds.transform.b) > 1e-9 or abs(ds.transform.d) > 1e-9:
            raise MapError(f"{path}: rotated geotransforms are not supported (transform={tuple(ds.transform)[:6]})")
        try:
            data = ds.read()
        except rasterio.errors.RasterioError as exc:  # the header opened, the pixels did not: truncated or corrupt
            raise MapError(f"{path}: cannot read the {what}'s pixels (truncated or corrupt file?): {exc}") from None
        return data, the_crs.to_wkt(), ds.transform, ds.nodata


MIN_MAP_PX = 64  # the smallest side a map may have (LiteSAM's smallest input)


class OrthoMap:
    """An orthophoto in a local NED frame, with optional DEM and an image pyramid."""

    def __init__(
        self,
        path: str | Path,
        *,
        origin: LocalFrame | None = None,
        terrain_height_m: float = 0.0,
        dem_path: str | Path | None = None,
        dem_offset_m: float = 0.0,
        name: str | None = None,
        crs: str | None = None,
    ) -> None:
        self.path = Path(path)
        self.name = name or self.path.stem
        data, self.crs_wkt, self.transform, _ = _read_raster(self.path, "orthophoto", crs)
        if data.dtype != np.uint8 or data.shape[0] not in (1, 3, 4):
            raise MapError(f"{self.path}: expected an 8-bit RGB or grayscale orthophoto, got {data.shape[0]} bands of {data.dtype}")
        if min(data.shape[1:]) < MIN_MAP_PX:
            raise MapError(f"{self.path}: a {data.shape[2]} x {data.shape[1]} px raster is too small to be a map "
                           f"(at least {MIN_MAP_PX} px a side: the matchers' smallest input)")
        rgb = np.ascontiguousarray(np.moveaxis(data[:3], 0, -1)) if data.shape[0] >= 3 else np.repeat(data[0][..., None], 3, axis=2)
        self.height_px, self.width_px = rgb.shape[:2]
        self.terrain_height_m = float(terrain_height_m)

        # Map centre as the default origin.
        cx, cy = self.transform @ (self.width_px / 2.0, self.height_px / 2.0)
        lat_c, lon_c = crs_to_wgs84(self.crs_wkt, cx, cy)
        self._dem = None
        if dem_path is not None:
            self._dem = _Dem(Path(dem_path), self.crs_wkt, dem_offset_m)
        if origin is None:
            h0 = self._dem.height_at_crs(np.array([cx]), np.array([cy]))[0] if self._dem else self.terrain_height_m
            origin = LocalFrame(float(lat_c), float(lon_c), float(h0))
        self.frame = origin

        # Fit level-0 pixel -> NE on a grid (plus its inverse).
        g = np.linspace(0.0, 1.0, 9)
        uu, vv = np.meshgrid(g * self.width_px, g * self.height_px)
        pix = np.c_[uu.ravel(), vv.ravel()]
        x, y = self.transform @ (pix[:, 0], pix[:, 1])
        lat, lon = crs_to_wgs84(self.crs_wkt, x, y)
        ned = self.frame.geodetic_to_ned(lat, lon, np.full_like(lat, self.frame.h0_m))
        self.pixel_to_ne, self.affine_residual_m = _affine_fit(pix, ned[:, :2])
        self.ne_to_pixel = np.linalg.inv(self.pixel_to_ne)
        self.gsd = float(math.sqrt(abs(np.linalg.det(self.pixel_to_ne[:2, :2]))))

        self.levels: list[np.ndarray] = _pyramid(rgb)
        self._gray: dict[int, np.ndarray] = {}

    # -- construction helpers --------------------------------------------------------------
    @classmethod
    def open(cls, path: str | Path, **kwargs) -> OrthoMap:
        return cls(path, **kwargs)

    def with_image(self, rgb: np.ndarray) -> OrthoMap:
        """The same georeferenced map with other pixels (a second epoch, or a test marker drawn
        into a copy): `rgb` must have the level-0 shape; the pyramid is rebuilt."""
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.shape != self.levels[0].shape:
            raise MapError(f"with_image.rgb: expected uint8 {self.levels[0].shape}, got {rgb.dtype} {rgb.shape}")
        other = copy.copy(self)
        other.levels = _pyramid(np.ascontiguousarray(rgb))
        other._gray = {}
        return other

    def on_terrain_of(self, other: OrthoMap) -> OrthoMap:
        """This raster on `other`'s terrain (its DEM, or its flat height): a second raster of
        the same area (another epoch or sensor) rendered with the ground the navigation map
        has, so only the pixels differ. Open it in `other`'s frame (origin=other.frame)."""
        out = copy.copy(self)
        out._dem, out.terrain_height_m = other._dem, other.terrain_height_m
        return out

    # -- queries ---------------------------------------------------------------------------
    @property
    def rgb(self) -> np.ndarray:
        return self.levels[0]

    def gray(self, level: int = 0) -> np.ndarray:
        if level not in self._gray:
            self._gray[level] = cv2.cvtColor(self.levels[level], cv2.COLOR_RGB2GRAY)
        return self._gray[level]

    def level_gsd(self, level: int) -> float:
        return self.gsd * 2.0**level

    def level_transform(self, level: int) -> np.ndarray:
        """3x3 level-0 continuous pixels -> continuous pixels of pyramid `level`.

        cv2.pyrDown keeps the even samples: level-k pixel i is centred on level-0 pixel 2^k·i
        (index convention), so x_k = (x_0 + (2^k - 1)/2) / 2^k; plain x_0 / 2^k is off by up to
        half a level-0 pixel."""
        if not 0 <= level < len(self.levels):
            raise MapError(f"level: expected a pyramid level in [0, {len(self.levels) - 1}], got {level}")
        s = 2.0**level
        return np.array([[1.0 / s, 0.0, (s - 1.0) / (2.0 * s)], [0.0, 1.0 / s, (s - 1.0) / (2.0 * s)], [0.0, 0.0, 1.0]])

    def level_for_gsd(self, gsd: float) -> int:
        """The coarsest pyramid level whose GSD is not coarser than `gsd` (no aliasing, least work)."""
        gsd = positive(gsd, "gsd", MapError)
        level = 0
        while level + 1 < len(self.levels) and self.level_gsd(level + 1) <= gsd * 1.0001:
            level += 1
        return level

    def ne_to_px(self, ne: np.ndarray) -> np.ndarray:
        """(N, 2) north/east -> level-0 continuous pixels (col, row)."""
        ne = np.atleast_2d(np.asarray(ne, float))
        return ne @ self.ne_to_pixel[:2, :2].T + self.ne_to_pixel[:2, 2]

    def px_to_ne(self, px: np.ndarray) -> np.ndarray:
        px = np.atleast_2d(np.asarray(px, float))
        return px @ self.pixel_to_ne[:2, :2].T + self.pixel_to_ne[:2, 2]

    def contains(self, north, east) -> np.ndarray | bool:
        """Is the ground point (north, east) on the map?"""
        n, e = np.broadcast_arrays(np.asarray(north, float), np.asarray(east, float))
        px = self.ne_to_px(np.c_[n.ravel(), e.ravel()])
        inside = (px[:, 0] >= 0) & (px[:, 0] <= self.width_px) & (px[:, 1] >= 0) & (px[:, 1] <= self.height_px)
        return bool(inside[0]) if n.ndim == 0 else inside.reshape(n.shape)

    @property
    def corners_ne(self) -> np.ndarray:
        """(4, 2) north/east of the map corners: top-left, top-right, bottom-right, bottom-left."""
        w, h = self.width_px, self.height_px
        return self.px_to_ne(np.array([[0, 0], [w, 0], [w, h], [0, h]], float))

    @property
    def bounds_ne(self) -> tuple[float, float, float, float]:
        """(north_min, north_max, east_min, east_max) of the map's corners."""
        c = self.corners_ne
        return float(c[:, 0].min()), float(c[:, 0].max()), float(c[:, 1].min()), float(c[:, 1].max())

    def ground_height(self, north, east) -> np.ndarray:
        """Terrain height above the ellipsoid (m) under (north, east): the DEM where present
        (bilinear), else the map's constant terrain height."""
        n, e = np.broadcast_arrays(np.asarray(north, float), np.asarray(east, float))
        if self._dem is None:
            return np.full(n.shape, self.terrain_height_m)
        lat_lon_h = self.frame.ned_to_geodetic(np.stack([n, e, np.zeros_like(n)], axis=-1))
        x, y = wgs84_to_crs(self.crs_wkt, lat_lon_h[..., 0], lat_lon_h[..., 1])
        return self._dem.height_at_crs(np.asarray(x), np.asarray(y)).reshape(n.shape)

    def ground_down(self, north, east) -> np.ndarray:
        """NED down coordinate of the terrain under (north, east) (tangent-plane approximation:
        Earth curvature, ~d²/2R, is ignored: 8 cm at 1 km)."""
        return self.frame.h0_m - self.ground_height(north, east)

    @property
    def has_dem(self) -> bool:
        return self._dem is not None

    def dem_grid(self, north: np.ndarray, east: np.ndarray) -> np.ndarray:
        """Terrain heights on a grid, vectorised (same as ground_height; named for intent)."""
        return self.ground_height(north, east)

    # -- crops -----------------------------------------------------------------------------
    def crop_transform(self, center_ne, heading: float, gsd: float, size: tuple[int, int]) -> np.ndarray:
        """3x3 mapping crop continuous pixels -> north/east for a crop centred at `center_ne`,
        image-up along `heading` (rad from north), `gsd` m/px, `size` = (width, height)."""
        c = as_vector(center_ne, 2, "crop.center_ne", MapError)
        gsd = positive(gsd, "crop.gsd", MapError)
        w, h = size
        fwd = np.array([math.cos(heading), math.sin(heading)])
        right = np.array([-math.sin(heading), math.cos(heading)])
        m = np.eye(3)
        m[:2, 0] = gsd * right
        m[:2, 1] = -gsd * fwd
        m[:2, 2] = c - gsd * (right * (w / 2.0) - fwd * (h / 2.0))
        return m

    def crop(
        self, center_ne, heading: float, gsd: float, size: tuple[int, int], *, gray: bool = True
    ) -> Crop:
        """Cut a rotated, scaled crop from the pyramid level nearest `gsd` (never finer than needed).

        Off-map pixels are 0 in the image and False in `valid`."""
        w, h = int(size[0]), int(size[1])
        if not (8 <= w <= 8192 and 8 <= h <= 8192):
            raise MapError(f"crop.size: expected (width, height) in [8, 8192], got {size}")
        crop_to_ne = self.crop_transform(center_ne, heading, gsd, (w, h))
        level = self.level_for_gsd(gsd)
        crop_to_level = self.level_transform(level) @ self.ne_to_pixel @ crop_to_ne
        m = to_cv_index(crop_to_level)[:2]
        src = self.gray(level) if gray else self.levels[level]
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        image = cv2.warpAffine(src, m, (w, h), flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        valid = self._valid_mask(crop_to_level, level, w, h)
        return Crop(image, crop_to_ne, valid, float(gsd), level)

    def _valid_mask(self, crop_to_level: np.ndarray, level: int, w: int, h: int) -> np.ndarray:
        lh, lw = self.levels[level].shape[:2]
        u = np.arange(w) + 0.5
        v = np.arange(h) + 0.5
        a = crop_to_level
        x = a[0, 0] * u[None, :] + a[0, 1] * v[:, None] + a[0, 2]
        y = a[1, 0] * u[None, :] + a[1, 1] * v[:, None] + a[1, 2]
        return (x >= 0) & (x <= lw) & (y >= 0) & (y <= lh)


def _pyramid(rgb: np.ndarray) -> list[np.ndarray]:
    levels = [rgb]
    while min(levels[-1].shape[:2]) >= 128:
        levels.append(cv2.pyrDown(levels[-1]))
    return levels


class _Dem:
    """A DEM raster sampled bilinearly in its own CRS; values + offset = ellipsoidal height."""

    def __init__(self, path: Path, map_crs_wkt: str, offset_m: float) -> None:
        data, crs_wkt, transform, nodata = _read_raster(path, "DEM")
        z = data[0].astype(np.float32)
        if nodata is not None and np.any(z == nodata):
            raise MapError(f"{path}: DEM has nodata pixels ({int(np.sum(z == nodata))}); fill them before use")
        self.path = path
        self.z = z + np.float32(offset_m)
        self.crs_wkt = crs_wkt
        self.map_crs_wkt = map_crs_wkt
        self.inv = ~transform

    def height_at_crs(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Heights at projected (x, y) in the *map's* CRS."""
        x = np.asarray(x, float).ravel()
        y = np.asarray(y, float).ravel()
        if self.crs_wkt != self.map_crs_wkt:
            lat, lon = crs_to_wgs84(self.map_crs_wkt, x, y)
            x, y = wgs84_to_crs(self.crs_wkt, lat, lon)
        col, row = self.inv @ (x, y)
        # continuous -> index coordinates, then bilinear remap (edge values clamp)
        # (cv2.remap maps must be under 32767 a side: fold long point lists into rows)
        n = x.size
        if n == 0:
            return np.empty(0)
        width = min(n, 4096)
        rows = -(-n // width)
        pad = rows * width - n
        mx = np.pad(np.asarray(col, np.float32) - 0.5, (0, pad)).reshape(rows, width)
        my = np.pad(np.asarray(row, np.float32) - 0.5, (0, pad)).reshape(rows, width)
        out = cv2.remap(self.z, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return out.ravel()[:n].astype(np.float64)
