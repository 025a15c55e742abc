"""The LiteSAM training configuration: one TOML file, validated by pydantic (unknown keys and
wrong types are errors that name the key), so a run is fully described by its config + seed.

    cfg = load_config("matcher/training/configs/cpu_256.toml")

Sections: [data] pair generation, [optim] optimizer/schedule/EMA, [loss] weights, [train]
run control (device, precision, checkpoints, validation). Every field has a default, so a
config file only lists what it changes.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from orthonav.nav.errors import ConfigError

CONFIGS_DIR = Path(__file__).resolve().parent / "configs"


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def _pair(v: tuple[float, float], name: str, lo: float | None = None) -> tuple[float, float]:
    a, b = v
    if a > b:
        raise ValueError(f"{name}: low ({a}) must not exceed high ({b})")
    if lo is not None and a < lo:
        raise ValueError(f"{name}: expected values >= {lo}, got {a}")
    return v


class EffectRangesModel(_Strict):
    """Overrides of sim.effects.EffectRanges (probabilities p_* and (low, high) ranges);
    unset fields keep sim's defaults. Validated by EffectRanges itself."""

    model_config = ConfigDict(extra="allow", frozen=True)

    def to_ranges(self):
        from orthonav.sim.effects import EffectRanges

        fields = dict(self.model_extra or {})
        known = set(EffectRanges.__dataclass_fields__)
        unknown = sorted(set(fields) - known)
        if unknown:
            raise ConfigError(f"effects: unknown field(s) {unknown}; valid: {sorted(known)}")
        return EffectRanges(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})


class DataConfig(_Strict):
    """Pair generation (see matcher.training.data). Sizes in pixels, angles in degrees."""

    maps: list[str] = Field(default_factory=list)  # shipped map names or GeoTIFF paths; empty = all shipped
    holdout_fraction: float = Field(0.25, gt=0.0, lt=1.0)  # southern strip kept for validation/test
    size: int = Field(256, ge=64, le=2048)  # square crops, a multiple of 32
    gsd_range: tuple[float, float] = (0.3, 1.0)  # m/px of image 0, drawn log-uniformly
    heading_error_deg: float = Field(15.0, ge=0.0, le=180.0)  # image-1 yaw about its optical axis
    scale_range: tuple[float, float] = (0.7, 1.4)  # image-1 zoom relative to image 0, log-uniform
    tilt_deg: float = Field(15.0, ge=0.0, le=45.0)  # image-1 roll and pitch, each uniform in +-tilt
    max_shift: float = Field(0.5, ge=0.0, le=1.0)  # image-1 centre offset, fraction of the crop, per axis
    hfov_deg: float = Field(60.0, gt=10.0, lt=120.0)  # image-1 camera (sets the perspective strength)
    swap_prob: float = Field(0.5, ge=0.0, le=1.0)  # chance the warped view is image 0 (matcher sees both orders)
    min_overlap: float = Field(0.25, ge=0.0, le=1.0)  # share of image-0 cells with a coarse ground truth
    max_tries: int = Field(20, ge=1, le=1000)  # draws per pair before giving up on a location
    effects0: EffectRangesModel = Field(default_factory=EffectRangesModel)  # map crop appearance
    effects1: EffectRangesModel = Field(default_factory=EffectRangesModel)  # UAV frame appearance
    # A named sim.effects preset on the UAV frame before its random effects (None: none); an
    # "epoch:S" preset is drawn per pair at a strength uniform in [0, S] (times the curriculum).
    effects1_preset: str | None = None
    # Curriculum (see matcher.training.data.difficulty): heading error, tilt, the log of the
    # scale range and every effect probability ramp linearly from curriculum_start x their
    # configured value at step 0 to the full value at curriculum_steps (0 = full from the
    # start). Translation (max_shift) is never eased. Validation always uses the full ranges.
    curriculum_steps: int = Field(0, ge=0)
    curriculum_start: float = Field(0.0, ge=0.0, le=1.0)

    @field_validator("size")
    @classmethod
    def _mult32(cls, v: int) -> int:
        if v % 32:
            raise ValueError(f"expected a multiple of 32 (LiteSAM's input), got {v}")
        return v

    @field_validator("effects1_preset")
    @classmethod
    def _preset(cls, v: str | None) -> str | None:
        from orthonav.sim.effects import effects_preset

        if v is not None:
            try:
                effects_preset(v)
            except ConfigError as exc:
                raise ValueError(str(exc)) from None
        return v

    @field_validator("gsd_range", "scale_range")
    @classmethod
    def _ranges(cls, v, info):
        return _pair(v, info.field_name, 1e-3)


class OptimConfig(_Strict):
    """AdamW + linear warm-up + cosine decay, EMA of the weights (reference §8)."""

    batch_size: int = Field(4, ge=1, le=256)
    lr: float = Field(1e-3, gt=0.0, le=1.0)
    weight_decay: float = Field(0.1, ge=0.0)
    betas: tuple[float, float] = (0.9, 0.999)
    warmup_steps: int = Field(500, ge=0)
    warmup_start: float = Field(0.1, gt=0.0, le=1.0)  # warm-up starts at this fraction of lr
    total_steps: int = Field(20000, ge=1)  # cosine reaches min_lr_ratio * lr here
    min_lr_ratio: float = Field(0.01, ge=0.0, le=1.0)
    grad_clip: float = Field(0.0, ge=0.0)  # 0 = off (as in the reference code)
    ema_decay: float = Field(0.999, ge=0.0, lt=1.0)

    @model_validator(mode="after")
    def _warmup_fits(self):
        if self.warmup_steps >= self.total_steps:
            raise ValueError(f"warmup_steps ({self.warmup_steps}) must be below total_steps ({self.total_steps})")
        return self


class LossConfig(_Strict):
    """Loss = coarse + fine + subpixel * L2 (reference §7, LiteSAM weights)."""

    coarse_weight: float = Field(1.0, ge=0.0)
    fine_weight: float = Field(1.0, ge=0.0)
    subpixel_weight: float = Field(0.15, ge=0.0)
    focal_alpha: float = Field(0.25, gt=0.0)
    focal_gamma: float = Field(2.0, ge=0.0)
    subpixel_max: float = Field(1.0, gt=0.0)  # L2 only on targets with max-norm below this (px)


class TrainConfig(_Strict):
    """Run control: where, how precise, how often to log, validate and checkpoint."""

    seed: int = Field(66, ge=0)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    precision: Literal["auto", "fp32", "bf16"] = "auto"  # auto: bf16 where the hardware has it
    threads: int = Field(0, ge=0)  # torch intra-op threads; 0 = torch's default
    data_workers: int = Field(0, ge=0, le=64)  # pair-generating processes (0: in the training process)
    out_dir: str = "checkpoints/litesam"
    init: str = "random"  # "random" or a weights/checkpoint path to fine-tune from
    log_every: int = Field(1, ge=1)
    val_every: int = Field(500, ge=1)  # steps
    val_pairs: int = Field(24, ge=1, le=10000)
    val_seed: int = Field(1234, ge=0)
    ckpt_every: int = Field(50, ge=1)  # steps
    ckpt_every_s: float = Field(600.0, gt=0.0)  # also checkpoint after this much wall time
    keep_checkpoints: int = Field(3, ge=1)  # numbered snapshots kept besides last.pt and best.pt


class TrainingConfig(_Strict):
    data: DataConfig = Field(default_factory=DataConfig)
    optim: OptimConfig = Field(default_factory=OptimConfig)
    loss: LossConfig = Field(default_factory=LossConfig)
    train: TrainConfig = Field(default_factory=TrainConfig)

    def to_dict(self) -> dict:
        return self.model_dump(mode="json")


def _fmt_errors(exc: ValidationError, where: str) -> str:
    parts = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(root)"
        parts.append(f"{loc}: {e['msg']} (got {e.get('input')!r})")
    return f"{where}: " + "; ".join(parts)


def data_config(where: str, **fields) -> DataConfig:
    """A DataConfig from keyword fields, its validation errors as one ConfigError naming `where`
    (a command's options: `--size` for `size`)."""
    try:
        return DataConfig(**fields)
    except ValidationError as exc:
        raise ConfigError(_fmt_errors(exc, where)) from None


def config_from_dict(d: dict, where: str = "training config") -> TrainingConfig:
    """Validate a plain dict (e.g. a checkpoint's stored config)."""
    try:
        cfg = TrainingConfig.model_validate(d)
    except ValidationError as exc:
        raise ConfigError(_fmt_errors(exc, where)) from None
    for name in ("effects0", "effects1"):  # let EffectRanges reject bad values now, not mid-run
        getattr(cfg.data, name).to_ranges()
    return cfg


def load_config(path: str | Path) -> TrainingConfig:
    """Read and validate a training TOML file (or a name in matcher/training/configs/)."""
    p = Path(path)
    if not p.is_file() and (CONFIGS_DIR / f"{path}.toml").is_file():
        p = CONFIGS_DIR / f"{path}.toml"
    if not p.is_file():
        raise ConfigError(f"training config not found: {path} (configs shipped: {sorted(x.stem for x in CONFIGS_DIR.glob('*.toml'))})")
    try:
        with p.open("rb") as f:
            d = tomllib.load(f)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    return config_from_dict(d, str(p))
