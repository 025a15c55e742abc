"""Camera rendering geometry: markers drawn into the map appear where the camera model puts them."""

import math

import numpy as np
import pytest

from orthonav.nav.camera import PinholeCamera, camera_pose, image_to_ground, project
from orthonav.nav.errors import ConfigError, MapError
from orthonav.nav.maps import load_map
from orthonav.nav.messages import TruthState
from orthonav.nav.rotation import quat_from_euler
from orthonav.sim.camera import CameraConfig, CameraRenderer
from orthonav.sim.effects import EffectsConfig, Haze, SensorNoise
from orthonav.sim.sensors import SensorSuite

SIGMA_PX = 4.0  # marker blob sigma, level-0 map pixels
# The requirement is 1 px; the renderer does ~0.1 px, and 0.2 px also catches the classic
# half-pixel convention bugs (0.5-0.7 px) that a 1 px bound would let through.
TOL_PX = 0.2
PATCH_PX = 36  # half-size of the black patch the blob is painted on


@pytest.fixture(scope="module")
def autzen():
    return load_map("autzen")


@pytest.fixture(scope="module")
def vienna():
    return load_map("vienna")


def draw_markers(ortho, ne_points):
    """A copy of the map with a Gaussian blob on a black patch at each (north, east)."""
    img = ortho.rgb.copy()
    for px in ortho.ne_to_px(np.asarray(ne_points, float)):
        c, r = int(px[0]), int(px[1])
        cols = np.arange(max(c - PATCH_PX, 0), min(c + PATCH_PX + 1, img.shape[1]))
        rows = np.arange(max(r - PATCH_PX, 0), min(r + PATCH_PX + 1, img.shape[0]))
        d2 = (cols[None, :] + 0.5 - px[0]) ** 2 + (rows[:, None] + 0.5 - px[1]) ** 2
        blob = np.round(250.0 * np.exp(-d2 / (2 * SIGMA_PX**2))).astype(np.uint8)
        img[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] = blob[..., None]
    return ortho.with_image(img)


def centroid(image, uv, radius):
    """Intensity centroid (continuous pixels) in a window around the predicted pixel uv."""
    gray = image.astype(float) if image.ndim == 2 else image.astype(float).mean(axis=2)
    u0, v0 = int(uv[0]), int(uv[1])
    win = gray[v0 - radius : v0 + radius + 1, u0 - radius : u0 + radius + 1]
    cols, rows = np.meshgrid(np.arange(u0 - radius, u0 + radius + 1) + 0.5, np.arange(v0 - radius, v0 + radius + 1) + 0.5)
    w = np.clip(win - 8.0, 0.0, None)  # ignore the resampled black floor
    return np.array([(w * cols).sum() / w.sum(), (w * rows).sum() / w.sum()])


def pose_looking_at(camera, target_ne, height_above, roll, pitch, yaw, ground_down=0.0):
    """Vehicle position whose image centre looks at target_ne from `height_above` m."""
    q = quat_from_euler(roll, pitch, yaw)
    probe = camera_pose(camera, np.array([0.0, 0.0, ground_down - height_above]), q)
    centre = image_to_ground(camera, probe, np.array([[camera.width / 2, camera.height / 2]]), ground_down)[0]
    return np.array([target_ne[0] - centre[0], target_ne[1] - centre[1], ground_down - height_above]), q


def marker_errors(renderer, ortho, points_ned, position, q, *, level=None):
    out = renderer.render(position, q)
    if level is not None:
        assert out.level == level
    uv, front = project(renderer.camera, out.pose, points_ned)
    assert front.all()
    gsd_ratio = ortho.gsd / out.gsd
    radius = max(4, int(math.ceil(3.5 * SIGMA_PX * gsd_ratio)))
    w, h = renderer.camera.width, renderer.camera.height
    assert np.all((uv[:, 0] > radius + 2) & (uv[:, 0] < w - radius - 2) & (uv[:, 1] > radius + 2) & (uv[:, 1] < h - radius - 2))
    found = np.array([centroid(out.frame.image, p, radius) for p in uv])
    return np.linalg.norm(found - uv, axis=1), out


# Markers at known WGS84 positions in Autzen (around the map centre, ~30-40 m apart).
AUTZEN_LATLON = [(44.05613, -123.06896), (44.05645, -123.06935), (44.05590, -123.06850), (44.05640, -123.06860), (44.05585, -123.06940)]


@pytest.mark.parametrize(
    "roll_deg, pitch_deg, yaw_deg, height, level",
    [(0, 0, 30, 150, 0), (15, 0, 30, 150, 0), (0, 15, -60, 150, 0), (-15, 15, 120, 150, 0), (10, -5, 200, 480, 1)],
)
def test_flat_markers_land_where_the_camera_model_projects_them(autzen, roll_deg, pitch_deg, yaw_deg, height, level):
    lat, lon = np.array(AUTZEN_LATLON).T
    ned = autzen.frame.geodetic_to_ned(lat, lon, np.full(len(lat), autzen.terrain_height_m))
    # The map is the plane down = ground_down in the local frame (Earth curvature ignored).
    points = np.c_[ned[:, :2], autzen.ground_down(ned[:, 0], ned[:, 1])]
    marked = draw_markers(autzen, points[:, :2])
    renderer = CameraRenderer(marked, PinholeCamera())
    pos, q = pose_looking_at(renderer.camera, points[:, :2].mean(axis=0), height, *np.radians([roll_deg, pitch_deg, yaw_deg]))
    err, out = marker_errors(renderer, autzen, points, pos, q, level=level)
    assert err.max() < TOL_PX, err
    assert out.frame.valid.all() and out.terrain == "flat"
    # The homography reported is the one the camera model gives for that plane.
    g = np.c_[points[:, :2], np.ones(len(points))] @ out.ground_to_image.T
    assert np.allclose(g[:, :2] / g[:, 2:], project(renderer.camera, out.pose, points)[0], atol=1e-6)


def test_flat_markers_in_gray_mode_and_with_a_lever_arm(autzen):
    points = np.array([[20.0, -30.0], [-25.0, 10.0], [10.0, 40.0]])
    points = np.c_[points, np.zeros(3)]
    marked = draw_markers(autzen, points[:, :2])
    cam = PinholeCamera(width=480, height=360, hfov_deg=70.0, lever_arm_body=np.array([0.5, 0.2, 0.3]))
    renderer = CameraRenderer(marked, cam, CameraConfig(gray=True))
    pos, q = pose_looking_at(cam, points[:, :2].mean(axis=0), 120, *np.radians([5, -8, 75]))
    err, out = marker_errors(renderer, autzen, points, pos, q)
    assert out.frame.image.ndim == 2 and out.frame.image.shape == (360, 480)
    assert err.max() < TOL_PX, err


def test_pyramid_levels_keep_the_marker_in_place(autzen):
    # nav.OrthoMap.level_transform: a blob at level-0 pixel p sits at level_transform(k) p.
    p = np.array([1210.3, 2005.7])
    marked = draw_markers(autzen, autzen.px_to_ne(p[None]))
    for k in (1, 2, 3):
        expected = (marked.level_transform(k) @ [p[0], p[1], 1.0])[:2]
        found = centroid(marked.levels[k], expected, max(3, int(3.5 * SIGMA_PX / 2**k)))
        assert np.linalg.norm(found - expected) < 0.1
    with pytest.raises(MapError, match="with_image.rgb"):
        autzen.with_image(np.zeros((10, 10, 3), np.uint8))


def test_dem_markers_land_where_their_3d_points_project(vienna):
    # Markers on the floor of the railway cutting (~8 m below the street) and on the street.
    ne = np.array([[245.0, -160.0], [245.0, -90.0], [207.0, -180.0], [205.0, -100.0], [185.0, -140.0]])
    points = np.c_[ne, vienna.ground_down(ne[:, 0], ne[:, 1])]
    assert np.ptp(points[:, 2]) > 7.0
    marked = draw_markers(vienna, ne)
    renderer = CameraRenderer(marked)
    assert renderer.terrain == "dem"
    for roll, pitch, yaw in [(0, 0, 0), (12, -10, 25), (-10, 12, -150)]:
        pos, q = pose_looking_at(renderer.camera, ne.mean(axis=0), 170, *np.radians([roll, pitch, yaw]))
        err, out = marker_errors(renderer, vienna, points, pos, q)
        assert err.max() < TOL_PX, (roll, pitch, yaw, err)
        # A flat ground plane at the nadir height would put the cutting markers far off.
        flat = np.c_[ne, np.full(len(ne), vienna.ground_down(pos[0], pos[1]))]
        shift = np.linalg.norm(project(renderer.camera, out.pose, flat)[0] - project(renderer.camera, out.pose, points)[0], axis=1)
        assert shift.max() > 5.0


def _expected_valid(renderer, ortho, pose, ground_down):
    w, h = renderer.camera.width, renderer.camera.height
    uu, vv = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    g = image_to_ground(renderer.camera, pose, np.c_[uu.ravel(), vv.ravel()], ground_down)
    return ortho.contains(g[:, 0], g[:, 1]).reshape(h, w)


def test_off_map_footprint_is_invalid(autzen):
    n_max = autzen.bounds_ne[1]
    renderer = CameraRenderer(autzen)
    out = renderer.render([n_max - 20.0, 100.0, -200.0], quat_from_euler(0.1, 0.0, 0.4))
    valid = out.frame.valid
    assert 0.2 < valid.mean() < 0.8
    expected = _expected_valid(renderer, autzen, out.pose, 0.0)
    assert np.mean(valid != expected) < 2e-3  # only pixels on the edge itself may differ
    assert (out.frame.image[~valid] == 0).all()
    assert out.frame.image[valid].mean() > 20


def test_off_map_footprint_is_invalid_over_a_dem(vienna):
    renderer = CameraRenderer(vienna)
    e_min = vienna.bounds_ne[2]
    out = renderer.render([0.0, e_min + 15.0, -120.0], quat_from_euler(0.0, 0.0, 0.0))
    valid = out.frame.valid
    assert 0.3 < valid.mean() < 0.7
    expected = _expected_valid(renderer, vienna, out.pose, float(vienna.ground_down(0.0, e_min)))
    assert np.mean(valid != expected) < 0.01
    assert (out.frame.image[~valid] == 0).all()


def test_rays_above_the_horizon_are_invalid(autzen):
    # Pitched up 75 deg with a 60 deg FOV: the top of the image sees the sky.
    renderer = CameraRenderer(autzen)
    out = renderer.render([0.0, 0.0, -100.0], quat_from_euler(0.0, math.radians(75), 0.0))
    assert 0.05 < out.frame.valid.mean() < 0.95
    assert not out.frame.valid[0].any() and out.frame.valid[-1].all()


def test_camera_runs_at_its_rate_in_a_sensor_suite(autzen):
    renderer = CameraRenderer(autzen, config=CameraConfig(rate_hz=2.0))
    suite = SensorSuite.build(3, imu=None, gps=None, baro=None, heading=None, extra=[renderer])
    frames = []
    for k in range(0, 301):  # 3 s of truth at 100 Hz, flying north at 20 m/s
        t = k / 100.0
        truth = TruthState(t, np.array([20.0 * t, 0.0, -150.0]), np.array([20.0, 0, 0]), quat_from_euler(0, 0, 0),
                           np.zeros(3), np.array([0, 0, -9.81]), 44.0, -123.0, 258.0, 150.0)  # fmt: skip
        frames += suite.step(truth)
    assert [f.t for f in frames] == [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
    assert [f.index for f in frames] == list(range(7))


def test_effects_are_seeded_and_keep_off_map_black(autzen):
    cfg = CameraConfig(effects=EffectsConfig(haze=Haze(transmission=0.6), noise=SensorNoise(read_sigma=3.0)))
    pos, q = [autzen.bounds_ne[1] - 30.0, 0.0, -150.0], quat_from_euler(0, 0, 0)
    a = CameraRenderer(autzen, config=cfg, seed=5).render(pos, q).frame
    b = CameraRenderer(autzen, config=cfg, seed=5).render(pos, q).frame
    c = CameraRenderer(autzen, config=cfg, seed=6).render(pos, q).frame
    plain = CameraRenderer(autzen).render(pos, q).frame
    assert np.array_equal(a.image, b.image) and not np.array_equal(a.image, c.image)
    assert not np.array_equal(a.image, plain.image)
    assert (a.image[~a.valid] == 0).all() and not a.valid.all()


def test_bad_config_and_pose():
    with pytest.raises(ConfigError, match="camera.rate_hz"):
        CameraConfig(rate_hz=0)
    with pytest.raises(ConfigError, match="camera.terrain"):
        CameraConfig(terrain="hills")
    with pytest.raises(ConfigError, match="camera.dem_grid_step_px"):
        CameraConfig(dem_grid_step_px=0)
    autzen = load_map("autzen")
    with pytest.raises(ConfigError, match="camera.terrain.*autzen"):
        CameraRenderer(autzen, config=CameraConfig(terrain="dem"))
    renderer = CameraRenderer(autzen)
    with pytest.raises(MapError, match="not above the terrain"):
        renderer.render([0.0, 0.0, 5.0], quat_from_euler(0, 0, 0))
    with pytest.raises(ConfigError, match="camera.position_ned"):
        renderer.render([0.0, np.nan, -100.0], quat_from_euler(0, 0, 0))
