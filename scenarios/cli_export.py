"""`orthonav export tum` / `foxglove-layout`: files other tools read (registered in scenarios.cli).

A run already leaves estimate.tum and truth.tum at the epochs its metrics.json scores; this
exports every recorded epoch of a flight.mcap (a whole run, or an imported log) for plotting
(`evo_traj tum estimate.tum --ref truth.tum -p`).
"""

from __future__ import annotations

from pathlib import Path

import typer

from orthonav.nav.errors import LogError, OrthonavError
from orthonav.scenarios.cli_common import fail

export_app = typer.Typer(help="Export a recorded flight to files other tools read.", no_args_is_help=True)


def recording_path(run: Path) -> Path:
    """A run folder's flight.mcap, or the .mcap file given; LogError naming what is missing."""
    path = run / "flight.mcap" if run.is_dir() else run
    if not path.is_file():
        raise LogError(f"{run}: no recording here (expected a run folder holding flight.mcap, or an .mcap file)")
    return path


@export_app.command("tum")
def tum(
    run: Path = typer.Argument(..., help="a run folder (its flight.mcap) or an .mcap file"),
    out: Path = typer.Option(..., "--out", help="folder for estimate.tum and truth.tum"),
) -> None:
    """Every recorded estimate and truth sample as TUM files (local NED, s since start)."""
    import numpy as np

    from orthonav.logs.reader import read_flight
    from orthonav.logs.tum import TumTrajectory, write_tum

    try:
        flight = read_flight(recording_path(run), recover=True)
        tracks = {"estimate": flight.estimates, "truth": flight.truth}
        if not any(tracks.values()):
            raise LogError(f"{flight.path}: the recording holds neither estimates nor truth samples to export")
        out.mkdir(parents=True, exist_ok=True)
        for name, samples in tracks.items():
            if not samples:
                typer.secho(f"warning: {flight.path} holds no {name} samples: {name}.tum not written",
                            fg=typer.colors.YELLOW, err=True)
                continue
            traj = TumTrajectory(np.array([x.t for x in samples]), np.array([x.position_ned for x in samples]),
                                 np.array([x.attitude for x in samples])).finite()
            write_tum(out / f"{name}.tum", traj)
            typer.echo(f"{out / f'{name}.tum'}: {len(traj.t)} poses")
    except OrthonavError as exc:
        fail(exc)
    except OSError as exc:
        fail(LogError(f"{out}: cannot write the TUM files: {exc}"))


@export_app.command("foxglove-layout")
def foxglove_layout(out: Path = typer.Option(..., "--out", help="where to write the layout (a .json file)")) -> None:
    """Foxglove layout for orthonav recordings: map, error plot, camera and match overlays, 3D (Layouts -> Import)."""
    from importlib.resources import files

    layout = files("orthonav.logs").joinpath("foxglove_layout.json").read_text()
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(layout)
    except OSError as exc:
        fail(LogError(f"{out}: cannot write the layout: {exc.strerror or exc}"))
    typer.echo(f"{out}: import it in Foxglove (Layouts -> Import from file), then open a flight.mcap")
