"""Truncated MobileOne-S3 backbone: 1/2, 1/4 and 1/8 feature maps from a grayscale image.

MobileOne trains each block as a sum of parallel conv-BN branches (more capacity, better
gradients) and folds them into one conv with bias for inference (same function, fewer ops).
`reparameterize()` does that fold exactly; the fused model is what the parameter budget
(812,928 here) and the shipped deploy weights describe.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from orthonav.matcher.litesam.fused_ops import conv_relu


def _fuse_conv_bn(kernel: torch.Tensor, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """Fold BN (eval statistics) into a preceding bias-free conv: W' = W*s, b' = beta - mu*s."""
    s = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return kernel * s.reshape(-1, 1, 1, 1), bn.bias - bn.running_mean * s


class MobileOneBlock(nn.Module):
    """One MobileOne block: k conv-BN branches + a 1x1 "scale" branch (3x3 kernels only) +
    a BN identity branch (same channels, stride 1), summed, then ReLU.

    After `reparameterize()` the block is a single conv with bias followed by ReLU.
    """

    def __init__(self, cin: int, cout: int, kernel: int, stride: int = 1, groups: int = 1, k: int = 1) -> None:
        super().__init__()
        self.cin, self.cout, self.kernel, self.stride, self.groups = cin, cout, kernel, stride, groups
        self.pad = kernel // 2
        self.branches = nn.ModuleList(self._conv_bn(kernel) for _ in range(k))
        self.scale = self._conv_bn(1) if kernel > 1 else None
        self.identity = nn.BatchNorm2d(cout) if cin == cout and stride == 1 else None
        self.fused: nn.Conv2d | None = None

    def _conv_bn(self, kernel: int) -> nn.Sequential:
        conv = nn.Conv2d(self.cin, self.cout, kernel, self.stride, kernel // 2, groups=self.groups, bias=False)
        return nn.Sequential(conv, nn.BatchNorm2d(self.cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.fused is not None:
            c = self.fused
            return conv_relu(x, c.weight, c.bias, padding=c.padding, stride=c.stride, groups=c.groups)
        out = sum(b(x) for b in self.branches)
        if self.scale is not None:
            out = out + self.scale(x)
        if self.identity is not None:
            out = out + self.identity(x)
        return F.relu(out)

    def fused_kernel_bias(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The single (kernel, bias) equal to the sum of all branches with eval BN statistics."""
        like = self.branches[0][0].weight
        kernel = like.new_zeros(self.cout, self.cin // self.groups, self.kernel, self.kernel)
        bias = like.new_zeros(self.cout)
        for branch in self.branches:
            w, b = _fuse_conv_bn(branch[0].weight, branch[1])
            kernel, bias = kernel + w, bias + b
        if self.scale is not None:
            w, b = _fuse_conv_bn(self.scale[0].weight, self.scale[1])
            kernel, bias = kernel + F.pad(w, [self.pad] * 4), bias + b
        if self.identity is not None:
            # Identity as a kernel: a 1 at the centre tap of input slot (c mod in_per_group).
            in_per_group = self.cin // self.groups
            ident = torch.zeros_like(kernel)
            c = torch.arange(self.cout)
            ident[c, c % in_per_group, self.pad, self.pad] = 1.0
            w, b = _fuse_conv_bn(ident, self.identity)
            kernel, bias = kernel + w, bias + b
        return kernel, bias

    @torch.no_grad()
    def reparameterize(self) -> None:
        """Replace the branches by one conv with bias (idempotent)."""
        if self.fused is not None:
            return
        kernel, bias = self.fused_kernel_bias()
        conv = nn.Conv2d(self.cin, self.cout, self.kernel, self.stride, self.pad, groups=self.groups, bias=True)
        conv = conv.to(device=kernel.device, dtype=kernel.dtype)
        conv.weight.copy_(kernel)
        conv.bias.copy_(bias)
        self.fused = conv
        self.branches, self.scale, self.identity = nn.ModuleList(), None, None


def _stage(cin: int, cout: int, units: int, stride: int, k: int) -> nn.Sequential:
    """`units` x (depthwise 3x3 block, pointwise 1x1 block); the first depthwise block strides."""
    blocks: list[nn.Module] = []
    for u in range(units):
        c = cin if u == 0 else cout
        blocks.append(MobileOneBlock(c, c, 3, stride if u == 0 else 1, groups=c, k=k))
        blocks.append(MobileOneBlock(c, cout, 1, 1, k=k))
    return nn.Sequential(*blocks)


class MobileOneBackbone(nn.Module):
    """MobileOne-S3 stages 0..2 on a 1-channel image, plus a grouped 1x1 projection to d_model.

    Returns (coarse 1/8 d_model, skip 1/4 128 ch, skip 1/2 64 ch). H and W must be multiples of 8.
    """

    def __init__(self, d_model: int = 256, widths: tuple[int, int, int] = (64, 128, 320),
                 units: tuple[int, int] = (2, 8), k: int = 1, proj_groups: int = 64) -> None:
        super().__init__()
        c0, c1, c2 = widths
        self.stage0 = MobileOneBlock(1, c0, 3, 2, k=k)
        self.stage1 = _stage(c0, c1, units[0], 2, k)
        self.stage2 = _stage(c1, c2, units[1], 2, k)
        self.proj = nn.Conv2d(c2, d_model, 1, groups=proj_groups, bias=True)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x1 = self.stage0(x)
        x2 = self.stage1(x1)
        xc = self.proj(self.stage2(x2))
        return xc, x2, x1

    def blocks(self) -> list[MobileOneBlock]:
        return [m for m in self.modules() if isinstance(m, MobileOneBlock)]

    def reparameterize(self) -> MobileOneBackbone:
        """Fold every block's branches into one conv (call in eval mode, after training)."""
        for b in self.blocks():
            b.reparameterize()
        return self

    @property
    def is_reparameterized(self) -> bool:
        return all(b.fused is not None for b in self.blocks())
