"""LiteSAMMatcher: any image size in, points in the given images' pixels out."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from orthonav.matcher import Localizer, NavPrior
from orthonav.matcher.base import Matches
from orthonav.matcher.litesam import LiteSAMMatcher
from orthonav.nav.camera import PinholeCamera
from orthonav.nav.errors import ConfigError, MatcherError, WeightsError
from orthonav.nav.messages import AbsoluteFix
from orthonav.nav.rotation import quat_from_euler
from orthonav.sim.camera import CameraRenderer

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def matcher() -> LiteSAMMatcher:
    return LiteSAMMatcher(weights="random", device="cpu")


def _img(h: int, w: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w), dtype=np.uint8)


def test_prepare_pads_bottom_right_and_keeps_pixels(matcher):
    img = _img(250, 333, 0)
    x, valid, scale = matcher.prepare(img, "img")
    assert x.shape == (1, 1, 256, 352) and valid == (250, 333) and scale.tolist() == [1.0, 1.0]
    assert torch.equal(x[0, 0, :250, :333], torch.from_numpy(img).float() / 255)
    assert float(x[0, 0, 250:].abs().max()) == 0.0 and float(x[0, 0, :, 333:].abs().max()) == 0.0
    assert x.is_contiguous(memory_format=torch.channels_last)


def test_prepare_resizes_to_max_size():
    m = LiteSAMMatcher(weights="random", device="cpu", max_size=320)
    x, valid, scale = m.prepare(_img(480, 640, 1), "img")
    assert valid == (240, 320) and x.shape == (1, 1, 256, 320)
    assert scale.tolist() == [2.0, 2.0]


@pytest.mark.parametrize("max_size", [None, 320])
def test_keypoints_of_any_size_land_inside_the_given_images(matcher, max_size):
    """Every matchable cell of an odd-size pair, refined, mapped back: inside both images."""
    m = matcher if max_size is None else LiteSAMMatcher(weights="random", device="cpu", max_size=max_size)
    img0, img1 = _img(250, 333, 2), _img(480, 640, 3)
    x0, v0, s0 = m.prepare(img0, "img0")
    x1, v1, s1 = m.prepare(img1, "img1")
    w0c, w1c = x0.shape[3] // 8, x1.shape[3] // 8
    rows0, cols0 = (v0[0] // 32) * 4, (v0[1] // 32) * 4
    cells = torch.tensor([r * w0c + c for r in range(2, rows0 - 2) for c in range(2, cols0 - 2)])
    j = torch.randint(0, (v1[0] // 32 * 4 - 4) * (v1[1] // 32 * 4 - 4), (len(cells),), generator=torch.Generator().manual_seed(0))
    cols1 = v1[1] // 32 * 4 - 4
    j = (j // cols1 + 2) * w1c + (j % cols1 + 2)
    ids = (torch.zeros_like(cells), cells, j)
    with torch.inference_mode():
        out = m.model({"image0": x0, "image1": x1, "valid0": v0, "valid1": v1}, coarse_ids=ids)
    k0 = out["mkpts0"].double().numpy() * s0
    k1 = out["mkpts1"].double().numpy() * s1
    for k, (h, w) in ((k0, img0.shape), (k1, img1.shape)):
        assert np.all(k >= 0) and np.all(k[:, 0] < w) and np.all(k[:, 1] < h)
    # image-0 points are pixel centres of the resized image, mapped back by the scale
    centred = k0 / s0 - 0.5
    assert np.allclose(centred, np.round(centred), atol=1e-6)


def test_match_runs_on_odd_sizes_and_returns_matches(matcher):
    img0, img1 = _img(250, 333, 4), _img(480, 640, 5)
    res = matcher.match(img0, img1)
    assert isinstance(res, Matches)
    assert res.kpts0.shape == res.kpts1.shape == (len(res), 2) and res.conf.shape == (len(res),)
    assert np.all((res.conf >= 0) & (res.conf <= 1))
    again = matcher.match(img0, img1)
    assert np.array_equal(res.kpts0, again.kpts0) and np.array_equal(res.conf, again.conf)


@pytest.mark.skipif(not torch.cpu._is_avx512_bf16_supported(), reason="CPU without AVX512-BF16")
def test_bf16_opt_mode_runs():
    m = LiteSAMMatcher(weights="random", device="cpu", mode="opt", precision="bf16")
    assert m.threshold == 25.0
    res = m.match(_img(160, 224, 6), _img(160, 224, 7))
    assert isinstance(res, Matches)


def test_bad_options_and_images_raise(matcher, tmp_path):
    with pytest.raises(ConfigError, match="mode"):
        LiteSAMMatcher(weights="random", mode="fast")
    with pytest.raises(ConfigError, match="precision"):
        LiteSAMMatcher(weights="random", precision="fp16")
    with pytest.raises(ConfigError, match="threshold"):
        LiteSAMMatcher(weights="random", threshold=2.0)
    with pytest.raises(ConfigError, match="max_size"):
        LiteSAMMatcher(weights="random", max_size=16)
    with pytest.raises(ConfigError, match="num_threads"):
        LiteSAMMatcher(weights="random", num_threads=0)
    with pytest.raises(WeightsError, match="missing.safetensors"):
        LiteSAMMatcher(weights=tmp_path / "missing.safetensors")
    with pytest.raises(MatcherError, match="at least 64x64"):
        matcher.match(_img(40, 200, 8), _img(128, 128, 9))
    with pytest.raises(MatcherError, match="uint8"):
        matcher.match(np.zeros((128, 128), np.float32), _img(128, 128, 9))


def test_registry_builds_litesam_with_the_named_mode():
    from orthonav import matcher

    m = matcher.load("litesam-opt", weights="random", device="cpu")
    assert isinstance(m, LiteSAMMatcher) and m.mode == "opt" and m.threshold == 25.0


# -- the relocalization search pass ------------------------------------------------------------
@pytest.fixture(scope="module")
def shipped() -> LiteSAMMatcher:
    return LiteSAMMatcher(device="cpu")


def _window_and_frame(autzen) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 512 px map window, and a 128 x 96 frame cut from it at (200, 136) px (the search shrinks
    the frame to the window's GSD)."""
    img = np.ascontiguousarray(autzen.gray()[1200:1712, 900:1412])
    frame = np.ascontiguousarray(img[136:136 + 96, 200:200 + 128])
    return img, frame, np.array([200.0, 136.0])


def test_search_match_is_the_coarse_level_of_match(shipped, autzen):
    """Cell-centre points; with the default border, exactly the coarse matches the full forward
    refines; and the right placement of the frame in the window, to within a cell."""
    win, frame, origin = _window_and_frame(autzen)
    res = shipped.search_match(frame, win)
    assert len(res) >= 30
    for k in (res.kpts0, res.kpts1):
        assert np.all(np.mod(k, 8.0) == 4.0)  # centre 8 (c + 0.5) of a coarse cell
    # frame pixel p sits at window pixel origin + p (origin is a whole number of cells, so exact)
    err = np.linalg.norm(res.kpts1 - (origin + res.kpts0), axis=1)
    assert np.mean(err == 0.0) >= 0.9  # the right cell, nearly always
    x0, v0, _ = shipped.prepare(frame, "f")
    x1, v1, _ = shipped.prepare(win, "w")
    batch = {"image0": x0, "image1": x1, "valid0": v0, "valid1": v1}
    with torch.inference_mode():
        coarse = shipped.model(batch, coarse_only=True)
        full = shipped.model(batch)
    for key in ("b_ids", "i_ids", "j_ids"):
        assert torch.equal(coarse[key], full[key])
    assert "offset" not in coarse and torch.equal(coarse["mkpts1"], full["mkpts1_c"])


def test_search_match_keeps_the_images_size_and_drops_one_border_cell(autzen, shipped):
    win, frame, _ = _window_and_frame(autzen)
    small = LiteSAMMatcher(device="cpu", max_size=128)  # would shrink the window 4x in `match`
    a, b = shipped.search_match(frame, win), small.search_match(frame, win)
    assert np.array_equal(a.kpts0, b.kpts0) and np.array_equal(a.kpts1, b.kpts1)
    # border 1: frame cells in the outer ring but one are matchable (16 x 12 cells, 2 .. 13 / 10)
    cols, rows = a.kpts0[:, 0] // 8, a.kpts0[:, 1] // 8
    assert cols.min() >= 1 and rows.min() >= 1 and cols.max() <= 14 and rows.max() <= 10
    assert np.any((cols == 1) | (rows == 1) | (cols == 14) | (rows == 10))


def test_bad_border_names_the_field(shipped):
    x = torch.zeros(1, 1, 64, 64)
    with pytest.raises(ConfigError, match="border"):
        shipped.model({"image0": x, "image1": x}, border=-1)


def test_the_pair_shrinks_by_the_frames_factor_so_both_keep_one_scale():
    """max_size brings image 0 (the frame) to its long side and image 1 (the map crop, larger
    than the frame) by the same factor: shrunk each on its own, a crop twice the frame's size
    would meet it at half the scale."""
    m = LiteSAMMatcher(weights="random", device="cpu", max_size=256)
    frame, crop = _img(480, 640, 4), _img(960, 1280, 5)
    f = m.shrink_factor(frame)
    assert f == 0.4 and m.shrink_factor(_img(100, 200, 6)) == 1.0
    _, v0, s0 = m.prepare(frame, "frame", f)
    _, v1, s1 = m.prepare(crop, "crop", f)
    assert v0 == (192, 256) and v1 == (384, 512) and s0.tolist() == s1.tolist() == [2.5, 2.5]
    with pytest.raises(MatcherError, match=r"crop: 200x150 pixels shrunk by 0\.2.*LiteSAM needs at least 64x64"):
        m.prepare(_img(150, 200, 7), "crop", 0.2)


def test_a_wide_prior_grows_the_crop_and_litesam_at_256_px_still_fixes(autzen):
    """A prior 20 m (1σ) off, as after a spell of failed fixes: the crop covers ±3σ, ~1.7x the
    frame's ground. At input_size 256 the crop is shrunk by the frame's factor, so LiteSAM sees
    one scale and the fix lands on the truth (shrunk to 256 px on its own, the crop met the
    frame at 0.6x and the fix failed or went wrong)."""
    camera = PinholeCamera(640, 480, 60.0)
    small = LiteSAMMatcher(device="cpu", max_size=256)
    for truth, yaw, offset in (((-150.0, 90.0, -150.0), 0.6, (25.0, -30.0)), ((200.0, -60.0, -150.0), -2.1, (-35.0, 10.0))):
        truth = np.array(truth)
        attitude = quat_from_euler(0.0, 0.0, yaw)
        frame = CameraRenderer(autzen, camera).render(truth, attitude).frame
        prior = NavPrior(truth + [*offset, 0.0], attitude, np.diag([20.0, 20.0, 5.0]) ** 2, math.radians(3.0))
        loc = Localizer(small).localize_detailed(frame, camera, prior, autzen)
        assert max(loc.crop.image.shape) > 1.5 * 640 * loc.frame_scale  # the crop did grow
        assert isinstance(loc.result, AbsoluteFix), loc.result
        assert np.linalg.norm(loc.result.position_ned[:2] - truth[:2]) < 2.0
