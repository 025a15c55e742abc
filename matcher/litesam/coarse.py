"""Coarse matching on the 1/8 grids: similarity, dual softmax (or raw logits), threshold,
border removal, mutual nearest neighbour; in training, padding with ground-truth matches.

Cells are indexed row-major: i = row * w_c + col. A `valid` region (rows, cols) is the
top-left block of cells that hold real image content (the rest is padding); it is the same
for every item of a batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class CoarseResult:
    """What coarse matching hands on: the matrix the loss needs and the selected cells."""

    conf: torch.Tensor  # (N, L0, L1): dual-softmax probabilities (full) or raw logits S (opt)
    b: torch.Tensor  # (M,) batch index
    i: torch.Tensor  # (M,) cell in image 0
    j: torch.Tensor  # (M,) cell in image 1
    mconf: torch.Tensor  # (M,) conf[b, i, j] (0 for ground-truth pads)
    is_gt: torch.Tensor  # (M,) bool: padded from ground truth (training only)


def at_least_fp32(t: torch.Tensor) -> torch.Tensor:
    """`t` in fp32, or unchanged when it is already fp32/fp64 (softmax-sensitive math)."""
    return t if t.dtype in (torch.float32, torch.float64) else t.float()


def dual_softmax(s: torch.Tensor) -> torch.Tensor:
    """softmax over dim 1 times softmax over dim 2 (in place when no gradient is recorded)."""
    a, b = torch.softmax(s, 1), torch.softmax(s, 2)
    return a.mul_(b) if not torch.is_grad_enabled() else a * b  # softmax backward needs a intact


def cell_mask(shape: tuple[int, int], valid: tuple[int, int], border: int, device: torch.device) -> torch.Tensor:
    """(rows*cols,) bool: cell inside `valid` and at least `border` cells from its edges."""
    rows, cols = shape
    vr, vc = valid
    r = torch.arange(rows, device=device)
    c = torch.arange(cols, device=device)
    ok_r = (r >= border) & (r < vr - border)
    ok_c = (c >= border) & (c < vc - border)
    return (ok_r[:, None] & ok_c[None, :]).reshape(-1)


def similarity(f0: torch.Tensor, f1: torch.Tensor, temperature: float) -> torch.Tensor:
    """S = (f0/sqrt(d)) (f1/sqrt(d))^T / temperature for (N, L, d) token sets -> (N, L0, L1).
    The scale goes on f0 (L*d values) rather than on S (L0*L1 values)."""
    d = f0.shape[-1]
    return torch.bmm(f0 * (1.0 / (d * temperature)), f1.transpose(1, 2))


def mutual_nearest(conf: torch.Tensor, thr: float, allowed0: torch.Tensor, allowed1: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(b, i, j, conf) where conf[b,i,j] is the max of its row and of its column, above `thr`,
    and both cells are allowed. At most one match per row and per column, even where low
    precision creates ties (the lowest row wins a tied column)."""
    row_max, row_arg = conf.max(dim=2)  # (N, L0)
    col_max = conf.amax(dim=1)  # (N, L1); amax is far faster than a strided argmax
    keep = (row_max >= col_max.gather(1, row_arg)) & (row_max > thr) & allowed0[None, :] & allowed1[row_arg]
    b, i = keep.nonzero(as_tuple=True)  # sorted by (b, i)
    j = row_arg[b, i]
    if len(b) > 1:  # a column tied between rows: keep its first row only
        key = b * conf.shape[2] + j
        first = torch.full((int(key.max()) + 1,), len(key), dtype=torch.long, device=key.device)
        first.scatter_reduce_(0, key, torch.arange(len(key), device=key.device), "amin")
        unique = first[key] == torch.arange(len(key), device=key.device)
        b, i, j = b[unique], i[unique], j[unique]
    return b, i, j, conf[b, i, j]


def pad_with_ground_truth(pred: tuple[torch.Tensor, ...], gt: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
                          n_candidates: int, percent: float, min_gt: int, generator: torch.Generator | None = None
                          ) -> tuple[torch.Tensor, ...]:
    """Training: keep at most `percent` of `n_candidates` matches for the fine stage, of which at
    least `min_gt` are random ground-truth matches (so the fine stage always sees positives)."""
    b, i, j, mconf = pred
    gb, gi, gj = gt
    n_train = int(n_candidates * percent)
    n_pred = len(b)
    keep_max = max(n_train - min_gt, 0)
    if n_pred > keep_max:
        sel = torch.randperm(n_pred, generator=generator)[:keep_max].to(b.device)
        b, i, j, mconf = b[sel], i[sel], j[sel], mconf[sel]
    is_gt = torch.zeros(len(b), dtype=torch.bool, device=b.device)
    if len(gb) == 0:
        return b, i, j, mconf, is_gt
    n_gt = max(n_train - len(b), min_gt)
    pick = torch.randint(len(gb), (n_gt,), generator=generator).to(gb.device)
    return (torch.cat([b, gb[pick]]), torch.cat([i, gi[pick]]), torch.cat([j, gj[pick]]),
            torch.cat([mconf, mconf.new_zeros(n_gt)]), torch.cat([is_gt, torch.ones_like(pick, dtype=torch.bool)]))


def coarse_match(f0: torch.Tensor, f1: torch.Tensor, shape0: tuple[int, int], shape1: tuple[int, int],
                 valid0: tuple[int, int], valid1: tuple[int, int], *, mode: str, thr: float, temperature: float,
                 border: int, low_precision: torch.dtype | None = None,
                 train_gt: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
                 train_percent: float = 0.3, train_min_gt: int = 200,
                 generator: torch.Generator | None = None) -> CoarseResult:
    """Coarse matches between token sets f0 (N, L0, d) and f1 (N, L1, d) on grids `shape*`.

    mode "full": P = softmax_rows(S) * softmax_cols(S) in fp32, kept where P > thr.
    mode "opt": no softmax; S itself (in `low_precision` when given) is kept where S > thr.
    Padded cells never win a row or column; border cells can win but are then dropped.
    """
    dev = f0.device
    inside0 = cell_mask(shape0, valid0, 0, dev)
    inside1 = cell_mask(shape1, valid1, 0, dev)
    with torch.autocast(dev.type, enabled=False):
        if mode == "full":
            s = similarity(at_least_fp32(f0), at_least_fp32(f1), temperature)
        else:
            dt = low_precision or at_least_fp32(f0).dtype
            s = similarity(f0.to(dt), f1.to(dt), temperature)
        pad0, pad1 = not bool(inside0.all()), not bool(inside1.all())
        low = torch.finfo(s.dtype).min  # padded cells can never win a row or a column
        if pad0:
            s[:, ~inside0] = low
        if pad1:
            s[:, :, ~inside1] = low
        conf = s
        if mode == "full":
            conf = dual_softmax(s)
            if pad0:  # a padded row against padded columns would otherwise hold 1/(L0 L1)
                conf[:, ~inside0] = 0.0
            if pad1:
                conf[:, :, ~inside1] = 0.0
    b, i, j, mconf = mutual_nearest(conf, thr, cell_mask(shape0, valid0, border, dev), cell_mask(shape1, valid1, border, dev))
    mconf = at_least_fp32(mconf)
    is_gt = torch.zeros(len(b), dtype=torch.bool, device=dev)
    if train_gt is not None:
        n_cand = conf.shape[0] * max(conf.shape[1], conf.shape[2])
        b, i, j, mconf, is_gt = pad_with_ground_truth((b, i, j, mconf), train_gt, n_cand, train_percent,
                                                      train_min_gt, generator)
    return CoarseResult(conf, b, i, j, mconf, is_gt)
