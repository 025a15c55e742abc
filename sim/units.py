"""JSBSim's imperial units -> SI: the one place where feet, slugs, pounds, knots and degrees
are converted (DESIGN.md). Everything outside `sim/aircraft.py` sees SI only.

The constants are exact by definition (international foot, pound-force, nautical mile), so
multiplying by them in a hot loop is the same as calling the functions below.
"""

from __future__ import annotations

import math

M_PER_FT = 0.3048  # international foot
KG_PER_SLUG = 14.593902937206364  # lbf·s²/ft
N_PER_LBF = 4.4482216152605  # pound-force
MPS_PER_KT = 1852.0 / 3600.0  # international nautical mile per hour
RAD_PER_DEG = math.pi / 180.0


def ft_to_m(x: float) -> float:
    return x * M_PER_FT


def m_to_ft(x: float) -> float:
    return x / M_PER_FT


def kt_to_mps(x: float) -> float:
    return x * MPS_PER_KT


def mps_to_kt(x: float) -> float:
    return x / MPS_PER_KT


def deg_to_rad(x: float) -> float:
    return x * RAD_PER_DEG


def rad_to_deg(x: float) -> float:
    return x / RAD_PER_DEG


def slug_to_kg(x: float) -> float:
    return x * KG_PER_SLUG


def lbf_to_n(x: float) -> float:
    return x * N_PER_LBF


def lbf_per_slug_to_mps2(x: float) -> float:
    """Force/mass in lbf/slug is ft/s² (1 lbf = 1 slug·ft/s²): specific force in m/s²."""
    return x * M_PER_FT
