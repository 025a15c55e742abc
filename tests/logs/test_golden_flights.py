"""The golden flights in logs/flights/ replay within their stated tolerances.

A failure here means the estimator (or the replay) now behaves differently on a recorded
flight. If the change is intended, re-record: `.venv/bin/python -m orthonav.scenarios.record_golden`.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from orthonav.scenarios.record_golden import FLIGHTS_DIR, GOLDEN, figure
from orthonav.scenarios.replay import replay
from orthonav.scenarios.report import compute_metrics

GOLDEN_FILES = sorted(FLIGHTS_DIR.glob("*.golden.json"))


def test_every_golden_flight_is_shipped():
    assert sorted(p.name for p in GOLDEN_FILES) == sorted(f"{n}.golden.json" for n in GOLDEN)
    total = sum((FLIGHTS_DIR / json.loads(p.read_text())["flight"]).stat().st_size for p in GOLDEN_FILES)
    assert total < 8e6, f"golden flights take {total / 1e6:.1f} MB; keep them small"


def drift(golden: dict, metrics: dict) -> list[str]:
    """The checked figures that moved past their tolerance."""
    out = []
    for key, tol in golden["tolerances"].items():
        want, got = golden["metrics"][key], figure(metrics, key)
        if want is None or got is None:
            if want != got:
                out.append(f"{key}: golden {want}, now {got}")
        elif not math.isclose(got, want, rel_tol=0.0, abs_tol=tol):
            out.append(f"{key}: golden {want}, now {got} (tolerance ±{tol})")
    return out


@pytest.mark.parametrize("golden_path", GOLDEN_FILES, ids=lambda p: p.name.split(".")[0])
def test_golden_flight_replays_within_tolerance(golden_path: Path):
    golden = json.loads(golden_path.read_text())
    metrics = compute_metrics(replay(FLIGHTS_DIR / golden["flight"]))
    assert metrics["status"] == golden["status"]
    assert metrics["scored_over"] == "gps_denied" and metrics["n_epochs"] > 0
    moved = drift(golden, metrics)
    assert not moved, (f"{golden_path.name}: metrics drifted (re-record with `{golden['recorded_with']}` if "
                       "intended):\n" + "\n".join(moved))


def test_a_different_estimator_tuning_is_caught():
    """The tolerances are tight enough to notice a changed fusion: a softer robust kernel on
    the same recording moves the figures past them."""
    golden = json.loads((FLIGHTS_DIR / "multirotor.golden.json").read_text())
    metrics = compute_metrics(replay(FLIGHTS_DIR / golden["flight"], ["estimator.gate.kernel_k=0.5"]))
    assert drift(golden, metrics)
