"""orthonav: closed-loop GPS-denied UAV navigation with a learned satellite/aerial matcher.

The names a user needs, imported on first use so that `import orthonav` stays light (no torch,
JSBSim or GTSAM until they are asked for):

    import orthonav
    ortho = orthonav.load_map("autzen")
    scenario = orthonav.load_scenario("demo", ["duration_s=40"])
    result = orthonav.run(scenario, "runs/x")
    metrics = orthonav.write_outputs(result, "runs/x")

The subpackages are `orthonav.nav` (messages, geodesy, maps, estimators), `orthonav.sim`
(flight, sensors, camera), `orthonav.matcher` (matchers, localizer), `orthonav.scenarios`
(schema, runner, CLI) and `orthonav.logs` (MCAP, MAVLink, autopilot logs).
"""

from __future__ import annotations

import importlib

from orthonav.nav.provenance import orthonav_version

__version__ = orthonav_version()

# name -> (module, attribute)
_EXPORTS: dict[str, tuple[str, str]] = {
    "load_map": ("orthonav.nav.maps", "load_map"),
    "OrthoMap": ("orthonav.nav.orthomap", "OrthoMap"),
    "PinholeCamera": ("orthonav.nav.camera", "PinholeCamera"),
    "CameraRenderer": ("orthonav.sim.camera", "CameraRenderer"),
    "load_matcher": ("orthonav.matcher", "load"),
    "Localizer": ("orthonav.matcher.localizer", "Localizer"),
    "NavPrior": ("orthonav.matcher.localizer", "NavPrior"),
    "load_scenario": ("orthonav.scenarios.loader", "load_scenario"),
    "run": ("orthonav.scenarios.runner", "run"),
    "write_outputs": ("orthonav.scenarios.report", "write_outputs"),
    "AbsoluteFix": ("orthonav.nav.messages", "AbsoluteFix"),
    "OrthonavError": ("orthonav.nav.errors", "OrthonavError"),
}

__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'orthonav' has no attribute {name!r}")
    module, attr = _EXPORTS[name]
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
