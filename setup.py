"""Stamps the commit a wheel is built from into it (orthonav/build_info.json), so an installed
copy can say which orthonav produced a result without asking git (see nav/provenance.py).
Everything else is declared in pyproject.toml."""

import json
import subprocess
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


def _git(*args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


class StampedBuildPy(build_py):
    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            return  # an editable install reads git from the checkout itself
        commit = _git("rev-parse", "HEAD")
        status = _git("status", "--porcelain", "--untracked-files=no") if commit else None
        stamp = {"version": self.distribution.get_version(), "commit": commit,
                 "dirty": None if status is None else bool(status)}
        target = Path(self.build_lib) / "orthonav" / "build_info.json"
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_text(json.dumps(stamp, indent=2) + "\n")


setup(cmdclass={"build_py": StampedBuildPy})
