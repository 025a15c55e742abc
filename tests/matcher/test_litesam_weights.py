"""LiteSAM safetensors weights: round trips (train and deploy) and clear errors."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file, save_file

from orthonav.matcher.litesam import LiteSAM, build_litesam, inference, load_weights, read_config, save_weights
from orthonav.nav.errors import WeightsError

torch.set_num_threads(1)


def _same_state(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_deploy_round_trip(tmp_path):
    model = build_litesam("random", seed=11)
    path = save_weights(model, tmp_path / "deploy.safetensors")
    back = build_litesam(path)
    assert back.is_reparameterized and _same_state(model, back)
    assert read_config(path) == model.config


def test_train_round_trip_and_folding_on_load(tmp_path):
    train = build_litesam("random", seed=12, reparameterize=False)
    path = save_weights(train, tmp_path / "train.safetensors")
    again = build_litesam(path, reparameterize=False)
    assert not again.is_reparameterized and _same_state(train, again)
    deploy = build_litesam(path)  # train-time file, deploy model: loaded then folded
    assert deploy.is_reparameterized
    assert _same_state(deploy, build_litesam("random", seed=12))
    fresh = LiteSAM().eval()  # a train-time model loading a deploy file reparameterizes itself
    load_weights(fresh, save_weights(deploy, tmp_path / "deploy.safetensors"))
    assert fresh.is_reparameterized and _same_state(fresh, deploy)


def test_missing_file_names_the_path(tmp_path):
    with pytest.raises(WeightsError, match="nothere.safetensors"):
        build_litesam(tmp_path / "nothere.safetensors")


def test_default_weights_missing_says_how_to_make_them(tmp_path, monkeypatch):
    monkeypatch.setattr(inference, "DEFAULT_WEIGHTS", tmp_path / "litesam_ortho.safetensors")
    with pytest.raises(WeightsError, match=r"litesam_ortho\.safetensors.*orthonav train-matcher"):
        build_litesam(None)


def test_wrong_shape_names_the_tensor(tmp_path):
    path = save_weights(build_litesam("random"), tmp_path / "w.safetensors")
    tensors = load_file(str(path))
    with open(path, "rb") as f:  # keep the metadata
        n = int.from_bytes(f.read(8), "little")
        meta = json.loads(f.read(n))["__metadata__"]
    tensors["fpn.lat4.weight"] = torch.zeros(256, 64, 1, 1)
    save_file(tensors, str(path), metadata=meta)
    with pytest.raises(WeightsError, match=r"'fpn\.lat4\.weight' has shape \(256, 64, 1, 1\), expected \(256, 128, 1, 1\)"):
        build_litesam(path)
    del tensors["fpn.lat4.weight"]
    save_file(tensors, str(path), metadata=meta)
    with pytest.raises(WeightsError, match=r"missing tensor 'fpn\.lat4\.weight'"):
        build_litesam(path)
    tensors["fpn.lat4.weight"] = torch.zeros(256, 128, 1, 1)
    tensors["extra.bias"] = torch.zeros(3)
    save_file(tensors, str(path), metadata=meta)
    with pytest.raises(WeightsError, match=r"unexpected tensor 'extra\.bias'"):
        build_litesam(path)


def test_non_finite_weights_are_refused(tmp_path):
    """Weights of a diverged run (NaN) loaded and flew with every frame unmatched: refused, named."""
    path = save_weights(build_litesam("random"), tmp_path / "w.safetensors")
    tensors = load_file(str(path))
    with open(path, "rb") as f:
        n = int.from_bytes(f.read(8), "little")
        meta = json.loads(f.read(n))["__metadata__"]
    tensors["fpn.lat4.weight"][0, :3] = float("nan")
    save_file(tensors, str(path), metadata=meta)
    with pytest.raises(WeightsError, match=r"w\.safetensors: tensor 'fpn\.lat4\.weight' holds 3 non-finite values"):
        build_litesam(path)


def test_not_safetensors_or_foreign_file(tmp_path):
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a weights file at all")
    with pytest.raises(WeightsError, match="bad.safetensors: not a readable safetensors file"):
        build_litesam(bad)
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign))
    with pytest.raises(WeightsError, match="metadata format"):
        build_litesam(foreign)
