"""LiteSAM behind the `Matcher` interface: numpy uint8 images in, `Matches` in their pixels out.

Images of any size are optionally shrunk (image 0's long side <= max_size, image 1 by the same
factor, so the pair keeps its relative scale), zero-padded at the bottom/
right to multiples of 32 and matched with the padding masked out (attention, border removal and
matching use only the valid region), then points are scaled back (see geometry.py).
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import cv2
import numpy as np
import torch

from orthonav.matcher.base import Matcher, Matches, check_image
from orthonav.matcher.litesam.geometry import STRIDE, padded_size, scaled_size, shrink_factor
from orthonav.matcher.litesam.model import DEFAULT_CONFIG, MODES, LiteSAM, LiteSAMConfig
from orthonav.matcher.litesam.weights import load_weights, read_config
from orthonav.nav.errors import ConfigError, MatcherError, WeightsError
from orthonav.nav.validate import finite

DEFAULT_WEIGHTS = Path(__file__).resolve().parents[1] / "weights" / "litesam_ortho.safetensors"
PRECISIONS = ("fp32", "bf16")
MIN_SIDE = 64  # 8 coarse cells: the 2-cell border removal leaves nothing matchable below this
# Coarse cells dropped at each edge in `search_match`: the search frame is small (128 px: 16 x 12
# cells), and the default 2 would discard half of it; on the AVL hard band 1 gives ~40 % more
# window inliers at the true place and no more at wrong ones.
SEARCH_BORDER = 1


def build_litesam(weights: str | Path | None = None, *, seed: int = 0, config: LiteSAMConfig | None = None,
                  reparameterize: bool = True) -> LiteSAM:
    """A LiteSAM in eval mode: from a safetensors file (default: the shipped ortho weights), or
    `weights="random"` for a seeded random init (tests, benchmarks; it matches nothing useful).
    `reparameterize` folds the backbone for inference (the default)."""
    if weights is None:
        weights = DEFAULT_WEIGHTS
        if not weights.is_file():
            raise WeightsError(f"LiteSAM weights not found at {weights}: they are produced by "
                               "`orthonav train-matcher` (or pass weights=PATH, or weights='random' for a random init)")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"litesam.seed: expected a non-negative integer, got {seed!r}")
    if not isinstance(weights, (str, Path)):
        raise WeightsError(f"litesam.weights: expected a path, 'random' or None, got {weights!r}")
    if weights == "random":
        gen_state = torch.random.get_rng_state()
        torch.manual_seed(seed)
        try:
            model = LiteSAM(config or DEFAULT_CONFIG)
        finally:
            torch.random.set_rng_state(gen_state)
        model.eval()
        return model.reparameterize() if reparameterize else model
    path = Path(weights)
    model = LiteSAM(config or read_config(path)).eval()
    if reparameterize:
        model.reparameterize()
    return load_weights(model, path).eval()


def bf16_supported(device: torch.device) -> bool:
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return device.type == "cpu" and torch.cpu._is_avx512_bf16_supported()


class LiteSAMMatcher(Matcher):
    """LiteSAM semi-dense matcher.

    mode "full" (dual softmax; conf = dual-softmax probability of the coarse match) or "opt"
    (raw logits, cheaper; conf = sigmoid(S - threshold), S the raw logit, so 0.5 at the
    threshold). precision "fp32" or "bf16" (autocast; CPUs with AVX512-BF16/AMX, or CUDA).
    num_threads sets torch's process-wide intra-op thread count.
    """

    name = "litesam"
    search_point_error_px = float(STRIDE)  # coarse points are cell centres: up to half a cell off in each image
    # The coarse level finds the place in a 128 px frame (AVL hard band, Autzen: 88 % hits, 4.5 s per
    # frame on 2 cores; at 192 px the map is 2.25x the pixels, the time with it); a search that finds
    # nothing is retried at 192 px (`RelocalizerConfig.retry_frame_px`: around clouds it needs the pixels)
    search_frame_px = 128

    def __init__(self, weights: str | Path | None = None, mode: str = "full", precision: str = "fp32",
                 device: str | None = None, threshold: float | None = None, max_size: int | None = None,
                 num_threads: int | None = None, seed: int = 0) -> None:
        if mode not in MODES:
            raise ConfigError(f"litesam.mode: expected one of {MODES}, got {mode!r}")
        if precision not in PRECISIONS:
            raise ConfigError(f"litesam.precision: expected one of {PRECISIONS}, got {precision!r}")
        if max_size is not None and (isinstance(max_size, bool) or not isinstance(max_size, int) or max_size < MIN_SIDE):
            raise ConfigError(f"litesam.max_size: expected an integer >= {MIN_SIDE} or None, got {max_size!r}")
        if num_threads is not None:
            if isinstance(num_threads, bool) or not isinstance(num_threads, int) or num_threads < 1:
                raise ConfigError(f"litesam.num_threads: expected a positive integer or None, got {num_threads!r}")
            torch.set_num_threads(num_threads)
        try:
            self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        except (RuntimeError, TypeError) as exc:
            raise ConfigError(f"litesam.device: {device!r} is not a torch device ({exc})") from None
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise MatcherError(f"litesam.device: {device!r} requested but CUDA is not available")
        if precision == "bf16" and not bf16_supported(self.device):
            raise MatcherError(f"litesam.precision: bf16 is not supported on {self.device} here (use 'fp32')")
        self.mode, self.precision, self.max_size = mode, precision, max_size
        model = build_litesam(weights, seed=seed)
        cfg = model.config
        if threshold is None:
            threshold = cfg.thr if mode == "full" else cfg.thr_opt
        threshold = finite(threshold, "litesam.threshold", ConfigError)
        if mode == "full" and not 0 <= threshold < 1:
            raise ConfigError(f"litesam.threshold: full mode thresholds a probability, expected [0, 1), got {threshold}")
        self.threshold = threshold
        self.model = model.to(self.device, memory_format=torch.channels_last).eval()

    def search_match(self, img0: np.ndarray, img1: np.ndarray) -> Matches:
        """Coarse-level matches only (cell centres, 8 px quantized; images at their own size,
        `max_size` ignored: the search sizes its frame and windows, `RelocalizerConfig.window_px`
        bounds them): the FPN and fine stage, ~2/3 of a forward, are skipped; enough to rank
        search windows."""
        a = check_image(img0, f"{self.name}.search_match img0")
        b = check_image(img1, f"{self.name}.search_match img1")
        return self._match(a, b, coarse_only=True)

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def shrink_factor(self, img: np.ndarray) -> float:
        """The factor that brings `img`'s long side to `max_size` (1 when it is no larger, or no
        `max_size`): the pair is shrunk by image 0's, so both keep the ground's relative scale."""
        return shrink_factor(*img.shape, self.max_size)

    def prepare(self, img: np.ndarray, name: str, factor: float | None = None
                ) -> tuple[torch.Tensor, tuple[int, int], np.ndarray]:
        """(padded (1, 1, H, W) tensor in [0, 1], valid (h, w), point scale (sx, sy) back to `img`);
        resized by `factor` (None: its own `shrink_factor`; 1: not resized)."""
        h, w = img.shape
        if min(h, w) < MIN_SIDE:
            raise MatcherError(f"{name}: LiteSAM needs at least {MIN_SIDE}x{MIN_SIDE} pixels, got {w}x{h}")
        f = self.shrink_factor(img) if factor is None else factor
        hr, wr = scaled_size(h, w, f)
        if min(hr, wr) < MIN_SIDE:
            raise MatcherError(f"{name}: {w}x{h} pixels shrunk by {f:.3g} (the pair's factor, max_size {self.max_size}) "
                               f"leave {wr}x{hr}; LiteSAM needs at least {MIN_SIDE}x{MIN_SIDE}")
        if (hr, wr) != (h, w):
            img = cv2.resize(img, (wr, hr), interpolation=cv2.INTER_AREA)
        hp, wp = padded_size(hr, wr)
        x = torch.zeros(1, 1, hp, wp)
        x[0, 0, :hr, :wr] = torch.from_numpy(img).float().div_(255.0)
        x = x.to(self.device).contiguous(memory_format=torch.channels_last)
        return x, (hr, wr), np.array([w / wr, h / hr])

    def _match(self, img0: np.ndarray, img1: np.ndarray, coarse_only: bool = False) -> Matches:
        """Full matching, or (`coarse_only`) the search pass: coarse level, no resize, SEARCH_BORDER."""
        # Both images shrink by one factor, image 0's (the frame's): shrinking each to max_size
        # on its own would meet a crop larger than the frame at another scale, and a prior that
        # grows its crop would push the pair outside the scales LiteSAM matches. The search sizes
        # its own windows and frame (and needs their relative scale): no resize there.
        f = 1.0 if coarse_only else self.shrink_factor(img0)
        x0, v0, s0 = self.prepare(img0, f"{self.name}.match img0", f)
        x1, v1, s1 = self.prepare(img1, f"{self.name}.match img1", f)
        batch = {"image0": x0, "image1": x1, "valid0": v0, "valid1": v1}
        with torch.inference_mode(), self._autocast():
            out = self.model(batch, mode=self.mode, thr=self.threshold, coarse_only=coarse_only,
                             border=SEARCH_BORDER if coarse_only else None)
        k0 = out["mkpts0"].double().cpu().numpy() * s0
        k1 = out["mkpts1"].double().cpu().numpy() * s1
        conf = out["mconf"].double().cpu().numpy()
        if self.mode == "opt":
            conf = 1.0 / (1.0 + np.exp(-(conf - self.threshold)))
        return Matches(k0, k1, conf)
