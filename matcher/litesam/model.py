"""The LiteSAM network: backbone -> TAIFormer -> coarse matching -> FPN -> pixel-level match ->
MinGRU sub-pixel offset. One forward serves inference and training (see `LiteSAM.forward`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from orthonav.matcher.litesam.backbone import MobileOneBackbone
from orthonav.matcher.litesam.coarse import CoarseResult, at_least_fp32, coarse_match
from orthonav.matcher.litesam.fine import WIN1, FineFPN, MinGRUHead, fine_match, gather_windows
from orthonav.matcher.litesam.geometry import STRIDE, WIN, cell_centers, valid_cells, window_offsets
from orthonav.matcher.litesam.taiformer import TAIFormer
from orthonav.nav.errors import ConfigError, MatcherError

MODES = ("full", "opt")


@dataclass(frozen=True)
class LiteSAMConfig:
    """Architecture and matching defaults (reference values; see shared/reference/litesam.md)."""

    d_model: int = 256
    backbone_widths: tuple[int, int, int] = (64, 128, 320)  # MobileOne-S3 stages 0..2
    backbone_units: tuple[int, int] = (2, 8)
    backbone_k: int = 1  # conv branches per block at train time
    proj_groups: int = 64
    heads: int = 8
    agg: int = 4  # TAIFormer aggregation (q: 4x4 conv, kv: 4x4 max-pool)
    layers: int = 8  # (self, cross) x 4
    rope_scale: tuple[float, float] = (1.0, 1.0)  # train size / test size, per axis
    temperature: float = 0.1  # dual-softmax temperature
    mode: str = "full"  # "full" (dual softmax) or "opt" (raw logits)
    thr: float = 0.2  # full mode: dual-softmax probability threshold
    thr_opt: float = 25.0  # opt mode: raw-logit threshold
    border: int = 2  # coarse cells dropped at every border of the valid region
    fine_dim: int = 64
    subpixel_dim: int = 8  # last channels of the fine map, used by the sub-pixel head
    mingru_steps: int = 4
    mingru_hidden: int = 16
    train_coarse_percent: float = 0.3
    train_pad_num_gt_min: int = 200

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"litesam.mode: expected one of {MODES}, got {self.mode!r}")
        for name in ("temperature", "thr_opt"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"litesam.{name}: expected a positive number, got {getattr(self, name)!r}")
        if not 0 <= self.thr < 1:
            raise ConfigError(f"litesam.thr: expected a probability in [0, 1), got {self.thr!r}")
        if not 0 < self.subpixel_dim < self.fine_dim:
            raise ConfigError(f"litesam.subpixel_dim: expected 0 < value < fine_dim={self.fine_dim}, got {self.subpixel_dim}")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LiteSAMConfig:
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ConfigError(f"litesam config: unknown field(s) {unknown}; valid: {sorted(names)}")
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


DEFAULT_CONFIG = LiteSAMConfig()

FineTargetsFn = Callable[[dict[str, torch.Tensor]], dict[str, Any]]


def _check_images(batch: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    imgs = []
    for key in ("image0", "image1"):
        if key not in batch:
            raise MatcherError(f"litesam batch: missing {key!r} (N, 1, H, W) float image in [0, 1]")
        x = batch[key]
        if not isinstance(x, torch.Tensor) or x.ndim != 4 or x.shape[1] != 1:
            raise MatcherError(f"litesam batch[{key!r}]: expected an (N, 1, H, W) tensor, got {getattr(x, 'shape', type(x))}")
        if x.shape[2] % 32 or x.shape[3] % 32:
            raise MatcherError(f"litesam batch[{key!r}]: H and W must be multiples of 32, got {tuple(x.shape[2:])} (pad it)")
        imgs.append(x)
    if imgs[0].shape[0] != imgs[1].shape[0]:
        raise MatcherError(f"litesam batch: image0 and image1 batch sizes differ ({imgs[0].shape[0]} vs {imgs[1].shape[0]})")
    return imgs[0], imgs[1]


def _valid_px(batch: dict[str, Any], key: str, img: torch.Tensor) -> tuple[int, int]:
    h, w = img.shape[2:]
    v = batch.get(key)
    if v is None:
        return h, w
    vh, vw = (int(t) for t in v)
    if not (0 < vh <= h and 0 < vw <= w):
        raise MatcherError(f"litesam batch[{key!r}]: expected (h, w) of the valid top-left region within {(h, w)}, got {v}")
    return vh, vw


def _pairwise(fn: Callable, a: tuple, b: tuple) -> tuple[Any, Any]:
    """Run `fn` once on both images (batched) when their tensors have equal shapes, else twice."""
    if all(x.shape == y.shape for x, y in zip(a, b)):
        n = a[0].shape[0]
        out = fn(*(torch.cat([x, y]) for x, y in zip(a, b)))
        if isinstance(out, tuple):
            return tuple(o[:n] for o in out), tuple(o[n:] for o in out)
        return out[:n], out[n:]
    return fn(*a), fn(*b)


class LiteSAM(nn.Module):
    """LiteSAM matcher network (6.31 M parameters after `reparameterize()`)."""

    def __init__(self, config: LiteSAMConfig = DEFAULT_CONFIG) -> None:
        super().__init__()
        c = config
        self.config = c
        self.backbone = MobileOneBackbone(c.d_model, c.backbone_widths, c.backbone_units, c.backbone_k, c.proj_groups)
        self.transformer = TAIFormer(c.d_model, c.heads, c.agg, c.layers, c.rope_scale)
        self.fpn = FineFPN(c.d_model, c.backbone_widths[1], c.backbone_widths[0], c.fine_dim)
        self.head = MinGRUHead(c.mingru_steps, 9, c.mingru_hidden)

    def reparameterize(self) -> LiteSAM:
        """Fold the backbone's train-time branches into single convs (eval statistics)."""
        self.backbone.reparameterize()
        return self

    @property
    def is_reparameterized(self) -> bool:
        return self.backbone.is_reparameterized

    def forward(self, batch: dict[str, Any], *, mode: str | None = None, thr: float | None = None,
                fine_targets_fn: FineTargetsFn | None = None, generator: torch.Generator | None = None,
                coarse_ids: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
                coarse_only: bool = False, border: int | None = None) -> dict[str, Any]:
        """Match a batch of image pairs.

        batch: "image0", "image1" (N, 1, H, W) float in [0, 1], H and W multiples of 32;
        optional "valid0"/"valid1" = (h, w) pixels of real content at the top left (the rest is
        padding; the same for every item); in training optional ground-truth coarse matches
        "gt_b_ids", "gt_i_ids", "gt_j_ids" pad the fine stage's candidates.
        fine_targets_fn(out) runs after coarse matching (it sees b/i/j_ids and the grids) and may
        return {"teacher": (m_ids, l_ids, r_ids)}: pixel-level ground-truth triples on which the
        MinGRU also runs (teacher forcing, output "offset_tf"); anything else it returns is
        merged into the output so the loss finds its targets there.
        coarse_ids = (b, i, j) replaces the coarse selection (evaluating the fine stage on known
        coarse matches; random-weight tests, where coarse matching finds nothing).
        coarse_only stops after coarse matching: mkpts0/mkpts1 are the matched cell centres
        (8 px quantized) and the FPN, ~70 % of the cost, never runs (relocalization scoring).
        border overrides `config.border` (coarse cells dropped at each edge of the valid region).

        Returns (M = number of coarse matches, points in pixels of the model input):
        conf_matrix (N, L0, L1), hw0_c/hw1_c grids, valid0_c/valid1_c, b_ids/i_ids/j_ids, mconf,
        is_gt, mkpts0_c/mkpts1_c (cell centres), conf_matrix_f (M, 64, 64), idx_l/idx_r,
        mkpts0_f/mkpts1_f (pixel level), offset (M, 2) MinGRU (dx, dy) in [-1, 1], mkpts0/mkpts1.
        """
        cfg = self.config
        mode = mode or cfg.mode
        if mode not in MODES:
            raise ConfigError(f"litesam mode: expected one of {MODES}, got {mode!r}")
        thr = (cfg.thr if mode == "full" else cfg.thr_opt) if thr is None else thr
        border = cfg.border if border is None else border
        if isinstance(border, bool) or not isinstance(border, int) or border < 0:
            raise ConfigError(f"litesam border: expected a non-negative integer, got {border!r}")
        img0, img1 = _check_images(batch)
        hw0, hw1 = tuple(img0.shape[2:]), tuple(img1.shape[2:])
        v0_c = valid_cells(*_valid_px(batch, "valid0", img0), cfg.agg)
        v1_c = valid_cells(*_valid_px(batch, "valid1", img1), cfg.agg)
        if min(v0_c + v1_c) < cfg.agg:
            raise MatcherError(f"litesam: valid image regions must be at least {cfg.agg * STRIDE} px a side "
                               f"(got {batch.get('valid0', hw0)} and {batch.get('valid1', hw1)})")

        (c0, x4_0, x2_0), (c1, x4_1, x2_1) = _pairwise(self.backbone, (img0,), (img1,))
        g0, g1 = tuple(c0.shape[2:]), tuple(c1.shape[2:])
        c0, c1 = self.transformer(c0, c1, v0_c, v1_c)

        gt = None
        if self.training and "gt_b_ids" in batch:
            gt = (batch["gt_b_ids"], batch["gt_i_ids"], batch["gt_j_ids"])
        co = coarse_match(c0.flatten(2).transpose(1, 2), c1.flatten(2).transpose(1, 2), g0, g1, v0_c, v1_c,
                          mode=mode, thr=thr, temperature=cfg.temperature, border=border,
                          low_precision=_opt_dtype(c0.device) if mode == "opt" else None, train_gt=gt,
                          train_percent=cfg.train_coarse_percent, train_min_gt=cfg.train_pad_num_gt_min,
                          generator=generator)
        if coarse_ids is not None:
            b, i, j = (t.to(device=c0.device, dtype=torch.long) for t in coarse_ids)
            co = CoarseResult(co.conf, b, i, j, at_least_fp32(co.conf[b, i, j]), torch.zeros_like(b, dtype=torch.bool))
        out: dict[str, Any] = {
            "conf_matrix": co.conf, "hw0_c": g0, "hw1_c": g1, "hw0_i": hw0, "hw1_i": hw1,
            "valid0_c": v0_c, "valid1_c": v1_c, "b_ids": co.b, "i_ids": co.i, "j_ids": co.j,
            "mconf": co.mconf, "is_gt": co.is_gt,
            "mkpts0_c": cell_centers(co.i, g0[1]), "mkpts1_c": cell_centers(co.j, g1[1]),
        }
        if coarse_only:
            out.update({"mkpts0": out["mkpts0_c"], "mkpts1": out["mkpts1_c"]})
            return out
        teacher = None
        if fine_targets_fn is not None:  # supervision must see the coarse matches before the fine stage
            extra = dict(fine_targets_fn(out) or {})
            teacher = extra.pop("teacher", None)
            out.update(extra)
        w0, w1 = self._windows(co, (c0, x4_0, x2_0), (c1, x4_1, x2_1), hw0, hw1)
        fr = fine_match(self.head, w0, w1, cfg.fine_dim - cfg.subpixel_dim, teacher)
        offset = at_least_fp32(fr.offset)
        mk0_f = out["mkpts0_c"].to(offset.dtype) + window_offsets(fr.idx_l).to(offset.dtype)
        mk1_f = out["mkpts1_c"].to(offset.dtype) + window_offsets(fr.idx_r).to(offset.dtype)
        out.update({
            "conf_matrix_f": fr.conf_f, "idx_l": fr.idx_l, "idx_r": fr.idx_r,
            "mkpts0_f": mk0_f, "mkpts1_f": mk1_f, "offset": offset,
            "mkpts0": mk0_f, "mkpts1": mk1_f + offset,
        })
        if fr.offset_tf is not None:
            out["offset_tf"] = at_least_fp32(fr.offset_tf)
        return out

    def _windows(self, co: CoarseResult, feats0: tuple, feats1: tuple, hw0: tuple[int, int],
                 hw1: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        """Fine windows (M, C, 64) of image 0 and (M, C, 100) of image 1 for the coarse matches."""
        cfg = self.config
        if len(co.b) == 0 and not self.training:  # nothing to refine: skip the FPN (most of the cost)
            dev = co.b.device
            return (torch.zeros(0, cfg.fine_dim, WIN * WIN, device=dev),
                    torch.zeros(0, cfg.fine_dim, WIN1 * WIN1, device=dev))
        scale = cfg.d_model ** 0.5  # keeps the FPN input small (fp16/bf16 overflow guard)
        (c0, x4_0, x2_0), (c1, x4_1, x2_1) = feats0, feats1
        w_c0, w_c1 = c0.shape[-1], c1.shape[-1]
        if self.training:  # supervision pads with matches anywhere: the whole map, both images at once
            (h0, h1), o0, o1 = _pairwise(self.fpn, (c0 / scale, x4_0, x2_0), (c1 / scale, x4_1, x2_1)), (0, 0), (0, 0)
        else:  # only around the matched cells (exact; a frame in a larger crop matches a part of it)
            h0, o0 = self.fpn.around(c0 / scale, x4_0, x2_0, co.i, w_c0)
            h1, o1 = self.fpn.around(c1 / scale, x4_1, x2_1, co.j, w_c1)
        return (gather_windows(h0, co.b, co.i, w_c0, hw0, ring=False, origin=o0),
                gather_windows(h1, co.b, co.j, w_c1, hw1, ring=True, origin=o1))


def _opt_dtype(device: torch.device) -> torch.dtype | None:
    """Opt mode's similarity dtype: the autocast dtype, else fp16 on CUDA, else None (fp32)."""
    if torch.is_autocast_enabled(device.type):
        return torch.get_autocast_dtype(device.type)
    return torch.float16 if device.type == "cuda" else None


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())
