"""LiteSAM network pieces: coarse matching, windows, RoPE, padding masks, training hooks."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from orthonav.matcher.litesam import LiteSAM, LiteSAMConfig, build_litesam, fine, fused_ops, taiformer
from orthonav.matcher.litesam.coarse import cell_mask, coarse_match, mutual_nearest, pad_with_ground_truth
from orthonav.matcher.litesam.fine import gather_windows, subpixel_patch
from orthonav.matcher.litesam.taiformer import ConvFFN, TAIFormer, apply_rope, rope_angles
from orthonav.nav.errors import ConfigError, MatcherError

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def model() -> LiteSAM:
    return build_litesam("random", seed=0)


def _images(h: int = 128, w: int = 160, n: int = 1, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {"image0": torch.rand(n, 1, h, w, generator=g), "image1": torch.rand(n, 1, h, w, generator=g)}


# --- coarse matching --------------------------------------------------------------------------

def _bruteforce_mnn(conf, thr, allowed0, allowed1):
    """EfficientLoFTR's definition: threshold, border mask, then max of its row and column."""
    mask = (conf > thr) & allowed0[None, :, None] & allowed1[None, None, :]
    mask &= (conf == conf.max(dim=2, keepdim=True).values) & (conf == conf.max(dim=1, keepdim=True).values)
    return mask.nonzero(as_tuple=True)


def test_mutual_nearest_equals_the_dense_definition():
    g = torch.Generator().manual_seed(1)
    conf = torch.rand(2, 6 * 7, 5 * 8, generator=g) ** 8
    a0 = cell_mask((6, 7), (6, 7), 1, conf.device)
    a1 = cell_mask((5, 8), (4, 8), 1, conf.device)
    b, i, j, c = mutual_nearest(conf, 0.05, a0, a1)
    rb, ri, rj = _bruteforce_mnn(conf, 0.05, a0, a1)
    assert len(b) > 0
    assert torch.equal(b, rb) and torch.equal(i, ri) and torch.equal(j, rj)
    assert torch.equal(c, conf[b, i, j])


def test_mutual_nearest_gives_one_match_per_column_under_ties():
    conf = torch.zeros(1, 9, 9)
    conf[0, 3, 4] = conf[0, 5, 4] = 0.9  # two rows tie for column 4 (low precision does this)
    ok = torch.ones(9, dtype=torch.bool)
    b, i, j, _ = mutual_nearest(conf, 0.5, ok, ok)
    assert i.tolist() == [3] and j.tolist() == [4]


def test_coarse_match_recovers_planted_correspondences_and_respects_masks():
    """Tokens of image 1 are a shifted copy of image 0's: matches must be that shift, never in
    the 2-cell border, never in padded cells, with dual-softmax confidence above threshold."""
    g = torch.Generator().manual_seed(2)
    rows, cols = 12, 16
    f0 = F.normalize(torch.randn(1, rows * cols, 256, generator=g), dim=-1) * 40
    grid0 = f0.reshape(1, rows, cols, 256)
    grid1 = torch.roll(grid0, shifts=(1, 2), dims=(1, 2))  # cell (r, c) of image 0 -> (r+1, c+2)
    f1 = grid1.reshape(1, rows * cols, 256)
    valid1 = (12, 12)  # image 1's last 4 columns are padding
    for mode, thr in (("full", 0.2), ("opt", 25.0)):
        res = coarse_match(f0, f1, (rows, cols), (rows, cols), (rows, cols), valid1, mode=mode, thr=thr,
                           temperature=0.1, border=2)
        assert len(res.b) > 20
        r0, c0 = res.i // cols, res.i % cols
        r1, c1 = res.j // cols, res.j % cols
        assert torch.equal(r1, r0 + 1) and torch.equal(c1, c0 + 2)
        assert bool(((r0 >= 2) & (r0 < rows - 2) & (c0 >= 2) & (c0 < cols - 2)).all())
        assert bool(((r1 >= 2) & (r1 < 10) & (c1 >= 2) & (c1 < 10)).all())  # border of the valid region
        assert bool((res.mconf > thr).all())
        if mode == "full":
            assert float(res.conf.reshape(1, -1, rows, cols)[..., 12:].max()) == 0.0  # padded columns
            assert bool((res.conf <= 1).all())


def test_pad_with_ground_truth_counts():
    g = torch.Generator().manual_seed(0)
    pred = (torch.zeros(500, dtype=torch.long), torch.arange(500), torch.arange(500), torch.ones(500))
    gt = (torch.zeros(30, dtype=torch.long), torch.arange(30), torch.arange(30) + 1)
    b, i, j, c, is_gt = pad_with_ground_truth(pred, gt, 2000, 0.3, 200, g)  # 600 slots: 400 pred + 200 gt
    assert len(b) == 600 and int(is_gt.sum()) == 200
    assert bool((c[is_gt] == 0).all()) and bool((j[is_gt] == i[is_gt] + 1).all())
    b, i, j, c, is_gt = pad_with_ground_truth(tuple(t[:50] for t in pred), gt, 2000, 0.3, 200, g)
    assert len(b) == 600 and int(is_gt.sum()) == 550  # few predictions: GT fills up to the budget
    b, *_ = pad_with_ground_truth(pred, tuple(t[:0] for t in gt), 2000, 0.3, 200, g)
    assert len(b) == 400  # no ground truth to pad with


# --- fine stage -------------------------------------------------------------------------------

def test_gathered_windows_equal_upsample_then_unfold():
    g = torch.Generator().manual_seed(3)
    n, c, h, w = 2, 6, 64, 96
    half = torch.randn(n, c, h // 2, w // 2, generator=g)
    full = F.interpolate(half, scale_factor=2.0, mode="bilinear", align_corners=False)
    hc, wc = h // 8, w // 8
    ref1 = F.unfold(full, 10, stride=8, padding=1).view(n, c, 10, 10, -1).permute(0, 4, 2, 3, 1)
    ref0 = F.unfold(full, 8, stride=8).view(n, c, 8, 8, -1).permute(0, 4, 2, 3, 1)
    cells = torch.cat([torch.tensor([0, wc - 1, (hc - 1) * wc, hc * wc - 1]), torch.randint(0, hc * wc, (40,), generator=g)])
    b = torch.randint(0, n, (len(cells),), generator=g)
    win1 = gather_windows(half, b, cells, wc, (h, w), ring=True)  # (M, C, 100), channel-major
    win0 = gather_windows(half, b, cells, wc, (h, w), ring=False)
    assert torch.allclose(win1, ref1[b, cells].flatten(1, 2).transpose(1, 2), atol=1e-5)
    assert torch.allclose(win0, ref0[b, cells].flatten(1, 2).transpose(1, 2), atol=1e-5)


@pytest.mark.parametrize("margin", [3, fine.FPN_MARGIN])
def test_fpn_around_the_matched_cells_gives_the_full_maps_windows(monkeypatch, margin):
    """The 1/2 map cut to the matched cells' box (+ margin) yields exactly the windows of the
    full map, for cells in the interior and at the image edges; 2 cells of margin would not."""
    g = torch.Generator().manual_seed(5)
    torch.manual_seed(5)
    fpn = fine.FineFPN(32, 16, 8, 16).eval()
    with torch.no_grad():  # non-trivial eval statistics
        for m in fpn.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 1.5)
    n, h, w = 1, 160, 224
    hc, wc = h // 8, w // 8
    c, x4, x2 = (torch.randn(n, ch, h // s, w // s, generator=g) for ch, s in ((32, 8), (16, 4), (8, 2)))
    groups = {"interior": [(8, 10), (11, 14), (9, 12)], "corner": [(0, 0), (2, 3)], "bottom right": [(hc - 1, wc - 1), (hc - 3, wc - 2)]}
    with torch.no_grad():
        full = fpn(c, x4, x2)
        for name, rc in groups.items():
            cells = torch.tensor([r * wc + q for r, q in rc])
            b = torch.zeros(len(cells), dtype=torch.long)
            for ring in (True, False):
                ref = fine.gather_windows(full, b, cells, wc, (h, w), ring=ring)
                for mg, exact in ((margin, True), (2, False)):
                    monkeypatch.setattr(fine, "FPN_MARGIN", mg)
                    half, origin = fpn.around(c, x4, x2, cells, wc)
                    got = fine.gather_windows(half, b, cells, wc, (h, w), ring=ring, origin=origin)
                    if name == "interior":
                        assert half.shape[-2] < full.shape[-2] and origin != (0, 0)
                    same = torch.allclose(got, ref, atol=1e-5, rtol=0)
                    if exact:
                        assert same, (name, ring, mg)
                    elif name == "interior":  # the box's own edge error reaches the windows
                        assert not same, (name, ring, mg)


def test_subpixel_patch_is_the_3x3_block_of_the_correlation():
    g = torch.Generator().manual_seed(4)
    w0, w1 = torch.randn(5, 64, 64, generator=g), torch.randn(5, 64, 100, generator=g)  # (M, C, pixels)
    m = torch.arange(5)
    l = torch.tensor([0, 9, 63, 17, 40])
    r = torch.tensor([0, 7, 63, 56, 27])  # corners of the inner 8x8 use the ring
    patch = subpixel_patch(w0, w1, m, l, r, 56)
    full = torch.einsum("mcl,mcr->mlr", w0[:, 56:], w1[:, 56:]).view(5, 64, 10, 10) / 8 ** 0.5
    for k in range(5):
        y, x = r[k] // 8 + 1, r[k] % 8 + 1
        assert torch.allclose(patch[k], full[k, l[k], y - 1 : y + 2, x - 1 : x + 2].reshape(9), atol=1e-5)


# --- transformer ------------------------------------------------------------------------------

def test_rope_scores_depend_only_on_relative_position():
    cos, sin = rope_angles(6, 7, 256)
    g = torch.Generator().manual_seed(5)
    q, k = torch.randn(256, generator=g), torch.randn(256, generator=g)
    qr = apply_rope(q.expand(42, 256), cos, sin)
    kr = apply_rope(k.expand(42, 256), cos, sin)
    tok = lambda r, c: r * 7 + c  # noqa: E731
    s1 = qr[tok(1, 2)] @ kr[tok(3, 5)]
    s2 = qr[tok(2, 3)] @ kr[tok(4, 6)]  # same offset (2, 3)
    s3 = qr[tok(2, 3)] @ kr[tok(3, 6)]  # other offset
    assert torch.allclose(s1, s2, atol=1e-3) and not torch.allclose(s1, s3, atol=1e-2)
    assert torch.allclose(qr.norm(dim=-1), q.norm().expand(42), atol=1e-4)  # a rotation


@pytest.mark.parametrize("train", [False, True])
def test_conv_ffn_on_the_aggregated_message_equals_fc1_on_the_upsampled_concat(train):
    """fc1's message half on the 4x-aggregated grid, then upsampled, is fc1 on concat(x,
    upsample(message)): same outputs and gradients (the FFN as written in the reference)."""
    torch.manual_seed(3)
    ffn = ConvFFN(16).train(train)
    with torch.no_grad():
        ffn.bn.running_mean.normal_()
        ffn.bn.running_var.uniform_(0.5, 2.0)
    x = torch.randn(2, 16, 12, 20, requires_grad=True)
    msg = torch.randn(2, 16, 3, 5, requires_grad=True)

    def reference(x, msg):
        up = F.interpolate(msg, scale_factor=4, mode="bilinear", align_corners=False)
        y = F.gelu(ffn.fc1(torch.cat([x, up], dim=1)))
        return x + ffn.fc2(ffn.bn(y + ffn.dw(y)))

    state = {k: v.clone() for k, v in ffn.bn.state_dict().items()}
    got = ffn(x, msg, 4)
    g_got = torch.autograd.grad(got.square().sum(), (x, msg, ffn.fc1.weight))
    ffn.bn.load_state_dict(state)  # train mode updated the running statistics once
    want = reference(x, msg)
    g_want = torch.autograd.grad(want.square().sum(), (x, msg, ffn.fc1.weight))
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    for a, b in zip(g_got, g_want):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)


def test_fused_inference_ops_equal_the_plain_ops():
    """Eval under inference mode takes the oneDNN fused convolutions and the folded FFN kernels
    (BN into fc2, the identity into the depthwise tap): same outputs as the plain ops, also on a
    sliced (non-contiguous) channels-last input like the TAIFormer's valid region."""
    torch.manual_seed(4)
    ffn = ConvFFN(32).eval()
    with torch.no_grad():
        ffn.bn.running_mean.normal_()
        ffn.bn.running_var.uniform_(0.5, 2.0)
        ffn.bn.weight.uniform_(0.5, 1.5)
        ffn.bn.bias.normal_()
    x = torch.randn(1, 32, 20, 24).contiguous(memory_format=torch.channels_last)[..., :16, :20]
    msg = torch.randn(1, 32, 4, 5)
    with torch.inference_mode():
        assert fused_ops.fusable(x)
        got = ffn(x, msg, 4)
        with fused_ops.reference_ops():
            assert not fused_ops.fusable(x)
            plain = ffn(x, msg, 4)
    up = F.interpolate(msg, scale_factor=4, mode="bilinear", align_corners=False)
    with torch.no_grad():
        y = F.gelu(ffn.fc1(torch.cat([x, up], dim=1)))
        want = x + ffn.fc2(ffn.bn(y + ffn.dw(y)))
    torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(plain, want, rtol=1e-4, atol=1e-4)
    assert not torch.allclose(got, x, atol=1e-2)  # the FFN did something
    w, b = torch.randn(48, 32, 3, 3), torch.randn(48)
    with torch.inference_mode():
        r = fused_ops.conv_relu(x, w, b, padding=1, stride=2)
    torch.testing.assert_close(r, F.relu(F.conv2d(x, w, b, 2, 1)), rtol=1e-4, atol=1e-4)
    assert (r == 0).any() and (r > 0).any()
    assert not fused_ops.fusable(torch.randn(2, requires_grad=True) * 1)  # autograd: plain ops
    with torch.inference_mode():
        assert not fused_ops.fusable(x.double())


def test_model_coarse_level_is_the_same_with_fused_ops():
    """A whole reparameterized forward (backbone ReLUs and TAIFormer adds fused) gives the plain
    ops' coarse confidences and matches (trained weights: real matches on a textured pair)."""
    model = build_litesam(None)
    g = torch.Generator().manual_seed(8)
    base = F.avg_pool2d(torch.rand(1, 1, 288, 288, generator=g), 5, 1, 2)
    img0, img1 = base[..., 16:144, 32:192].contiguous(), base[..., :256, :256].contiguous()
    sizes = {"image0": img0, "image1": img1}
    # equal shapes and valid regions: the batched self layers on sliced (non-contiguous) maps
    same = {"image0": base[..., 16:272, 16:272].contiguous(), "image1": base[..., :256, :256].contiguous(),
            "valid0": (224, 192), "valid1": (224, 192)}
    for pair in (sizes, same):
        with torch.inference_mode():
            got = model(pair, coarse_only=True)
            with fused_ops.reference_ops():
                want = model(pair, coarse_only=True)
        torch.testing.assert_close(got["conf_matrix"], want["conf_matrix"], rtol=1e-3, atol=1e-4)
        assert len(want["i_ids"]) > 0
        assert torch.equal(got["i_ids"], want["i_ids"]) and torch.equal(got["j_ids"], want["j_ids"])


def test_rope_tables_are_cached_with_a_bound():
    tf = TAIFormer(layers=2)
    first = tf._rope(3, 4, torch.device("cpu"))
    assert tf._rope(3, 4, torch.device("cpu")) is first
    for rows in range(1, taiformer.ROPE_CACHE_SIZE + 10):
        tf._rope(rows, 5, torch.device("cpu"))
    assert len(tf._rope_cache) == taiformer.ROPE_CACHE_SIZE
    assert tf._rope(3, 4, torch.device("cpu")) is not first  # dropped, rebuilt
    torch.testing.assert_close(tf._rope(3, 4, torch.device("cpu")), first)


def test_taiformer_ignores_padding_content():
    torch.manual_seed(0)
    tf = TAIFormer(layers=2).eval()
    g = torch.Generator().manual_seed(6)
    f0, f1 = torch.randn(1, 256, 12, 16, generator=g), torch.randn(1, 256, 16, 16, generator=g)
    with torch.no_grad():
        a0, a1 = tf(f0, f1, (8, 12), None)
        f0b = f0.clone()
        f0b[..., 8:, :] = 100.0
        f0b[..., :, 12:] = -7.0
        b0, b1 = tf(f0b, f1, (8, 12), None)
    assert torch.equal(a0, b0) and torch.equal(a1, b1)
    assert float(a0[..., 8:, :].abs().max()) == 0.0 and float(a0[..., :8, :12].abs().max()) > 0


# --- whole model ------------------------------------------------------------------------------

def test_forward_outputs_and_keypoint_geometry(model):
    batch = _images()
    ids = (torch.zeros(30, dtype=torch.long), torch.arange(30) + 42, torch.arange(30) + 60)
    with torch.inference_mode():
        out = model(batch, coarse_ids=ids)
    m = 30
    assert out["conf_matrix"].shape == (1, 320, 320) and out["hw0_c"] == (16, 20)
    assert out["conf_matrix_f"].shape == (m, 64, 64)
    for key in ("mkpts0_c", "mkpts1_c", "mkpts0_f", "mkpts1_f", "mkpts0", "mkpts1", "offset"):
        assert out[key].shape == (m, 2), key
    p = out["conf_matrix_f"]
    assert bool((p >= 0).all()) and bool((p <= 1).all())
    best = p.flatten(1).argmax(1)
    assert torch.equal(out["idx_l"], best // 64) and torch.equal(out["idx_r"], best % 64)
    assert float((out["mkpts0_f"] - out["mkpts0_c"]).abs().max()) <= 3.5
    assert float((out["mkpts1_f"] - out["mkpts1_c"]).abs().max()) <= 3.5
    assert torch.equal(out["mkpts0"], out["mkpts0_f"])
    assert float((out["mkpts1"] - out["mkpts1_f"]).abs().max()) <= 1.0
    # pixel-level points are pixel centres: half-integers
    frac = (out["mkpts1_f"] - 0.5) % 1.0
    assert float(frac.abs().max()) == 0.0


def test_eval_forward_with_the_fpn_box_equals_the_full_fpn(model, monkeypatch):
    """Two items whose coarse matches sit in different places of a large image 1: the fine
    output through `FineFPN.around` (one box per image over the batch) is the full map's."""
    g = torch.Generator().manual_seed(6)
    batch = {"image0": torch.rand(2, 1, 96, 128, generator=g), "image1": torch.rand(2, 1, 320, 384, generator=g)}
    w1 = 384 // 8
    b = torch.tensor([0, 0, 0, 1, 1, 1])
    i = torch.tensor([20, 21, 40, 33, 34, 50])
    j = torch.tensor([3 * w1 + 4, 3 * w1 + 6, 5 * w1 + 5, 12 * w1 + 14, 13 * w1 + 16, 11 * w1 + 18])
    shapes = []
    around = fine.FineFPN.around

    def spy(self, *args):
        half, origin = around(self, *args)
        shapes.append(tuple(half.shape[-2:]))
        return half, origin

    monkeypatch.setattr(fine.FineFPN, "around", spy)
    with torch.inference_mode():
        boxed = model(batch, coarse_ids=(b, i, j))
        monkeypatch.setattr(fine, "FPN_MARGIN", 10_000)  # the box is the whole map
        full = model(batch, coarse_ids=(b, i, j))
    assert shapes[1][0] < 160 and shapes[1][1] < 192 and shapes[3] == (160, 192)  # image 1's 1/2 map: boxed, then whole
    for key in ("conf_matrix_f", "mkpts0", "mkpts1", "offset"):
        assert torch.allclose(boxed[key], full[key], atol=1e-5, rtol=0), key


def test_eval_is_deterministic_and_seeded():
    a, b = build_litesam("random", seed=7), build_litesam("random", seed=7)
    batch = _images(seed=1)
    ids = (torch.zeros(10, dtype=torch.long), torch.arange(10) + 50, torch.arange(10) + 70)
    with torch.inference_mode():
        o1, o2, o3 = a(batch, coarse_ids=ids), a(batch, coarse_ids=ids), b(batch, coarse_ids=ids)
    for key in ("conf_matrix", "conf_matrix_f", "mkpts0", "mkpts1", "offset"):
        assert torch.equal(o1[key], o2[key]) and torch.equal(o1[key], o3[key]), key
    c = build_litesam("random", seed=8)
    assert not torch.equal(c.head.out.weight, a.head.out.weight)


def test_different_image_sizes_and_padding_regions(model):
    g = torch.Generator().manual_seed(2)
    batch = {"image0": torch.rand(1, 1, 128, 160, generator=g), "image1": torch.rand(1, 1, 96, 224, generator=g),
             "valid0": (100, 150), "valid1": (96, 200)}
    with torch.inference_mode():
        out = model(batch, thr=0.0)
    assert out["conf_matrix"].shape == (1, 320, 12 * 28)
    assert out["valid0_c"] == (12, 16) and out["valid1_c"] == (12, 24)
    # (where matches may fall is checked on planted features above: random weights match nothing)
    conf = out["conf_matrix"].reshape(1, 16, 20, 12, 28)
    assert float(conf[:, 12:].max()) == 0.0 and float(conf[..., 24:].max()) == 0.0


def test_training_forward_pads_with_ground_truth_and_backpropagates():
    model = build_litesam("random", seed=1, reparameterize=False).train()
    batch = _images(128, 128, n=2, seed=3)
    batch["valid1"] = (128, 96)  # a padded side, so masking is on the gradient path
    g = torch.Generator().manual_seed(0)
    batch["gt_b_ids"] = torch.randint(0, 2, (50,), generator=g)
    batch["gt_i_ids"] = torch.randint(0, 256, (50,), generator=g)
    batch["gt_j_ids"] = torch.randint(0, 256, (50,), generator=g)
    seen = {}

    def targets(out):
        seen.update(out)
        m = len(out["b_ids"])
        tg = torch.Generator().manual_seed(1)
        return {"teacher": (torch.arange(m), torch.randint(0, 64, (m,), generator=tg), torch.randint(0, 64, (m,), generator=tg)),
                "spv_marker": m}

    out = model(batch, fine_targets_fn=targets, generator=torch.Generator().manual_seed(2))
    m = len(out["b_ids"])
    assert m == 200 and int(out["is_gt"].sum()) == 200  # 2 x 256 x 0.3 < 200: all from ground truth
    assert "conf_matrix_f" not in seen and out["spv_marker"] == m  # targets ran before the fine stage
    assert out["offset_tf"].shape == (m, 2)
    pos = out["conf_matrix"][out["b_ids"], out["i_ids"], out["j_ids"]]
    loss = -pos.clamp(1e-6).log().mean() - out["conf_matrix_f"].clamp(1e-6).log().mean() + out["offset_tf"].pow(2).mean()
    loss.backward()
    for name, p in model.named_parameters():
        assert p.grad is not None, name
        assert bool(torch.isfinite(p.grad).all()), name


def test_batch_and_config_validation(model):
    with pytest.raises(MatcherError, match="multiples of 32"):
        model({"image0": torch.rand(1, 1, 100, 128), "image1": torch.rand(1, 1, 128, 128)})
    with pytest.raises(MatcherError, match="image1"):
        model({"image0": torch.rand(1, 1, 128, 128)})
    with pytest.raises(MatcherError, match="valid0"):
        model({**_images(), "valid0": (200, 10)})
    with pytest.raises(MatcherError, match="at least 32 px"):
        model({**_images(), "valid0": (20, 100)})
    with pytest.raises(ConfigError, match="mode"):
        model(_images(), mode="fast")
    with pytest.raises(ConfigError, match="litesam.thr"):
        LiteSAMConfig(thr=1.5)
    with pytest.raises(ConfigError, match="unknown field"):
        LiteSAMConfig.from_dict({"d_model": 256, "width": 3})
    assert LiteSAMConfig.from_dict(LiteSAMConfig().to_dict()) == LiteSAMConfig()
