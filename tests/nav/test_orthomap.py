"""The georeferenced map: georeferencing, crops, pyramid, DEM, bad input."""


import cv2
import numpy as np
import pytest

from orthonav.nav.camera import PinholeCamera, camera_pose, ground_to_image, image_to_ground, project
from orthonav.nav.errors import ConfigError, MapError
from orthonav.nav.maps import load_map, shipped_maps
from orthonav.nav.orthomap import OrthoMap
from orthonav.nav.rotation import quat_from_euler


@pytest.fixture(scope="module")
def autzen():
    return load_map("autzen")


def test_shipped_maps():
    assert shipped_maps() == ["autzen", "vienna"]


def test_autzen_corners_match_published_bounds(autzen):
    # SOURCE.md: UL corner 44.061993, -123.074865; LR 44.050277, -123.063054.
    ul, _, lr, _ = autzen.corners_ne
    lat_lon = autzen.frame.ned_to_geodetic(np.array([[ul[0], ul[1], 0.0], [lr[0], lr[1], 0.0]]))
    assert lat_lon[0, :2] == pytest.approx([44.061993, -123.074865], abs=2e-6)
    assert lat_lon[1, :2] == pytest.approx([44.050277, -123.063054], abs=2e-6)
    assert autzen.affine_residual_m < 0.01
    assert autzen.gsd == pytest.approx(0.30, rel=2e-3)
    n0, n1, e0, e1 = autzen.bounds_ne
    assert (n1 - n0) == pytest.approx(1302, abs=2) and (e1 - e0) == pytest.approx(945, abs=2)


def test_contains(autzen):
    assert autzen.contains(0.0, 0.0)
    assert not autzen.contains(700.0, 0.0)
    assert list(autzen.contains([0.0, 0.0], [400.0, 500.0])) == [True, False]


def test_crop_geometry_matches_map_pixels(autzen):
    # A north-up crop at the map's own GSD reproduces the map pixels exactly.
    px = np.array([[1000.0, 1500.0]])  # a pixel corner of level 0
    centre = autzen.px_to_ne(px)[0]
    crop = autzen.crop(centre, 0.0, autzen.gsd, (64, 48))
    assert crop.level == 0 and crop.valid.all()
    expected = autzen.gray(0)[1500 - 24 : 1500 + 24, 1000 - 32 : 1000 + 32]
    assert np.abs(crop.image.astype(int) - expected).max() <= 1
    # The centre of the crop maps back to the requested ground point.
    assert (crop.pixel_to_ne @ [32, 24, 1])[:2] == pytest.approx(centre, abs=1e-6)


def test_crop_heading_rotates_image_up(autzen):
    centre = np.array([100.0, -50.0])
    crop = autzen.crop(centre, np.pi / 2, 1.0, (100, 100))
    # Image-up points east at heading 90 deg: a point 10 px above the centre is 10 m east.
    ne = crop.pixel_to_ne @ [50, 40, 1]
    assert ne[:2] == pytest.approx(centre + [0.0, 10.0], abs=1e-9)
    assert crop.level == autzen.level_for_gsd(1.0) == 1


def test_crop_off_map_is_invalid(autzen):
    n0, n1, _, _ = autzen.bounds_ne
    crop = autzen.crop((n1, 0.0), 0.0, 1.0, (100, 100))
    frac = crop.valid.mean()
    assert 0.45 < frac < 0.55
    assert (crop.image[~crop.valid] == 0).all()


def test_level_for_gsd(autzen):
    assert autzen.level_for_gsd(0.1) == 0
    assert autzen.level_for_gsd(autzen.level_gsd(2) * 1.01) == 2
    with pytest.raises(MapError, match="gsd"):
        autzen.level_for_gsd(0.0)


def test_vienna_dem_heights():
    v = load_map("vienna")
    assert v.has_dem
    h = v.ground_height(np.array([0.0, 200.0, -200.0]), np.array([0.0, 100.0, -100.0]))
    # DEM values 23-37 m above Wiener Null + 201.2 m to the ellipsoid (map.toml).
    assert np.all((h > 201.2 + 22) & (h < 201.2 + 37))
    assert v.ground_down(0.0, 0.0) == pytest.approx(0.0, abs=1e-3)  # origin sits on the terrain


def test_missing_map_file(tmp_path):
    with pytest.raises(MapError, match="not found.*nope.tif"):
        load_map(tmp_path / "nope.tif")
    with pytest.raises(MapError, match="unknown map 'atlantis'"):
        load_map("atlantis")


def test_non_georeferenced_image(tmp_path):
    path = tmp_path / "plain.png"
    cv2.imwrite(str(path), np.full((32, 32, 3), 128, np.uint8))
    with pytest.raises(MapError, match="plain.png.*not georeferenced"):
        load_map(path)


def test_jpeg_with_world_file(tmp_path):
    path = tmp_path / "tile.jpg"
    cv2.imwrite(str(path), np.random.default_rng(0).integers(0, 255, (200, 300, 3), dtype=np.uint8))
    # World file: pixel size, rotation terms, top-left pixel *centre* (x, y), in UTM 10N.
    (tmp_path / "tile.jgw").write_text("0.5\n0\n0\n-0.5\n494000.25\n4878000.25\n")
    with pytest.raises(MapError, match="tile.jpg.*no CRS"):
        load_map(path)
    with pytest.raises(MapError, match="geographic"):
        load_map(path, crs="EPSG:4326")
    m = load_map(path, terrain_height_m=100.0, crs="EPSG:32610")
    assert m.gsd == pytest.approx(0.5, rel=2e-3)
    n0, n1, e0, e1 = m.bounds_ne
    assert (n1 - n0) == pytest.approx(100.0, rel=2e-3) and (e1 - e0) == pytest.approx(150.0, rel=2e-3)


def test_camera_projection_round_trip():
    cam = PinholeCamera()
    assert cam.K[0, 2] == 320 and cam.K[1, 2] == 240
    assert cam.focal_px == pytest.approx(320 / np.tan(np.radians(30)))
    q = quat_from_euler(np.radians(10), np.radians(-5), np.radians(40))
    pose = camera_pose(cam, np.array([10.0, 20.0, -150.0]), q)
    px = np.array([[0.0, 0.0], [320.0, 240.0], [600.5, 470.25]])
    ground = image_to_ground(cam, pose, px, ground_down=5.0)
    uv, front = project(cam, pose, np.c_[ground, np.full(len(ground), 5.0)])
    assert front.all() and np.allclose(uv, px, atol=1e-9)
    h = ground_to_image(cam, pose, 5.0)
    g = np.c_[ground, np.ones(len(ground))] @ h.T
    assert np.allclose(g[:, :2] / g[:, 2:], px, atol=1e-9)


def test_nadir_mount_image_up_is_nose():
    cam = PinholeCamera()
    pose = camera_pose(cam, np.array([0.0, 0.0, -100.0]), quat_from_euler(0.0, 0.0, 0.0))
    uv, _ = project(cam, pose, np.array([[10.0, 0.0, 0.0], [0.0, 10.0, 0.0]]))
    assert uv[0, 1] < 240 and uv[0, 0] == pytest.approx(320)  # north (nose) is up
    assert uv[1, 0] > 320 and uv[1, 1] == pytest.approx(240)  # east (right wing) is right


def test_camera_rejects_bad_config():
    with pytest.raises(ConfigError, match="camera.width"):
        PinholeCamera(width=0)
    with pytest.raises(ConfigError, match="camera.hfov_deg"):
        PinholeCamera(hfov_deg=180.0)


def test_a_truncated_raster_or_a_folder_is_a_map_error_naming_the_path(tmp_path):
    from orthonav.nav.maps import MAPS_DIR

    whole = (MAPS_DIR / "vienna" / "ortho.tif").read_bytes()
    cut = tmp_path / "cut.tif"
    cut.write_bytes(whole[: len(whole) // 2])  # the header and half the tiles: opens, then fails to read
    with pytest.raises(MapError, match=r"cut\.tif: cannot read the orthophoto's pixels \(truncated or corrupt"):
        OrthoMap(cut)
    with pytest.raises(MapError, match="is a folder; expected the orthophoto as a file"):
        OrthoMap(tmp_path)


def test_a_raster_too_small_to_be_a_map_says_so_and_a_path_is_named_by_its_file(tmp_path):
    import rasterio
    from rasterio.transform import from_origin

    def write(path, side):
        with rasterio.open(path, "w", driver="GTiff", height=side, width=side, count=3, dtype="uint8", crs="EPSG:32610",
                           transform=from_origin(500000, 4800000, 0.3, 0.3)) as d:
            d.write(np.full((3, side, side), 120, np.uint8))

    write(tmp_path / "one.tif", 1)
    with pytest.raises(MapError, match=r"one\.tif: a 1 x 1 px raster is too small to be a map"):
        OrthoMap(tmp_path / "one.tif")
    write(tmp_path / "field.tif", 64)
    assert OrthoMap(tmp_path / "field.tif").name == "field" and load_map(tmp_path / "field.tif").name == "field"
