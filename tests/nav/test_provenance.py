"""nav.provenance: orthonav's own commit from its checkout, the build stamp when installed, and
never the commit of a repository that merely contains an installed copy."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

from orthonav.nav import provenance as pv

REPO = Path(__file__).resolve().parents[2]


def git(cwd: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True).stdout.strip()


def test_checkout_reports_its_own_commit():
    commit = pv.source_commit(REPO)
    assert commit["source"] == "git"
    assert commit["commit"] == git(REPO, "rev-parse", "HEAD")
    assert isinstance(commit["dirty"], bool)


def test_installed_copy_inside_a_users_repository_reports_the_build_stamp(tmp_path):
    user = tmp_path / "user_project"
    pkg = user / ".venv" / "lib" / "site-packages" / "orthonav"
    (pkg / "nav").mkdir(parents=True)
    git(user, "init", "-q")
    (user / "pyproject.toml").write_text('[project]\nname = "user-project"\n')
    git(user, "add", "pyproject.toml")
    git(user, "-c", "user.name=u", "-c", "user.email=u@x", "commit", "-q", "-m", "user commit")
    users_commit = git(user, "rev-parse", "HEAD")

    # git run where the copy lives would answer with the user's commit; provenance must not
    assert git(pkg, "rev-parse", "HEAD") == users_commit
    assert pv.source_commit(pkg) == {"commit": None, "dirty": None, "source": None}
    (pkg / pv.BUILD_INFO).write_text(json.dumps({"version": "9.9.9", "commit": "abc123", "dirty": False}))
    commit = pv.source_commit(pkg)
    assert commit == {"commit": "abc123", "dirty": False, "source": "build"}
    # The user's own repository root is not orthonav's checkout either.
    assert not pv.is_orthonav_checkout(user)


def test_provenance_record_names_versions_and_machine():
    record = pv.provenance()
    assert record["packages"]["numpy"] and record["packages"]["orthonav"] == record["orthonav"]
    assert record["git_commit"] == pv.source_commit()["commit"]
    m = pv.machine()
    assert m["cpus_usable"] >= 1 and m["cpu_model"]
