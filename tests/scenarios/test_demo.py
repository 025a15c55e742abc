"""`orthonav demo` runs the shipped demo scenario (scenarios/demo.toml) into its output folder."""

import json

from typer.testing import CliRunner

from orthonav.scenarios.cli import app
from orthonav.scenarios.loader import load_scenario


def test_demo_scenario_is_short_and_gps_denied():
    s = load_scenario("demo")
    assert s.duration_s <= 120 and s.denial_windows() and s.fix_source.kind == "matcher"


def test_demo_runs_the_closed_loop(tmp_path):
    out = tmp_path / "demo"
    result = CliRunner().invoke(app, ["demo", "--out", str(out), "--duration", "36"])
    assert result.exit_code == 0, result.output
    assert f"report: {out / 'report.md'}" in result.output
    m = json.loads((out / "metrics.json").read_text())
    assert m["scenario"] == "demo" and m["status"] == "completed" and abs(m["duration_s"] - 36.0) < 1e-6
    assert m["matcher"] == "sift" and m["fixes_accepted"] >= 4 and m["rmse_h_m"] < 5.0
    assert (out / "flight.mcap").is_file() and (out / "track.png").is_file()


def test_demo_cli_bad_input(tmp_path):
    result = CliRunner().invoke(app, ["demo", "--out", str(tmp_path), "--duration", "-5"])
    assert result.exit_code == 2
    assert "duration_s" in result.output


def test_a_route_off_the_map_names_the_scenario_file_and_leaves_no_folder(tmp_path):
    out = tmp_path / "off"
    result = CliRunner().invoke(app, ["run", "demo", "--out", str(out), "--set", "route.center_ne=[5000.0, 0.0]"])
    assert result.exit_code == 2, result.output
    assert "scenarios/demo.toml: route 'demo': waypoint 0" in result.output and "outside map 'autzen'" in result.output
    assert not out.exists()
    kept = tmp_path / "mine"
    kept.mkdir()
    (kept / "notes.txt").write_text("mine")
    again = CliRunner().invoke(app, ["run", "demo", "--out", str(kept), "--set", "route.center_ne=[5000.0, 0.0]"])
    assert again.exit_code == 2 and (kept / "notes.txt").read_text() == "mine"  # a folder it did not make is left alone
