"""Fine stage: the feature pyramid back to stride 1, pixel-level matching inside each coarse
match's windows, and the MinGRU sub-pixel head.

The stride-1 map is the bilinear x2 upsampling of the FPN's 1/2 map. It is never built for
the whole image: each match needs only an 8x8 (image 0) or 10x10 (image 1) window, and both
windows of a cell come from the same 6x6 patch of the 1/2 map through a fixed linear map
(kron of a 10x6 matrix with itself), so gathering patches and applying it gives exactly what
upsample-then-unfold gives, in one GEMM for all matches.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from orthonav.matcher.litesam.coarse import at_least_fp32, dual_softmax
from orthonav.matcher.litesam.geometry import WIN

WIN1 = WIN + 2  # image-1 window with its 1-px ring
# Coarse cells around the matched cells over which `FineFPN.around` computes the 1/2 map: a
# crop's edge error spreads 1 px (upsampling) + 2 px (two 3x3 convs) at 1/4, then x2 + 1 + 2 px
# at 1/2 = 9 half-res px, and a window reads from 4r-1: 3 cells are exact (tested), 4 for margin.
FPN_MARGIN = 4


def _conv(cin: int, cout: int, k: int) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, k, padding=k // 2, bias=False)


def _up2(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=False)


class FineFPN(nn.Module):
    """Fuse 1/8 (d) -> 1/4 (+skip 128) -> 1/2 (+skip 64); returns the 1/2 map (fine_dim ch)."""

    def __init__(self, d: int = 256, c4: int = 128, c2: int = 64, fine_dim: int = 64) -> None:
        super().__init__()
        self.lat8 = _conv(d, d, 1)
        self.lat4 = _conv(c4, d, 1)
        self.out4 = nn.Sequential(_conv(d, d, 3), nn.BatchNorm2d(d), nn.LeakyReLU(0.01, inplace=True), _conv(d, c4, 3))
        self.lat2 = _conv(c2, c4, 1)
        self.out2 = nn.Sequential(_conv(c4, c4, 3), nn.BatchNorm2d(c4), nn.LeakyReLU(0.01, inplace=True), _conv(c4, fine_dim, 3))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, c: torch.Tensor, x4: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
        # In-place adds onto fresh conv outputs: large maps, and a new allocation costs page faults.
        a = self.out4(self.lat4(x4).add_(_up2(self.lat8(c))))
        return self.out2(self.lat2(x2).add_(_up2(a)))

    def around(self, c: torch.Tensor, x4: torch.Tensor, x2: torch.Tensor, cells: torch.Tensor,
               w_c: int) -> tuple[torch.Tensor, tuple[int, int]]:
        """The 1/2 map only over the bounding box of coarse cells `cells` (row-major, w_c wide)
        plus FPN_MARGIN cells, and that box's top-left cell (row, col). Where the box is inside
        the image its border values differ from the full map's (zero padding, edge-clamped
        upsampling) but never within FPN_MARGIN cells of it, so every window `gather_windows`
        reads is exactly the full map's. Matches of a small frame in a large crop cover a small
        part of it: the FPN is ~70 % of a full forward."""
        rows, cols = c.shape[-2:]
        if len(cells) == 0:
            return self(c, x4, x2), (0, 0)
        r, q = cells // w_c, cells % w_c
        r0, r1 = max(int(r.min()) - FPN_MARGIN, 0), min(int(r.max()) + 1 + FPN_MARGIN, rows)
        c0, c1 = max(int(q.min()) - FPN_MARGIN, 0), min(int(q.max()) + 1 + FPN_MARGIN, cols)
        if (r0, c0, r1, c1) == (0, 0, rows, cols):
            return self(c, x4, x2), (0, 0)
        half = self(c[..., r0:r1, c0:c1], x4[..., 2 * r0:2 * r1, 2 * c0:2 * c1], x2[..., 4 * r0:4 * r1, 4 * c0:4 * c1])
        return half, (r0, c0)


def upsample_matrix(device: torch.device | None = None, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(10, 6) weights: stride-1 pixels 8r-1 .. 8r+8 of a cell from rows 4r-1 .. 4r+4 of the 1/2 map.

    Bilinear x2 with align_corners=False: pixel 2k = 0.25 h[k-1] + 0.75 h[k], pixel 2k+1 =
    0.75 h[k] + 0.25 h[k+1], with h clamped at the edges (replicate padding by one).
    """
    u = torch.zeros(WIN1, 6, dtype=dtype, device=device)
    for t in range(WIN1):
        q = t - 1  # pixel offset from 8r
        m = q // 2
        if q % 2 == 0:  # patch index p = m + 1 holds half-res row 4r + m
            u[t, m], u[t, m + 1] = 0.25, 0.75
        else:
            u[t, m + 1], u[t, m + 2] = 0.75, 0.25
    return u


def gather_windows(half: torch.Tensor, b: torch.Tensor, cell: torch.Tensor, w_c: int,
                   full_hw: tuple[int, int], ring: bool, origin: tuple[int, int] = (0, 0)) -> torch.Tensor:
    """Stride-1 windows of cells `cell` (row-major on the full w_c-wide grid) of items `b`, from
    the 1/2 map `half` (N, C, ., .) whose top-left is coarse cell `origin` (row, col) of the full
    map (`FineFPN.around`), channel-major in fp32: (M, C, 100) with the 1-px ring (zeros outside
    the image, as unfold's padding) when `ring`, else the cell's own (M, C, 64). Pixels are row-major."""
    hh, wh = half.shape[-2:]
    cl = half.permute(0, 2, 3, 1)  # (N, H/2, W/2, C): a free view of a channels-last map
    r, c = cell // w_c, cell % w_c
    ar = torch.arange(-1, 5, device=half.device)
    # half-res rows 4r-1 .. 4r+4, replicated at the edges (a cropped map ends at an image edge or
    # has FPN_MARGIN cells beyond every requested cell, so its clamp is the full map's)
    rows = ((4 * (r - origin[0]))[:, None] + ar).clamp_(0, hh - 1)
    cols = ((4 * (c - origin[1]))[:, None] + ar).clamp_(0, wh - 1)
    patch = cl[b[:, None, None], rows[:, :, None], cols[:, None, :]]  # (M, 6, 6, C)
    m, ch = len(patch), patch.shape[-1]
    patch = at_least_fp32(patch).permute(0, 3, 1, 2).reshape(m * ch, 36)
    u = upsample_matrix(half.device, patch.dtype)
    if not ring:
        u = u[1:-1]
    k = torch.kron(u, u)  # (P, 36): both axes of the separable upsampling at once
    win = (patch @ k.T).reshape(m, ch, len(k))  # one GEMM for all windows
    h, w = full_hw
    edge = (r == 0) | (c == 0) | (8 * r + 8 >= h) | (8 * c + 8 >= w)
    if ring and bool(edge.any()):  # only cells on the map's edge have ring pixels outside it
        t = torch.arange(WIN1, device=half.device) - 1
        ok_y = ((8 * r)[:, None] + t >= 0) & ((8 * r)[:, None] + t < h)
        ok_x = ((8 * c)[:, None] + t >= 0) & ((8 * c)[:, None] + t < w)
        win = win * (ok_y[:, :, None] & ok_x[:, None, :]).reshape(m, 1, -1).to(win.dtype)
    return win


def pixel_matrix(w0: torch.Tensor, w1: torch.Tensor, pixel_dim: int) -> torch.Tensor:
    """(M, 64, 64) pixel-level dual-softmax between the windows w0 (M, C, 64) of image 0 and
    w1 (M, C, 100) of image 1 (ring dropped after the softmax), on the first `pixel_dim` channels."""
    # Each side is divided by sqrt of the full fine width C (= 64), not of pixel_dim.
    s = torch.bmm(w0[:, :pixel_dim].transpose(1, 2) * (1.0 / w0.shape[1]), w1[:, :pixel_dim])
    p = dual_softmax(s)  # (M, 64, 100)
    return p.unflatten(2, (WIN1, WIN1))[:, :, 1:-1, 1:-1].flatten(2)


def subpixel_patch(w0: torch.Tensor, w1: torch.Tensor, m: torch.Tensor, l: torch.Tensor, r: torch.Tensor,
                   pixel_dim: int) -> torch.Tensor:
    """(K, 9) raw correlations of pixel `l` of window 0 with the 3x3 block of window 1 centred on
    inner pixel `r` (row-major, dy outer), on the channels after `pixel_dim` (windows as in
    `gather_windows`); only the image-1 side is scaled, by 1/sqrt(channels)."""
    f0 = w0[m, pixel_dim:, l]  # (K, c)
    d = torch.arange(-1, 2, device=w0.device)
    ry, rx = r // WIN + 1, r % WIN + 1  # position in the 10x10 grid
    idx = ((ry[:, None] + d)[:, :, None] * WIN1 + (rx[:, None] + d)[:, None, :]).flatten(1)  # (K, 9)
    f1 = w1[:, pixel_dim:].transpose(1, 2)[m[:, None], idx]  # (K, 9, c)
    return torch.einsum("kc,knc->kn", f0, f1) / f1.shape[-1] ** 0.5


class MinGRUStep(nn.Module):
    """One MinGRU time step: gates from the input only, h = (1 - z) h_prev + z g(h~)."""

    def __init__(self, dim_in: int, hidden: int) -> None:
        super().__init__()
        self.gates = nn.Linear(dim_in, 2 * hidden, bias=False)

    @staticmethod
    def g(a: torch.Tensor) -> torch.Tensor:
        """Positive candidate state: a + 0.5 for a >= 0, sigmoid(a) below (continuous at 0)."""
        return torch.where(a >= 0, a + 0.5, torch.sigmoid(a))

    def forward(self, x: torch.Tensor, h: torch.Tensor | None) -> torch.Tensor:
        a, k = self.gates(x).chunk(2, dim=-1)
        z = torch.sigmoid(k)
        return z * self.g(a) if h is None else (1 - z) * h + z * self.g(a)


class MinGRUHead(nn.Module):
    """Sub-pixel head: `steps` MinGRU iterations with their own weights on the 9 correlations,
    then tanh -> (dx, dy) in [-1, 1] px for the image-1 point."""

    def __init__(self, steps: int = 4, dim_in: int = 9, hidden: int = 16) -> None:
        super().__init__()
        self.inp = nn.ModuleList(nn.Linear(dim_in, dim_in) for _ in range(steps))
        self.cells = nn.ModuleList(MinGRUStep(dim_in, hidden) for _ in range(steps))
        self.post = nn.ModuleList(nn.Linear(hidden, hidden) for _ in range(steps))
        self.out = nn.Linear(hidden, 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = None
        for inp, cell, post in zip(self.inp, self.cells, self.post):
            x = inp(x)
            h = post(cell(x, h))
        return torch.tanh(self.out(F.leaky_relu(h, 0.1)))


@dataclass(frozen=True)
class FineResult:
    conf_f: torch.Tensor  # (M, 64, 64) pixel-level dual softmax
    idx_l: torch.Tensor  # (M,) argmax pixel in the 8x8 window of image 0 (row-major)
    idx_r: torch.Tensor  # (M,) argmax pixel in the 8x8 window of image 1
    offset: torch.Tensor  # (M, 2) MinGRU (dx, dy) in [-1, 1] at the argmax
    offset_tf: torch.Tensor | None  # (K, 2) MinGRU output on teacher-forced (m, l, r) triples


def fine_match(head: MinGRUHead, w0: torch.Tensor, w1: torch.Tensor, pixel_dim: int,
               teacher: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None) -> FineResult:
    """Pixel-level argmax and sub-pixel offsets for windows w0 (M, C, 64) and w1 (M, C, 100)
    (`gather_windows`). Runs in fp32 (autocast off): the softmaxes and the 9 correlations are
    precision-sensitive."""
    with torch.autocast(w0.device.type, enabled=False):
        w0, w1 = at_least_fp32(w0), at_least_fp32(w1)
        m = len(w0)
        conf_f = pixel_matrix(w0, w1, pixel_dim)
        if m:
            best = conf_f.flatten(1).max(dim=1).indices  # max: much faster than argmax on CPU
        else:
            best = torch.zeros(0, dtype=torch.long, device=w0.device)
        idx_l, idx_r = best // (WIN * WIN), best % (WIN * WIN)
        ids = torch.arange(m, device=w0.device)
        offset = head(subpixel_patch(w0, w1, ids, idx_l, idx_r, pixel_dim))
        offset_tf = None
        if teacher is not None:
            offset_tf = head(subpixel_patch(w0, w1, *teacher, pixel_dim))
    return FineResult(conf_f, idx_l, idx_r, offset, offset_tf)
