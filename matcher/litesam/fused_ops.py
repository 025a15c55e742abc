"""Fused CPU inference ops: a convolution and the ReLU or the add after it in one oneDNN call.

Why: on a relocalization search window (768 px map, 96 x 96 coarse cells) the passes after
each convolution — the backbone's ReLUs, the TAIFormer's residual and message adds — are
memory-bound; oneDNN applies them while the convolution's output is still in cache (the
post-ops PyTorch's own compiler uses on CPU). With the FFN's folds (`ConvFFN`) a 768 px
window's coarse pass was ~15-20 % faster in an interleaved A/B on 2 AMD EPYC cores; whole AVL
hard frames, with the ellipse-trimmed windows, ~13 % less CPU. The function is the same (the
tests compare against the separate ops); only rounding order can differ.

The fused call is taken only where it is known to work: CPU, fp32 tensors, no autograd (the
op has no backward), no autocast, oneDNN present and enabled (`torch.backends.mkldnn.flags`).
Everywhere else (training, CUDA, bf16) the plain ops run. `reference_ops()` forces the plain
ops (tests; bisecting a numeric question).
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
import torch.nn.functional as F

_state = {"enabled": True}


@contextlib.contextmanager
def reference_ops() -> Iterator[None]:
    """Run the plain (unfused) ops inside this block."""
    before = _state["enabled"]
    _state["enabled"] = False
    try:
        yield
    finally:
        _state["enabled"] = before


def _pointwise():
    return getattr(torch.ops.mkldnn, "_convolution_pointwise", None)


def fusable(*tensors: torch.Tensor) -> bool:
    """True where the oneDNN fused convolution can run on these tensors (see the module docstring)."""
    return (_state["enabled"] and torch.backends.mkldnn.is_available() and torch.backends.mkldnn.enabled
            and _pointwise() is not None
            and not torch.is_grad_enabled() and not torch.is_autocast_enabled("cpu")
            and all(t.device.type == "cpu" and t.dtype == torch.float32 for t in tensors))


def _args(conv_padding: int | tuple[int, int], stride: int | tuple[int, int], groups: int) -> tuple:
    pair = lambda v: [v, v] if isinstance(v, int) else list(v)  # noqa: E731
    return pair(conv_padding), pair(stride), [1, 1], groups


def _cl(x: torch.Tensor) -> torch.Tensor:
    return x.contiguous(memory_format=torch.channels_last)


def conv_relu(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, *, padding: int | tuple[int, int] = 0,
              stride: int | tuple[int, int] = 1, groups: int = 1) -> torch.Tensor:
    """relu(conv2d(x, weight, bias)), fused where `fusable`."""
    if fusable(x, weight):
        return _pointwise()(_cl(x), weight, bias, *_args(padding, stride, groups), "relu", [], "")
    return F.relu(F.conv2d(x, weight, bias, stride, padding, 1, groups))


def conv_add(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, other: torch.Tensor, *,
             padding: int | tuple[int, int] = 0, groups: int = 1) -> torch.Tensor:
    """conv2d(x, weight, bias) + other (stride 1, `other` shaped like the output), fused where `fusable`."""
    if fusable(x, weight, other):
        return _pointwise().binary(_cl(x), _cl(other), weight, bias, *_args(padding, 1, groups),
                                   "add", 1.0, None, [], None)
    return F.conv2d(x, weight, bias, 1, padding, 1, groups) + other
