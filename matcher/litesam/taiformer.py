"""TAIFormer: the 1/8 feature transformer (4 x (self, cross) layers).

Each layer attends on a 4x-aggregated grid (a 16x cheaper attention than on every 1/8 token),
then brings the result back to full 1/8 resolution through a gated convolutional token mixer
(CTM), and mixes it with the input in a convolutional FFN. Self layers carry 2-D rotary
position encodings so attention sees relative position; cross layers carry none.
"""

from __future__ import annotations

import math
from collections import OrderedDict

import torch
import torch.nn.functional as F
from torch import nn

from orthonav.matcher.litesam.fused_ops import conv_add

ROPE_CACHE_SIZE = 64  # RoPE tables kept (least recently used dropped; ≤ 1.2 MB each at a 768 px window)


def rope_angles(rows: int, cols: int, dim: int, scale: tuple[float, float] = (1.0, 1.0),
                device: torch.device | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin tables (rows*cols, dim) of the 2-D RoPE on a token grid.

    Channel pair p = (2p, 2p+1) turns by row*f_(p//2) for even p and col*f_(p//2) for odd p,
    f_k = 10000^(-k/(dim/4)); rows/cols are 1-based and multiplied by `scale` (train/test size).
    """
    nf = dim // 4
    freq = torch.exp(torch.arange(nf, dtype=torch.float32, device=device) * (-math.log(10000.0) / nf))
    r = torch.arange(1, rows + 1, dtype=torch.float32, device=device) * scale[0]
    c = torch.arange(1, cols + 1, dtype=torch.float32, device=device) * scale[1]
    ang_r = r[:, None, None] * freq  # (rows, 1, nf)
    ang_c = c[None, :, None] * freq  # (1, cols, nf)
    ang = torch.stack(torch.broadcast_tensors(ang_r, ang_c), dim=-1)  # (rows, cols, nf, 2): pairs p=2k (row), 2k+1 (col)
    ang = ang.reshape(rows * cols, dim // 2).repeat_interleave(2, dim=-1)  # both channels of a pair share an angle
    return torch.cos(ang), torch.sin(ang)


def apply_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate interleaved channel pairs (x0, x1) -> (x0 cos - x1 sin, x1 cos + x0 sin)."""
    x2 = x.unflatten(-1, (-1, 2))
    rot = torch.stack((-x2[..., 1], x2[..., 0]), dim=-1).flatten(-2)
    return x * cos.to(x.dtype) + rot * sin.to(x.dtype)


class ConvFFN(nn.Module):
    """x + FFN(concat(x, message)): 1x1 (2d -> d), GELU, y + dw3x3(y), BN, 1x1 (d -> d).

    The message is the aggregated-grid result upsampled bilinearly; a 1x1 conv (and its bias:
    the interpolation weights sum to 1) commutes with that upsampling, so fc1's message half
    runs on the aggregated grid (agg² fewer pixels) and no concat is built (~4 % off a 768 px
    search window). In eval the BN folds into fc2 and the `y +` into the depthwise kernel's
    centre tap, and fc1's and fc2's adds fuse into their convolutions (`fused_ops`): the same
    function (tested against the plain form); with the backbone's fused ReLUs ~15-20 % off a
    768 px search window's coarse pass on 2 AMD EPYC cores (interleaved A/B, `fused_ops`)."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.fc1 = nn.Conv2d(2 * d, d, 1)
        self.dw = nn.Conv2d(d, d, 3, padding=1, groups=d)
        self.bn = nn.BatchNorm2d(d)
        self.fc2 = nn.Conv2d(d, d, 1)

    def forward(self, x: torch.Tensor, message: torch.Tensor, agg: int) -> torch.Tensor:
        """`x` (N, d, H, W); `message` (N, d, H/agg, W/agg), upsampled by `agg` as the input's second half.
        Returns x + FFN (the residual included, so eval can fuse it)."""
        w_x, w_m = self.fc1.weight.split(x.shape[1], dim=1)
        m = F.interpolate(F.conv2d(message, w_m, self.fc1.bias), scale_factor=agg, mode="bilinear", align_corners=False)
        y = F.gelu(conv_add(x, w_x, None, m))
        if self.bn.training:  # BN on batch statistics: nothing to fold
            return x + self.fc2(self.bn(y + self.dw(y)))
        dw_w, (w2, b2) = self._eval_kernels()
        z = F.conv2d(y, dw_w, self.dw.bias, padding=1, groups=y.shape[1])  # y + dw(y)
        return conv_add(z, w2, b2, x)

    def _eval_kernels(self) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """(depthwise kernel with the identity in its centre tap, (fc2 weight, bias) with BN folded in);
        recomputed per call (a few hundred kB) so loaded weights are never stale."""
        dw_w = self.dw.weight.clone()
        dw_w[:, 0, 1, 1] += 1.0
        bn = self.bn
        s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        w2 = self.fc2.weight[:, :, 0, 0]
        return dw_w, ((w2 * s).unsqueeze(-1).unsqueeze(-1), self.fc2.bias + w2 @ (bn.bias - bn.running_mean * s))


class TAIFormerLayer(nn.Module):
    """One attention layer; `x` (N, d, H, W) attends to `source` (N, d, H', W'), H, W multiples of agg."""

    def __init__(self, d: int = 256, heads: int = 8, agg: int = 4) -> None:
        super().__init__()
        self.d, self.heads, self.agg = d, heads, agg
        self.q_agg = nn.Conv2d(d, d, agg, stride=agg, groups=d, bias=False)
        self.norm = nn.LayerNorm(d)
        self.q = nn.Linear(d, d, bias=False)
        self.k = nn.Linear(d, d, bias=False)
        self.v = nn.Linear(d, d, bias=False)
        self.merge = nn.Linear(d, d, bias=False)
        self.ctm_dw = nn.Conv2d(d, d, 3, padding=1, groups=d, bias=False)
        self.ctm_proj = nn.Conv2d(d, d, 1)
        self.ffn = ConvFFN(d)

    def forward(self, x: torch.Tensor, source: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        n, d, h, w = x.shape
        ha, wa = h // self.agg, w // self.agg
        q_in = self.norm(self.q_agg(x).flatten(2).transpose(1, 2))  # (N, ha*wa, d)
        kv_in = self.norm(F.max_pool2d(source, self.agg, self.agg).flatten(2).transpose(1, 2))
        q, k, v = self.q(q_in), self.k(kv_in), self.v(kv_in)
        q_map = q.transpose(1, 2).reshape(n, d, ha, wa)  # un-rotated q feeds the token mixer
        if rope is not None:
            q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        split = lambda t: t.unflatten(-1, (self.heads, d // self.heads)).transpose(1, 2)  # noqa: E731
        att = F.scaled_dot_product_attention(split(q), split(k), split(v))  # scale 1/sqrt(d/heads)
        g = self.merge(att.transpose(1, 2).flatten(2)).transpose(1, 2).reshape(n, d, ha, wa)
        u = F.silu(self.ctm_dw(q_map)) * F.silu(g)
        return self.ffn(x, self.ctm_proj(u), self.agg)


class TAIFormer(nn.Module):
    """`layers` alternating self/cross layers on the two coarse maps.

    In a cross layer image 0 is updated first and image 1 attends to the updated image 0.
    Only the valid top-left region (rounded down to a multiple of `agg`) takes part; the rest
    of a padded map is returned as zeros.
    """

    def __init__(self, d: int = 256, heads: int = 8, agg: int = 4, layers: int = 8,
                 rope_scale: tuple[float, float] = (1.0, 1.0)) -> None:
        super().__init__()
        self.agg, self.d, self.rope_scale = agg, d, rope_scale
        self.layers = nn.ModuleList(TAIFormerLayer(d, heads, agg) for _ in range(layers))
        self.kinds = ["self" if i % 2 == 0 else "cross" for i in range(layers)]
        # grid sizes seen (search windows trimmed to the map or the prior's ellipse vary): bounded
        self._rope_cache: OrderedDict[tuple, tuple[torch.Tensor, torch.Tensor]] = OrderedDict()
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    def _rope(self, rows: int, cols: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
        key = (rows, cols, str(device), self.rope_scale)
        if key in self._rope_cache:
            self._rope_cache.move_to_end(key)
        else:
            self._rope_cache[key] = rope_angles(rows, cols, self.d, self.rope_scale, device)
            if len(self._rope_cache) > ROPE_CACHE_SIZE:
                self._rope_cache.popitem(last=False)
        return self._rope_cache[key]

    def forward(self, f0: torch.Tensor, f1: torch.Tensor, valid0: tuple[int, int] | None = None,
                valid1: tuple[int, int] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """`valid*` = (rows, cols) of the valid region (multiples of `agg`); None = whole map."""
        h0, w0 = valid0 or f0.shape[-2:]
        h1, w1 = valid1 or f1.shape[-2:]
        x0, x1 = f0[..., :h0, :w0], f1[..., :h1, :w1]
        rope0 = self._rope(h0 // self.agg, w0 // self.agg, f0.device)
        rope1 = self._rope(h1 // self.agg, w1 // self.agg, f1.device)
        # One batched call for both self layers when the grids agree; in training the two
        # images keep separate calls so BatchNorm statistics stay per image side.
        batched = x0.shape == x1.shape and not self.training
        for layer, kind in zip(self.layers, self.kinds):
            if kind == "self" and batched:
                x = torch.cat([x0, x1])
                x0, x1 = layer(x, x, rope0).chunk(2)
            elif kind == "self":
                x0, x1 = layer(x0, x0, rope0), layer(x1, x1, rope1)
            else:
                x0 = layer(x0, x1)
                x1 = layer(x1, x0)
        return _paste(f0, x0), _paste(f1, x1)


def _paste(full: torch.Tensor, part: torch.Tensor) -> torch.Tensor:
    """`part` in the top-left corner of a zero map shaped like `full` (no copy when it fills it)."""
    if part.shape == full.shape:
        return part
    out = torch.zeros_like(full, dtype=part.dtype)
    out[..., : part.shape[-2], : part.shape[-1]] = part
    return out
