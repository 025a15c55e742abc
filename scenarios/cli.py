"""The `orthonav` command line."""

from __future__ import annotations

from pathlib import Path

import typer

from nav.errors import OrthonavError

app = typer.Typer(help="orthonav: closed-loop GPS-denied UAV navigation over real orthophotos.", no_args_is_help=True)


def _fail(exc: Exception) -> None:
    typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code=2)


@app.command()
def demo(
    out: Path = typer.Option(Path("runs/demo"), help="output folder"),
    duration: float = typer.Option(60.0, help="simulated seconds"),
    seed: int = typer.Option(0, help="scenario seed"),
) -> None:
    """Fly the demo route (J3Cub racetrack over Autzen) and write truth, sensor streams and frames."""
    from scenarios.demo import run_demo

    try:
        r = run_demo(out, duration_s=duration, seed=seed)
    except OrthonavError as exc:
        _fail(exc)
    typer.echo(f"flew {r.duration_s:.0f} s in {r.wall_s:.1f} s wall ({r.duration_s / r.wall_s:.0f}x real time)")
    typer.echo(f"cross-track error after capture: RMS {r.cross_track_rms_m:.1f} m, max {r.cross_track_max_m:.1f} m")
    typer.echo("wrote " + ", ".join(f"{k}: {v}" for k, v in r.counts.items()) + f" -> {r.out_dir}")


@app.command()
def version() -> None:
    """Print the orthonav version."""
    from importlib.metadata import version as v

    typer.echo(v("orthonav"))


if __name__ == "__main__":
    app()
