"""LiteSAM weights in safetensors files, train-time (multi-branch) or deploy (reparameterized).

The header metadata says which ("state": "train" | "deploy") and carries the config, so a
deploy model can load either kind: a train-time file is loaded into a fresh train-time model
and folded. Every failure is a WeightsError naming the file and, for a mismatch, the first
tensor that does not fit (name, expected shape, got shape).

A sidecar `<stem>.json` beside the file (written by matcher.training's export) carries its
sha256; when present, the file is checked against it before loading.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from orthonav.matcher.litesam.model import LiteSAM, LiteSAMConfig
from orthonav.nav.errors import ConfigError, WeightsError

FORMAT = "orthonav-litesam"
FORMAT_VERSION = "1"
STATES = ("train", "deploy")


def save_weights(model: LiteSAM, path: str | Path) -> Path:
    """Write `model`'s state dict (CPU, contiguous) with format/state/config metadata."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().to("cpu").contiguous() for k, v in model.state_dict().items()}
    meta = {"format": FORMAT, "version": FORMAT_VERSION,
            "state": "deploy" if model.is_reparameterized else "train",
            "config": json.dumps(model.config.to_dict())}
    save_file(tensors, str(path), metadata=meta)
    return path


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def verify_checksum(path: Path) -> None:
    """Raise WeightsError when `path` has a sidecar `<stem>.json` whose sha256 it does not match."""
    sidecar = path.with_suffix(".json")
    if not sidecar.is_file():
        return
    try:
        meta = json.loads(sidecar.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise WeightsError(f"{sidecar}: unreadable checksum sidecar of {path.name} ({exc})") from exc
    expected = meta.get("sha256") if isinstance(meta, dict) else None
    if not expected:
        return
    got = file_sha256(path)
    if got != expected:
        raise WeightsError(f"{path}: sha256 {got} does not match {expected} in {sidecar.name} "
                           "(corrupt or replaced file; re-export it or restore it from git)")


def _open(path: Path) -> tuple[dict[str, str], dict[str, torch.Tensor]]:
    if not path.is_file():
        raise WeightsError(f"LiteSAM weights file not found: {path}")
    verify_checksum(path)
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            meta = dict(f.metadata() or {})
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError, ValueError) as exc:
        raise WeightsError(f"{path}: not a readable safetensors file ({exc})") from exc
    if meta.get("format") != FORMAT:
        raise WeightsError(f"{path}: metadata format is {meta.get('format')!r}, expected {FORMAT!r} "
                           "(write it with matcher.litesam.save_weights)")
    if meta.get("state") not in STATES:
        raise WeightsError(f"{path}: metadata state is {meta.get('state')!r}, expected one of {STATES}")
    return meta, tensors


def read_config(path: str | Path) -> LiteSAMConfig:
    """The config stored in a weights file's metadata."""
    path = Path(path)
    meta, _ = _open(path)
    try:
        return LiteSAMConfig.from_dict(json.loads(meta.get("config", "{}")))
    except (json.JSONDecodeError, ConfigError, TypeError) as exc:
        raise WeightsError(f"{path}: metadata config is not a valid LiteSAM config ({exc})") from exc


def _check_fit(path: Path, expected: dict[str, torch.Tensor], got: dict[str, torch.Tensor], state: str) -> None:
    for name, ref in expected.items():
        if name not in got:
            raise WeightsError(f"{path}: missing tensor {name!r} (expected shape {tuple(ref.shape)}) in the {state} weights")
        if tuple(got[name].shape) != tuple(ref.shape):
            raise WeightsError(f"{path}: tensor {name!r} has shape {tuple(got[name].shape)}, expected {tuple(ref.shape)}")
        if got[name].is_floating_point() and not bool(torch.isfinite(got[name]).all()):
            bad = int((~torch.isfinite(got[name])).sum())
            raise WeightsError(f"{path}: tensor {name!r} holds {bad} non-finite values (NaN or inf): a diverged or "
                               "corrupt training run; these weights would fly with every frame unmatched")
    extra = sorted(set(got) - set(expected))
    if extra:
        raise WeightsError(f"{path}: unexpected tensor {extra[0]!r} (shape {tuple(got[extra[0]].shape)}) "
                           f"and {len(extra) - 1} more; not LiteSAM {state} weights of this config")


def load_weights(model: LiteSAM, path: str | Path) -> LiteSAM:
    """Load `path` into `model` in place. A deploy file reparameterizes a train-time `model`
    first; a train-time file into a deploy `model` is loaded into a train-time copy and folded."""
    path = Path(path)
    meta, tensors = _open(path)
    state = meta["state"]
    if state == "deploy" and not model.is_reparameterized:
        model.eval().reparameterize()
    target = model
    if state == "train" and model.is_reparameterized:
        target = LiteSAM(model.config)
    _check_fit(path, target.state_dict(), tensors, state)
    target.load_state_dict({k: v for k, v in tensors.items()}, strict=True)
    if target is not model:
        target.eval().reparameterize()
        model.load_state_dict(target.state_dict(), strict=True)
    return model
