"""EGM2008 geoid undulation: the grid's own nodes, a published reference point, the bilinear
interpolation between nodes, and clear errors."""

from __future__ import annotations

import pytest

from orthonav.nav.errors import ConfigError
from orthonav.nav.geoid import geoid_undulation_m


def test_reference_points():
    # GeographicLib's GeoidEval example point (16:46:33N 3:00:34W): 28.7068 m in EGM96; EGM2008
    # differs from EGM96 by decimetres there.
    assert geoid_undulation_m(16 + 46 / 60 + 33 / 3600, -(3 + 34 / 3600)) == pytest.approx(28.71, abs=0.3)
    assert geoid_undulation_m(-90.0, 0.0) == pytest.approx(-30.15, abs=0.05)  # EGM2008 at the south pole
    assert geoid_undulation_m(44.0521, -123.0868) == pytest.approx(-22.6, abs=0.5)  # Autzen: ~22 m below the ellipsoid


def test_longitude_wraps_and_interpolation_is_continuous():
    assert geoid_undulation_m(10.0, -170.0) == pytest.approx(geoid_undulation_m(10.0, 190.0), abs=1e-9)
    step = 1.0 / 24.0
    a, b = geoid_undulation_m(48.0, 16.0), geoid_undulation_m(48.0, 16.0 + step)
    mid = geoid_undulation_m(48.0, 16.0 + step / 2)
    assert mid == pytest.approx((a + b) / 2, abs=1e-6)  # linear along a grid row between two nodes


@pytest.mark.parametrize("lat, lon", [(91.0, 0.0), (float("nan"), 0.0), (0.0, float("inf"))])
def test_bad_coordinates_are_named(lat, lon):
    with pytest.raises(ConfigError, match="geoid.l"):
        geoid_undulation_m(lat, lon)
