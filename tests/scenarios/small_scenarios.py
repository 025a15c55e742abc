"""Small scenarios for the runner and report tests, built from one base with overrides."""

from __future__ import annotations

from orthonav.scenarios.loader import scenario_from_dict

BASE = {
    "name": "test",
    "duration_s": 30.0,
    "seed": 0,
    "vehicle": {"aircraft": "J3Cub"},
    "map": {"name": "autzen"},
    "route": {"kind": "racetrack", "length_m": 500.0, "turn_radius_m": 180.0, "height_agl_m": 150.0},
    "gps_denial": {"windows": [[10.0, float("inf")]]},
    "fix_source": {"kind": "oracle"},
    "record": {"camera_every_n": 5},
}


def make_scenario(*overrides: str, **top):
    """The base scenario with `key.path=value` overrides (and top-level keys as kwargs)."""
    return scenario_from_dict({**BASE, **top}, source="<test scenario>", overrides=overrides)
