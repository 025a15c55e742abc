"""`orthonav avl-bench` (registered in scenarios.cli): the paper-style absolute-visual-localization
benchmark (scenarios.avl_bench) over a shipped map or any georeferenced orthophoto.

    orthonav avl-bench --map autzen --matchers sift,orb --frames 50 --json runs/avl/autzen.json
    orthonav avl-bench --map my_area.tif --frames-dir my_flight/ --matchers sift
    orthonav avl-bench --map summer.tif --render autumn.tif --matchers sift,litesam
"""

from __future__ import annotations

from pathlib import Path

import typer

from orthonav.nav.errors import OrthonavError
from orthonav.scenarios.cli_common import exit_if_unavailable, fail


def avl_bench(
    map_name: str = typer.Option("autzen", "--map", help="shipped map name (autzen, vienna) or a path to a GeoTIFF"),
    matchers: str = typer.Option("litesam,litesam-opt,aliked-lightglue,sift,orb", "--matchers", help="comma-separated names"),
    json_path: Path | None = typer.Option(None, "--json", help="write the table, rows and per-frame results here"),
    plot_path: Path | None = typer.Option(None, "--plot", help="PNG plot (default: beside --json, same name)"),
    frames: int = typer.Option(50, "--frames", min=1, help="frames per band (the same frames in every band)"),
    bands: str = typer.Option("near,easy,moderate,hard", "--bands", help="prior offset bands: near (0-50 m), easy (0-150), "
                              "moderate (150-300), hard (300-600)"),
    agl: float = typer.Option(75.0, "--agl", help="frame height above the terrain, m (the footprint must fit the held-out strip)"),
    effects: str = typer.Option("random", "--effects", help="camera effects: 'random' (per frame) or a preset (off, mild, harsh, epoch, epoch:S)"),
    frames_dir: Path | None = typer.Option(None, "--frames-dir", help="real frames: folder with camera.toml and frames.csv"),
    render: Path | None = typer.Option(None, "--render", help="render the frames from this raster of the same area "
                                                               "(a second epoch or sensor); the map stays --map"),
    heading_sigma: float = typer.Option(5.0, "--heading-sigma-deg", help="prior heading error σ (drawn and claimed)"),
    altitude_sigma: float = typer.Option(5.0, "--altitude-sigma-m", help="prior altitude error σ (drawn and claimed)"),
    max_tilt: float = typer.Option(3.0, "--max-tilt-deg", help="frame roll/pitch drawn uniform in ±this"),
    seed: int = typer.Option(0, "--seed", min=0),
    threads: int | None = typer.Option(None, "--threads", min=1, help="torch threads for the learned matchers"),
    litesam_weights: str | None = typer.Option(None, "--litesam-weights", help="LiteSAM weights path, or 'random' (plumbing only)"),
    max_crop_px: int = typer.Option(1600, "--max-crop-px", help="localizer crop limit: larger priors are searched"),
    search_frame_px: int | None = typer.Option(None, "--search-frame-px",
                                               help="frame long side at the search GSD (default: each matcher's own, 128 LiteSAM, 192 others)"),
    window_px: int = typer.Option(768, "--window-px", help="search window side, px"),
    retry_frame_px: int = typer.Option(192, "--retry-frame-px", min=0,
                                       help="no candidate -> search again with this frame long side (if larger; 0: never)"),
    resolve_candidates: int = typer.Option(3, "--resolve-candidates", min=1,
                                           help="places tied at the search GSD refined and compared at full resolution (1: reject the tie)"),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="progress bar on stderr"),
) -> None:
    """Hit rate within 5/10/30 m, RMSE@30, matches and time per frame per prior-offset band (paper Table 4 form)."""
    from orthonav.matcher import LocalizerConfig
    from orthonav.matcher.relocalize import RelocalizerConfig
    from orthonav.scenarios.avl_bench import AvlConfig, run_avl_bench

    names = [n.strip() for n in matchers.split(",") if n.strip()]
    try:
        cfg = AvlConfig(frames=frames, bands=tuple(b.strip() for b in bands.split(",") if b.strip()), agl_m=agl,
                        max_tilt_deg=max_tilt, effects=effects, heading_sigma_deg=heading_sigma,
                        altitude_sigma_m=altitude_sigma, seed=seed, localizer=LocalizerConfig(max_crop_px=max_crop_px),
                        relocalizer=RelocalizerConfig(search_frame_px=search_frame_px, window_px=window_px,
                                                      retry_frame_px=retry_frame_px or None,
                                                      resolve_candidates=resolve_candidates))
        if plot_path is None and json_path is not None:
            plot_path = json_path.with_suffix(".png")
        report = run_avl_bench(map_name, names, cfg, frames_dir=frames_dir, render=render, litesam_weights=litesam_weights,
                               threads=threads, json_path=None, plot_path=plot_path, progress=progress,
                               log=lambda m: typer.echo(m, err=True))
    except OrthonavError as exc:
        fail(exc)
    report["machine"] = machine(threads)
    typer.echo(report["table"])
    if json_path is not None:
        from orthonav.scenarios.avl_bench import write_json

        write_json(report, json_path)
        typer.echo(f"wrote {json_path}" + (f" and {plot_path}" if plot_path else ""), err=True)
    elif plot_path is not None:
        typer.echo(f"wrote {plot_path}", err=True)
    exit_if_unavailable(report["rows"], "avl-bench")


def machine(threads: int | None) -> dict:
    """The machine record (nav.provenance) with the threads asked for."""
    from orthonav.nav.provenance import machine as machine_record

    info = machine_record()
    info["threads_requested"] = threads
    return info
