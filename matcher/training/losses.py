"""LiteSAM losses (reference §7/§9): focal loss on the coarse dual-softmax at ground-truth
positives, focal loss on the pixel-level 64x64 matrices at pixel positives (both weighted by
overlap), and L2 on the teacher-forced MinGRU offsets.

    total = coarse_weight * L_coarse + fine_weight * L_pixel + subpixel_weight * L_subpixel
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from orthonav.matcher.training.config import LossConfig
from orthonav.matcher.training.supervision import CoarseTargets, FineTargets


@dataclass(frozen=True)
class LossParts:
    total: torch.Tensor
    coarse: torch.Tensor
    fine: torch.Tensor
    subpixel: torch.Tensor
    n_coarse: int  # supervised coarse positives
    n_fine: int  # pixel-level positives
    n_subpixel: int  # sub-pixel targets used

    def scalars(self) -> dict[str, float]:
        return {"loss": float(self.total.detach()), "coarse": float(self.coarse), "fine": float(self.fine),
                "subpixel": float(self.subpixel), "n_coarse": self.n_coarse, "n_fine": self.n_fine}


def focal_positive(p: torch.Tensor, weight: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Mean of -alpha (1 - p)^gamma log p * weight over positives (0 when there are none; the
    result stays on the graph so backward works either way)."""
    if p.numel() == 0:
        return p.sum() * 0.0
    p = p.float().clamp(1e-6, 1.0 - 1e-6)
    loss = -alpha * (1.0 - p).pow(gamma) * p.log()
    return (loss * weight.to(loss.dtype)).mean()


def focal_positive_log(logp: torch.Tensor, weight: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """focal_positive from log-probabilities: no clamp, so the gradient never vanishes for
    confidently wrong positives (p -> 0), and the value is the same where p >= 1e-6."""
    if logp.numel() == 0:
        return logp.sum() * 0.0
    logp = logp.float().clamp(max=0.0)
    loss = -alpha * (1.0 - logp.exp()).pow(gamma) * logp
    return (loss * weight.to(loss.dtype)).mean()


def litesam_loss(out: dict, coarse: CoarseTargets, fine: FineTargets, cfg: LossConfig) -> LossParts:
    """The training loss from a training-mode forward `out` (full mode: conf_matrix holds the
    dual-softmax probabilities; optional "coarse_logp" the log-probabilities at the coarse
    targets, which are then used instead) and its targets."""
    conf = out["conf_matrix"]
    dev = conf.device
    if "coarse_logp" in out:  # stable form (see trainer.coarse_log_prob)
        l_c = focal_positive_log(out["coarse_logp"], coarse.weight.to(dev), cfg.focal_alpha, cfg.focal_gamma)
    else:
        pc = conf[coarse.b.to(dev), coarse.i.to(dev), coarse.j.to(dev)]
        l_c = focal_positive(pc, coarse.weight.to(dev), cfg.focal_alpha, cfg.focal_gamma)
    conf_f = out["conf_matrix_f"]
    pf = conf_f[fine.m, fine.u, fine.v] if len(fine.m) else conf_f.new_zeros(0)
    l_f = focal_positive(pf, fine.weight, cfg.focal_alpha, cfg.focal_gamma)
    off = out.get("offset_tf")
    if off is None or len(fine.m) == 0:
        l_s = conf_f.sum() * 0.0
        n_s = 0
    else:
        keep = fine.residual.abs().amax(-1) < cfg.subpixel_max
        n_s = int(keep.sum())
        l_s = ((off[keep] - fine.residual[keep]) ** 2).sum(-1).mean() if n_s else off.sum() * 0.0
    total = cfg.coarse_weight * l_c + cfg.fine_weight * l_f + cfg.subpixel_weight * l_s
    return LossParts(total, l_c.detach(), l_f.detach(), l_s.detach(), len(coarse.b), len(fine.m), n_s)
