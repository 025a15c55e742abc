"""The record every benchmark writes beside its numbers: a timing means nothing without the
CPU, the usable cores, the thread settings, the library versions and the code it measured."""

from __future__ import annotations

import json
from pathlib import Path

from orthonav.nav.provenance import machine, orthonav_version, source_commit


def machine_info() -> dict:
    """nav.provenance.machine() plus orthonav's version and commit."""
    commit = source_commit()
    return {**machine(), "orthonav": orthonav_version(), "git_commit": commit["commit"], "git_dirty": commit["dirty"]}


def write_json(path, payload: dict) -> None:
    """Write a benchmark's results (with its machine record) to `path`, creating folders."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2, default=str) + "\n")
