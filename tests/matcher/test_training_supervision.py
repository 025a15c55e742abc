"""Homography ground truth for LiteSAM: coarse cycle-consistent pairs and overlap weights,
pixel-level targets and sub-pixel residuals that, through the model's own coordinate
mapping, reproduce the homography."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from orthonav.matcher.litesam import build_litesam, cell_centers, window_offsets
from orthonav.matcher.training.config import LossConfig
from orthonav.matcher.training.data import flight_homography, warp_points
from orthonav.matcher.training.losses import focal_positive, litesam_loss
from orthonav.matcher.training.supervision import coarse_targets, fine_targets, warp, window_points

torch.set_num_threads(1)
S = 128
GRID = (S // 8, S // 8)


def _h(yaw=8.0, scale=1.15, roll=6.0, pitch=-9.0, shift=(9.0, -5.0)) -> torch.Tensor:
    h = flight_homography(S, math.radians(yaw), scale, math.radians(roll), math.radians(pitch), shift, 60.0)
    return torch.from_numpy(h)[None]


def _ones(n=1):
    return torch.ones(n, S, S, dtype=torch.bool)


def test_coarse_targets_of_a_translation():
    """A shift by (3, -2) px: every cell i maps to the cell it lands in, weights (1-6/8)(1-4/8)."""
    h = torch.eye(3, dtype=torch.float64)[None].clone()
    h[0, 0, 2], h[0, 1, 2] = 3.0 + 16.0, -2.0  # two cells right, a bit up
    ct = coarse_targets(h, _ones(), _ones(), GRID, GRID)
    ri, ci = ct.i // GRID[1], ct.i % GRID[1]
    rj, cj = ct.j // GRID[1], ct.j % GRID[1]
    assert torch.equal(cj, ci + 2) and torch.equal(rj, ri)
    assert len(ct.i) == (GRID[0]) * (GRID[1] - 2)  # the last two columns leave image 1
    assert torch.allclose(ct.weight, torch.full_like(ct.weight, (1 - 6 / 8) * (1 - 4 / 8)))


def test_coarse_targets_are_cycle_consistent_and_respect_masks():
    h = _h()
    v1 = _ones()
    v1[0, :, : S // 2] = False  # left half of image 1 invalid (off the map)
    ct = coarse_targets(h, _ones(), v1, GRID, GRID)
    assert len(ct.i) > 30
    c0 = cell_centers(ct.i, GRID[1]).double()
    p1 = warp(h, c0[None])[0]
    assert torch.equal(torch.floor(p1[:, 0] / 8).long() + GRID[1] * torch.floor(p1[:, 1] / 8).long(), ct.j)
    back = warp(torch.linalg.inv(h), cell_centers(ct.j, GRID[1]).double()[None])[0]
    assert torch.equal(torch.floor(back[:, 0] / 8).long() + GRID[1] * torch.floor(back[:, 1] / 8).long(), ct.i)
    assert bool((p1[:, 0] >= S // 2).all())  # nothing lands on invalid pixels
    assert bool((ct.weight > 0).all() & (ct.weight <= 1).all())
    full = coarse_targets(h, _ones(), _ones(), GRID, GRID)
    assert len(full.i) > len(ct.i)
    # batch items are independent
    both = coarse_targets(torch.cat([h, h]), _ones(2), torch.cat([v1, _ones()]), GRID, GRID)
    assert int((both.b == 0).sum()) == len(ct.i) and int((both.b == 1).sum()) == len(full.i)


def test_fine_targets_reproduce_the_homography():
    """Points rebuilt from the targets the way the model reports them (cell centre + window
    offset, + sub-pixel residual for image 1) lie exactly on H, and a fitted homography equals H."""
    h = _h()
    ct = coarse_targets(h, _ones(), _ones(), GRID, GRID)
    ft = fine_targets(h, _ones(), _ones(), ct.b, ct.i, ct.j, GRID, GRID)
    assert len(ft.m) > 10 * len(ct.i)  # most window pixels land in the matched window
    p0 = cell_centers(ct.i[ft.m], GRID[1]) + window_offsets(ft.u)
    p1 = cell_centers(ct.j[ft.m], GRID[1]) + window_offsets(ft.v) + ft.residual
    truth = warp(h, p0.double()[None])[0]
    assert float((p1.double() - truth).abs().max()) < 1e-4
    assert float(ft.residual.abs().max()) <= 0.5
    assert bool((ft.weight >= 0).all() & (ft.weight <= 1).all())
    h_fit, _ = cv2.findHomography(p0.numpy().astype(np.float64), p1.numpy().astype(np.float64), 0)
    corners = np.array([[0, 0], [S, 0], [S, S], [0, S]], float)
    err = np.linalg.norm(warp_points(h_fit, corners) - warp_points(h[0].numpy(), corners), axis=1)
    assert err.max() < 1e-3


def test_supervision_uses_the_models_coordinate_mapping():
    """The model's pixel-level keypoints for given coarse matches are exactly the supervision's
    window points at the model's argmax, so an ideal prediction (argmax at the target, offset =
    residual) is the true correspondence."""
    model = build_litesam("random", seed=3)
    h = _h(yaw=-5.0, scale=0.9)
    ct = coarse_targets(h, _ones(), _ones(), GRID, GRID)
    g = torch.Generator().manual_seed(0)
    img = torch.rand(1, 1, S, S, generator=g)
    with torch.inference_mode():
        out = model({"image0": img, "image1": img}, coarse_ids=(ct.b, ct.i, ct.j))
    w0 = window_points(ct.i, GRID[1])
    assert torch.equal(out["mkpts0_f"], w0[torch.arange(len(ct.i)), out["idx_l"]])
    assert torch.equal(out["mkpts1_f"], window_points(ct.j, GRID[1])[torch.arange(len(ct.j)), out["idx_r"]])
    ft = fine_targets(h, _ones(), _ones(), ct.b, ct.i, ct.j, out["hw0_c"], out["hw1_c"])
    ideal1 = window_points(ct.j, GRID[1])[ft.m, ft.v] + ft.residual
    truth = warp(h, w0[ft.m, ft.u].double()[None])[0]
    assert float((ideal1.double() - truth).abs().max()) < 1e-4


def test_fine_targets_of_a_wrong_coarse_match_are_empty():
    h = _h()
    ct = coarse_targets(h, _ones(), _ones(), GRID, GRID)
    wrong = (ct.j + 3 * GRID[1]) % (GRID[0] * GRID[1])  # three rows off
    ft = fine_targets(h, _ones(), _ones(), ct.b[:20], ct.i[:20], wrong[:20], GRID, GRID)
    assert len(ft.m) == 0
    empty = fine_targets(h, _ones(), _ones(), ct.b[:0], ct.i[:0], ct.j[:0], GRID, GRID)
    assert len(empty.m) == 0 and empty.residual.shape == (0, 2)


def test_focal_loss_values_and_gradient():
    p = torch.tensor([0.5, 0.9], requires_grad=True)
    w = torch.tensor([1.0, 0.5])
    got = focal_positive(p, w, 0.25, 2.0)
    ref = (-0.25 * 0.25 * math.log(0.5) - 0.25 * 0.01 * math.log(0.9) * 0.5) / 2
    assert float(got.detach()) == pytest.approx(ref, rel=1e-6)
    got.backward()
    assert float(p.grad[0]) < 0  # pushing a positive up lowers the loss
    z = torch.zeros(0, requires_grad=True)
    assert float(focal_positive(z, z, 0.25, 2.0).detach()) == 0.0


def test_loss_parts_on_a_training_forward():
    model = build_litesam("random", seed=4, reparameterize=False).train()
    h = _h()
    ct = coarse_targets(h, _ones(), _ones(), GRID, GRID)
    box = {}

    def targets(out):
        box["ft"] = fine_targets(h, _ones(), _ones(), out["b_ids"], out["i_ids"], out["j_ids"], out["hw0_c"], out["hw1_c"])
        return {"teacher": (box["ft"].m, box["ft"].u, box["ft"].v)}

    g = torch.Generator().manual_seed(1)
    batch = {"image0": torch.rand(1, 1, S, S, generator=g), "image1": torch.rand(1, 1, S, S, generator=g),
             "gt_b_ids": ct.b, "gt_i_ids": ct.i, "gt_j_ids": ct.j}
    out = model(batch, fine_targets_fn=targets, generator=g)
    parts = litesam_loss(out, ct, box["ft"], LossConfig())
    assert parts.n_coarse == len(ct.i) and parts.n_fine == len(box["ft"].m) > 0
    assert float(parts.total.detach()) == pytest.approx(float(parts.coarse + parts.fine + 0.15 * parts.subpixel), rel=1e-5)
    assert out["offset_tf"].shape == (len(box["ft"].m), 2)
    parts.total.backward()
    assert model.head.out.weight.grad is not None and float(model.head.out.weight.grad.abs().sum()) > 0
