"""Ground truth for LiteSAM from homographies (reference §7, EfficientLoFTR's rules with the
depth warp replaced by x1 = H x0).

Coordinates follow matcher.litesam.geometry exactly (the model's own functions are used):
a coarse cell's keypoint is its centre 8 (col + 0.5, row + 0.5); window pixel u of a cell is
the pixel centre cell_centre + (u % 8 - 3.5, u // 8 - 3.5). So a prediction built from the
targets (cell centres, window offsets, sub-pixel residual) reproduces H.

- Coarse: cell i of image 0 is positive with cell j of image 1 when H maps i's centre into
  j and H^-1 maps j's centre back into i (cycle check), both points land on valid pixels;
  weight = prod over x, y of (1 - 2 |d|), d the warped centre's offset from j's centre in
  cells (0 at a cell edge, 1 at the centre).
- Fine (for the coarse matches the model hands to the fine stage): each of the 64 pixels of
  i's window is warped into image 1; where it lands inside j's 8x8 window on a valid pixel,
  (u, v) is a pixel-level positive with weight prod (1 - 2 |r|) and the residual r from v's
  centre (in [-0.5, 0.5) px) is the sub-pixel target of the MinGRU (teacher-forced on v).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from orthonav.matcher.litesam.geometry import STRIDE, WIN, cell_centers, point_to_cell, point_to_window_pixel, window_offsets


@dataclass(frozen=True)
class CoarseTargets:
    b: torch.Tensor  # (P,) batch item
    i: torch.Tensor  # (P,) cell of image 0
    j: torch.Tensor  # (P,) cell of image 1
    weight: torch.Tensor  # (P,) overlap weight in [0, 1]


@dataclass(frozen=True)
class FineTargets:
    m: torch.Tensor  # (Q,) index into the fine stage's coarse matches
    u: torch.Tensor  # (Q,) pixel of image 0's window (row-major)
    v: torch.Tensor  # (Q,) pixel of image 1's window
    weight: torch.Tensor  # (Q,) pixel overlap weight in [0, 1]
    residual: torch.Tensor  # (Q, 2) sub-pixel (dx, dy) of the true image-1 point from v's centre


def warp(h: torch.Tensor, pts: torch.Tensor) -> torch.Tensor:
    """Points (B, N, 2) through homographies (B, 3, 3); points at infinity become a huge value."""
    p = torch.cat([pts, torch.ones_like(pts[..., :1])], -1) @ h.transpose(1, 2)
    w = p[..., 2:]
    w = torch.where(w.abs() > 1e-12, w, torch.full_like(w, 1e-12))
    return p[..., :2] / w


def _on_valid(mask: torch.Tensor, b: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """Is point xy (continuous px) of item b inside the image and on a True pixel of mask (B, H, W)?"""
    h, w = mask.shape[-2:]
    col = torch.floor(xy[..., 0]).long()
    row = torch.floor(xy[..., 1]).long()
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    return inside & mask[b, row.clamp(0, h - 1), col.clamp(0, w - 1)]


def _overlap_weight(d: torch.Tensor) -> torch.Tensor:
    return (1.0 - 2.0 * d.abs()).clamp_(min=0.0).prod(-1)


def coarse_targets(h01: torch.Tensor, valid0: torch.Tensor, valid1: torch.Tensor,
                   grid0: tuple[int, int], grid1: tuple[int, int]) -> CoarseTargets:
    """Positive coarse pairs for a batch: homographies (B, 3, 3) image 0 -> 1, validity masks
    (B, H, W) of both images, coarse grids (rows, cols)."""
    h01 = h01.double()
    h10 = torch.linalg.inv(h01)
    nb = h01.shape[0]
    l0 = grid0[0] * grid0[1]
    c0 = cell_centers(torch.arange(l0), grid0[1]).double().expand(nb, -1, -1)  # (B, L0, 2)
    p1 = warp(h01, c0)
    j, in1 = point_to_cell(p1.reshape(-1, 2), grid1)
    j = j.view(nb, l0)
    c1 = cell_centers(j.reshape(-1), grid1[1]).double().view(nb, l0, 2)
    back = warp(h10, c1)
    i_back, in0 = point_to_cell(back.reshape(-1, 2), grid0)
    bb = torch.arange(nb)[:, None].expand(nb, l0)
    ok = in1.view(nb, l0) & in0.view(nb, l0) & (i_back.view(nb, l0) == torch.arange(l0)[None])
    ok &= _on_valid(valid0, bb, c0) & _on_valid(valid1, bb, p1)
    b, i = ok.nonzero(as_tuple=True)
    jj = j[b, i]
    d = (p1[b, i] - c1[b, i]) / STRIDE
    return CoarseTargets(b, i, jj, _overlap_weight(d).float())


def window_points(cells: torch.Tensor, w_c: int) -> torch.Tensor:
    """(M, 64, 2) pixel centres of the 8x8 windows of `cells`, exactly as the model reports a
    pixel-level point (cell centre + window offset)."""
    u = torch.arange(WIN * WIN)
    return cell_centers(cells, w_c)[:, None, :] + window_offsets(u)[None]


def fine_targets(h01: torch.Tensor, valid0: torch.Tensor, valid1: torch.Tensor, b: torch.Tensor,
                 i: torch.Tensor, j: torch.Tensor, grid0: tuple[int, int], grid1: tuple[int, int]) -> FineTargets:
    """Pixel-level positives and sub-pixel targets for coarse matches (b, i, j) (any source:
    predicted or ground-truth pads; wrong ones simply get no positives)."""
    dev = b.device
    b, i, j = b.cpu(), i.cpu(), j.cpu()
    m_count = len(b)
    nwin = WIN * WIN
    if m_count == 0:
        z = torch.zeros(0, dtype=torch.long)
        return FineTargets(z, z, z, torch.zeros(0), torch.zeros(0, 2))
    p0 = window_points(i, grid0[1]).double()  # (M, 64, 2)
    p1 = warp(h01.double()[b], p0)  # per-match homography
    jj = j[:, None].expand(m_count, nwin).reshape(-1)
    v, inside, residual = point_to_window_pixel(p1.reshape(-1, 2), jj, grid1[1])
    bb = b[:, None].expand(m_count, nwin)
    ok = inside.view(m_count, nwin) & _on_valid(valid0, bb, p0) & _on_valid(valid1, bb, p1)
    m, u = ok.nonzero(as_tuple=True)
    flat = m * nwin + u
    res = residual[flat]
    out = FineTargets(m, u, v[flat], _overlap_weight(res).float(), res.float())
    return FineTargets(*(t.to(dev) for t in (out.m, out.u, out.v, out.weight, out.residual)))
