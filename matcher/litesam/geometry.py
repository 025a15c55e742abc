"""Pixel conventions of LiteSAM, in one place (model, matcher and training all use these).

Coordinates are continuous (x, y) with the origin at the top-left corner of the top-left pixel,
as everywhere in orthonav: pixel (col, row) covers [col, col+1) x [row, row+1) and has its
centre at (col + 0.5, row + 0.5).

- Coarse cell i (row-major on a w_c-wide grid, stride 8) covers pixels [8 col, 8 col + 8) and its
  keypoint is the cell centre 8 (col + 0.5, row + 0.5).
- Pixel u (row-major) of a cell's 8x8 window is pixel (8 col + u % 8, 8 row + u // 8); its centre
  is the cell centre plus (u % 8 - 3.5, u // 8 - 3.5) (EfficientLoFTR's offsets, here exact).
- The sub-pixel offset moves the image-1 point by (dx, dy) in [-1, 1] px from that centre.
- The model sees the image padded at the bottom/right (so padding never moves a point) after an
  optional resize by (sx, sy) = (W / W_r, H / H_r); a point maps back by x * sx, y * sy, which is
  exact for cv2.resize's pixel-area alignment.
"""

from __future__ import annotations

import torch

STRIDE = 8  # coarse cell size in pixels (1/8 map)
WIN = 8  # pixels per window side at stride 1 (= STRIDE)


def cell_centers(idx: torch.Tensor, w_c: int, stride: int = STRIDE) -> torch.Tensor:
    """(M, 2) float (x, y) centres of row-major cells `idx` on a grid `w_c` cells wide."""
    col, row = idx % w_c, idx // w_c
    return torch.stack([col, row], dim=-1).to(torch.float32).add_(0.5).mul_(stride)


def window_offsets(u: torch.Tensor, win: int = WIN) -> torch.Tensor:
    """(M, 2) offset of window pixel `u` (row-major) from its cell centre: (u%win - 3.5, u//win - 3.5)."""
    half = (win - 1) / 2.0
    return torch.stack([u % win, u // win], dim=-1).to(torch.float32).sub_(half)


def point_to_cell(xy: torch.Tensor, grid: tuple[int, int], stride: int = STRIDE) -> tuple[torch.Tensor, torch.Tensor]:
    """(cell index, inside-grid mask) of the cells containing points `xy` (M, 2).
    The inverse of `cell_centers` (supervision uses it to label coarse matches)."""
    rows, cols = grid
    col = torch.floor(xy[:, 0] / stride).long()
    row = torch.floor(xy[:, 1] / stride).long()
    inside = (col >= 0) & (col < cols) & (row >= 0) & (row < rows)
    return row.clamp(0, rows - 1) * cols + col.clamp(0, cols - 1), inside


def point_to_window_pixel(xy: torch.Tensor, cell: torch.Tensor, w_c: int,
                          stride: int = STRIDE) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(pixel u in the cell's window, inside-window mask, residual (M, 2) in [-0.5, 0.5) from the
    pixel centre) for points `xy`: the pixel-level and sub-pixel targets of a known match."""
    origin = cell_centers(cell, w_c, stride) - stride / 2.0  # window's top-left corner
    local = xy - origin
    px = torch.floor(local).long()
    inside = (px >= 0).all(-1) & (px < stride).all(-1)
    pc = px.clamp(0, stride - 1)
    residual = local - (px.to(local.dtype) + 0.5)
    return pc[:, 1] * stride + pc[:, 0], inside, residual


def valid_cells(h_px: int, w_px: int, agg: int = 4, stride: int = STRIDE) -> tuple[int, int]:
    """(rows, cols) of the coarse cells that take part in matching for an h x w valid image:
    whole cells only, rounded down to a multiple of the TAIFormer aggregation size."""
    step = stride * agg
    return (h_px // step) * agg, (w_px // step) * agg


def padded_size(h: int, w: int, multiple: int = 32) -> tuple[int, int]:
    """Smallest (H, W) >= (h, w) that are multiples of `multiple`."""
    return -(-h // multiple) * multiple, -(-w // multiple) * multiple


def shrink_factor(h: int, w: int, max_size: int | None) -> float:
    """The factor that brings the long side of (h, w) to `max_size` (1 when it is no larger, or
    no `max_size`)."""
    if max_size is None or max(h, w) <= max_size:
        return 1.0
    return max_size / max(h, w)


def scaled_size(h: int, w: int, factor: float) -> tuple[int, int]:
    """(h, w) scaled by `factor`, rounded (at least 1 px; unchanged at factor 1)."""
    if factor == 1.0:
        return h, w
    return max(1, round(h * factor)), max(1, round(w * factor))

