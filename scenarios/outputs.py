"""The files a run (or a replay) writes into its output folder, and the check made on that
folder before any work: it must be a folder that can be written, and must not hold another
run's outputs unless the user asked to replace them (`--overwrite`), so runs never mix."""

from __future__ import annotations

import contextlib
import tempfile
from pathlib import Path

from orthonav.nav.errors import ConfigError

# Everything `orthonav run` writes (scenarios.report.write_outputs and the recorder); a replay
# writes the same minus the recordings.
RUN_OUTPUTS = ("metrics.json", "report.md", "error.png", "track.png", "nees.png", "estimate.tum", "truth.tum",
               "flight.mcap", "flight.rrd")


def previous_outputs(out: Path) -> list[str]:
    """The run outputs already in `out` (empty when it does not exist)."""
    return [n for n in RUN_OUTPUTS if (out / n).exists()] if out.is_dir() else []


def prepare_output_folder(out: Path, overwrite: bool = False) -> None:
    """Check `out` before a run: a writable folder (made when missing) holding no other run's
    outputs; with `overwrite` those outputs are removed first. Raises ConfigError naming the
    folder and what is wrong; nothing is removed unless the check passes."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: is a file, not a folder")
    old = previous_outputs(out)
    if old and not overwrite:
        raise ConfigError(f"--out {out}: holds another run's outputs ({', '.join(old)}); pass --overwrite to "
                          "replace them, or choose another folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".orthonav-write-check-"):
            pass
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    for name in old:
        with contextlib.suppress(FileNotFoundError):
            (out / name).unlink()
