"""LiteSAM pixel conventions: cells, windows, padding and resizing map points back exactly."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from orthonav.matcher.litesam.geometry import (
    cell_centers,
    padded_size,
    point_to_cell,
    point_to_window_pixel,
    scaled_size,
    shrink_factor,
    valid_cells,
    window_offsets,
)


def test_cell_centres_follow_the_continuous_convention():
    # grid 5 wide: cell 0 covers pixels [0, 8) -> centre 4; cell 7 = (col 2, row 1) -> (20, 12)
    c = cell_centers(torch.tensor([0, 7, 24]), 5)
    assert c.tolist() == [[4.0, 4.0], [20.0, 12.0], [36.0, 36.0]]


def test_window_offsets_land_on_pixel_centres():
    u = torch.arange(64)
    pts = cell_centers(torch.full((64,), 7), 5) + window_offsets(u)
    # cell 7 window = pixels x in [16, 24), y in [8, 16); u row-major
    assert torch.equal(pts[:, 0], 16 + (u % 8).float() + 0.5)
    assert torch.equal(pts[:, 1], 8 + (u // 8).float() + 0.5)
    assert window_offsets(torch.tensor([0, 63])).tolist() == [[-3.5, -3.5], [3.5, 3.5]]


def test_point_to_cell_inverts_cell_centres_and_flags_outside():
    grid = (6, 9)
    idx = torch.arange(54)
    back, inside = point_to_cell(cell_centers(idx, grid[1]) + torch.tensor([3.9, -3.9]), grid)
    assert torch.equal(back, idx) and bool(inside.all())
    _, inside = point_to_cell(torch.tensor([[-0.1, 4.0], [4.0, 48.0], [71.99, 47.99]]), grid)
    assert inside.tolist() == [False, False, True]


def test_point_to_window_pixel_gives_pixel_and_residual():
    cell = torch.tensor([7, 7, 7])  # window x in [16, 24), y in [8, 16) on a 5-wide grid
    xy = torch.tensor([[16.5, 8.5], [23.9, 15.1], [24.2, 10.0]])
    u, inside, res = point_to_window_pixel(xy, cell, 5)
    assert u[:2].tolist() == [0, 7 * 8 + 7]
    assert inside.tolist() == [True, True, False]
    assert torch.allclose(res[:2], torch.tensor([[0.0, 0.0], [0.4, -0.4]]), atol=1e-5)
    # round trip: pixel centre + residual = the point
    pts = cell_centers(cell[:2], 5) + window_offsets(u[:2]) + res[:2]
    assert torch.allclose(pts, xy[:2], atol=1e-5)


def test_valid_cells_and_padded_size_for_odd_images():
    assert padded_size(250, 333) == (256, 352)
    assert padded_size(480, 640) == (480, 640)
    assert valid_cells(250, 333) == (28, 40)  # whole 32-px blocks only
    assert valid_cells(480, 640) == (60, 80)


def resized_size(h: int, w: int, max_size: int | None) -> tuple[int, int]:
    return scaled_size(h, w, shrink_factor(h, w, max_size))


def test_the_shrink_factor_keeps_the_long_side_bound():
    assert shrink_factor(480, 640, None) == shrink_factor(480, 640, 640) == 1.0
    assert resized_size(480, 640, None) == (480, 640)
    assert resized_size(480, 640, 640) == (480, 640)
    assert resized_size(480, 640, 320) == (240, 320)
    assert resized_size(250, 333, 200) == (150, 200)
    assert scaled_size(960, 1280, 0.4) == (384, 512)


def _centroid(img: np.ndarray) -> np.ndarray:
    ys, xs = np.mgrid[: img.shape[0], : img.shape[1]]
    w = img.astype(np.float64)
    return np.array([(w * (xs + 0.5)).sum(), (w * (ys + 0.5)).sum()]) / w.sum()  # continuous coordinates


@pytest.mark.parametrize("shape,max_size", [((480, 640), 320), ((250, 333), 200), ((300, 400), 256)])
def test_resize_maps_points_back_by_the_size_ratio(shape, max_size):
    """cv2.resize (INTER_AREA) preserves an intensity centroid under x_orig = x_resized * W / W_r."""
    h, w = shape
    img = np.zeros(shape, np.uint8)
    img[101:121, 150:174] = 255  # a 24 x 20 block, centroid at (162, 111)
    hr, wr = resized_size(h, w, max_size)
    small = cv2.resize(img, (wr, hr), interpolation=cv2.INTER_AREA)
    back = _centroid(small) * np.array([w / wr, h / hr])
    assert np.allclose(back, _centroid(img), atol=0.02)
