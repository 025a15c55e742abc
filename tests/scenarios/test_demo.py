"""`orthonav demo` writes the truth track, sensor streams and frames, deterministically."""

import csv

import numpy as np
from typer.testing import CliRunner

from scenarios.cli import app
from scenarios.demo import run_demo


def _read(path):
    with path.open() as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], float)


def test_demo_outputs_and_determinism(tmp_path):
    a = run_demo(tmp_path / "a", duration_s=12.0, seed=3, frame_every_s=5.0)
    assert a.counts["imu"] == 2400 and a.counts["gps"] == 60 and a.counts["baro"] == 240 and a.counts["heading"] == 120
    assert a.counts["frames"] == 4  # 2 plain + 2 with effects (t = 5, 10 s)
    header, truth = _read(tmp_path / "a" / "truth.csv")
    assert header[:4] == ["t_s", "lat_deg", "lon_deg", "height_wgs84_m"]
    assert np.isfinite(truth).all() and len(truth) == 120
    # Flying over Autzen at ~150 m above the terrain.
    assert np.all(np.abs(truth[:, 1] - 44.056) < 0.01) and np.all(truth[:, 14] > 100)
    _, imu = _read(tmp_path / "a" / "imu.csv")
    assert abs(np.mean(imu[:, 3]) + 9.8) < 0.5  # specific force z ~ -g in FRD
    b = run_demo(tmp_path / "b", duration_s=12.0, seed=3, frame_every_s=5.0)
    for name in ("truth.csv", "imu.csv", "gps.csv"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    assert [p.read_bytes() for p in a.frames] == [p.read_bytes() for p in b.frames]


def test_demo_cli_bad_input(tmp_path):
    result = CliRunner().invoke(app, ["demo", "--out", str(tmp_path), "--duration", "-5"])
    assert result.exit_code == 2
    assert "duration_s" in result.output
