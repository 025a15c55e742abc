"""Every benchmark runs as `python -m benchmarks.NAME` from the checkout (no sys.path tricks)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.stem for p in (REPO / "benchmarks").glob("*.py") if 'if __name__ == "__main__"' in p.read_text())


@pytest.mark.parametrize("name", SCRIPTS)
def test_benchmark_runs_as_a_module(name):
    out = subprocess.run([sys.executable, "-m", f"benchmarks.{name}", "--help"], cwd=REPO, capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "usage" in out.stdout.lower()
