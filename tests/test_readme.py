"""The README is for users: its library example runs (and is right), it stays short, and the
repository speaks of the software, not of how the work was organised."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import numpy as np

import orthonav

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"


def library_example() -> str:
    text = README.read_text()
    assert "<!-- example:library -->" in text, "README lost its library example marker"
    return text.split("<!-- example:library -->", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]


def test_library_example_localizes_the_frame(capsys):
    code = library_example()
    assert len(code.strip().splitlines()) <= 12, "the README example should stay about ten lines"
    scope: dict = {}
    exec(compile(code, "README.md example", "exec"), scope)
    fix, truth = scope["fix"], scope["truth"]
    assert isinstance(fix, orthonav.AbsoluteFix), fix
    err = fix.position_ned - truth
    assert np.linalg.norm(err[:2]) < 2.0 and abs(err[2]) < 2.0, err
    printed = np.array([float(v) for v in re.findall(r"-?\d+\.\d+(?:e-?\d+)?", capsys.readouterr().out)])
    assert np.allclose(printed, err, atol=1e-6)


def test_readme_is_short():
    assert len(README.read_text().splitlines()) <= 160


def test_no_history_of_the_work_in_tracked_files():
    pattern = r"session[- ]?[0-9]"
    out = subprocess.run(["git", "grep", "-nIiE", pattern, "--", "."], cwd=REPO, capture_output=True, text=True)
    assert out.returncode in (0, 1), out.stderr  # 1: no match
    assert not out.stdout, f"tracked files speak of work sessions:\n{out.stdout[:2000]}"
    names = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True, check=True).stdout.split()
    dated = [n for n in names if re.search(r"_s[0-9]+(_|\.)|session", n)]
    assert not dated, f"files named after when they were made, not what they measure: {dated[:10]}"
