"""Shared fixtures for the matcher tests (maps are opened once per session)."""

from __future__ import annotations

import pytest

from orthonav.nav.maps import load_map
from orthonav.nav.orthomap import OrthoMap


@pytest.fixture(scope="session")
def autzen() -> OrthoMap:
    return load_map("autzen")


@pytest.fixture(scope="session")
def vienna() -> OrthoMap:
    return load_map("vienna")
