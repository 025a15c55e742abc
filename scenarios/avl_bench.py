"""The absolute-visual-localization (AVL) benchmark behind `orthonav avl-bench`, in the form of
the LiteSAM paper's Table 4: a frame is registered against the map from a prior that is off by
0–150 m (easy), 150–300 m (moderate) or 300–600 m (hard); per difficulty the hit rate within
30 m (and 5 m, 10 m), RMSE over the 30 m hits, median matches and time per frame.

Frames. Rendered by `sim.camera` over the map's held-out strip — the southern
`holdout_fraction` (25 %) of the map by north coordinate, the definition training uses
(`matcher.training.data.holdout_split_north`), so a learned matcher never saw that ground —
at `agl_m` above the terrain, roll/pitch uniform in ±`max_tilt_deg`, heading uniform; a draw
is kept only if the frame's whole ground footprint, grown by the resampling support of the
pyramid level it is rendered from, lies in the strip (and on the map). The
default 75 m AGL gives an 87 m x 65 m footprint (108 m diagonal) for the 640x480, 60° camera:
it fits Vienna's 125 m strip (500 m x 125 m) at any heading. Camera effects: a `sim.effects`
preset, "random" (seeded `random_effects` per frame, the eval-matcher convention) or an
`EffectsConfig` of one's own (every frame; `benchmarks/avl_effects_ablation.py`). Or real
frames with truth from a folder (`load_frame_folder`).

Priors. For frame i and band [lo, hi]: offset distance uniform in [lo, hi], direction uniform,
heading error N(0, heading_sigma), altitude error N(0, altitude_sigma); the prior claims
σ_h = hi/3 (its 3σ reaches the band's edge), heading σ and vertical σ as drawn. Priors are not
clamped to the map: the 3σ region always contains the true position, which is on the map, so
it always meets the map; a prior off the map is searched like any other (windows off the map
are skipped). On a map smaller than the search radius (Vienna is 500 m across) the hard band
searches the whole map. Every matcher sees the same frames and the same priors; every band the
same frames.

Each prior goes through `matcher.Localizer` with relocalization on: the one-crop path when the
prior's region fits a crop, the search (`matcher.relocalize`) when not — so the time per frame
against the search radius (3σ: 50, 150, 300, 600 m) is the cost a user pays.

A miss is a frame without a fix or with a fix more than 30 m off; `wrong` counts the fixes more
than 30 m off (what would mislead a navigation filter).
"""

from __future__ import annotations

import csv
import json
import math
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from orthonav import matcher
from orthonav.matcher import Localizer, LocalizerConfig, NavPrior
from orthonav.matcher.relocalize import RelocalizerConfig, search_frame_px
from orthonav.matcher.training.data import SUPPORT_PX, holdout_split_north
from orthonav.nav.camera import PinholeCamera, camera_pose, image_to_ground
from orthonav.nav.errors import ConfigError, OrthonavError
from orthonav.nav.messages import AbsoluteFix, CameraFrame
from orthonav.nav.orthomap import OrthoMap
from orthonav.nav.rng import rng_for
from orthonav.nav.rotation import quat_from_euler, quat_multiply
from orthonav.nav.validate import non_negative, positive
from orthonav.sim.camera import CameraConfig, CameraRenderer
from orthonav.sim.effects import EffectsConfig, effects_preset, is_preset, preset_names, random_effects

MATCHERS = ("litesam", "litesam-opt", "aliked-lightglue", "sift", "orb")
# name -> prior offset band (m). "near" is not in the paper: it times the one-crop path (radius 50 m).
BANDS: dict[str, tuple[float, float]] = {"near": (0.0, 50.0), "easy": (0.0, 150.0), "moderate": (150.0, 300.0),
                                         "hard": (300.0, 600.0)}
HIT_M = (5.0, 10.0, 30.0)
CAMERA = PinholeCamera(640, 480, 60.0)


@dataclass(frozen=True)
class AvlConfig:
    """Benchmark settings (units in the names); see the module docstring."""

    frames: int = 50  # frames per band (the same frames in every band)
    bands: tuple[str, ...] = ("near", "easy", "moderate", "hard")
    agl_m: float = 75.0
    max_tilt_deg: float = 3.0
    effects: str | EffectsConfig = "random"  # a sim.effects preset name, "random", or an EffectsConfig (every frame)
    heading_sigma_deg: float = 5.0
    altitude_sigma_m: float = 5.0
    holdout_fraction: float = 0.25
    seed: int = 0
    camera: PinholeCamera = CAMERA
    localizer: LocalizerConfig = field(default_factory=LocalizerConfig)
    relocalizer: RelocalizerConfig = field(default_factory=RelocalizerConfig)

    def __post_init__(self) -> None:
        if isinstance(self.frames, bool) or not isinstance(self.frames, int) or self.frames < 1:
            raise ConfigError(f"avl.frames: expected a positive integer, got {self.frames!r}")
        bands = tuple(self.bands)
        unknown = [b for b in bands if b not in BANDS]
        if not bands or unknown:
            raise ConfigError(f"avl.bands: expected names from {list(BANDS)}, got {list(bands)}")
        object.__setattr__(self, "bands", bands)
        positive(self.agl_m, "avl.agl_m", ConfigError)
        for name in ("max_tilt_deg", "heading_sigma_deg", "altitude_sigma_m"):
            non_negative(getattr(self, name), f"avl.{name}", ConfigError)
        if self.max_tilt_deg >= 45.0:
            raise ConfigError(f"avl.max_tilt_deg: expected a near-nadir tilt below 45 deg, got {self.max_tilt_deg}")
        if not isinstance(self.effects, EffectsConfig) and (
                not isinstance(self.effects, str) or (self.effects != "random" and not is_preset(self.effects))):
            raise ConfigError(f"avl.effects: expected 'random', a preset from {preset_names()} or an EffectsConfig, "
                              f"got {self.effects!r}")
        if not 0.0 < self.holdout_fraction <= 1.0:
            raise ConfigError(f"avl.holdout_fraction: expected a fraction in (0, 1], got {self.holdout_fraction}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ConfigError(f"avl.seed: expected a non-negative integer, got {self.seed!r}")
        for name, cls in (("camera", PinholeCamera), ("localizer", LocalizerConfig), ("relocalizer", RelocalizerConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"avl.{name}: expected a {cls.__name__}, got {type(getattr(self, name)).__name__}")


@dataclass(frozen=True)
class AvlFrame:
    """A frame and its truth: vehicle position (NED m), attitude (body->NED) and camera centre."""

    index: int
    frame: CameraFrame
    vehicle_ned: np.ndarray
    attitude: np.ndarray
    camera_ned: np.ndarray
    name: str = ""


@dataclass(frozen=True)
class AvlPrior:
    frame: int
    band: str
    offset_m: float
    prior: NavPrior


@dataclass(frozen=True)
class FrameResult:
    """One localize call: horizontal/vertical error (inf without a fix), what it cost."""

    matcher: str
    band: str
    frame: int
    offset_m: float
    radius_m: float
    error_h_m: float
    error_v_m: float
    n_matches: int
    n_inliers: int
    seconds: float  # wall time of the localize call
    cpu_seconds: float  # process CPU time of the call (all threads): robust to other load on the machine
    reason: str  # "" for a fix
    searched: bool
    windows: int
    refine_runs: int = 0  # full-resolution refine calls of a search (2: the refine followed a fix off its candidate)
    search_passes: int = 0  # 2: the first search found no candidate and the retry frame size searched again
    tied: int = 0  # places tied at the search GSD and refined to break the tie (0: none)


# -- frames -------------------------------------------------------------------------------------
def heldout_north(ortho: OrthoMap, fraction: float) -> tuple[float, float]:
    """(north_min, north_split): the held-out strip, as training defines it."""
    return ortho.bounds_ne[0], holdout_split_north(ortho, fraction)


def frame_effects(effects: str | EffectsConfig, rng: np.random.Generator) -> EffectsConfig:
    """One frame's effects: drawn from `rng` for "random", else the preset or the config itself."""
    if isinstance(effects, EffectsConfig):
        return effects
    return random_effects(rng) if effects == "random" else effects_preset(effects)


def render_frames(ortho: OrthoMap, cfg: AvlConfig, max_draws_per_frame: int = 200,
                  source: OrthoMap | None = None) -> list[AvlFrame]:
    """`cfg.frames` frames whose footprint lies in the held-out strip (see the module docstring),
    rendered from `source` (another raster of the same area: a second epoch or sensor, in
    `ortho`'s frame) when given, else from `ortho` itself; the footprint must lie on both."""
    src = source if source is not None else ortho
    cam = cfg.camera
    n_lo, split = heldout_north(ortho, cfg.holdout_fraction)
    _, _, e0, e1 = ortho.bounds_ne
    box = np.array([[0.0, 0.0], [cam.width, 0.0], [cam.width, cam.height], [0.0, cam.height]])
    tilt = math.radians(cfg.max_tilt_deg)
    # As for training pairs: the footprint grown by the resampling support of the level it is read from.
    margin = SUPPORT_PX * ortho.level_gsd(ortho.level_for_gsd(max(cam.gsd_at(cfg.agl_m), ortho.gsd)))
    # One renderer without effects (its DEM set-up costs a second); each frame's effects are
    # applied after, with the frame's own seeded stream, before off-map pixels are blanked.
    renderer = CameraRenderer(src, cam, CameraConfig())
    frames: list[AvlFrame] = []
    k = 0
    while len(frames) < cfg.frames:
        if k >= max_draws_per_frame * cfg.frames:
            w, h = cam.width * cam.gsd_at(cfg.agl_m), cam.height * cam.gsd_at(cfg.agl_m)
            raise ConfigError(f"avl.agl_m: only {len(frames)} of {cfg.frames} frames fit the held-out strip of {ortho.name!r} "
                              f"(N {n_lo:.0f}..{split:.0f} m) at {cfg.agl_m:g} m AGL (footprint {w:.0f} x {h:.0f} m); "
                              "fly lower or hold out more")
        rng = rng_for(cfg.seed, f"avl.frame/{k}")
        k += 1
        north, east = rng.uniform(n_lo, split), rng.uniform(e0, e1)
        rpy = (float(rng.uniform(-tilt, tilt)), float(rng.uniform(-tilt, tilt)), float(rng.uniform(-math.pi, math.pi)))
        fx_seed = int(rng.integers(2**31))
        ground = float(ortho.ground_down(north, east))
        vehicle = np.array([north, east, ground - cfg.agl_m])
        att = quat_from_euler(*rpy)
        pose = camera_pose(cam, vehicle, att)
        corners = image_to_ground(cam, pose, box, ground)
        if not (np.all(np.isfinite(corners)) and np.all(corners[:, 0] < split - margin)
                and np.all(ortho.contains(corners[:, 0], corners[:, 1]))
                and (source is None or np.all(source.contains(corners[:, 0], corners[:, 1])))):
            continue
        fx_rng = np.random.default_rng(fx_seed)
        fx = frame_effects(cfg.effects, fx_rng)
        rendered = renderer.render(vehicle, att, float(len(frames)))
        image, valid = rendered.frame.image, rendered.frame.valid
        if fx.active:
            image = fx.apply(image, fx_rng)
            image[~valid] = 0
        frame = CameraFrame(rendered.frame.t, image, len(frames), valid)
        frames.append(AvlFrame(len(frames), frame, vehicle, att, rendered.pose.position_ned))
    return frames


def load_frame_folder(folder: str | Path, ortho: OrthoMap) -> tuple[PinholeCamera, list[AvlFrame]]:
    """Real frames with truth: `camera.toml` (width, height, hfov_deg) and `frames.csv` with
    columns image, roll_deg, pitch_deg, yaw_deg and either north_m, east_m, down_m (the map's
    NED frame) or lat_deg, lon_deg, height_m (WGS84, ellipsoidal height). Images are read as
    8-bit gray and must have the camera's size."""
    folder = Path(folder)
    cam_path, csv_path = folder / "camera.toml", folder / "frames.csv"
    for p in (cam_path, csv_path):
        if not p.is_file():
            raise ConfigError(f"avl.frames_dir: {p} not found (a frame folder holds camera.toml and frames.csv)")
    try:
        with cam_path.open("rb") as f:
            c = tomllib.load(f)
        cam = PinholeCamera(int(c["width"]), int(c["height"]), float(c["hfov_deg"]))
    except (KeyError, ValueError, TypeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{cam_path}: expected width, height and hfov_deg ({type(exc).__name__}: {exc})") from None
    with csv_path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise ConfigError(f"{csv_path}: no frames")
    frames = []
    for i, row in enumerate(rows):
        where = f"{csv_path} row {i + 2}"
        try:
            rpy = tuple(math.radians(float(row[k])) for k in ("roll_deg", "pitch_deg", "yaw_deg"))
            if row.get("north_m") not in (None, ""):
                vehicle = np.array([float(row[k]) for k in ("north_m", "east_m", "down_m")])
            else:
                vehicle = ortho.frame.geodetic_to_ned(float(row["lat_deg"]), float(row["lon_deg"]), float(row["height_m"]))
            name = row["image"]
        except (KeyError, ValueError, TypeError) as exc:
            raise ConfigError(f"{where}: expected image, roll_deg, pitch_deg, yaw_deg and north_m/east_m/down_m or "
                              f"lat_deg/lon_deg/height_m ({type(exc).__name__}: {exc})") from None
        img = cv2.imread(str(folder / name), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ConfigError(f"{where}: cannot read image {folder / name}")
        if img.shape != (cam.height, cam.width):
            raise ConfigError(f"{where}: image {name} is {img.shape[1]}x{img.shape[0]}, camera.toml says {cam.width}x{cam.height}")
        att = quat_from_euler(*rpy)
        vehicle = np.asarray(vehicle, float).reshape(3)
        frames.append(AvlFrame(i, CameraFrame(float(i), img), vehicle, att, camera_pose(cam, vehicle, att).position_ned, name))
    return cam, frames


# -- priors -------------------------------------------------------------------------------------
def draw_priors(frames: list[AvlFrame], cfg: AvlConfig) -> list[AvlPrior]:
    """One prior per frame and band (see the module docstring); seeded per (band, frame)."""
    out = []
    for band in cfg.bands:
        lo, hi = BANDS[band]
        sigma_h = hi / 3.0
        for fr in frames:
            rng = rng_for(cfg.seed, f"avl.prior/{band}/{fr.index}")
            dist, bearing = rng.uniform(lo, hi), rng.uniform(0.0, 2.0 * math.pi)
            dyaw = rng.normal(0.0, math.radians(cfg.heading_sigma_deg))
            dz = rng.normal(0.0, cfg.altitude_sigma_m)
            pos = fr.vehicle_ned + np.array([dist * math.cos(bearing), dist * math.sin(bearing), dz])
            att = quat_multiply(quat_from_euler(0.0, 0.0, dyaw), fr.attitude)  # yaw error about NED down
            cov = np.diag([sigma_h**2, sigma_h**2, max(cfg.altitude_sigma_m, 0.5) ** 2])
            prior = NavPrior(pos, att, cov, max(math.radians(cfg.heading_sigma_deg), math.radians(0.5)))
            out.append(AvlPrior(fr.index, band, float(dist), prior))
    return out


# -- running ------------------------------------------------------------------------------------
def localize_all(m, name: str, frames: list[AvlFrame], priors: list[AvlPrior], ortho: OrthoMap, cfg: AvlConfig,
                 camera: PinholeCamera, on_step=None) -> list[FrameResult]:
    """Every prior through the localizer (relocalization on) with matcher `m`."""
    loc = Localizer(m, cfg.localizer, cfg.relocalizer)
    by_index = {f.index: f for f in frames}
    out = []
    for p in priors:
        fr = by_index[p.frame]
        t0, c0 = time.perf_counter(), time.process_time()
        res = loc.localize_detailed(fr.frame, camera, p.prior, ortho)
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        r = res.result
        if isinstance(r, AbsoluteFix):
            d = r.position_ned - fr.camera_ned
            err_h, err_v, reason = float(np.linalg.norm(d[:2])), float(abs(d[2])), ""
        else:
            err_h = err_v = math.inf
            reason = str(r.reason.value)
        s = res.search
        search = (len(s.windows), s.refine_runs, s.passes, s.tied) if s is not None else (0, 0, 0, 0)
        out.append(FrameResult(name, p.band, p.frame, p.offset_m, BANDS[p.band][1], err_h, err_v, r.n_matches,
                               r.n_inliers, seconds, cpu, reason, s is not None, *search))
        if on_step is not None:
            on_step()
    return out


def summarize(results: list[FrameResult], band: str) -> dict:
    """One table row: hit rates (fractions), RMSE@30, wrong fixes, matches, time, search."""
    rs = [r for r in results if r.band == band]
    e = np.array([r.error_h_m for r in rs])
    t = np.array([r.seconds for r in rs])
    hits = e <= 30.0
    reasons: dict[str, int] = {}
    for r in rs:
        if r.reason:
            reasons[r.reason] = reasons.get(r.reason, 0) + 1
    wins = [r.windows for r in rs if r.searched]
    return {
        "band": band, "offset_m": list(BANDS[band]), "radius_m": BANDS[band][1], "frames": len(rs),
        **{f"hit{int(h)}": float(np.mean(e <= h)) for h in HIT_M},
        "rmse30_m": float(np.sqrt(np.mean(e[hits] ** 2))) if hits.any() else None,
        "wrong_fix": float(np.mean(np.isfinite(e) & ~hits)), "fix_rate": float(np.mean(np.isfinite(e))),
        "median_matches": float(np.median([r.n_matches for r in rs])),
        "t_median_s": float(np.median(t)), "t_p95_s": float(np.percentile(t, 95)),
        "cpu_median_s": float(np.median([r.cpu_seconds for r in rs])),
        "searched": float(np.mean([r.searched for r in rs])),
        "retried": float(np.mean([r.search_passes > 1 for r in rs])),
        "tied": float(np.mean([r.tied > 1 for r in rs])),
        "median_windows": float(np.median(wins)) if wins else 0.0, "rejections": reasons,
    }


def run_avl_bench(map_name: str | Path, matchers=MATCHERS, cfg: AvlConfig | None = None, *, frames_dir: str | Path | None = None,
                  render: str | Path | None = None, litesam_weights: str | None = None, threads: int | None = None,
                  json_path: str | Path | None = None, plot_path: str | Path | None = None, progress: bool = False,
                  log=print) -> dict:
    """Run the benchmark; returns a JSON-ready dict (settings, rows, per-frame results, table)
    and writes it to `json_path` and the plot to `plot_path` when given. A matcher that cannot
    be built (e.g. LiteSAM without trained weights) is a row with its error. `render`: a second
    raster of the same area the frames are rendered from (the map stays `map_name`), so a
    user with two epochs of their own area scores the real gap."""
    from orthonav.nav.maps import load_map

    cfg = cfg or AvlConfig()
    names = [matchers] if isinstance(matchers, str) else list(matchers)
    for n in names:
        if n not in matcher.available():
            raise ConfigError(f"avl.matchers: unknown matcher {n!r}; expected names from {matcher.available()}")
    if not names:
        raise ConfigError("avl.matchers: expected at least one matcher name")
    ortho = load_map(map_name)
    if render is not None and frames_dir is not None:
        raise ConfigError("avl.render: frames come either from --frames-dir or are rendered (--render), not both")
    source = load_map(render, origin=ortho.frame).on_terrain_of(ortho) if render is not None else None
    t0 = time.perf_counter()
    if frames_dir is not None:
        camera, frames = load_frame_folder(frames_dir, ortho)
        frames = frames[: cfg.frames]
    else:
        camera, frames = cfg.camera, render_frames(ortho, cfg, source=source)
    priors = draw_priors(frames, cfg)
    fx_label = cfg.effects if isinstance(cfg.effects, str) else "custom"
    log(f"avl-bench: {len(frames)} frames x {len(cfg.bands)} bands over {ortho.name!r} "
        f"({'frames from ' + str(frames_dir) if frames_dir else f'held-out strip, {cfg.agl_m:g} m AGL, effects {fx_label}'}"
        f"{', rendered from ' + str(render) if render is not None else ''}), "
        f"prepared in {time.perf_counter() - t0:.1f} s")
    results: list[FrameResult] = []
    rows: list[dict] = []
    with _progress(progress, len(names) * len(priors)) as step:
        for name in names:
            try:
                m = matcher.load_for_benchmark(name, litesam_weights, threads)
            except OrthonavError as exc:
                log(f"{name}: unavailable ({type(exc).__name__}: {exc})")
                rows.append({"matcher": name, "error": f"{type(exc).__name__}: {exc}"})
                step(name, len(priors))
                continue
            res = localize_all(m, name, frames, priors, ortho, cfg, camera, on_step=lambda name=name: step(name, 1))
            results += res
            frame_px = search_frame_px(cfg.relocalizer, m)
            rows += [{"matcher": name, "search_frame_px": frame_px, **summarize(res, b)} for b in cfg.bands]
    settings = {"map": ortho.name, "map_path": str(ortho.path), "frames": len(frames), "frames_dir": str(frames_dir) if frames_dir else None,
                "render": str(source.path) if source is not None else None,
                "camera": {"width": camera.width, "height": camera.height, "hfov_deg": camera.hfov_deg},
                "bands": {b: list(BANDS[b]) for b in cfg.bands}, "holdout_north_m": list(heldout_north(ortho, cfg.holdout_fraction)),
                **{k: v for k, v in asdict(cfg).items() if k not in ("camera", "bands", "localizer", "relocalizer")},
                "localizer": asdict(cfg.localizer), "relocalizer": asdict(cfg.relocalizer),
                "litesam_weights": litesam_weights, "threads": threads, "matchers": names}
    if isinstance(cfg.effects, EffectsConfig):  # a label for the table, the whole config beside it
        settings["effects"], settings["effects_config"] = fx_label, asdict(cfg.effects)
    report = {"settings": settings, "rows": rows, "frames": [_record(r) for r in results]}
    report["table"] = format_table(report)
    if json_path is not None:
        write_json(report, json_path)
    if plot_path is not None:
        plot(report, plot_path)
    return report


def write_json(report: dict, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n")
    return path


def _record(r: FrameResult) -> dict:
    d = asdict(r)
    for k in ("error_h_m", "error_v_m"):
        d[k] = None if not math.isfinite(d[k]) else d[k]
    return d


class _progress:
    """A rich progress bar over all localize calls (silent when off or not a terminal)."""

    def __init__(self, enabled: bool, total: int) -> None:
        self.enabled, self.total, self._bar = enabled, total, None

    def __enter__(self):
        if self.enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

            self._bar = Progress(TextColumn("[bold]avl-bench {task.fields[matcher]}"), BarColumn(), MofNCompleteColumn(),
                                 TimeElapsedColumn(), TimeRemainingColumn(), console=Console(stderr=True))
            self._bar.__enter__()
            self._task = self._bar.add_task("avl", total=self.total, matcher="")
        return self.step

    def step(self, name: str, n: int) -> None:
        if self._bar is not None:
            self._bar.update(self._task, advance=n, matcher=name)

    def __exit__(self, *exc) -> None:
        if self._bar is not None:
            self._bar.__exit__(*exc)


# -- output -------------------------------------------------------------------------------------
def format_table(report: dict) -> str:
    """The paper-style table (per matcher and band) and time per frame against search radius."""
    s = report["settings"]
    head = (f"AVL benchmark: map {s['map']}, {s['frames']} frames per band, "
            + (f"frames from {s['frames_dir']}" if s["frames_dir"] else
               f"held-out strip N {s['holdout_north_m'][0]:.0f}..{s['holdout_north_m'][1]:.0f} m, {s['agl_m']:g} m AGL, "
               f"effects {s['effects']}") + f", seed {s['seed']}")
    cols = f"{'matcher':<17}{'band':<9}{'offset m':>9}{'hit@5':>7}{'hit@10':>7}{'hit@30':>7}{'RMSE@30':>8}{'wrong':>6}" \
           f"{'matches':>8}{'t med s':>8}{'t p95 s':>8}{'cpu med':>8}{'search':>7}{'retry':>6}{'tie':>5}{'windows':>8}"
    lines = [head, cols]
    for r in report["rows"]:
        if "error" in r:
            lines.append(f"{r['matcher']:<17}unavailable: {r['error']}")
            continue
        rmse = f"{r['rmse30_m']:.2f}" if r["rmse30_m"] is not None else "-"
        lines.append(f"{r['matcher']:<17}{r['band']:<9}{r['offset_m'][0]:>4.0f}-{r['offset_m'][1]:<4.0f}"
                     f"{100 * r['hit5']:>7.1f}{100 * r['hit10']:>7.1f}{100 * r['hit30']:>7.1f}{rmse:>8}"
                     f"{100 * r['wrong_fix']:>6.1f}{r['median_matches']:>8.0f}{r['t_median_s']:>8.2f}{r['t_p95_s']:>8.2f}"
                     f"{r['cpu_median_s']:>8.2f}{100 * r['searched']:>6.0f}%{100 * r.get('retried', 0.0):>5.0f}%"
                     f"{100 * r.get('tied', 0.0):>4.0f}%{r['median_windows']:>8.0f}")
    ok = [r for r in report["rows"] if "error" not in r]
    if ok:
        names = list(dict.fromkeys(r["matcher"] for r in ok))
        lines += ["", "time per frame (median / p95 s, median search windows) against search radius (prior 3σ):",
                  f"{'radius m':>9}" + "".join(f"{n:>22}" for n in names)]
        for radius in sorted({r["radius_m"] for r in ok}):
            cells = []
            for n in names:
                r = next((x for x in ok if x["matcher"] == n and x["radius_m"] == radius), None)
                cells.append(f"{r['t_median_s']:.2f} / {r['t_p95_s']:.2f} ({r['median_windows']:.0f})" if r else "-")
            lines.append(f"{radius:>9.0f}" + "".join(f"{c:>22}" for c in cells))
    lines.append("hit@X: share of frames with a fix within X m (no fix = miss); wrong: fixes more than 30 m off; "
                 "t: wall time per frame; cpu: process CPU time per frame (all threads); "
                 "search: share of frames searched (the rest: one crop); retry: share searched again with the larger "
                 "retry frame after no candidate; tie: share whose search refined places that scored alike at the "
                 "search GSD, the tie broken or not (none with resolve_candidates 1); windows: median search windows "
                 "of those (of the last pass)")
    return "\n".join(lines)


def plot(report: dict, path: str | Path) -> Path:
    """PNG: hit rate within 30 m against the prior offset (50 m bins), and time per frame
    against the search radius, one line per matcher."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recs = report["frames"]
    fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(11, 4.2))
    edges = np.arange(0.0, 650.0, 50.0)
    for name in dict.fromkeys(r["matcher"] for r in recs):
        rs = [r for r in recs if r["matcher"] == name]
        off = np.array([r["offset_m"] for r in rs])
        hit = np.array([r["error_h_m"] is not None and r["error_h_m"] <= 30.0 for r in rs])
        idx = np.digitize(off, edges) - 1
        xs, ys = [], []
        for b in range(len(edges) - 1):
            sel = idx == b
            if sel.any():
                xs.append((edges[b] + edges[b + 1]) / 2)
                ys.append(100.0 * hit[sel].mean())
        ax0.plot(xs, ys, "o-", label=name)
        radii = sorted({r["radius_m"] for r in rs})
        ax1.plot(radii, [np.median([r["seconds"] for r in rs if r["radius_m"] == x]) for x in radii], "o-", label=name)
    ax0.set(xlabel="prior offset (m)", ylabel="hit rate within 30 m (%)", ylim=(0, 105),
            title=f"AVL hit rate, map {report['settings']['map']}")
    ax1.set(xlabel="search radius = prior 3σ (m)", ylabel="median time per frame (s)", title="time per frame")
    for ax in (ax0, ax1):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
