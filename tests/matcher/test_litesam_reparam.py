"""MobileOne reparameterization: parameter budget and exact equivalence of the folded model."""

from __future__ import annotations

import copy

import pytest
import torch

from orthonav.matcher.litesam import build_litesam, count_parameters
from orthonav.matcher.litesam.backbone import MobileOneBackbone, MobileOneBlock

torch.set_num_threads(1)


def randomize_bn_(module: torch.nn.Module, seed: int) -> None:
    """Non-trivial BN statistics and affine terms, so folding them is really exercised."""
    g = torch.Generator().manual_seed(seed)
    for m in module.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            c = m.num_features
            m.running_mean.copy_(torch.rand(c, generator=g) * 0.4 - 0.2)
            m.running_var.copy_(torch.rand(c, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(c, generator=g) + 0.5)
            m.bias.data.copy_(torch.rand(c, generator=g) * 0.2 - 0.1)


def test_backbone_parameter_counts_match_reference():
    bb = MobileOneBackbone()
    assert count_parameters(bb) == 835_712  # train time, multi-branch
    bb.eval().reparameterize()
    assert count_parameters(bb) == 812_928  # deploy (reference table)
    assert count_parameters(bb.stage0) == 640
    assert count_parameters(bb.stage1) == 26_752
    assert count_parameters(bb.stage2) == 784_000
    assert count_parameters(bb.proj) == 1_536


@pytest.mark.parametrize(
    "cin,cout,kernel,stride,groups,k",
    [
        (1, 64, 3, 2, 1, 1),  # stem: conv + scale branches, no identity
        (32, 32, 3, 1, 32, 1),  # depthwise with identity
        (32, 32, 3, 2, 32, 1),  # depthwise strided: no identity
        (32, 48, 1, 1, 1, 1),  # pointwise, no identity
        (48, 48, 1, 1, 1, 2),  # pointwise with identity and k = 2 conv branches
        (16, 32, 3, 1, 4, 1),  # grouped conv: identity kernel lands on slot c mod in_per_group (no identity here)
        (32, 32, 3, 1, 4, 3),  # grouped conv with identity, k = 3
    ],
)
def test_block_reparameterization_is_exact(cin, cout, kernel, stride, groups, k):
    torch.manual_seed(0)
    block = MobileOneBlock(cin, cout, kernel, stride, groups, k).double()
    randomize_bn_(block, 1)
    block.eval()
    x = torch.randn(2, cin, 17, 20, dtype=torch.float64)
    with torch.no_grad():
        ref = block(x)
        block.reparameterize()
        out = block(x)
    assert block.fused is not None and len(block.branches) == 0
    assert torch.allclose(out, ref, rtol=0, atol=1e-10)


def test_backbone_fp32_reparameterized_features_agree():
    torch.manual_seed(0)
    bb = MobileOneBackbone().eval()
    randomize_bn_(bb, 2)
    folded = copy.deepcopy(bb).reparameterize()
    x = torch.rand(2, 1, 96, 128, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        for a, b in zip(bb(x), folded(x)):
            assert a.shape == b.shape
            assert (a - b).abs().max().item() < 1e-4


def test_reparameterize_is_idempotent_and_changes_state_keys():
    bb = MobileOneBackbone().eval()
    bb.reparameterize()
    keys = set(bb.state_dict())
    bb.reparameterize()
    assert set(bb.state_dict()) == keys
    assert "stage0.fused.weight" in keys and not any("branches" in k for k in keys)


def _pair(dtype: torch.dtype):
    g = torch.Generator().manual_seed(5)
    x0 = torch.rand(1, 1, 128, 160, generator=g, dtype=torch.float64).to(dtype)
    x1 = torch.rand(1, 1, 128, 160, generator=g, dtype=torch.float64).to(dtype)
    # Fixed coarse matches: with random weights the coarse matcher itself finds almost nothing.
    ids = (torch.zeros(40, dtype=torch.long), torch.arange(40) + 45, torch.arange(40) + 50)
    return {"image0": x0, "image1": x1}, ids


def _models(dtype: torch.dtype):
    m = build_litesam("random", seed=3, reparameterize=False)
    randomize_bn_(m.backbone, 1)
    m = m.to(dtype)
    return m, copy.deepcopy(m).reparameterize()


@pytest.mark.parametrize("mode", ["full", "opt"])
def test_full_model_reparameterized_equals_multibranch_fp64(mode):
    """In float64 the fold is exact: only rounding separates the two models."""
    multi, folded = _models(torch.float64)
    batch, ids = _pair(torch.float64)
    with torch.inference_mode():
        a = multi(batch, mode=mode, coarse_ids=ids)
        b = folded(batch, mode=mode, coarse_ids=ids)
    assert a["conf_matrix"].dtype == torch.float64
    assert (a["conf_matrix"] - b["conf_matrix"]).abs().max().item() < 1e-9
    assert torch.equal(a["idx_l"], b["idx_l"]) and torch.equal(a["idx_r"], b["idx_r"])
    assert (a["mkpts1"] - b["mkpts1"]).abs().max().item() < 1e-9
    assert (a["conf_matrix_f"] - b["conf_matrix_f"]).abs().max().item() < 1e-9


def test_full_model_reparameterized_equals_multibranch_fp32():
    multi, folded = _models(torch.float32)
    batch, ids = _pair(torch.float32)
    with torch.inference_mode():
        a = multi(batch, coarse_ids=ids)
        b = folded(batch, coarse_ids=ids)
    # These random BN statistics give peaked dual-softmax rows (logits in the hundreds), which
    # amplify fp32 rounding: 1e-3 absolute on probabilities, still far below any threshold.
    assert (a["conf_matrix"] - b["conf_matrix"]).abs().max().item() < 1e-3
    assert torch.equal(a["idx_l"], b["idx_l"]) and torch.equal(a["idx_r"], b["idx_r"])
    assert (a["mkpts0"] - b["mkpts0"]).abs().max().item() < 1e-4
    assert (a["mkpts1"] - b["mkpts1"]).abs().max().item() < 1e-4


def test_deploy_parameter_budget():
    m = build_litesam("random", reparameterize=False)
    assert count_parameters(m) == 6_331_850  # 6,332,426 in the reference minus the 576 unused MinGRU projections
    m.reparameterize()
    total = count_parameters(m)
    assert total == 6_309_066
    assert abs(total - 6.31e6) / 6.31e6 < 0.01
    assert count_parameters(m.backbone) == 812_928
    assert count_parameters(m.transformer) == 4_280_320
    assert count_parameters(m.transformer.layers[0]) == 535_040
    assert count_parameters(m.fpn) == 1_213_184
    assert count_parameters(m.head) == 3_210 - 576


@pytest.mark.skipif(not torch.cpu._is_avx512_bf16_supported(), reason="CPU without AVX512-BF16")
def test_bf16_backbone_stays_close_to_fp32():
    torch.manual_seed(0)
    bb = MobileOneBackbone().eval()
    randomize_bn_(bb, 4)
    bb.reparameterize()
    x = torch.rand(1, 1, 128, 128, generator=torch.Generator().manual_seed(6))
    with torch.inference_mode():
        ref = bb(x)
        cl = bb.to(memory_format=torch.channels_last)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = cl(x.contiguous(memory_format=torch.channels_last))
    for a, b in zip(ref, low):
        assert b.dtype == torch.bfloat16
        rel = ((a - b.float()).norm() / a.norm()).item()
        assert rel < 2e-2, rel
