"""Small checks shared by every public function that takes user data."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from orthonav.nav.errors import OrthonavError


def as_vector(value: Any, size: int, name: str, err: type[OrthonavError] = OrthonavError) -> np.ndarray:
    """Return `value` as a finite float64 vector of length `size`, or raise naming `name`."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (size,):
        raise err(f"{name}: expected a vector of {size} numbers, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise err(f"{name}: expected finite numbers, got {arr.tolist()}")
    return arr


def as_matrix(value: Any, shape: tuple[int, int], name: str, err: type[OrthonavError] = OrthonavError) -> np.ndarray:
    """Return `value` as a finite float64 matrix of `shape`, or raise naming `name`."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != shape:
        raise err(f"{name}: expected a {shape[0]}x{shape[1]} matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise err(f"{name}: expected finite numbers")
    return arr


def as_covariance(value: Any, size: int, name: str, err: type[OrthonavError] = OrthonavError) -> np.ndarray:
    """A symmetric positive semi-definite `size`x`size` covariance (small asymmetry is averaged away)."""
    arr = as_matrix(value, (size, size), name, err)
    if not np.allclose(arr, arr.T, rtol=1e-6, atol=1e-9):
        raise err(f"{name}: covariance must be symmetric")
    arr = 0.5 * (arr + arr.T)
    if np.min(np.linalg.eigvalsh(arr)) < -1e-9 * max(1.0, float(np.max(np.abs(arr)))):
        raise err(f"{name}: covariance must be positive semi-definite")
    return arr


def finite(value: Any, name: str, err: type[OrthonavError] = OrthonavError) -> float:
    """A finite float, or raise naming `name`."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise err(f"{name}: expected a number, got {value!r}") from None
    if not math.isfinite(x):
        raise err(f"{name}: expected a finite number, got {x}")
    return x


def positive(value: Any, name: str, err: type[OrthonavError] = OrthonavError) -> float:
    """A finite float > 0, or raise naming `name`."""
    x = finite(value, name, err)
    if x <= 0:
        raise err(f"{name}: expected a positive number, got {x}")
    return x


def non_negative(value: Any, name: str, err: type[OrthonavError] = OrthonavError) -> float:
    """A finite float >= 0, or raise naming `name`."""
    x = finite(value, name, err)
    if x < 0:
        raise err(f"{name}: expected a number >= 0, got {x}")
    return x
