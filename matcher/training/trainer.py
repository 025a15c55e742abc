"""The LiteSAM training loop: data -> supervision -> loss -> AdamW, with an EMA of the weights,
warm-up + cosine schedule, periodic validation on the hold-out strips, and checkpoints a
stopped run resumes from bit for bit.

Determinism: the batch of step k is drawn from the stream "litesam.train/k" of the seed, and
the fine stage's ground-truth padding from a torch Generator seeded from the same stream, so
step k sees the same data whether the run went straight through or was resumed at k.

Checkpoints (`<out>/last.pt`, numbered snapshots, `best.pt` by validation AUC@10 of the EMA)
hold the model, EMA, optimizer, scheduler, step, pairs seen, wall time, the hardware of every
session and the config; they are written to a temporary file and renamed (atomic on POSIX),
so a kill mid-write never corrupts the last good one.
"""

from __future__ import annotations

import contextlib
import copy
import json
import math
import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from orthonav.matcher.litesam.coarse import similarity
from orthonav.matcher.litesam.inference import LiteSAMMatcher, bf16_supported
from orthonav.matcher.litesam.model import DEFAULT_CONFIG, LiteSAM, LiteSAMConfig
from orthonav.matcher.litesam.weights import file_sha256, load_weights, save_weights, verify_checksum
from orthonav.matcher.training.config import LossConfig, OptimConfig, TrainingConfig, config_from_dict
from orthonav.matcher.training.data import PairSampler, difficulty, load_maps, pairs_to_batch
from orthonav.matcher.training.evaluate import EvalPair, heldout_pairs, score_matcher
from orthonav.matcher.training.losses import LossParts, litesam_loss
from orthonav.matcher.training.supervision import CoarseTargets, coarse_targets, fine_targets
from orthonav.nav.errors import ConfigError, WeightsError
from orthonav.nav.provenance import cpu_model, machine, source_commit
from orthonav.nav.rng import rng_for

CKPT_FORMAT = "orthonav-litesam-train"
CKPT_VERSION = 1


# -- device, precision, hardware ----------------------------------------------------------------
def select_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device: 'cuda' requested but CUDA is not available (use 'auto' or 'cpu')")
    return torch.device(name)


def select_precision(name: str, device: torch.device) -> str:
    if name == "auto":
        return "bf16" if bf16_supported(device) else "fp32"
    if name == "bf16" and not bf16_supported(device):
        raise ConfigError(f"train.precision: bf16 is not supported on {device} here (use 'fp32' or 'auto')")
    return name


def autocast(device: torch.device, precision: str) -> contextlib.AbstractContextManager:
    if precision == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    return contextlib.nullcontext()


def hardware(device: torch.device) -> dict[str, Any]:
    """What this session ran on (recorded with the weights: numbers need their machine)."""
    info = {"cpu": cpu_model(), "cores": machine()["cpus_usable"],
            "torch": torch.__version__, "torch_threads": torch.get_num_threads(), "device": str(device)}
    if device.type == "cuda":
        info["gpu"] = torch.cuda.get_device_name(device)
    return info


def git_commit() -> dict[str, Any]:
    """orthonav's commit and whether the code differs from it (see nav.provenance)."""
    commit = source_commit()
    return {"commit": commit["commit"], "dirty": commit["dirty"]}


# -- schedule and EMA ---------------------------------------------------------------------------
def lr_factor(step: int, cfg: OptimConfig) -> float:
    """Linear warm-up from warmup_start to 1, then cosine down to min_lr_ratio at total_steps."""
    if step < cfg.warmup_steps:
        return cfg.warmup_start + (1.0 - cfg.warmup_start) * step / cfg.warmup_steps
    t = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.total_steps - cfg.warmup_steps))
    return cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


class EMA:
    """Exponential moving average of a model's parameters (buffers are copied: BatchNorm's
    running statistics are already averages). The decay ramps up, min(decay, (1+n)/(10+n)),
    so the average is not dominated by the random initialisation early on."""

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        self.decay = decay
        self.model = copy.deepcopy(model).eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.updates = 0

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        self.updates += 1
        d = min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))
        for e, p in zip(self.model.parameters(), model.parameters()):
            e.mul_(d).add_(p.detach(), alpha=1.0 - d)
        for e, b in zip(self.model.buffers(), model.buffers()):
            e.copy_(b)

    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "updates": self.updates, "decay": self.decay}

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        self.updates = int(state["updates"])


def param_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    """Weight decay on matrices and kernels only (not on biases and norm scales)."""
    decay, no_decay = [], []
    for p in model.parameters():
        if p.requires_grad:
            (decay if p.ndim >= 2 else no_decay).append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


# -- one step -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class StepResult:
    loss: LossParts
    out: dict
    coarse: CoarseTargets


def forward_with_targets(model: LiteSAM, batch: dict, loss_cfg: LossConfig, generator: torch.Generator,
                         device: torch.device, precision: str = "fp32") -> StepResult:
    """Training-mode forward with ground truth: coarse targets before the network (they pad
    the fine stage), fine targets between coarse and fine stage (teacher forcing), the loss."""
    s0, s1 = batch["image0"].shape[-2:], batch["image1"].shape[-2:]
    grid0, grid1 = (s0[0] // 8, s0[1] // 8), (s1[0] // 8, s1[1] // 8)
    h, v0, v1 = batch["H_0to1"], batch["valid0"], batch["valid1"]
    coarse = coarse_targets(h, v0, v1, grid0, grid1)
    fine_box: dict = {}

    def targets(out: dict) -> dict:
        ft = fine_targets(h, v0, v1, out["b_ids"], out["i_ids"], out["j_ids"], out["hw0_c"], out["hw1_c"])
        fine_box["fine"] = ft
        return {"teacher": (ft.m, ft.u, ft.v)}

    feats: dict = {}
    hook = model.transformer.register_forward_hook(lambda _m, _inp, output: feats.update(c=output))
    fmt = torch.channels_last
    model_batch = {
        "image0": batch["image0"].to(device).contiguous(memory_format=fmt),
        "image1": batch["image1"].to(device).contiguous(memory_format=fmt),
        "gt_b_ids": coarse.b.to(device), "gt_i_ids": coarse.i.to(device), "gt_j_ids": coarse.j.to(device),
    }
    try:
        with autocast(device, precision):
            out = model(model_batch, mode="full", fine_targets_fn=targets, generator=generator)
    finally:
        hook.remove()
    c0, c1 = feats["c"]
    out["coarse_logp"] = coarse_log_prob(c0, c1, coarse, model.config.temperature)
    loss = litesam_loss(out, coarse, fine_box["fine"], loss_cfg)
    return StepResult(loss, out, coarse)


def coarse_log_prob(c0: torch.Tensor, c1: torch.Tensor, coarse: CoarseTargets, temperature: float) -> torch.Tensor:
    """log P[b, i, j] of the coarse dual softmax at the ground-truth pairs, from the TAIFormer
    outputs (N, d, H, W): log P = 2 S - logsumexp_i S - logsumexp_j S, with S the model's own
    similarity. Same value as log(conf_matrix) where that is representable, but its gradient
    survives where P underflows: at initialisation most positives have P < 1e-6, where the
    reference's clamp would zero their gradient. (Unpadded training images: no masks.)"""
    with torch.autocast(c0.device.type, enabled=False):
        f0 = c0.float().flatten(2).transpose(1, 2)
        f1 = c1.float().flatten(2).transpose(1, 2)
        s = similarity(f0, f1, temperature)  # (N, L0, L1)
        lse_i = torch.logsumexp(s, dim=1)  # (N, L1): softmax over image-0 cells
        lse_j = torch.logsumexp(s, dim=2)  # (N, L0)
        b, i, j = (t.to(s.device) for t in (coarse.b, coarse.i, coarse.j))
        return 2.0 * s[b, i, j] - lse_i[b, j] - lse_j[b, i]


# -- a LiteSAM matcher around an in-memory model (validation, export checks) -----------------------
class ModelMatcher(LiteSAMMatcher):
    """LiteSAMMatcher on a given network (e.g. the EMA during training) instead of a file."""

    def __init__(self, model: LiteSAM, device: torch.device, precision: str = "fp32", mode: str = "full") -> None:
        self.model, self.device, self.precision, self.mode = model.eval(), device, precision, mode
        self.max_size = None
        self.threshold = model.config.thr if mode == "full" else model.config.thr_opt


def coarse_progress(model: LiteSAM, pairs: list[EvalPair], device: torch.device, precision: str = "fp32") -> dict:
    """Progress a young model shows before any match clears the threshold: the share of true
    coarse cells (homography ground truth) whose dual-softmax row argmax is their match (chance
    is 1 / cells) and the median over pairs of the largest probability. Pairs whose sides are
    not multiples of 32 are skipped (the network pads those, which shifts the grid)."""
    hits = total = 0
    max_p: list[float] = []
    model.eval()
    for p in pairs:
        if any(n % 32 for n in p.image0.shape + p.image1.shape):
            continue
        x0, x1 = (torch.from_numpy(np.ascontiguousarray(im)).float().div_(255.0)[None, None].to(device)
                  for im in (p.image0, p.image1))
        with torch.inference_mode(), autocast(device, precision):
            # coarse level only: the conf matrix is all this needs (the FPN is ~70 % of a forward)
            conf = model({"image0": x0, "image1": x1}, mode="full", coarse_only=True)["conf_matrix"][0].float()
        g0 = (p.image0.shape[0] // 8, p.image0.shape[1] // 8)
        g1 = (p.image1.shape[0] // 8, p.image1.shape[1] // 8)
        ones0 = torch.ones((1, *p.image0.shape), dtype=torch.bool)
        ones1 = torch.ones((1, *p.image1.shape), dtype=torch.bool)
        gt = coarse_targets(torch.from_numpy(p.H).double()[None], ones0, ones1, g0, g1)
        hits += int((conf.argmax(1).cpu()[gt.i] == gt.j).sum())
        total += len(gt.i)
        max_p.append(float(conf.max()))
    return {"coarse_acc": hits / total if total else 0.0, "coarse_cells": total,
            "coarse_max_p": float(np.median(max_p)) if max_p else 0.0}


# -- checkpoints --------------------------------------------------------------------------------
def save_checkpoint(path: Path, state: dict) -> Path:
    """torch.save to a temporary file, fsync, rename over `path` (never a half-written file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with tmp.open("wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path, *, mmap: bool = False) -> dict:
    """A training checkpoint's state dict (validated format). `mmap` maps the tensors from the
    file instead of reading them (`lineage` needs only the small metadata of each ancestor)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f"training checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False, mmap=mmap)
    except Exception as exc:  # torch raises many kinds on a corrupt file
        raise WeightsError(f"{path}: not a readable training checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict) or state.get("format") != CKPT_FORMAT:
        raise WeightsError(f"{path}: not an orthonav LiteSAM training checkpoint (format {state.get('format') if isinstance(state, dict) else type(state).__name__!r})")
    return state


def _same_run(stored: dict, cfg: TrainingConfig, path: Path) -> None:
    """A resumed run must be the same experiment: data, optimizer, loss and seed unchanged."""
    new = cfg.to_dict()
    diffs = [f"{sec}.{k}: {stored[sec].get(k)!r} -> {v!r}" for sec in ("data", "optim", "loss")
             for k, v in new[sec].items() if stored[sec].get(k) != v]
    if stored["train"]["seed"] != new["train"]["seed"]:
        diffs.append(f"train.seed: {stored['train']['seed']} -> {new['train']['seed']}")
    if diffs:
        raise ConfigError(f"--resume: {path} was trained with another config ({'; '.join(diffs)}); "
                          "use a new --out folder for a new experiment")


class StepBatches(torch.utils.data.Dataset):
    """Batch of step k = pairs from stream "litesam.train/k" of the seed, plus the seed of the
    torch Generator the model's ground-truth padding draws from at that step. Indexable by step,
    so DataLoader workers can build future steps in any order with identical results."""

    def __init__(self, sampler: PairSampler, seed: int, batch_size: int) -> None:
        self.sampler, self.seed, self.batch_size = sampler, seed, batch_size

    def __len__(self) -> int:  # steps are unbounded; the sampler passed to DataLoader picks them
        return 2**62

    def __getitem__(self, step: int) -> tuple[dict, int]:
        rng = rng_for(self.seed, f"litesam.train/{int(step)}")
        data_seed, torch_seed = (int(s) for s in rng.integers(0, 2**63, size=2))
        pairs = self.sampler.batch(np.random.default_rng(data_seed), self.batch_size,
                                   difficulty(int(step), self.sampler.cfg))
        return pairs_to_batch(pairs), torch_seed


# -- the trainer --------------------------------------------------------------------------------
@dataclass(frozen=True)
class RunSummary:
    step: int
    pairs_seen: int
    wall_s: float
    steps_this_session: int
    s_per_step: float
    pairs_per_s: float
    last_loss: dict
    val: dict | None
    checkpoint: Path
    stopped: str  # "max_steps", "total_steps", "max_time", "signal"


class Trainer:
    """Builds data, model, optimizer from a config; `run()` trains and checkpoints."""

    def __init__(self, cfg: TrainingConfig, out_dir: str | Path | None = None, *, resume: bool = False,
                 threads: int | None = None, log=None) -> None:
        if not isinstance(cfg, TrainingConfig):
            raise ConfigError(f"Trainer: expected a TrainingConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self.out_dir = Path(out_dir if out_dir is not None else cfg.train.out_dir)
        n_threads = threads if threads is not None else cfg.train.threads
        if n_threads:
            torch.set_num_threads(int(n_threads))
        self.device = select_device(cfg.train.device)
        self.precision = select_precision(cfg.train.precision, self.device)
        self.log = log or (lambda msg: None)
        maps = load_maps(cfg.data.maps)
        self.train_data = PairSampler(maps, cfg.data, "train")
        self._steps = StepBatches(self.train_data, cfg.train.seed, cfg.optim.batch_size)
        self.maps = maps
        self._val_pairs: list[EvalPair] | None = None
        self.init_weights: dict | None = None  # a weights-file init: its sha256 and lineage (`weights_provenance`)

        self.model = self._init_model().to(self.device, memory_format=torch.channels_last).train()
        self.ema = EMA(self.model, cfg.optim.ema_decay)
        o = cfg.optim
        self.optimizer = torch.optim.AdamW(param_groups(self.model, o.weight_decay), lr=o.lr, betas=o.betas)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lambda s: lr_factor(s, o))
        self.step = 0
        self.pairs_seen = 0
        self.wall_s = 0.0
        self.sessions: list[dict] = []
        self.history: list[dict] = []
        self.best: dict | None = None
        if resume:
            self._resume()
        elif (self.out_dir / "last.pt").is_file():
            raise ConfigError(f"{self.out_dir / 'last.pt'} exists: pass --resume to continue that run, or choose "
                              "another --out (starting over would overwrite it)")

    def _init_model(self) -> LiteSAM:
        init = self.cfg.train.init
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.cfg.train.seed)
            model = LiteSAM(DEFAULT_CONFIG)
        if init == "random":
            return model
        path = Path(init)
        if path.suffix == ".pt":
            return load_state(model, load_checkpoint(path)["ema"]["model"])
        # A deploy file (the shipped weights) trains in its folded form: each backbone block is
        # one conv + bias, the same function the file describes, so training continues exactly
        # where it stopped (the multi-branch over-parameterization is not recovered).
        model = load_weights(LiteSAM(DEFAULT_CONFIG), path)
        # Read now: the file may be replaced by this very run's export (the shipped weights are
        # fine-tuned in place), and its sidecar's lineage with it.
        self.init_weights = weights_provenance(path, "training start")
        return model

    def _resume(self) -> None:
        path = self.out_dir / "last.pt"
        if not path.is_file():
            raise ConfigError(f"--resume: no checkpoint at {path} (start without --resume, or pass the --out of that run)")
        state = load_checkpoint(path)
        _same_run(state["config"], self.cfg, path)
        self.model.load_state_dict(state["model"])
        self.ema.load_state_dict(state["ema"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        self.step, self.pairs_seen, self.wall_s = int(state["step"]), int(state["pairs_seen"]), float(state["wall_s"])
        self.sessions, self.history, self.best = list(state["sessions"]), list(state["history"]), state.get("best")
        # a checkpoint from before init provenance was recorded: the file as it is now
        self.init_weights = state.get("init_weights") or (self.init_weights and {**self.init_weights, "read_at": "resume"})
        self.log(f"resumed {path} at step {self.step} ({self.pairs_seen} pairs, {self.wall_s / 3600:.2f} h)")

    # -- state ---------------------------------------------------------------------------------
    def state(self) -> dict:
        return {
            "format": CKPT_FORMAT, "version": CKPT_VERSION, "step": self.step, "pairs_seen": self.pairs_seen,
            "wall_s": self.wall_s, "sessions": self.sessions, "history": self.history, "best": self.best,
            "config": self.cfg.to_dict(), "model_config": self.model.config.to_dict(),
            "model": self.model.state_dict(), "ema": self.ema.state_dict(),
            "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
            "torch_rng": torch.get_rng_state(), "code": git_commit(), "init_weights": self.init_weights,
        }

    def checkpoint(self) -> Path:
        path = save_checkpoint(self.out_dir / "last.pt", self.state())
        snap = self.out_dir / f"step_{self.step:07d}.pt"
        if self.step % (self.cfg.train.ckpt_every * 10) == 0:  # sparse numbered snapshots
            save_checkpoint(snap, self.state())
            snaps = sorted(self.out_dir.glob("step_*.pt"))
            for old in snaps[: -self.cfg.train.keep_checkpoints]:
                old.unlink(missing_ok=True)
        return path

    # -- data ----------------------------------------------------------------------------------
    def batch_for_step(self, step: int) -> tuple[dict, torch.Generator]:
        batch, torch_seed = self._steps[step]
        return batch, torch.Generator().manual_seed(torch_seed)

    def _batches(self, start: int, end: int):
        """(step, batch, generator) for steps start..end-1, generated in `train.data_workers`
        processes ahead of the loop (the same batches as in-process: each depends on its step only)."""
        workers = self.cfg.train.data_workers
        if workers == 0:
            for step in range(start, end):
                yield (step, *self.batch_for_step(step))
            return
        loader = torch.utils.data.DataLoader(self._steps, batch_size=None, sampler=range(start, end),
                                             num_workers=workers, prefetch_factor=4, persistent_workers=False)
        for step, (batch, torch_seed) in zip(range(start, end), loader):
            yield step, batch, torch.Generator().manual_seed(torch_seed)

    @property
    def val_pairs(self) -> list[EvalPair]:
        if self._val_pairs is None:
            self._val_pairs = heldout_pairs(self.maps, self.cfg.data, self.cfg.train.val_pairs, self.cfg.train.val_seed)
        return self._val_pairs

    # -- loop ----------------------------------------------------------------------------------
    def train_step(self, batch: dict | None = None, gen: torch.Generator | None = None) -> tuple[LossParts, float]:
        """One optimizer step (on the step's own batch unless given); returns the loss parts and
        the seconds spent waiting for data."""
        t0 = time.perf_counter()
        if batch is None:
            batch, gen = self.batch_for_step(self.step)
        t_data = time.perf_counter() - t0
        self.model.train()
        res = forward_with_targets(self.model, batch, self.cfg.loss, gen, self.device, self.precision)
        self.optimizer.zero_grad(set_to_none=True)
        res.loss.total.backward()
        if self.cfg.optim.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.cfg.optim.grad_clip)
        self.optimizer.step()
        self.scheduler.step()
        self.ema.update(self.model)
        self.step += 1
        self.pairs_seen += self.cfg.optim.batch_size
        return res.loss, t_data

    def validate(self) -> dict:
        t0 = time.perf_counter()
        with torch.inference_mode():
            m = ModelMatcher(self.ema.model, self.device, self.precision)
            summary = score_matcher(m, self.val_pairs, "litesam-ema").summary()
        summary.update(coarse_progress(self.ema.model, self.val_pairs, self.device, self.precision))
        summary.update(step=self.step, pairs_seen=self.pairs_seen, seconds=time.perf_counter() - t0)
        self.history.append(summary)
        if self.best is None or summary["auc@10"] > self.best["auc@10"]:
            self.best = dict(summary)
            save_checkpoint(self.out_dir / "best.pt", self.state())
        return summary

    def run(self, max_steps: int | None = None, max_seconds: float | None = None, progress=None) -> RunSummary:
        """Train until total_steps, `max_steps` more steps, `max_seconds` of wall time, or a
        SIGINT/SIGTERM (each ends with a checkpoint). `progress(step, total, loss, pairs_s)`
        is called after every step (the CLI draws its progress bar from it)."""
        cfg = self.cfg
        end = cfg.optim.total_steps if max_steps is None else min(cfg.optim.total_steps, self.step + int(max_steps))
        session = {"start_step": self.step, "hardware": hardware(self.device), "precision": self.precision,
                   "started": time.strftime("%Y-%m-%dT%H:%M:%S")}
        self.sessions.append(session)
        stop = {"why": None}
        handlers = {}

        def on_signal(signum, _frame):
            stop["why"] = "signal"

        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(ValueError):  # not in the main thread: no handler
                handlers[sig] = signal.signal(sig, on_signal)
        t_start, t_ckpt = time.perf_counter(), time.perf_counter()
        start_step, last_loss, val = self.step, {}, None
        log_path = self.out_dir / "log.jsonl"
        self.out_dir.mkdir(parents=True, exist_ok=True)
        batches = self._batches(self.step, end)
        try:
            while self.step < end and stop["why"] is None:
                t0 = time.perf_counter()
                step, batch, gen = next(batches)
                t_data = time.perf_counter() - t0
                if step != self.step:  # pragma: no cover - the iterator and the loop share one counter
                    raise RuntimeError(f"data for step {step} arrived at step {self.step}")
                loss, _ = self.train_step(batch, gen)
                dt = time.perf_counter() - t0
                self.wall_s += dt
                last_loss = loss.scalars()
                pairs_s = cfg.optim.batch_size / dt
                if self.step % cfg.train.log_every == 0 or self.step == end:
                    rec = {"step": self.step, **last_loss, "lr": self.scheduler.get_last_lr()[0],
                           "difficulty": difficulty(self.step - 1, cfg.data), "s_step": dt,
                           "s_data": t_data, "pairs_seen": self.pairs_seen, "wall_s": self.wall_s}
                    with log_path.open("a") as f:
                        f.write(json.dumps(rec) + "\n")
                if progress is not None:
                    progress(self.step, end, last_loss, pairs_s)
                if self.step % cfg.train.val_every == 0:
                    val = self.validate()
                    self.log(f"step {self.step}: val auc@3/5/10 {val['auc@3']:.3f}/{val['auc@5']:.3f}/{val['auc@10']:.3f}, "
                             f"prec@3 {val['prec@3']:.3f}, {val['matches_per_pair']:.0f} matches/pair; coarse argmax "
                             f"accuracy {val['coarse_acc']:.3f}, median max P {val['coarse_max_p']:.3f}")
                if self.step % cfg.train.ckpt_every == 0 or time.perf_counter() - t_ckpt > cfg.train.ckpt_every_s:
                    self.checkpoint()
                    t_ckpt = time.perf_counter()
                if max_seconds is not None and time.perf_counter() - t_start > max_seconds:
                    stop["why"] = "max_time"
        finally:
            batches.close()
            for sig, h in handlers.items():
                signal.signal(sig, h)
            session.update(end_step=self.step, wall_s=time.perf_counter() - t_start)
            path = self.checkpoint()
        n = self.step - start_step
        elapsed = time.perf_counter() - t_start
        why = stop["why"] or ("total_steps" if self.step >= cfg.optim.total_steps else "max_steps")
        return RunSummary(self.step, self.pairs_seen, self.wall_s, n, elapsed / max(n, 1),
                          n * cfg.optim.batch_size / max(elapsed, 1e-9), last_loss, val, path, why)


# -- export -------------------------------------------------------------------------------------
def _rounded_fp16(model: LiteSAM) -> LiteSAM:
    m = copy.deepcopy(model)
    with torch.no_grad():
        for t in list(m.parameters()) + list(m.buffers()):
            if t.is_floating_point():
                t.copy_(t.half().float())
    return m


def is_deploy_state(state: dict) -> bool:
    """Does a LiteSAM state dict hold the folded (reparameterized) backbone?"""
    return any(".fused." in k for k in state)


def load_state(model: LiteSAM, state: dict) -> LiteSAM:
    """Load a checkpoint's state dict into `model`, folding `model` first when the dict is folded
    (a run fine-tuned from deploy weights trains folded)."""
    if is_deploy_state(state):
        model.eval().reparameterize()
    model.load_state_dict(state)
    return model


def weights_provenance(path: str | Path, read_at: str) -> dict:
    """What a weights file used as `train.init` says of its own training: its sha256 and the
    lineage in its sidecar (exported weights have one; a file without it has an unknown past).
    `read_at` says when it was read ("training start", or "export" for a checkpoint from before
    this was recorded, where the file may have changed since the run started)."""
    path = Path(path)
    verify_checksum(path)  # the sidecar, where there is one, is readable and describes this file
    sidecar = path.with_suffix(".json")
    meta = json.loads(sidecar.read_text()) if sidecar.is_file() else None
    lineage_ = meta.get("lineage") if isinstance(meta, dict) else None
    return {"weights": str(path), "sha256": file_sha256(path), "read_at": read_at, "lineage_known": isinstance(lineage_, list),
            "lineage": list(lineage_) if isinstance(lineage_, list) else []}


def lineage(state: dict, max_depth: int = 16) -> list[dict]:
    """The runs a checkpoint descends from through `train.init` (itself first): each one's step,
    pairs seen, optimizer wall time and hardware, so shipped weights state their whole training
    (a curriculum is several runs). An init that is a weights file (the shipped weights
    fine-tuned) adds that file's sha256 and the lineage its sidecar stated when the run started;
    a checkpoint no longer on disk ends the chain with what is known of it."""
    chain: list[dict] = []
    while state is not None and len(chain) < max_depth:
        cfg = state["config"]
        chain.append({"out_dir": cfg["train"]["out_dir"], "step": state["step"], "pairs_seen": state["pairs_seen"],
                      "wall_s": state["wall_s"], "hardware": [x.get("hardware") for x in state["sessions"]],
                      "init": cfg["train"]["init"]})
        init = cfg["train"]["init"]
        path = Path(init)  # resolved as Trainer._init_model resolves it
        if init == "random":
            break
        if path.suffix != ".pt":  # a weights file: its provenance as read when the run started
            src = state.get("init_weights") or (weights_provenance(path, "export") if path.is_file() else None)
            if src is None:
                chain.append({"out_dir": None, "init_missing": init})
            else:
                chain.append({"out_dir": None, **{k: v for k, v in src.items() if k != "lineage"}})
                chain.extend(src["lineage"])
            break
        if not path.is_file():
            chain.append({"out_dir": None, "init_missing": init})
            break
        state = load_checkpoint(path, mmap=True)
    return chain


def export_weights(checkpoint: str | Path, out_path: str | Path, *, use_ema: bool = True, fp16: bool | None = None,
                   check_pairs: int = 8, max_auc_drop: float = 0.01, train_state: bool = False) -> dict:
    """Deploy weights from a training checkpoint: EMA (default), reparameterized, stored in
    fp16 when that keeps the validation metrics within `max_auc_drop` of fp32 (fp16=None: decide
    by that check; True/False: force). Writes `out_path` and a sidecar `<stem>.json` with the
    sha256 (checked at load), training config, pairs seen, wall time, hardware, validation
    metrics and the producing commit. Returns the sidecar's content.
    `train_state=True` keeps the multi-branch backbone (not folded): a file a later run continues
    from exactly (`train.init`) when its checkpoints cannot be kept (a fresh machine per session)."""
    ckpt_path = Path(checkpoint)
    state = load_checkpoint(ckpt_path)
    cfg = config_from_dict(state["config"], f"{ckpt_path} config")
    chain = lineage(state)
    model = LiteSAM(LiteSAMConfig.from_dict(state["model_config"]))
    load_state(model, state["ema"]["model"] if use_ema else state["model"]).eval()
    if not train_state:
        model.reparameterize()
    device = torch.device("cpu")

    check = heldout_pairs(load_maps(cfg.data.maps), cfg.data, check_pairs, cfg.train.val_seed)
    with torch.inference_mode():
        ref = score_matcher(ModelMatcher(model, device), check, "fp32").summary()
        half = score_matcher(ModelMatcher(_rounded_fp16(model), device), check, "fp16").summary()
    keys = ("auc@3", "auc@5", "auc@10", "prec@1", "prec@3")
    drop = max(ref[k] - half[k] for k in keys)
    use_fp16 = drop <= max_auc_drop if fp16 is None else bool(fp16)
    out_path = Path(out_path)
    sidecar_path = out_path.with_suffix(".json")
    sidecar_path.unlink(missing_ok=True)  # the old checksum must not judge the new file
    to_save = model.half() if use_fp16 else model
    save_weights(to_save, out_path)
    loaded = load_weights(LiteSAM(model.config).eval(), out_path)  # round trip through the real loader
    for a, b in zip(loaded.state_dict().values(), to_save.state_dict().values()):
        if a.is_floating_point() and not torch.equal(a.float(), b.float()):
            raise WeightsError(f"{out_path}: weights read back differ from what was written")
    sidecar = {
        "file": out_path.name, "sha256": file_sha256(out_path), "dtype": "fp16" if use_fp16 else "fp32",
        "state": "deploy" if model.is_reparameterized else "train",
        "source_checkpoint": str(ckpt_path), "weights": "ema" if use_ema else "model",
        "step": state["step"], "pairs_seen": state["pairs_seen"], "wall_s": state["wall_s"],
        "wall_h": state["wall_s"] / 3600.0,  # optimizer steps only; sessions add validation and checkpoints
        "sessions_wall_h": sum(x.get("wall_s", 0.0) for x in state["sessions"]) / 3600.0, "sessions": state["sessions"],
        "val_last": state["history"][-1] if state["history"] else None, "val_best": state.get("best"),
        "lineage": chain, "pairs_seen_total": sum(x.get("pairs_seen", 0) for x in chain),
        "wall_h_total": sum(x.get("wall_s", 0.0) for x in chain) / 3600.0,
        "fp16_check": {"pairs": check_pairs, "fp32": ref, "fp16": half, "max_drop": drop, "accepted": use_fp16},
        "training_config": state["config"], "model_config": state["model_config"],
        "code": state.get("code"), "exported_by": git_commit(),
        "exported": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    sidecar_path.write_text(json.dumps(sidecar, indent=2, default=str) + "\n")
    load_weights(LiteSAM(model.config).eval(), out_path)  # now through the checksum check
    return sidecar
