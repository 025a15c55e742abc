"""sim.units: the imperial -> SI boundary."""

import math

import pytest

from orthonav.sim import units


def test_constants_are_the_exact_definitions():
    assert units.M_PER_FT == 0.3048
    assert units.MPS_PER_KT == pytest.approx(1852.0 / 3600.0, rel=1e-15)
    assert units.RAD_PER_DEG == pytest.approx(math.pi / 180.0, rel=1e-15)
    # 1 lbf = 1 slug * 1 ft/s^2, so the three constants must agree
    assert units.N_PER_LBF / units.KG_PER_SLUG == pytest.approx(units.M_PER_FT, rel=1e-12)


@pytest.mark.parametrize(
    "forward, back, value",
    [
        (units.ft_to_m, units.m_to_ft, 1234.5),
        (units.kt_to_mps, units.mps_to_kt, 60.0),
        (units.deg_to_rad, units.rad_to_deg, -37.25),
    ],
)
def test_round_trips(forward, back, value):
    assert back(forward(value)) == pytest.approx(value, rel=1e-14)


def test_known_values():
    assert units.ft_to_m(1000.0) == pytest.approx(304.8)
    assert units.kt_to_mps(100.0) == pytest.approx(51.4444, abs=1e-4)
    assert units.slug_to_kg(1.0) == pytest.approx(14.5939, abs=1e-4)
    assert units.lbf_to_n(1.0) == pytest.approx(4.44822, abs=1e-5)
    # JSBSim's standard gravity, 32.174 ft/s^2, as lbf/slug
    assert units.lbf_per_slug_to_mps2(32.174) == pytest.approx(9.80664, abs=1e-4)
