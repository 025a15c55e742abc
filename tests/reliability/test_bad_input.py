"""Bad inputs and faults through the CLI, table-driven: each case runs one command as a user
would (in-process, the real components behind it) and must exit with the stated code, print
no traceback, and name the file, key or value that is wrong. (Signals on real child processes
are in tests/scenarios/test_interrupt.py.)"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from orthonav.nav.maps import MAPS_DIR
from orthonav.scenarios.cli import app

EXIT_BAD_INPUT = 2


@dataclasses.dataclass(frozen=True)
class Case:
    """`argv` (with {tmp} for the case's folder, {...} for what `setup` returns), the exit code
    expected and a regex the output must match (the thing named)."""

    name: str
    argv: tuple[str, ...]
    code: int
    says: str
    setup: Callable[[Path], dict[str, str]] | None = None


def _write(tmp: Path, name: str, text: str | bytes) -> str:
    path = tmp / name
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    return str(path)


def _truncated_map(tmp: Path) -> dict[str, str]:
    whole = (MAPS_DIR / "vienna" / "ortho.tif").read_bytes()
    return {"map": _write(tmp, "cut.tif", whole[: len(whole) // 2])}


def _tiny_map(tmp: Path) -> dict[str, str]:
    import rasterio
    from rasterio.transform import from_origin

    path = tmp / "one.tif"
    with rasterio.open(path, "w", driver="GTiff", height=1, width=1, count=3, dtype="uint8", crs="EPSG:32610",
                       transform=from_origin(500000, 4800000, 0.3, 0.3)) as d:
        d.write(np.zeros((3, 1, 1), np.uint8))
    return {"map": str(path)}


def _nan_weights(tmp: Path) -> dict[str, str]:
    from safetensors.numpy import load_file, save_file

    from orthonav.matcher.litesam.inference import DEFAULT_WEIGHTS

    tensors = load_file(DEFAULT_WEIGHTS)
    first = sorted(tensors)[0]
    tensors[first] = np.full_like(tensors[first], np.nan)
    path = tmp / "nan.safetensors"
    save_file(tensors, str(path))
    return {"weights": str(path), "tensor": first}


def _file(tmp: Path) -> dict[str, str]:
    return {"file": _write(tmp, "a_file.txt", "x")}


def _previous_run(tmp: Path) -> dict[str, str]:
    run = tmp / "run"
    run.mkdir()
    (run / "metrics.json").write_text("{}")
    return {"run": str(run)}


def _not_mcap(tmp: Path) -> dict[str, str]:
    return {"mcap": _write(tmp, "bad.mcap", b"not an mcap recording")}


def _syntax(tmp: Path) -> dict[str, str]:
    return {"toml": _write(tmp, "bad.toml", 'name = "x"\nduration_s = 10.0\n[route\nkind = "racetrack"\n')}


DEMO = ("run", "demo", "--out", "{tmp}/out")
CASES = [
    # scenario files and overrides
    Case("missing scenario", ("run", "{tmp}/nope.toml", "--out", "{tmp}/o"), 2, r"nope"),
    Case("TOML syntax error", ("run", "{toml}", "--out", "{tmp}/o"), 2, r"bad\.toml: TOML syntax error.*line 3", _syntax),
    Case("unknown key", (*DEMO, "--set", "vehicle.wings=2"), 2, r"vehicle\.wings"),
    Case("wrong type", (*DEMO, "--set", "duration_s='long'"), 2, r"duration_s"),
    Case("negative duration", (*DEMO, "--set", "duration_s=-5"), 2, r"duration_s"),
    Case("override without =", (*DEMO, "--set", "duration_s"), 2, r"duration_s"),
    Case("unknown matcher", (*DEMO, "--set", "matcher.name='surf'"), 2, r"surf"),
    Case("unknown effects preset", (*DEMO, "--set", "camera.effects='stormy'"), 2, r"stormy"),
    Case("epoch strength out of range", (*DEMO, "--set", "faults.appearance_shift='epoch:7'"), 2, r"epoch:7"),
    Case("even scale hypotheses", (*DEMO, "--set", "matcher.localizer.scale_hypotheses=2"), 2, r"scale_hypotheses"),
    Case("route off the map", (*DEMO, "--set", "route.center_ne=[5000.0, 0.0]"), 2, r"demo\.toml: route 'demo'"),
    Case("unknown shipped scenario", ("run", "nonexistent", "--out", "{tmp}/o"), 2, r"nonexistent"),
    Case("denial window ends before it starts", (*DEMO, "--set", "gps_denial.windows=[[50.0, 10.0]]"), 2, r"gps_denial"),
    Case("zero camera rate", (*DEMO, "--set", "camera.rate_hz=0"), 2, r"camera\.rate_hz"),
    Case("unknown estimator", (*DEMO, "--set", "estimator.name='ukf'"), 2, r"ukf"),
    Case("unknown IMU preset", (*DEMO, "--set", "sensors.imu.preset='toy'"), 2, r"toy"),
    Case("unknown route kind", (*DEMO, "--set", "route.kind='spiral'"), 2, r"spiral"),
    Case("unknown aircraft", (*DEMO, "--set", "vehicle.aircraft='Concorde'"), 2, r"Concorde"),
    Case("unknown image format", (*DEMO, "--set", "record.image_format='gif'"), 2, r"image_format"),
    Case("LiteSAM input too small", (*DEMO, "--set", "matcher.name='litesam'", "--set", "matcher.input_size=16"), 2,
         r"input_size"),
    Case("LiteSAM option on SIFT", (*DEMO, "--set", "matcher.input_size=256"), 2, r"input_size: only applies"),
    Case("too many rotation hypotheses", (*DEMO, "--set", "matcher.localizer.rotation_hypotheses=100"), 2,
         r"rotation_hypotheses"),
    Case("heading offset without a prior start", (*DEMO, "--set", "estimator.prior.heading_offset_deg=10.0"), 2,
         r"heading_offset_deg: only applies with init = 'prior'"),
    Case("field of view out of range", (*DEMO, "--set", "camera.hfov_deg=200.0"), 2, r"hfov_deg"),
    Case("missing sweep file", ("sweep", "{tmp}/none.toml", "--out", "{tmp}/o"), 2, r"none\.toml"),
    Case("sweep with a bad key", ("sweep", "{sweep}", "--out", "{tmp}/o"), 2, r"vehicle\.wings", lambda t: {
        "sweep": _write(t, "s.toml", 'name = "s"\nscenario = "demo"\nseeds = [0]\nset = ["vehicle.wings=2"]\n')}),
    Case("sweep file TOML syntax error", ("sweep", "{sweep}", "--out", "{tmp}/o"), 2, r"s\.toml: TOML syntax error",
         lambda t: {"sweep": _write(t, "s.toml", 'name = "s"\nscenario = \n')}),
    Case("sweep grid over seeds", ("sweep", "{sweep}", "--out", "{tmp}/o"), 2, r"grid\.seed", lambda t: {
        "sweep": _write(t, "s.toml", 'name = "s"\nscenario = "demo"\nseeds = [0]\n[grid]\nseed = [1, 2]\n')}),
    Case("sweep resume without results", ("sweep", "{sweep}", "--out", "{tmp}/o", "--resume"), 2, r"nothing to resume",
         lambda t: {"sweep": _write(t, "s.toml", 'name = "s"\nscenario = "demo"\nseeds = [0]\n')}),
    Case("demo negative duration", ("demo", "--out", "{tmp}/o", "--duration", "-5"), 2, r"duration_s"),
    Case("train-matcher TOML syntax error", ("train-matcher", "--config", "{cfg}"), 2, r"c\.toml", lambda t: {
        "cfg": _write(t, "c.toml", "[data\n")}),
    Case("export-matcher not a checkpoint", ("export-matcher", "{ckpt}", "--out", "{tmp}/w.safetensors"), 2, r"x\.pt",
         lambda t: {"ckpt": _write(t, "x.pt", b"not a torch checkpoint")}),
    Case("eval-matcher zero pairs", ("eval-matcher", "--matchers", "sift", "--pairs", "0"), 2, r"pairs"),
    Case("train-matcher missing config", ("train-matcher", "--config", "{tmp}/none.toml"), 2, r"none\.toml"),
    Case("train-matcher unknown key", ("train-matcher", "--config", "{cfg}"), 2, r"wings", lambda t: {
        "cfg": _write(t, "c.toml", "[data]\nwings = 2\n")}),
    Case("export-matcher missing checkpoint", ("export-matcher", "{tmp}/none.pt", "--out", "{tmp}/w.safetensors"), 2,
         r"none\.pt"),
    # maps
    Case("missing map", (*DEMO, "--set", "map.name='{tmp}/none.tif'"), 2, r"none\.tif"),
    Case("truncated map", (*DEMO, "--set", "map.name='{map}'"), 2, r"cut\.tif: cannot read the orthophoto's pixels", _truncated_map),
    Case("1x1 raster", (*DEMO, "--set", "map.name='{map}'"), 2, r"one\.tif: a 1 x 1 px raster is too small", _tiny_map),
    Case("folder as render raster", (*DEMO, "--set", "map.render='{tmp}'"), 2, r"map\.render: .* nor a file"),
    # weights
    Case("missing LiteSAM weights", (*DEMO, "--set", "matcher.name='litesam'", "--set", "matcher.weights='{tmp}/w.safetensors'"),
         2, r"w\.safetensors"),
    Case("NaN LiteSAM weights", (*DEMO, "--set", "matcher.name='litesam'", "--set", "matcher.weights='{weights}'"),
         2, r"nan\.safetensors", _nan_weights),
    # output folders
    Case("--out is a file", ("run", "demo", "--out", "{file}"), 2, r"a_file\.txt: is a file", _file),
    Case("--out under a file", ("run", "demo", "--out", "{file}/sub"), 2, r"cannot write there", _file),
    Case("--out holds another run", ("run", "demo", "--out", "{run}"), 2, r"holds another run's outputs \(metrics\.json",
         _previous_run),
    # recordings
    Case("replay of a missing file", ("replay", "{tmp}/none.mcap", "--out", "{tmp}/o"), 2, r"none\.mcap: no such recording"),
    Case("replay of a non-MCAP", ("replay", "{mcap}", "--out", "{tmp}/o"), 2, r"bad\.mcap.*not an MCAP", _not_mcap),
    Case("mavlink replay of a non-MCAP", ("mavlink", "--replay", "{mcap}"), 2, r"bad\.mcap", _not_mcap),
    # MAVLink
    Case("mavlink to a remote host", ("mavlink", "--out", "udpout:192.168.1.10:14550", "--scenario", "demo"), 2,
         r"--allow-remote"),
    Case("mavlink bad URL", ("mavlink", "--out", "serial:/dev/ttyUSB0:57600", "--scenario", "demo"), 2, r"not supported"),
    Case("mavlink bad port", ("mavlink", "--out", "udpout:127.0.0.1:99999", "--scenario", "demo"), 2, r"1\.\.65535"),
    # benchmarks on the CLI
    Case("avl-bench unknown band", ("avl-bench", "--bands", "extreme", "--no-progress"), 2, r"avl\.bands"),
    Case("avl-bench unknown matcher", ("avl-bench", "--matchers", "surf", "--no-progress"), 2, r"surf"),
    Case("avl-bench bad effects", ("avl-bench", "--effects", "epoch:x", "--no-progress"), 2, r"epoch:x"),
    Case("avl-bench missing map", ("avl-bench", "--map", "{tmp}/none.tif", "--no-progress"), 2, r"none\.tif"),
    Case("avl-bench missing frames folder", ("avl-bench", "--frames-dir", "{tmp}/none", "--matchers", "sift",
                                             "--no-progress"), 2, r"none"),
    Case("avl-bench missing render raster", ("avl-bench", "--render", "{tmp}/none.tif", "--matchers", "sift",
                                             "--frames", "1", "--no-progress"), 2, r"none\.tif"),
    Case("avl-bench render and frames folder", ("avl-bench", "--render", "{map}", "--frames-dir", "{tmp}", "--matchers",
                                                "sift", "--no-progress"), 2, r"avl\.render", _truncated_map),
    Case("avl-bench negative height", ("avl-bench", "--agl", "-5", "--matchers", "sift", "--no-progress"), 2, r"agl"),
    Case("eval-matcher size not a multiple of 32", ("eval-matcher", "--matchers", "sift", "--size", "100", "--no-crossdate"),
         2, r"32"),
    Case("ArduPilot SITL build not found", ("run", "ardupilot_plane_denied", "--out", "{tmp}/o", "--set",
                                             "autopilot.sitl_dir='{tmp}/no_sitl'"), 2, r"no_sitl; set autopilot\.sitl_dir or \$ORTHONAV_SITL_DIR"),
    Case("ArduPilot with a 5 Hz GPS", ("run", "ardupilot_plane_denied", "--out", "{tmp}/o",
                                         "--set", "sensors.gps.rate_hz=5.0"), 2, r"sensors\.gps\.rate_hz.*10 Hz"),
    Case("mavlink without a source", ("mavlink",), 2, r"--replay|--scenario"),
    Case("mavlink replay of a missing file", ("mavlink", "--replay", "{tmp}/none.mcap"), 2, r"none\.mcap"),
    Case("eval-matcher unknown matcher", ("eval-matcher", "--matchers", "surf"), 2, r"surf"),
    Case("eval-matcher bad effects", ("eval-matcher", "--matchers", "sift", "--effects", "bogus", "--no-crossdate",
                                      "--pairs", "1"), 2, r"bogus"),
    Case("eval-matcher missing cross-date folder", ("eval-matcher", "--matchers", "sift", "--crossdate-dir", "{tmp}/none",
                                                    "--pairs", "1", "--localizer-frames", "0"), 2, r"none"),
]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_is_a_clear_error(case: Case, tmp_path: Path):
    values = {"tmp": str(tmp_path), **(case.setup(tmp_path) if case.setup else {})}
    argv = [a.format(**values) for a in case.argv]
    result = CliRunner().invoke(app, argv)
    out = result.output
    assert result.exit_code == case.code, f"{case.name}: exit {result.exit_code}\n{out}"
    assert "Traceback" not in out and not (result.exception and not isinstance(result.exception, SystemExit)), out
    assert re.search(case.says.format(**values) if "{" in case.says else case.says, out, re.S), f"{case.name}: {out}"


def test_the_suite_holds_enough_cases():
    assert len(CASES) >= 60 and len({c.name for c in CASES}) == len(CASES)
