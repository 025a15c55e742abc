"""Shared helpers for the logs tests: a deterministic synthetic run covering every message type."""

from __future__ import annotations

import numpy as np
import pytest

from orthonav.nav import messages as m
from orthonav.nav.geo import LocalFrame
from orthonav.nav.rotation import quat_from_euler

FRAME = LocalFrame(44.0521, -123.0868, 130.0)  # Autzen area, Oregon


def _cov(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n)


def synthetic_run(seed: int = 7, seconds: float = 2.0) -> list:
    """Messages in the order a runner would write them: 200 Hz IMU, 5 Hz GPS/estimate/truth,
    20 Hz baro, 10 Hz heading, 1 Hz camera + fix. Values use the full float64 mantissa so a
    lossy encoding would show."""
    rng = np.random.default_rng(seed)
    out: list = []
    n = int(round(seconds * 200))
    for k in range(n):
        t = k / 200.0
        out.append(m.ImuSample(t, rng.normal(size=3) + [0, 0, -9.81], rng.normal(size=3) * 1e-2, 0.005))
        if k % 10 == 0:
            out.append(m.BaroSample(t, 100.0 + rng.normal(), 0.5))
        if k % 20 == 0:
            out.append(m.HeadingSample(t, float(rng.uniform(-np.pi, np.pi)), 0.02))
        if k % 40 == 0:
            pos = rng.normal(size=3) * 300.0
            q = quat_from_euler(*rng.normal(size=3) * [0.1, 0.1, 1.0])
            out.append(m.GpsFix(t, pos + rng.normal(size=3), rng.normal(size=3) * 20, _cov(rng, 3), _cov(rng, 3) * 0.01))
            status = [m.EstimatorStatus.HEALTHY, m.EstimatorStatus.DEGRADED][k // 40 % 2]
            out.append(m.NavEstimate(t, pos, rng.normal(size=3) * 20, q, rng.normal(size=3) * 1e-3,
                                     rng.normal(size=3) * 1e-5, _cov(rng, 15), status, "few fixes" if status != "healthy" else ""))
            lat, lon, h = FRAME.ned_to_geodetic(pos)
            out.append(m.TruthState(t, pos, rng.normal(size=3), q, rng.normal(size=3), rng.normal(size=3),
                                    float(lat), float(lon), float(h), 120.0 + rng.normal(), 25.0,
                                    extra={"throttle": float(rng.uniform()), "mode": "cruise", "wp": [1, 2]}))
        if k % 200 == 0:
            img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) if k % 400 == 0 else rng.integers(0, 256, (40, 56), dtype=np.uint8)
            valid = rng.random(img.shape[:2]) > 0.2 if k % 400 == 0 else None
            out.append(m.CameraFrame(t, img, k // 200, valid))
            out.append(m.AbsoluteFix(t, rng.normal(size=3) * 300, _cov(rng, 3), t + 0.25, "matcher", 120, 80, 0.7))
    return out


def assert_same_message(a, b) -> None:
    """Field-by-field equality; arrays must match bit for bit (dtype and bytes)."""
    assert type(a) is type(b)
    for name in a.__dataclass_fields__:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            assert isinstance(x, np.ndarray) and isinstance(y, np.ndarray), name
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
        else:
            assert x == y and type(x) is type(y), (name, x, y)


@pytest.fixture(scope="session")
def frame() -> LocalFrame:
    return FRAME


@pytest.fixture(scope="session")
def make_run():
    """The synthetic-run builder (a fixture, so test modules need not import conftest)."""
    return synthetic_run


@pytest.fixture(scope="session")
def same_message():
    return assert_same_message


@pytest.fixture
def copter_sitl():
    """The ArduCopter SITL build (logs.sitl.find_sitl), or the test is skipped saying where it looked."""
    from orthonav.logs import sitl

    install = sitl.find_sitl()
    if install is None:
        pytest.skip(f"ArduPilot SITL not found: set {sitl.SITL_DIR_ENV} to a folder with arducopter and copter.parm "
                    f"(looked in {', '.join(map(str, sitl.sitl_search_dirs()))})")
    return install
