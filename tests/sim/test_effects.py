"""Appearance effects: each moves the image the way it should, off is identity, seeded."""

import dataclasses
from dataclasses import fields

import cv2
import numpy as np
import pytest

from orthonav.nav.errors import ConfigError
from orthonav.nav.maps import load_map
from orthonav.sim.effects import (
    Clouds,
    ColorShift,
    EffectRanges,
    EffectsConfig,
    Haze,
    Jpeg,
    MotionBlur,
    Optics,
    Phenology,
    Photometric,
    Radiometry,
    Relief,
    SensorNoise,
    SunShadows,
    Transients,
    effects_preset,
    motion_blur_kernel,
    random_effects,
)

FULL = effects_preset("harsh")
# Every stage on: harsh plus the cross-epoch stages.
EVERY = dataclasses.replace(
    FULL, relief=Relief(1.0), transients=Transients(50.0, change_fraction=0.1), phenology=Phenology(0.5),
    shadows=SunShadows(0.5, 0.5, (5.0, -5.0)), radiometry=Radiometry(s_curve=0.3, vignetting=0.1), optics=Optics(0.7))


@pytest.fixture(scope="module")
def photo():
    """A real 640x480 orthophoto patch (vegetation, roofs, roads)."""
    return np.ascontiguousarray(load_map("autzen").rgb[1500:1980, 900:1540])


def rng(seed=0):
    return np.random.default_rng(seed)


def luma(img):
    return img.astype(float) if img.ndim == 2 else img.astype(float) @ [0.299, 0.587, 0.114]


def hf_energy(img):
    return float(np.var(cv2.Laplacian(luma(img), cv2.CV_64F)))


def test_off_is_identity(photo):
    gray = cv2.cvtColor(photo, cv2.COLOR_RGB2GRAY)
    for img in (photo, gray):
        assert np.array_equal(EffectsConfig().apply(img, rng()), img)
    neutral = EffectsConfig(ColorShift(0, 1, 0), Photometric(0, 1, 1), Clouds(coverage=0.0), Haze(1.0), MotionBlur(0.5), SensorNoise(0, 0), Jpeg(0))
    assert not neutral.active and np.array_equal(neutral.apply(photo, rng()), photo)


def test_deterministic_per_seed_and_shape_preserved(photo):
    assert all(EVERY.__dict__[f.name].active for f in fields(EffectsConfig))  # every effect is exercised
    a, b, c = EVERY.apply(photo, rng(1)), EVERY.apply(photo, rng(1)), EVERY.apply(photo, rng(2))
    assert a.shape == photo.shape and a.dtype == np.uint8
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    gray = cv2.cvtColor(photo, cv2.COLOR_RGB2GRAY)
    assert EVERY.apply(gray, rng(1)).shape == gray.shape


def test_turning_an_effect_on_does_not_change_another_ones_randomness(photo):
    noise_only = EffectsConfig(noise=SensorNoise(3.0)).apply(photo, rng(4)).astype(int)
    clouds = EffectsConfig(clouds=Clouds(coverage=0.3))
    cloud_only = clouds.apply(photo, rng(4))
    both = EffectsConfig(clouds=clouds.clouds, noise=SensorNoise(3.0)).apply(photo, rng(4)).astype(int)
    clear = np.all(cloud_only == photo, axis=2)
    assert 0.3 < clear.mean() < 0.8
    # Where there is no cloud the noise is the same draw (a few pixels under a faint cloud
    # edge round differently); an unrelated noise draw would match at only ~15 % of them.
    assert np.mean(np.all(both[clear] == noise_only[clear], axis=1)) > 0.98
    other = EffectsConfig(noise=SensorNoise(3.0)).apply(photo, rng(5)).astype(int)
    assert np.mean(np.all(other[clear] == noise_only[clear], axis=1)) < 0.1


def test_photometric_directions(photo):
    base = luma(photo)
    brighter = luma(EffectsConfig(photometric=Photometric(brightness=0.1)).apply(photo, rng()))
    flatter = luma(EffectsConfig(photometric=Photometric(contrast=0.6)).apply(photo, rng()))
    darker_mid = luma(EffectsConfig(photometric=Photometric(gamma=1.5)).apply(photo, rng()))
    assert brighter.mean() == pytest.approx(base.mean() + 25.5, abs=3.0)
    assert flatter.std() == pytest.approx(0.6 * base.std(), rel=0.03)
    assert darker_mid.mean() < base.mean() - 10


def test_color_hue_saturation_and_season():
    px = np.array([[[200, 30, 30], [40, 160, 50], [120, 120, 120]]], np.uint8)  # red, green (vegetation), grey
    rotated = EffectsConfig(color=ColorShift(hue_deg=120.0)).apply(px, rng())
    assert np.argmax(rotated[0, 0]) == 1  # red -> green
    assert np.abs(rotated[0, 2].astype(int) - 120).max() <= 1  # grey stays grey
    grey = EffectsConfig(color=ColorShift(saturation=0.0)).apply(px, rng())
    assert np.ptp(grey[0].astype(int), axis=1).max() <= 1
    autumn = EffectsConfig(color=ColorShift(season=1.0)).apply(px, rng()).astype(int)
    r0, g0, _ = px[0, 1].astype(int)
    r1, g1, b1 = autumn[0, 1]
    assert r1 > r0 + 20 and g1 < g0 and r1 > b1  # vegetation turns yellow-brown
    assert np.array_equal(autumn[0, 2], px[0, 2]) and np.abs(autumn[0, 0] - px[0, 0]).max() <= 1  # non-vegetation untouched


def test_haze_raises_darks_toward_airlight_and_lowers_contrast(photo):
    t, a = 0.6, 210.0
    hazy = EffectsConfig(haze=Haze(transmission=t, airlight=a)).apply(photo, rng())
    assert np.abs(hazy.astype(float) - (photo * t + a * (1 - t))).max() <= 0.51  # I = J t + A (1 - t)
    dark = luma(photo) < np.percentile(luma(photo), 5)
    assert luma(hazy)[dark].min() >= a * (1 - t) - 1
    assert luma(hazy)[dark].mean() > luma(photo)[dark].mean() + 30
    assert luma(hazy).std() == pytest.approx(t * luma(photo).std(), rel=0.02)
    graded = luma(EffectsConfig(haze=Haze(transmission=0.9, gradient=0.5)).apply(photo, rng()))
    assert np.mean(np.abs(graded[:40] - luma(photo)[:40])) > np.mean(np.abs(graded[-40:] - luma(photo)[-40:]))


def test_clouds_cover_the_requested_fraction_with_soft_edges(photo):
    c = Clouds(coverage=0.35, scale_px=120.0)
    mask = c.mask(photo.shape[:2], rng(3))
    assert np.mean(mask > 0.5) == pytest.approx(0.35, abs=0.05)
    assert 0.01 < np.mean((mask > 0.05) & (mask < 0.95)) < 0.3  # soft edges, not a hard step
    assert np.abs(np.diff(mask, axis=1)).max() < 0.35  # and no hard step at pixel scale
    cloudy = c(photo.astype(np.float32), rng(3))  # the effect itself, drawing the same mask
    a = 0.9 * mask  # opacity 0.9, cloud value 235
    assert np.abs(luma(cloudy) - (luma(photo) * (1 - a) + 235 * a)).max() < 0.01
    assert luma(cloudy)[mask > 0.99].min() > 0.9 * 235
    assert np.array_equal(cloudy[mask == 0], photo[mask == 0])
    shade = EffectsConfig(clouds=Clouds(coverage=0.35, opacity=0.0, shadow_strength=0.5)).apply(photo, rng(3))
    assert luma(shade).mean() < luma(photo).mean() - 5
    assert np.all(shade.astype(int) <= photo.astype(int) + 1)


def test_motion_blur_lowers_high_frequencies_along_its_direction(photo):
    k = motion_blur_kernel(7.0, 0.0)
    assert k.sum() == pytest.approx(1.0, abs=1e-6)
    xs = np.arange(k.shape[1]) - k.shape[1] // 2
    assert np.sqrt((k.sum(axis=0) * xs**2).sum() * 12) == pytest.approx(7.0, rel=0.1)  # uniform over 7 px
    blurred = EffectsConfig(blur=MotionBlur(7.0, 0.0)).apply(photo, rng())
    assert hf_energy(blurred) < 0.5 * hf_energy(photo)
    vertical = luma(EffectsConfig(blur=MotionBlur(7.0, 90.0)).apply(photo, rng()))

    def grad(img, axis):
        return np.abs(np.diff(img, axis=axis)).mean()

    # Horizontal blur removes horizontal detail more than vertical blur does, and vice versa.
    assert grad(luma(blurred), 1) < 0.8 * grad(vertical, 1)
    assert grad(vertical, 0) < 0.8 * grad(luma(blurred), 0)


def test_sensor_noise_read_and_shot():
    flat = np.full((200, 200), 60, np.uint8)
    bright = np.full((200, 200), 200, np.uint8)
    read = EffectsConfig(noise=SensorNoise(read_sigma=4.0)).apply(flat, rng(1)).astype(float)
    assert (read - 60).std() == pytest.approx(4.0, rel=0.05)
    assert abs((read - 60).mean()) < 0.1
    shot = EffectsConfig(noise=SensorNoise(shot_gain=0.5))
    dark_sd = (shot.apply(flat, rng(1)).astype(float) - 60).std()
    bright_sd = (shot.apply(bright, rng(1)).astype(float) - 200).std()
    assert dark_sd == pytest.approx(np.sqrt(30.0), rel=0.05) and bright_sd == pytest.approx(10.0, rel=0.05)


def test_jpeg_lower_quality_more_error(photo):
    err = [np.abs(Jpeg(q)(photo).astype(int) - photo).mean() for q in (95, 50, 10)]
    assert err[0] < err[1] < err[2] and err[0] > 0
    red = np.zeros((64, 64, 3), np.uint8)
    red[..., 0] = 200
    assert np.argmax(Jpeg(80)(red).reshape(-1, 3).mean(axis=0)) == 0  # channel order kept


def test_random_effects_seeded_within_ranges():
    r = EffectRanges()
    cfgs = [random_effects(rng(s), r) for s in range(200)]
    assert random_effects(rng(3), r) == cfgs[3] and cfgs[3] != cfgs[4]
    on = [c.haze.active for c in cfgs]
    assert 0.15 < np.mean(on) < 0.45  # p_haze = 0.3
    for c in cfgs:
        if c.photometric.active:
            assert r.contrast[0] <= c.photometric.contrast <= r.contrast[1]
            assert r.gamma[0] <= c.photometric.gamma <= r.gamma[1]
        if c.jpeg.active:
            assert r.jpeg_quality[0] <= c.jpeg.quality <= r.jpeg_quality[1]
        if c.blur.active:
            assert r.blur_length_px[0] <= c.blur.length_px <= r.blur_length_px[1]
    never = EffectRanges(**{f.name: 0.0 for f in fields(EffectRanges) if f.name.startswith("p_")})
    assert not random_effects(rng(1), never).active
    # Changing one range does not reshuffle the draws of another effect.
    other = EffectRanges(hue_deg=(-40.0, 40.0))
    assert all(random_effects(rng(s), other).photometric == random_effects(rng(s), r).photometric for s in range(20))


@pytest.mark.parametrize(
    "make, field",
    [
        (lambda: Haze(transmission=0.0), "effects.haze.transmission"),
        (lambda: Photometric(gamma=0.0), "effects.photometric.gamma"),
        (lambda: ColorShift(season=2.0), "effects.color.season"),
        (lambda: Clouds(coverage=1.5), "effects.clouds.coverage"),
        (lambda: Clouds(shadow_offset_px=(1.0,)), "effects.clouds.shadow_offset_px"),
        (lambda: MotionBlur(length_px=-1.0), "effects.blur.length_px"),
        (lambda: SensorNoise(read_sigma=float("nan")), "effects.noise.read_sigma"),
        (lambda: Jpeg(quality=101), "effects.jpeg.quality"),
        (lambda: Jpeg(quality=50.5), "effects.jpeg.quality"),
        (lambda: EffectsConfig(haze=0.5), "effects.haze"),
        (lambda: EffectRanges(contrast=(2.0, 1.0)), "effect_ranges.contrast"),
        (lambda: EffectRanges(p_haze=1.5), "effect_ranges.p_haze"),
        (lambda: EffectsConfig().apply(np.zeros((4, 4), np.float32), rng()), "effects.apply"),
        (lambda: EffectsConfig().apply(np.zeros((4, 4), np.uint8), 0), "effects.apply"),
        (lambda: random_effects(1), "random_effects"),
        (lambda: effects_preset("stormy"), "effects.preset"),
    ],
)
def test_bad_config_names_the_field(make, field):
    with pytest.raises(ConfigError, match=field):
        make()
