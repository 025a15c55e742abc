"""The AVL benchmark on a tiny set: frames over the held-out strip, priors per band, the table,
JSON and plot, unavailable matchers as rows, real-frame folders, the CLI command."""

from __future__ import annotations

import csv
import dataclasses
import json
import math

import cv2
import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from orthonav.matcher.training.data import holdout_split_north
from orthonav.nav.camera import camera_pose, image_to_ground
from orthonav.nav.errors import ConfigError
from orthonav.nav.maps import load_map
from orthonav.nav.rotation import euler_from_quat
from orthonav.scenarios.avl_bench import BANDS, AvlConfig, draw_priors, load_frame_folder, render_frames, run_avl_bench
from orthonav.scenarios.cli_avl import avl_bench


@pytest.fixture(scope="module")
def vienna():
    return load_map("vienna")


def test_frames_lie_in_the_held_out_strip_and_priors_in_their_band(vienna):
    cfg = AvlConfig(frames=4, bands=("easy", "hard"), seed=3)
    frames = render_frames(vienna, cfg)
    split = holdout_split_north(vienna, 0.25)
    box = np.array([[0, 0], [640, 0], [640, 480], [0, 480]], float)
    for f in frames:
        ground = float(vienna.ground_down(*f.vehicle_ned[:2]))
        assert f.vehicle_ned[2] == pytest.approx(ground - 75.0)
        corners = image_to_ground(cfg.camera, camera_pose(cfg.camera, f.vehicle_ned, f.attitude), box, ground)
        assert np.all(corners[:, 0] < split) and np.all(vienna.contains(corners[:, 0], corners[:, 1]))
    priors = draw_priors(frames, cfg)
    assert len(priors) == 8
    for p in priors:
        lo, hi = BANDS[p.band]
        truth = frames[p.frame].vehicle_ned
        assert lo <= p.offset_m <= hi
        assert np.linalg.norm(p.prior.position_ned[:2] - truth[:2]) == pytest.approx(p.offset_m)
        assert 3.0 * math.sqrt(p.prior.cov_position[0, 0]) == pytest.approx(hi)
    # Same seed, same frames and priors; another seed, others.
    again = render_frames(vienna, cfg)
    np.testing.assert_array_equal(again[2].frame.image, frames[2].frame.image)
    np.testing.assert_array_equal(draw_priors(again, cfg)[5].prior.position_ned, priors[5].prior.position_ned)
    other = render_frames(vienna, AvlConfig(frames=1, seed=4))
    assert not np.allclose(other[0].vehicle_ned, frames[0].vehicle_ned)


def test_tiny_bench_writes_table_json_and_plot(tmp_path, vienna):
    out = tmp_path / "avl.json"
    report = run_avl_bench("vienna", ["sift", "orb", "litesam"], AvlConfig(frames=2, bands=("near", "hard")),
                           litesam_weights=str(tmp_path / "missing.safetensors"), json_path=out,
                           plot_path=tmp_path / "avl.png", log=lambda m: None)
    data = json.loads(out.read_text())
    assert data["table"] == report["table"] and data["settings"]["map"] == "vienna"
    rows = {(r["matcher"], r.get("band")): r for r in data["rows"]}
    assert set(rows) == {("sift", "near"), ("sift", "hard"), ("orb", "near"), ("orb", "hard"), ("litesam", None)}
    assert "missing.safetensors" in rows[("litesam", None)]["error"]
    for (_name, band), r in rows.items():
        if band is None:
            continue
        assert r["frames"] == 2 and 0.0 <= r["hit5"] <= r["hit10"] <= r["hit30"] <= 1.0
        assert r["t_median_s"] > 0 and r["t_p95_s"] >= r["t_median_s"] and r["cpu_median_s"] > 0
    # A 50 m prior fits one crop; a 600 m prior on this 500 m map is searched.
    assert rows[("sift", "near")]["searched"] == 0.0 and rows[("sift", "hard")]["searched"] == 1.0
    assert rows[("sift", "hard")]["median_windows"] >= 2
    assert rows[("sift", "hard")]["hit30"] > 0 and rows[("sift", "hard")]["rmse30_m"] < 5.0
    # Every matcher saw the same priors.
    recs = data["frames"]
    assert len(recs) == 8
    by = {(r["matcher"], r["band"], r["frame"]): r["offset_m"] for r in recs}
    assert all(by[("sift", b, i)] == by[("orb", b, i)] for b in ("near", "hard") for i in range(2))
    for r in recs:
        assert (r["error_h_m"] is None) == bool(r["reason"])
        assert r["refine_runs"] == 0 if not r["searched"] else r["refine_runs"] >= (0 if r["reason"] else 1)
    table = report["table"]
    assert "hit@30" in table and "RMSE@30" in table and "litesam          unavailable" in table
    assert "against search radius" in table
    assert (tmp_path / "avl.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_real_frame_folder(tmp_path, vienna):
    frames = render_frames(vienna, AvlConfig(frames=2, seed=1))
    folder = tmp_path / "flight"
    folder.mkdir()
    (folder / "camera.toml").write_text("width = 640\nheight = 480\nhfov_deg = 60.0\n")
    with (folder / "frames.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["image", "north_m", "east_m", "down_m", "lat_deg", "lon_deg", "height_m", "roll_deg", "pitch_deg", "yaw_deg"])
        for fr in frames:
            name = f"f{fr.index}.png"
            cv2.imwrite(str(folder / name), fr.frame.gray)
            rpy = np.degrees(euler_from_quat(fr.attitude))
            if fr.index == 0:  # NED row
                w.writerow([name, *fr.vehicle_ned, "", "", "", *rpy])
            else:  # geodetic row
                lat, lon, h = vienna.frame.ned_to_geodetic(fr.vehicle_ned)
                w.writerow([name, "", "", "", repr(float(lat)), repr(float(lon)), repr(float(h)), *rpy])
    cam, loaded = load_frame_folder(folder, vienna)
    assert (cam.width, cam.height, cam.hfov_deg) == (640, 480, 60.0)
    for a, b in zip(loaded, frames):
        np.testing.assert_allclose(a.vehicle_ned, b.vehicle_ned, atol=1e-3)
        np.testing.assert_allclose(a.camera_ned, b.camera_ned, atol=1e-3)
    report = run_avl_bench("vienna", ["orb"], AvlConfig(frames=2, bands=("near",)), frames_dir=folder, log=lambda m: None)
    assert report["settings"]["frames_dir"] == str(folder) and report["rows"][0]["frames"] == 2
    (folder / "frames.csv").write_text("image,roll_deg\nf0.png,0\n")
    with pytest.raises(ConfigError, match=r"frames\.csv row 2"):
        load_frame_folder(folder, vienna)


def test_cli_avl_bench(tmp_path):
    app = typer.Typer()
    app.command("avl-bench")(avl_bench)
    app.command("noop")(lambda: None)  # two commands: the name is needed, as under `orthonav`
    out = tmp_path / "cli.json"
    args = ["avl-bench", "--map", "vienna", "--matchers", "orb", "--frames", "1", "--bands", "near", "--json", str(out),
            "--no-progress", "--resolve-candidates", "1", "--retry-frame-px", "0"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert "machine" in data and data["rows"][0]["matcher"] == "orb" and out.with_suffix(".png").is_file()
    header = next(line for line in result.output.splitlines() if line.startswith("matcher "))
    assert "hit@30" in header and header.split()[-2:] == ["tie", "windows"]
    reloc = data["settings"]["relocalizer"]
    assert reloc["resolve_candidates"] == 1 and reloc["retry_frame_px"] is None
    bad = CliRunner().invoke(app, ["avl-bench", "--map", "vienna", "--bands", "extreme", "--no-progress"])
    assert bad.exit_code == 2 and "avl.bands" in bad.output
    # A requested matcher that cannot load: the others are measured and written, then exit 2 naming it.
    partial = tmp_path / "partial.json"
    missing = CliRunner().invoke(app, [*args[:4], "orb,litesam", *args[5:9], "--json", str(partial), *args[11:],
                                       "--litesam-weights", str(tmp_path / "none.safetensors")])
    assert missing.exit_code == 2, missing.output
    assert "litesam" in missing.output and "none.safetensors" in missing.output
    assert {r["matcher"] for r in json.loads(partial.read_text())["rows"]} == {"orb", "litesam"}


def test_bad_settings_name_the_field(vienna):
    with pytest.raises(ConfigError, match=r"avl\.bands"):
        AvlConfig(bands=("extreme",))
    with pytest.raises(ConfigError, match=r"avl\.effects"):
        AvlConfig(effects="fog")
    with pytest.raises(ConfigError, match=r"avl\.effects"):
        AvlConfig(effects=["harsh"])
    with pytest.raises(ConfigError, match=r"avl\.frames"):
        AvlConfig(frames=0)
    with pytest.raises(ConfigError, match=r"avl\.matchers: unknown matcher 'surf'"):
        run_avl_bench("vienna", ["surf"], AvlConfig(frames=1), log=lambda m: None)
    # 250 m AGL: a 290 m wide footprint cannot fit Vienna's 125 m held-out strip.
    with pytest.raises(ConfigError, match=r"avl\.agl_m: only 0 of 2 frames fit"):
        render_frames(vienna, AvlConfig(frames=2, agl_m=250.0), max_draws_per_frame=10)


def test_effects_of_ones_own_render_like_the_preset_they_copy(vienna):
    from orthonav.sim.effects import Clouds, effects_preset

    harsh = effects_preset("harsh")
    a = render_frames(vienna, AvlConfig(frames=2, effects="harsh"))
    b = render_frames(vienna, AvlConfig(frames=2, effects=harsh))
    assert all(np.array_equal(x.frame.image, y.frame.image) for x, y in zip(a, b))
    clear = dataclasses.replace(harsh, clouds=Clouds(coverage=0.0))
    c = render_frames(vienna, AvlConfig(frames=2, effects=clear))
    assert all(np.array_equal(x.vehicle_ned, y.vehicle_ned) for x, y in zip(a, c))  # same draws, other effects
    assert not any(np.array_equal(x.frame.image, y.frame.image) for x, y in zip(a, c))
    rep = run_avl_bench("vienna", ["orb"], AvlConfig(frames=1, bands=("near",), effects=clear), log=lambda m: None)
    assert rep["settings"]["effects"] == "custom" and rep["settings"]["effects_config"]["clouds"]["coverage"] == 0.0
    json.dumps(rep["settings"])  # the report stays JSON


def test_effects_ablation_variants_take_out_one_effect_at_a_time():
    from benchmarks.avl_effects_ablation import variants
    from orthonav.sim.effects import EffectsConfig, effects_preset

    harsh, off = effects_preset("harsh"), EffectsConfig()
    v = variants("harsh")
    names = [f.name for f in dataclasses.fields(EffectsConfig) if getattr(harsh, f.name) != getattr(off, f.name)]
    assert v["harsh"] == harsh and len(v) == 1 + 2 * len(names) and "clouds" in names
    for n in names:
        assert getattr(v[f"harsh - {n}"], n) == getattr(off, n) and getattr(v[f"{n} only"], n) == getattr(harsh, n)
        others = [m for m in names if m != n]
        assert all(getattr(v[f"harsh - {n}"], m) == getattr(harsh, m) for m in others)
        assert all(getattr(v[f"{n} only"], m) == getattr(off, m) for m in others)


@pytest.fixture(scope="module")
def vienna_half_inverted(tmp_path_factory, vienna):
    """vienna's own GeoTIFF with its eastern half inverted (255 - value): a second raster of the
    same area differing in a known way."""
    import rasterio

    path = tmp_path_factory.mktemp("render") / "vienna_half_inverted.tif"
    with rasterio.open(vienna.path) as src:
        data, profile = src.read(), src.profile
    half = data.shape[2] // 2
    data[:, :, half:] = 255 - data[:, :, half:]
    profile.update(compress="deflate", photometric="rgb")  # lossless: the west half keeps its pixels exactly
    with rasterio.open(path, "w", **profile) as dst:
        dst.write(data)
    return path


def test_render_draws_the_frames_from_the_second_raster(vienna, vienna_half_inverted):
    path = vienna_half_inverted
    second = load_map(path, origin=vienna.frame).on_terrain_of(vienna)
    cfg = AvlConfig(frames=6, bands=("near",), seed=5, effects="off")
    own, other = render_frames(vienna, cfg), render_frames(vienna, cfg, source=second)
    half_px = vienna.rgb.shape[1] // 2
    pix_to_ne = np.linalg.inv(vienna.ne_to_pixel)
    boundary_e = float((pix_to_ne @ [half_px, 0.0, 1.0])[1])
    ys, xs = np.mgrid[8:480:16, 8:640:16]
    px = np.c_[xs.ravel(), ys.ravel()].astype(float) + 0.5
    n_east = n_west = 0
    for a, b in zip(own, other):
        assert np.allclose(a.vehicle_ned, b.vehicle_ned)  # the same poses, another raster
        ground = float(vienna.ground_down(*a.vehicle_ned[:2]))
        g = image_to_ground(cfg.camera, camera_pose(cfg.camera, a.vehicle_ned, a.attitude), px, ground)
        va = a.frame.image[ys.ravel(), xs.ravel()].astype(int)
        vb = b.frame.image[ys.ravel(), xs.ravel()].astype(int)
        east, west = g[:, 1] > boundary_e + 2.0, g[:, 1] < boundary_e - 2.0
        assert np.all(np.abs(vb[west] - va[west]) <= 1)
        assert np.all(np.abs(vb[east] - (255 - va[east])) <= 2)
        n_east, n_west = n_east + east.sum(), n_west + west.sum()
    assert n_east > 100 and n_west > 100  # both halves were seen
    report = run_avl_bench("vienna", ["orb"], AvlConfig(frames=1, bands=("near",), effects="off"), render=path, log=lambda m: None)
    assert report["settings"]["render"] == str(path)
    with pytest.raises(ConfigError, match="avl.render"):
        run_avl_bench("vienna", ["orb"], AvlConfig(frames=1), render=path, frames_dir=path.parent, log=lambda m: None)
