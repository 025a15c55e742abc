"""Training pairs: hold-out separation (down to the pixels' resampling support), homography
ground truth against the rendered images, determinism, config validation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from orthonav.matcher.training.config import DataConfig, config_from_dict, load_config
from orthonav.matcher.training.data import PairSampler, flight_homography, holdout_split_north, pairs_to_batch, warp_points
from orthonav.nav.camera import to_cv_index
from orthonav.nav.errors import ConfigError

OFF = {k: 0.0 for k in ("p_color", "p_photometric", "p_clouds", "p_haze", "p_blur", "p_noise", "p_jpeg")}


def _painted(ortho, fraction: float):
    """A copy of the map: 255 in the hold-out strip, 0 elsewhere (per level-0 pixel centre)."""
    h, w = ortho.height_px, ortho.width_px
    cols, rows = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    north = ortho.pixel_to_ne[0, 0] * cols + ortho.pixel_to_ne[0, 1] * rows + ortho.pixel_to_ne[0, 2]
    img = np.where(north < holdout_split_north(ortho, fraction), 255, 0).astype(np.uint8)
    return ortho.with_image(np.repeat(img[..., None], 3, axis=2))


def _inner(valid: np.ndarray) -> np.ndarray:
    """Valid pixels at least 2 px from invalid ones or the image edge (bilinear blends at map edges)."""
    return cv2.erode(valid.astype(np.uint8), np.ones((5, 5)), borderType=cv2.BORDER_CONSTANT, borderValue=0).astype(bool)


@pytest.mark.parametrize("size", [128, 256])
def test_training_pairs_never_touch_the_holdout_strip(autzen, vienna, size):
    """Maps painted white in the hold-out strip and black elsewhere: every training image must
    be exactly black (nothing of the strip reaches it, even through pyramid blur and bilinear
    support), every hold-out image white wherever it is valid."""
    cfg = DataConfig(size=size, effects0=OFF, effects1=OFF, gsd_range=(0.3, 1.0))
    maps = [_painted(autzen, cfg.holdout_fraction), _painted(vienna, cfg.holdout_fraction)]
    train = PairSampler(maps, cfg, "train")
    hold = PairSampler(maps, cfg, "holdout")
    rng = np.random.default_rng(3)
    levels = set()
    for _ in range(25):
        p = train.sample(rng)
        assert p.image0.max() == 0 and p.image1.max() == 0, p.map_name
        split = holdout_split_north(next(m for m in maps if m.name == p.map_name), cfg.holdout_fraction)
        assert p.footprint_ne[:, 0].min() > split
        levels.add(round(np.log2(p.gsd / 0.3)))
        q = hold.sample(rng)
        inner0, inner1 = _inner(q.valid0), _inner(q.valid1)
        assert q.image0[inner0].min() == 255 and q.image1[inner1].min() == 255, q.map_name
    assert len(levels) >= 2  # several pyramid levels were exercised


def test_holdout_region_shrinks_gsd_or_drops_a_map(autzen, vienna):
    cfg = DataConfig(size=512)
    hold = PairSampler([autzen, vienna], cfg, "holdout")
    assert [r.ortho.name for r in hold.regions] == ["autzen"] and "vienna" in hold.dropped
    assert hold.regions[0].gsd_hi < cfg.gsd_range[1]
    with pytest.raises(ConfigError, match="no map can hold"):
        PairSampler([vienna], cfg, "holdout")


def test_homography_maps_image0_onto_image1(autzen, vienna):
    cfg = DataConfig(size=256, effects0=OFF, effects1=OFF, swap_prob=0.5)
    s = PairSampler([autzen, vienna], cfg, "train")
    rng = np.random.default_rng(11)
    swapped = set()
    for _ in range(8):
        p = s.sample(rng)
        swapped.add(p.swapped)
        warped = cv2.warpPerspective(p.image0, to_cv_index(p.H), (256, 256), flags=cv2.INTER_LINEAR)
        seen = cv2.warpPerspective(p.valid0.astype(np.uint8), to_cv_index(p.H), (256, 256), flags=cv2.INTER_NEAREST)
        m = _inner(seen.astype(bool) & p.valid1)
        assert m.mean() > 0.2
        err = np.abs(warped.astype(float) - p.image1)[m].mean()
        off = np.abs(np.roll(warped, 3, axis=1).astype(float) - p.image1)[m].mean()  # 3 px off
        assert err < 4.0 and err < 0.5 * off, (err, off)
    assert swapped == {False, True}


def test_flight_homography_parameters():
    s = 256
    h = flight_homography(s, 0.0, 1.0, 0.0, 0.0, (0.0, 0.0), 60.0)
    assert np.allclose(h, np.eye(3), atol=1e-9)
    h = flight_homography(s, 0.0, 1.25, 0.0, 0.0, (10.0, -20.0), 60.0)
    c = warp_points(h, np.array([[s / 2 + 10.0, s / 2 - 20.0], [s / 2 + 14.0, s / 2 - 20.0]]))
    assert np.allclose(c[0], [s / 2, s / 2]) and np.isclose(c[1, 0] - c[0, 0], 5.0)  # offset and scale
    h = flight_homography(s, np.radians(10.0), 1.0, 0.0, 0.0, (0.0, 0.0), 60.0)
    d = warp_points(h, np.array([[s / 2 + 50.0, s / 2]])) - s / 2
    assert np.isclose(np.degrees(np.arctan2(d[0, 1], d[0, 0])), 10.0)  # yaw rotates the view (y down)
    h = flight_homography(s, 0.0, 1.0, 0.0, np.radians(15.0), (0.0, 0.0), 60.0)
    assert abs(h[2, 1]) > 1e-4  # pitch: real perspective


def test_pairs_are_deterministic_and_batch(autzen):
    s = PairSampler([autzen], DataConfig(size=128), "train")
    a = s.batch(np.random.default_rng(5), 3)
    b = s.batch(np.random.default_rng(5), 3)
    for p, q in zip(a, b):
        assert np.array_equal(p.image0, q.image0) and np.array_equal(p.image1, q.image1) and np.array_equal(p.H, q.H)
    assert not np.array_equal(a[0].image0, a[1].image0)
    batch = pairs_to_batch(a)
    assert batch["image0"].shape == (3, 1, 128, 128) and batch["image0"].dtype.is_floating_point
    assert float(batch["image1"].max()) <= 1.0 and batch["valid1"].dtype == np.bool_ or str(batch["valid1"].dtype) == "torch.bool"
    assert batch["H_0to1"].shape == (3, 3, 3)
    # effects are on by default: the two images differ in more than geometry
    assert any(p.image1.std() != p.image0.std() for p in a)


def test_config_errors_name_the_field(tmp_path):
    with pytest.raises(ConfigError, match="data.size"):
        config_from_dict({"data": {"size": 100}})
    with pytest.raises(ConfigError, match="optim.lrate"):
        config_from_dict({"optim": {"lrate": 0.1}})
    with pytest.raises(ConfigError, match="effect_ranges.p_haze"):
        config_from_dict({"data": {"effects1": {"p_haze": 2.0}}})
    with pytest.raises(ConfigError, match="unknown field"):
        config_from_dict({"data": {"effects1": {"p_fog": 0.5}}})
    with pytest.raises(ConfigError, match="warmup_steps"):
        config_from_dict({"optim": {"warmup_steps": 10, "total_steps": 5}})
    bad = tmp_path / "bad.toml"
    bad.write_text("[data\nsize = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")
    assert load_config("cpu_256").data.size == 256  # shipped configs by name


@pytest.mark.parametrize("name", ["cpu_128", "cpu_128_easy", "cpu_128_translate", "cpu_128_curriculum_lr1e-3", "cpu_128_curriculum", "cpu_256", "cpu_256_finetune", "gpu_512", "tiny_test"])
def test_shipped_training_configs_validate(name):
    """Every shipped config passes the schema, including its effect overrides."""
    cfg = load_config(name)
    assert cfg.data.size % 32 == 0 and cfg.optim.warmup_steps < cfg.optim.total_steps
    cfg.data.effects0.to_ranges(), cfg.data.effects1.to_ranges()


def test_curriculum_ramps_difficulty_and_eases_geometry_and_effects(autzen):
    """difficulty(step) rises linearly from curriculum_start to 1; at difficulty 0 image 1 is a
    pure translation of image 0 (H has identity linear part) with no effects; at 1 the pair is
    exactly the un-eased one (same draws)."""
    from orthonav.matcher.training.data import difficulty, eased_effects

    cfg = DataConfig(size=128, curriculum_steps=100, curriculum_start=0.2)
    assert difficulty(0, cfg) == pytest.approx(0.2)
    assert difficulty(50, cfg) == pytest.approx(0.6)
    assert difficulty(100, cfg) == 1.0 and difficulty(10_000, cfg) == 1.0
    assert difficulty(7, DataConfig(size=128)) == 1.0  # off by default
    with pytest.raises(ConfigError, match="step must be a non-negative integer"):
        difficulty(-1, cfg)
    eased = eased_effects(PairSampler([autzen], cfg, "train").ranges1, 0.5)
    assert eased.p_noise == pytest.approx(0.25) and eased.read_sigma == (0.5, 4.0)

    s = PairSampler([autzen], DataConfig(size=128, swap_prob=0.0), "train")
    for seed in range(4):
        easy = s.sample(np.random.default_rng(seed), difficulty=0.0)
        assert np.allclose(easy.H[:2, :2], np.eye(2), atol=1e-9) and np.allclose(easy.H[2, :2], 0.0, atol=1e-12)
        assert np.array_equal(easy.image0[easy.valid0], s.sample(np.random.default_rng(seed), 0.0).image0[easy.valid0])
        full = s.sample(np.random.default_rng(seed), difficulty=1.0)
        again = s.sample(np.random.default_rng(seed))
        assert np.array_equal(full.image1, again.image1) and np.array_equal(full.H, again.H)
        assert not np.allclose(full.H[:2, :2], np.eye(2), atol=1e-3)
    with pytest.raises(ConfigError, match="difficulty must be in"):
        s.sample(np.random.default_rng(0), difficulty=1.5)


def test_curriculum_config_is_validated():
    with pytest.raises(ConfigError, match="curriculum_start"):
        config_from_dict({"data": {"curriculum_start": 1.5}})
    with pytest.raises(ConfigError, match="curriculum_steps"):
        config_from_dict({"data": {"curriculum_steps": -3}})


def test_a_preset_s_changed_scene_is_left_out_of_the_supervision():
    """Through the epoch preset, image 1's patches of new content and moved relief leave its
    validity mask (so no ground-truth match lands there); the images and the geometry stay."""
    from orthonav.matcher.training.data import PairSampler, load_maps

    maps = load_maps([])
    plain = PairSampler(maps, DataConfig(size=128), "holdout")
    epoch = PairSampler(maps, DataConfig(size=128, effects1_preset="epoch:1"), "holdout")
    fewer = 0
    for k in range(6):
        a, b = plain.sample(np.random.default_rng(k)), epoch.sample(np.random.default_rng(k))
        assert np.array_equal(a.H, b.H) and a.swapped == b.swapped
        va, vb = (a.valid0, b.valid0) if a.swapped else (a.valid1, b.valid1)  # the UAV side
        assert not (vb & ~va).any()  # never more valid than the view itself
        fewer += int(vb.sum() < va.sum())
    assert fewer >= 3  # strengths are drawn in [0, 1]: most pairs lose part of their view
