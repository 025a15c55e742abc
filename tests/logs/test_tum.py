"""TUM trajectories: bit-exact round trip, clear errors, and evo's RMSE over a run's files is metrics.json's."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from orthonav.logs.tum import TumTrajectory, read_tum, write_tum
from orthonav.nav.errors import LogError
from orthonav.scenarios.cli import app
from orthonav.scenarios.report import write_outputs
from orthonav.scenarios.runner import run
from tests.scenarios.small_scenarios import make_scenario


def _random_traj(n: int, seed: int = 0) -> TumTrajectory:
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return TumTrajectory(np.sort(rng.uniform(0, 100, n)), rng.normal(0, 300, (n, 3)), q / np.linalg.norm(q, axis=1)[:, None])


def test_round_trip_is_bit_exact(tmp_path):
    traj = _random_traj(50)
    back = read_tum(write_tum(tmp_path / "a.tum", traj))
    for a, b in ((traj.t, back.t), (traj.position, back.position), (traj.attitude, back.attitude)):
        assert np.array_equal(a, b)
    first = (tmp_path / "a.tum").read_text().splitlines()[1].split()
    assert float(first[7]) == traj.attitude[0, 0]  # w last, as TUM orders it


def test_non_finite_poses_are_refused_and_finite_selects_them_out(tmp_path):
    traj = _random_traj(5)
    traj.position[2, 0] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        write_tum(tmp_path / "a.tum", traj)
    assert len(traj.finite().t) == 4 and not (tmp_path / "a.tum").exists()


def test_a_malformed_line_is_named(tmp_path):
    path = tmp_path / "bad.tum"
    path.write_text("# header\n0 1 2 3 0 0 0 1\n1 2 3\n")
    with pytest.raises(LogError, match=r"bad\.tum:3: expected 8 numbers"):
        read_tum(path)


@pytest.fixture(scope="module")
def run_outputs(tmp_path_factory):
    out = tmp_path_factory.mktemp("tum_run")
    result = run(make_scenario("duration_s=16"), out)
    return write_outputs(result, out), out


def test_a_run_writes_the_scored_epochs(run_outputs):
    metrics, out = run_outputs
    est, truth = read_tum(out / "estimate.tum"), read_tum(out / "truth.tum")
    assert metrics["tum"]["epochs"] == len(est.t) == len(truth.t) == metrics["n_epochs"] > 0
    assert np.array_equal(est.t, truth.t)
    assert json.loads((out / "metrics.json").read_text())["tum"]["scored_over"] == "gps_denied"
    rmse = float(np.sqrt(np.mean(np.sum((est.position[:, :2] - truth.position[:, :2]) ** 2, axis=1))))
    assert rmse == pytest.approx(metrics["rmse_h_m"], abs=1e-9)


def _evo_ape() -> str | None:
    found = Path(sys.executable).with_name("evo_ape")
    return str(found) if found.is_file() else shutil.which("evo_ape")


@pytest.mark.skipif(_evo_ape() is None, reason="evo is not installed (pip install '.[test]')")
def test_evo_ape_reproduces_the_horizontal_rmse(run_outputs, tmp_path):
    metrics, out = run_outputs
    results = tmp_path / "ape.zip"  # evo prints 6 digits; its saved stats hold the float
    cmd = [_evo_ape(), *metrics["tum"]["rmse_h_m"].split()[1:], "--save_results", str(results)]
    done = subprocess.run(cmd, cwd=out, capture_output=True, text=True, timeout=120,
                          env={"MPLBACKEND": "Agg", "HOME": str(tmp_path), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 0, done.stderr
    printed = float(re.search(r"^\s*rmse\s+([0-9.eE+-]+)", done.stdout, re.M).group(1))
    assert printed == pytest.approx(metrics["rmse_h_m"], abs=1e-6)
    with zipfile.ZipFile(results) as z:
        assert json.loads(z.read("stats.json"))["rmse"] == pytest.approx(metrics["rmse_h_m"], abs=1e-9)


def test_export_tum_writes_every_recorded_epoch(run_outputs, tmp_path):
    _, out = run_outputs
    res = CliRunner().invoke(app, ["export", "tum", str(out), "--out", str(tmp_path / "x")])
    assert res.exit_code == 0, res.output
    est, truth = read_tum(tmp_path / "x" / "estimate.tum"), read_tum(tmp_path / "x" / "truth.tum")
    assert len(truth.t) > len(read_tum(out / "truth.tum").t)  # the whole run, not only the denied part
    assert set(read_tum(out / "estimate.tum").t) <= set(est.t)


def test_export_tum_names_a_folder_without_recording(tmp_path):
    res = CliRunner().invoke(app, ["export", "tum", str(tmp_path), "--out", str(tmp_path / "x")])
    assert res.exit_code == 2 and "no recording here" in res.output
