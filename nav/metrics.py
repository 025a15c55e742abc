"""Navigation accuracy and consistency metrics, unaligned, in the local NED frame.

No trajectory alignment is done (unlike evo's APE with Umeyama): the estimator's job is to
be right in the map frame, so an offset is an error. Horizontal = north/east, 3-D adds down.
Consistency follows Bar-Shalom: NEES of the position error against the estimator's own
covariance, per epoch and averaged over Monte-Carlo runs, with the two-sided chi-square band;
NIS of accepted fixes likewise.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.stats import chi2

from orthonav.nav.errors import MetricsError


def _array(value, name: str, shape_tail: tuple[int, ...], n: int | None = None) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        raise MetricsError(f"{name}: expected shape (N, {', '.join(map(str, shape_tail))}), got {a.shape}"
                           if shape_tail else f"{name}: expected shape (N,), got {a.shape}")
    if n is not None and a.shape[0] != n:
        raise MetricsError(f"{name}: expected {n} rows to match the other inputs, got {a.shape[0]}")
    if a.shape[0] == 0:
        raise MetricsError(f"{name}: empty")
    if not np.all(np.isfinite(a)):
        bad = int(np.argwhere(~np.isfinite(a.reshape(a.shape[0], -1)))[0, 0])
        raise MetricsError(f"{name}: non-finite value at row {bad}")
    return a


def _times(t, name: str = "t", n: int | None = None) -> np.ndarray:
    a = _array(t, name, (), n)
    if np.any(np.diff(a) <= 0):
        i = int(np.argmax(np.diff(a) <= 0))
        raise MetricsError(f"{name}: times must increase strictly (row {i + 1}: {a[i + 1]} after {a[i]})")
    return a


def position_errors(estimate, truth) -> np.ndarray:
    """(N, 3) estimate - truth, validated."""
    e = _array(estimate, "estimate", (3,))
    return e - _array(truth, "truth", (3,), len(e))


@dataclass(frozen=True)
class ErrorStats:
    """Position error statistics (m). CEPxx: radius holding xx % of the horizontal errors."""

    n: int
    rmse_h: float
    rmse_3d: float
    cep50: float
    cep95: float
    max_h: float
    max_3d: float
    final_h: float
    final_3d: float

    def to_dict(self) -> dict:
        return asdict(self)


def error_stats(estimate, truth) -> ErrorStats:
    e = position_errors(estimate, truth)
    h = np.linalg.norm(e[:, :2], axis=1)
    d3 = np.linalg.norm(e, axis=1)
    return ErrorStats(len(e), float(np.sqrt(np.mean(h**2))), float(np.sqrt(np.mean(d3**2))),
                      float(np.percentile(h, 50)), float(np.percentile(h, 95)), float(h.max()), float(d3.max()),
                      float(h[-1]), float(d3[-1]))


@dataclass(frozen=True)
class DenialGrowth:
    """Horizontal error over a denial window: at its start, end, worst, and the least-squares
    growth rate (m/s) over it."""

    t_start: float
    t_end: float
    error_start_m: float
    error_end_m: float
    error_max_m: float
    growth_rate_mps: float


def denial_growth(t, estimate, truth, window: tuple[float, float]) -> DenialGrowth:
    ts = _times(t)
    e = np.linalg.norm(position_errors(estimate, truth)[:, :2], axis=1)
    if len(e) != len(ts):
        raise MetricsError(f"t: expected {len(e)} times to match the estimates, got {len(ts)}")
    t0, t1 = float(window[0]), float(window[1])
    if not (np.isfinite(t0) and np.isfinite(t1) and t1 > t0):
        raise MetricsError(f"window: expected (start, end) with end > start, got {window}")
    inside = (ts >= t0) & (ts <= t1)
    if inside.sum() < 2:
        raise MetricsError(f"window {window}: fewer than 2 epochs inside (t spans {ts[0]}..{ts[-1]})")
    ti, ei = ts[inside], e[inside]
    slope = float(np.polyfit(ti - ti[0], ei, 1)[0])
    return DenialGrowth(float(ti[0]), float(ti[-1]), float(ei[0]), float(ei[-1]), float(ei.max()), slope)


def reconvergence_time(t, estimate, truth, resume_t: float, threshold_m: float) -> float | None:
    """Seconds from `resume_t` (fixes come back) until the horizontal error drops below
    `threshold_m` and stays there for the rest of the record; None if it never does."""
    ts = _times(t)
    e = np.linalg.norm(position_errors(estimate, truth)[:, :2], axis=1)
    if len(e) != len(ts):
        raise MetricsError(f"t: expected {len(e)} times to match the estimates, got {len(ts)}")
    if not threshold_m > 0:
        raise MetricsError(f"threshold_m: expected > 0, got {threshold_m}")
    after = ts >= resume_t
    if not after.any():
        raise MetricsError(f"resume_t={resume_t}: no epoch at or after it (last t {ts[-1]})")
    ta, ea = ts[after], e[after]
    above = np.nonzero(ea >= threshold_m)[0]
    if len(above) == 0:
        return 0.0
    if above[-1] == len(ea) - 1:
        return None
    return float(ta[above[-1] + 1] - resume_t)


def horizontal_sigma(cov: np.ndarray) -> float:
    """1σ (m) along the least certain horizontal direction of a position covariance (its
    top-left 2x2 block): how far off a horizontal position may be, one number for gates, crop
    sizes and relocalization triggers (the localizer and the estimator share it; no GTSAM here)."""
    return float(np.sqrt(max(float(np.linalg.eigvalsh(np.asarray(cov, float)[:2, :2])[-1]), 0.0)))


def nees(errors, covariances) -> np.ndarray:
    """Per-epoch e' P^-1 e for (N, k) errors and (N, k, k) covariances."""
    e = np.asarray(errors, float)
    if e.ndim != 2:
        raise MetricsError(f"errors: expected shape (N, k), got {e.shape}")
    k = e.shape[1]
    e = _array(e, "errors", (k,))
    p = _array(covariances, "covariances", (k, k), len(e))
    try:
        np.linalg.cholesky(p)
    except np.linalg.LinAlgError:
        raise MetricsError("covariances: every covariance must be positive definite") from None
    return np.einsum("ni,ni->n", e, np.linalg.solve(p, e[..., None])[..., 0])


@dataclass(frozen=True)
class ChiSquareSummary:
    """Mean of chi-square statistics (NEES over runs, or NIS over fixes) against the two-sided
    band in which the mean of `n` consistent samples falls with probability `confidence`."""

    n: int
    dof: int
    confidence: float
    mean: float
    band: tuple[float, float]
    consistent: bool

    def to_dict(self) -> dict:
        return asdict(self)


def chi2_band(n: int, dof: int, confidence: float = 0.95) -> tuple[float, float]:
    """Bounds of the mean of n independent chi2(dof) samples (chi2(n dof) / n)."""
    if n < 1 or dof < 1 or not 0 < confidence < 1:
        raise MetricsError(f"chi2_band: expected n >= 1, dof >= 1, 0 < confidence < 1; got {n}, {dof}, {confidence}")
    a = (1.0 - confidence) / 2.0
    lo, hi = chi2.ppf([a, 1.0 - a], n * dof) / n
    return float(lo), float(hi)


def chi2_summary(values, dof: int, confidence: float = 0.95) -> ChiSquareSummary:
    v = _array(values, "values", ())
    lo, hi = chi2_band(len(v), dof, confidence)
    m = float(v.mean())
    return ChiSquareSummary(len(v), dof, confidence, m, (lo, hi), lo <= m <= hi)


@dataclass(frozen=True)
class MonteCarloNees:
    """Average NEES over R runs at each of M epochs, the per-epoch band (chi2(R dof)/R), the
    fraction of epochs inside it (about `confidence` for a consistent estimator) and the
    grand mean."""

    runs: int
    dof: int
    per_epoch: np.ndarray
    band: tuple[float, float]
    fraction_in_band: float
    mean: float

    def to_dict(self) -> dict:
        d = asdict(self)
        d["per_epoch"] = self.per_epoch.tolist()
        return d


def monte_carlo_nees(nees_runs, dof: int, confidence: float = 0.95) -> MonteCarloNees:
    """`nees_runs`: (R runs, M epochs) NEES at common epochs."""
    a = np.asarray(nees_runs, float)
    if a.ndim != 2:
        raise MetricsError(f"nees_runs: expected shape (runs, epochs), got {a.shape}")
    a = _array(a, "nees_runs", (a.shape[1],))
    per_epoch = a.mean(axis=0)
    lo, hi = chi2_band(a.shape[0], dof, confidence)
    inside = float(np.mean((per_epoch >= lo) & (per_epoch <= hi)))
    return MonteCarloNees(a.shape[0], dof, per_epoch, (lo, hi), inside, float(per_epoch.mean()))


@dataclass(frozen=True)
class HitRate:
    """Share of fixes within `radius_m` horizontally of the truth, and the RMSE over those."""

    n: int
    n_hits: int
    radius_m: float
    rate: float
    rmse_hits_m: float | None


def hit_rate(fix_positions, truth_positions, radius_m: float = 30.0) -> HitRate:
    h = np.linalg.norm(position_errors(fix_positions, truth_positions)[:, :2], axis=1)
    if not radius_m > 0:
        raise MetricsError(f"radius_m: expected > 0, got {radius_m}")
    hits = h <= radius_m
    rmse = float(np.sqrt(np.mean(h[hits] ** 2))) if hits.any() else None
    return HitRate(len(h), int(hits.sum()), float(radius_m), float(hits.mean()), rmse)
