"""Metrics against hand-computed answers, consistency statistics against sampled chi-square
data, input validation, and TUM round trips."""

import numpy as np
import pytest
from scipy.stats import chi2

from orthonav.nav.errors import LogError, MetricsError
from orthonav.nav.messages import NavEstimate
from orthonav.nav.metrics import (
    chi2_band,
    chi2_summary,
    denial_growth,
    error_stats,
    hit_rate,
    horizontal_sigma,
    monte_carlo_nees,
    nees,
    reconvergence_time,
)
from orthonav.nav.rotation import quat_from_euler
from orthonav.nav.tum import read_tum, write_estimates, write_tum


def test_error_stats_known_answer():
    truth = np.zeros((4, 3))
    est = np.array([[3.0, 4.0, 0.0], [0.0, 0.0, 2.0], [6.0, 8.0, 0.0], [0.0, 1.0, 0.0]])
    s = error_stats(est, truth)
    h = np.array([5.0, 0.0, 10.0, 1.0])
    assert s.n == 4
    assert s.rmse_h == pytest.approx(np.sqrt(np.mean(h**2)))
    assert s.rmse_3d == pytest.approx(np.sqrt((25 + 4 + 100 + 1) / 4))
    assert s.max_h == 10.0 and s.max_3d == 10.0 and s.final_h == 1.0 and s.final_3d == 1.0
    assert s.cep50 == pytest.approx(np.percentile(h, 50))
    assert s.cep95 == pytest.approx(np.percentile(h, 95))


def test_cep_of_a_gaussian_cloud():
    rng = np.random.default_rng(0)
    e = np.column_stack([rng.standard_normal((200_000, 2)) * 3.0, np.zeros(200_000)])
    s = error_stats(e, np.zeros_like(e))
    # Circular Gaussian: CEP50 = 1.1774 sigma, CEP95 = 2.4477 sigma, horizontal RMSE = sqrt(2) sigma.
    assert s.cep50 == pytest.approx(1.1774 * 3.0, rel=0.01)
    assert s.cep95 == pytest.approx(2.4477 * 3.0, rel=0.01)
    assert s.rmse_h == pytest.approx(np.sqrt(2) * 3.0, rel=0.01)


def test_denial_growth_and_reconvergence():
    t = np.arange(0.0, 100.0, 1.0)
    err = np.where(t < 40, 1.0, np.where(t <= 70, 1.0 + 0.5 * (t - 40), 0.0))
    err = np.where((t > 70) & (t < 76), 16.0 - 3.0 * (t - 70), err)  # fixes back at 70: 16 m -> below 5 m at 74
    err = np.where(t >= 76, 1.0, err)
    est = np.column_stack([err, np.zeros_like(t), np.full_like(t, 7.0)])
    truth = np.column_stack([np.zeros_like(t), np.zeros_like(t), np.full_like(t, 7.0)])
    g = denial_growth(t, est, truth, (40.0, 70.0))
    assert g.error_start_m == 1.0 and g.error_end_m == 16.0 and g.error_max_m == 16.0
    assert g.growth_rate_mps == pytest.approx(0.5)
    assert reconvergence_time(t, est, truth, 70.0, 5.0) == pytest.approx(4.0)
    assert reconvergence_time(t, est, truth, 70.0, 20.0) == 0.0
    diverging = est.copy()
    diverging[-1, 0] = 50.0
    assert reconvergence_time(t, diverging, truth, 70.0, 5.0) is None


def test_nees_is_chi_square_for_a_consistent_estimator():
    rng = np.random.default_rng(1)
    runs, epochs = 50, 40
    a = rng.standard_normal((3, 3))
    cov = a @ a.T + np.eye(3)
    chol = np.linalg.cholesky(cov)
    values = []
    for _ in range(runs):
        e = rng.standard_normal((epochs, 3)) @ chol.T
        values.append(nees(e, np.repeat(cov[None], epochs, axis=0)))
    mc = monte_carlo_nees(np.array(values), dof=3)
    lo, hi = chi2.ppf([0.025, 0.975], 3 * runs) / runs
    assert mc.band == pytest.approx((lo, hi))
    assert mc.band[0] <= mc.mean <= mc.band[1]
    assert mc.fraction_in_band > 0.85
    # An estimator that claims half the true sigma is caught.
    over = monte_carlo_nees(np.array(values) * 4.0, dof=3)
    assert over.mean > over.band[1] and over.fraction_in_band == 0.0


def test_nis_summary_and_band():
    rng = np.random.default_rng(2)
    s = chi2_summary(rng.chisquare(3, 500), dof=3)
    assert s.consistent and s.n == 500
    assert not chi2_summary(rng.chisquare(3, 500) * 2.0, dof=3).consistent
    lo, hi = chi2_band(1, 1)
    assert lo == pytest.approx(chi2.ppf(0.025, 1)) and hi == pytest.approx(chi2.ppf(0.975, 1))


def test_hit_rate_and_rmse_over_hits():
    truth = np.zeros((5, 3))
    fixes = np.array([[3.0, 4.0, 9.0], [0.0, 29.0, 0.0], [31.0, 0.0, 0.0], [400.0, 0.0, 0.0], [0.0, 0.0, 100.0]])
    h = hit_rate(fixes, truth, 30.0)
    assert (h.n, h.n_hits) == (5, 3) and h.rate == pytest.approx(0.6)
    assert h.rmse_hits_m == pytest.approx(np.sqrt((25 + 29**2 + 0) / 3))
    assert hit_rate(fixes[2:4], truth[2:4], 30.0).rmse_hits_m is None


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: error_stats(np.zeros((3, 3)), np.zeros((4, 3))), "truth: expected 3 rows"),
        (lambda: error_stats(np.zeros((3, 2)), np.zeros((3, 2))), "shape"),
        (lambda: error_stats(np.array([[0.0, np.nan, 0.0]]), np.zeros((1, 3))), "non-finite value at row 0"),
        (lambda: error_stats(np.zeros((0, 3)), np.zeros((0, 3))), "empty"),
        (lambda: denial_growth([0.0, 2.0, 1.0], np.zeros((3, 3)), np.zeros((3, 3)), (0, 2)), "increase strictly"),
        (lambda: denial_growth([0.0, 1.0, 2.0], np.zeros((3, 3)), np.zeros((3, 3)), (5, 9)), "fewer than 2"),
        (lambda: nees(np.zeros((2, 3)), np.zeros((2, 3, 3))), "positive definite"),
        (lambda: monte_carlo_nees(np.ones(5), 3), "runs, epochs"),
        (lambda: hit_rate(np.zeros((1, 3)), np.zeros((1, 3)), 0.0), "radius_m"),
    ],
)
def test_metrics_validate_inputs(call, match):
    with pytest.raises(MetricsError, match=match):
        call()


def test_tum_round_trip(tmp_path):
    t = np.array([0.0, 0.5, 1.25])
    p = np.array([[1.0, 2.0, -3.0], [4.5, 5.5, -6.5], [7.0, 8.0, -9.0]])
    q = quat_from_euler(np.array([0.1, 0.0, -0.2]), np.array([0.0, 0.3, 0.1]), np.array([1.0, -2.0, 3.0]))
    path = write_tum(tmp_path / "traj" / "est.tum", t, p, q)
    lines = path.read_text().splitlines()
    assert lines[0].startswith("# timestamp tx ty tz qx qy qz qw")
    first = [float(x) for x in lines[1].split()]
    assert first[:4] == [0.0, 1.0, 2.0, -3.0]
    assert first[7] == pytest.approx(q[0, 0], abs=1e-9) and first[4] == pytest.approx(q[0, 1], abs=1e-9)  # qw last
    back = read_tum(path)
    assert np.allclose(back.t, t) and np.allclose(back.position, p) and np.allclose(back.attitude, q, atol=1e-9)


def test_tum_from_estimates_and_errors(tmp_path):
    est = [NavEstimate(float(i), np.full(3, i), np.zeros(3), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3),
                       np.eye(15)) for i in range(3)]
    back = read_tum(write_estimates(tmp_path / "e.tum", est))
    assert np.allclose(back.position[:, 0], [0, 1, 2])
    with pytest.raises(MetricsError, match="increase strictly"):
        write_tum(tmp_path / "x.tum", [0.0, 0.0], np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)))
    with pytest.raises(MetricsError, match="unit quaternions"):
        write_tum(tmp_path / "x.tum", [0.0], np.zeros((1, 3)), [[2.0, 0, 0, 0]])
    with pytest.raises(MetricsError, match="no estimates"):
        write_estimates(tmp_path / "x.tum", [])
    bad = tmp_path / "bad.tum"
    bad.write_text("1 2 3\n")
    with pytest.raises(LogError, match="8 columns"):
        read_tum(bad)
    with pytest.raises(LogError, match="no such"):
        read_tum(tmp_path / "missing.tum")


def test_horizontal_sigma_is_the_ellipse_semi_major_axis():
    a = 0.7
    r = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    cov = r @ np.diag([30.0**2, 4.0**2, 100.0**2]) @ r.T  # vertical larger: not part of it
    assert horizontal_sigma(cov) == pytest.approx(30.0)
    assert horizontal_sigma(np.diag([-1e-12, -1e-12])) == 0.0  # round-off below zero is clamped
