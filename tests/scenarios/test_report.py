"""Run outputs: metrics.json with the required figures, report.md with its plots, flight.rrd,
and the `orthonav run` command."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import pytest
from typer.testing import CliRunner

from orthonav.scenarios.cli import app
from orthonav.scenarios.report import compute_metrics, write_outputs
from orthonav.scenarios.runner import run
from tests.scenarios.small_scenarios import BASE, make_scenario

REQUIRED = ("status", "duration_s", "rmse_h_m", "rmse_3d_m", "cep50_m", "cep95_m", "max_err_h_m", "final_err_h_m",
            "nees_pos_mean", "fix_accept_rate", "hit_rate_30m", "rmse_at_30m", "realtime_factor")
ERROR_FIGURES = ("rmse_h_m", "rmse_3d_m", "cep50_m", "cep95_m", "max_err_h_m", "final_err_h_m", "nees_pos_mean")


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    result = run(make_scenario("duration_s=20", "faults.outlier_rate=0.2"), out)
    return result, write_outputs(result, out), out


def test_metrics_json_holds_the_required_figures(outputs):
    result, metrics, out = outputs
    on_disk = json.loads((out / "metrics.json").read_text())
    assert on_disk == json.loads(json.dumps(metrics))
    for key in REQUIRED:
        assert on_disk[key] is not None, key
    assert on_disk["status"] == "completed" and on_disk["duration_s"] == pytest.approx(20.0)
    for key in ERROR_FIGURES:
        assert isinstance(on_disk["dead_reckoning"][key], float), key
    assert on_disk["cep50_m"] <= on_disk["cep95_m"] <= on_disk["max_err_h_m"]
    assert 0 < on_disk["fix_accept_rate"] <= 1 and on_disk["faults_injected"]["outlier"] > 0
    assert set(on_disk["stage_seconds"]) == {"sim", "sensors", "render", "matcher", "estimator", "dead_reckoning",
                                             "recording"}
    assert 0 < sum(on_disk["stage_share"].values()) <= 1.0 + 1e-9
    assert on_disk == json.loads(json.dumps(compute_metrics(result)))  # metrics are a function of the result


def test_report_and_plots(outputs):
    _, metrics, out = outputs
    text = (out / "report.md").read_text()
    assert text.startswith("# test: completed")
    assert f"| horizontal RMSE (m) | {metrics['rmse_h_m']:.2f} | {metrics['dead_reckoning']['rmse_h_m']:.2f} |" in text
    assert "GPS denied: 10–end s" in text and f"{metrics['realtime_factor']:.2f}×" in text
    for png in ("error.png", "track.png", "nees.png"):
        assert f"]({png})" in text
        img = cv2.imread(str(out / png))
        assert img is not None and img.shape[0] > 300 and img.std() > 10, png


def test_rerun_recording_verifies(outputs):
    pytest.importorskip("rerun")
    _, _, out = outputs
    rrd = out / "flight.rrd"
    assert rrd.is_file() and rrd.stat().st_size > 10_000
    cli = shutil.which("rerun", path=str(Path(sys.executable).parent))
    if cli is None:
        pytest.skip("the rerun CLI is not installed beside this Python")
    done = subprocess.run([cli, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    listing = subprocess.run([cli, "rrd", "print", str(rrd)], capture_output=True, text=True, timeout=60).stdout
    for entity in ("/map/image", "/map/truth", "/map/estimate", "/map/fixes", "/error_h/estimate"):
        assert entity in listing, entity


def test_a_run_that_ended_early_still_reports(tmp_path):
    r = run(make_scenario("sensors.imu.preset=tactical", "estimator.gtsam.factorization=CHOLESKY"), tmp_path)
    m = write_outputs(r, tmp_path)
    assert m["status"] == "solver_failed" and "Indeterminate" in m["reason"]
    assert (tmp_path / "report.md").read_text().startswith("# test: solver_failed")
    assert json.loads((tmp_path / "metrics.json").read_text())["rmse_h_m"] is None


def _scenario_file(tmp_path) -> Path:
    lines = [f'name = "{BASE["name"]}"', "duration_s = 12.0", "[map]", 'name = "autzen"', "[route]", 'kind = "racetrack"',
             "length_m = 500.0", "turn_radius_m = 180.0", "height_agl_m = 150.0", "[gps_denial]", "windows = [[6.0, inf]]",
             "[fix_source]", 'kind = "oracle"']
    p = tmp_path / "cli.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_cli_run_writes_everything_and_exits_by_status(tmp_path):
    path, out = _scenario_file(tmp_path), tmp_path / "out"
    result = CliRunner().invoke(app, ["run", str(path), "--out", str(out), "--set", "seed=2"])
    assert result.exit_code == 0, result.output
    assert "test: completed" in result.output and str(out / "report.md") in result.output
    for name in ("metrics.json", "report.md", "error.png", "track.png", "nees.png", "flight.mcap"):
        assert (out / name).is_file(), name
    assert json.loads((out / "metrics.json").read_text())["seed"] == 2
    bad = CliRunner().invoke(app, ["run", str(path), "--out", str(out), "--set", "route.kind=circle"])
    assert bad.exit_code == 2 and f"{path}: route" in bad.output and "circle" in bad.output
    early = CliRunner().invoke(app, ["run", str(path), "--out", str(tmp_path / "o2"), "--set",
                                     "sensors.imu.preset=tactical", "--set", "estimator.gtsam.factorization=CHOLESKY"])
    assert early.exit_code == 3 and "solver_failed" in early.output
