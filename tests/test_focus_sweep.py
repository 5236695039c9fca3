"""FS-I2P Focus / Sweep / MLayer / HierarchicalInteraction at toy sizes (C=16, E=16, N=4, maps up to 6x8).

Exact inverses of the stream orders, Focus = identity at init, depth 0 = identity, the shared point projection equals
the plain block, causality of the Sweep scan, every Table-2 config and layer type through the assembled model.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from fsi2p.errors import FsI2PError
from fsi2p.models.focus_sweep import (TOKEN_ORDERS, Focus, GlobalSelfAttention, HierarchicalInteraction,
                                      MambaStreamMixer, Sweep, WindowSelfAttention, build_mlayer, interleave,
                                      mamba_from_projection, shifted_window_mask, split_stream, stream_permutation,
                                      window_partition, window_reverse)
from fsi2p.models.model import build_model
from fsi2p.models.ssm import SS2D, MambaBlock
from toy import TINY_LEVELS, tiny_interaction_config, tiny_interaction_inputs, toy_batch, toy_named_config

C, NS = 16, 4  # width, SSM state size (expand 1: inner width 16)
SSM = dict(d_state=NS, expand=1.0, backend="torch")
tiny_cfg = tiny_interaction_config
SIZES = TINY_LEVELS
_inputs = tiny_interaction_inputs


class IdentityMixer(nn.Module):
    """Builds the hybrid stream and splits it again: the Sweep must then return its inputs."""

    def forward(self, streams, points):
        return split_stream(interleave(streams, points), streams.shape[1], streams.shape[2])


# ------------------------------------------------------------------------------------------------ token orders
def test_stream_permutations_on_a_4x4_map():
    assert stream_permutation(4, 4, 2, "paper").tolist() == [0, 1, 4, 5, 2, 3, 6, 7, 8, 9, 12, 13, 10, 11, 14, 15]
    assert stream_permutation(4, 4, 2, "raster").tolist() == list(range(16))
    assert stream_permutation(4, 4, 2, "reverse").tolist() == list(range(15, -1, -1))
    assert stream_permutation(4, 4, 2, "column").tolist() == [0, 4, 8, 12, 1, 5, 9, 13, 2, 6, 10, 14, 3, 7, 11, 15]
    assert torch.equal(stream_permutation(4, 4, 2, "bidirectional"), stream_permutation(4, 4, 2, "paper"))


def test_window_partition_is_the_paper_permutation_and_inverts():
    x = torch.randn(2, 6, 8, 3)
    win = window_partition(x, 2)
    assert win.shape == (2, 12, 4, 3)
    assert torch.equal(win.reshape(2, 48, 3), x.reshape(2, 48, 3)[:, stream_permutation(6, 8, 2, "paper")])
    assert torch.equal(window_reverse(win, 2, 6, 8), x)
    assert torch.equal(win[0, 1, 2], x[0, 1, 2])  # window (0, 1), token (1, 0) inside it = pixel row 1, col 2


@pytest.mark.parametrize("order", TOKEN_ORDERS)
def test_sweep_split_and_reorganise_are_exact_inverses(order):
    g = torch.Generator().manual_seed(1)
    img, pts = torch.randn(1, 6, 8, C, generator=g), torch.randn(1, 5, C, generator=g)
    sweep = Sweep((6, 8), 2, IdentityMixer(), order)
    streams = sweep.to_streams(img)
    assert streams.shape == (1, 12, 4, C)
    assert torch.equal(sweep.from_streams(streams), img)
    hybrid = interleave(streams, pts)
    assert hybrid.shape == (1, 6 * 8 + 12 * 5, C)  # hw + tN
    assert torch.equal(hybrid[0, 4:9], pts[0])  # F_P follows the first stream
    back, copies = split_stream(hybrid, 12, 4)
    assert torch.equal(back, streams) and torch.equal(copies, pts[:, None].expand(1, 12, 5, C))
    out_img, out_pts = sweep(img, pts)
    assert torch.equal(out_img, img)
    torch.testing.assert_close(out_pts, pts)  # lambda = 1/t: the mean of identical copies


def test_window_that_does_not_tile_is_a_config_error():
    with pytest.raises(FsI2PError, match=r"window_sizes\[0\]=4 does not tile level 0 of size 6x8"):
        build_mlayer(tiny_cfg(window_sizes=(4, 1, 1)), (6, 8), 4, 0)
    build_mlayer(tiny_cfg(token_order="raster"), (6, 8), 4, 0)  # chunks of 16 tokens tile 48 tokens


@pytest.mark.parametrize("override,message", [
    ("model.interaction.token_order=column", "needs layer_type=mamba"),
    ("model.interaction.focus_d_conv=4", "must be odd"),
    ("model.interaction.depth=-1", ">= 0"),
    ("model.policy.baseline_momentum=1.0", "in \\[0, 1\\)"),
    ("model.interaction.dt_rank=0", "'auto' or >= 1"),
])
def test_bad_interaction_settings_are_config_errors(override, message):
    from fsi2p.config import apply_overrides, load_config

    cfg = load_config("fsi2p-cpu-small")
    extra = ["model.interaction.layer_type=transformer"] if "token_order" in override else []
    with pytest.raises(FsI2PError, match=message):
        apply_overrides(cfg, extra + [override])


# ------------------------------------------------------------------------------------------------ Sweep / Mamba
def test_mamba_from_projection_equals_the_block():
    torch.manual_seed(0)
    op = MambaBlock(C, out_norm=True, **{**SSM, "backend": "ref"})
    x = torch.randn(2, 21, C)
    torch.testing.assert_close(mamba_from_projection(op, op.in_proj(x)), op(x))


@pytest.mark.parametrize("bidirectional", [False, True])
def test_shared_point_projection_equals_the_plain_stream(bidirectional):
    """The exact saving: LN + in_proj of the N points once == the block over the materialised stream (+ grads)."""
    torch.manual_seed(0)
    mixer = MambaStreamMixer(C, bidirectional=bidirectional, mlp_ratio=2.0, **SSM)
    streams = torch.randn(1, 6, 4, C, requires_grad=True)
    pts = torch.randn(1, 5, C, requires_grad=True)
    results = []
    for share in (True, False):
        mixer.share_point_projection = share
        a, b = mixer(streams, pts)
        (a.square().sum() + (b * torch.arange(5.0)[:, None]).sum()).backward()
        grads = [streams.grad.clone(), pts.grad.clone()] + [p.grad.clone() for p in mixer.parameters()]
        streams.grad = pts.grad = None
        mixer.zero_grad()
        results.append((a.detach(), b.detach(), grads))
    (a1, b1, g1), (a2, b2, g2) = results
    torch.testing.assert_close(a1, a2, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(b1, b2, rtol=1e-5, atol=1e-6)
    for x, y in zip(g1, g2):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)


def test_sweep_scan_is_causal_and_copies_differ():
    """Perturbing window u changes nothing before it: windows < u and point copies < u stay; copy u moves."""
    torch.manual_seed(0)
    mixer = MambaStreamMixer(C, **SSM)
    streams, pts = torch.randn(1, 6, 4, C), torch.randn(1, 5, C)
    a, b = mixer(streams, pts)
    bumped = streams.clone()
    bumped[:, 3] += torch.randn(4, C)  # not a constant: LN would remove it
    a2, b2 = mixer(bumped, pts)
    assert torch.equal(a2[:, :3], a[:, :3]) and torch.equal(b2[:, :3], b[:, :3])
    assert (b2[:, 3] - b[:, 3]).abs().max() > 1e-4
    assert (b[:, 1] - b[:, 0]).abs().max() > 1e-4  # the copies have seen different windows


def test_bidirectional_is_not_causal():
    torch.manual_seed(0)
    mixer = MambaStreamMixer(C, bidirectional=True, **SSM)
    streams, pts = torch.randn(1, 6, 4, C), torch.randn(1, 5, C)
    bumped = streams.clone()
    bumped[:, 5] += torch.randn(4, C)
    assert (mixer(bumped, pts)[0][:, 0] - mixer(streams, pts)[0][:, 0]).abs().max() > 1e-5


# ------------------------------------------------------------------------------------------------ Focus
@pytest.mark.parametrize("mixer", ["ss2d", "attention", "window"])
def test_focus_is_identity_at_init_and_learns(mixer):
    torch.manual_seed(0)
    m = {"ss2d": lambda: SS2D(C, ssm_ratio=1.0, d_state=NS, backend="torch"),
         "attention": lambda: GlobalSelfAttention(C, 2),
         "window": lambda: WindowSelfAttention(C, 2, (6, 8), 2, shift=1)}[mixer]()
    focus = Focus(C, m)
    img, pts = torch.randn(1, 6, 8, C), torch.randn(1, 7, C)
    out = focus(img, pts)
    assert torch.equal(out, img)
    out.square().sum().backward()
    assert focus.modulation[-1].weight.grad.abs().sum() > 0  # the zero-init layer still learns
    with torch.no_grad():
        focus.modulation[-1].bias.normal_()
    assert (focus(img, pts) - img).abs().max() > 1e-4
    # the modulation depends on the points only through their mean
    assert torch.allclose(focus(img, pts), focus(img, pts.mean(1, keepdim=True)), atol=1e-6)


def test_shifted_window_mask():
    mask = shifted_window_mask(6, 8, 2, 1, extra=3)
    assert mask.shape == (12, 7, 7) and not mask.diagonal(dim1=1, dim2=2).any()
    assert torch.equal(mask, mask.transpose(1, 2)) and not mask[:, 4:].any() and not mask[:, :, 4:].any()
    assert not mask[0].any()  # an interior window holds one region
    assert mask[-1, :4, :4].sum() == 12  # the corner window: 4 regions of one token each
    assert shifted_window_mask(6, 8, 2, 0) is None


# ------------------------------------------------------------------------------------------------ hierarchy
def test_depth_zero_leaves_every_level_unchanged():
    torch.manual_seed(0)
    hi = HierarchicalInteraction(tiny_cfg(depth=0), SIZES)
    maps, pts = _inputs()
    out_maps, level_pcd, extra = hi(maps, pts)
    assert len(list(hi.parameters())) == 0  # nothing is built for depth 0
    assert all(torch.equal(a, b) for a, b in zip(out_maps, maps))
    assert all(torch.equal(p, pts) for p in level_pcd)
    assert extra["level_depths"].tolist() == [0, 0, 0]


def test_policy_depth_zero_is_identity_for_that_level_only():
    torch.manual_seed(0)
    hi = HierarchicalInteraction(tiny_cfg(policy__enabled=True), SIZES).eval()
    with torch.no_grad():
        for k, head in enumerate(hi.policy.heads):
            head[-1].bias.copy_(torch.tensor([5.0, 0, 0, 0]) if k == 0 else torch.tensor([0, 0, 5.0, 0]))
        # make the (zero-init) Focus gates non-zero so that a layer that runs really changes the features
        for p in hi.parameters():
            if p.dim() == 1 and p.shape[0] == 3 * C:
                p.normal_()
        maps, pts = _inputs()
        out_maps, level_pcd, extra = hi(maps, pts)
    assert extra["level_depths"].tolist() == [0, 2, 2]
    assert torch.equal(out_maps[0], maps[0]) and torch.equal(level_pcd[0], pts)
    for k in (1, 2):
        assert out_maps[k].shape == maps[k].shape and (out_maps[k] - maps[k]).abs().max() > 1e-4
        assert (level_pcd[k] - pts).abs().max() > 1e-4


def test_without_hts_only_the_finest_level_interacts():
    torch.manual_seed(0)
    hi = HierarchicalInteraction(tiny_cfg(hts=False, depth=1), SIZES)
    assert len(hi.levels) == 1
    maps, pts = _inputs()
    out_maps, level_pcd, extra = hi(maps, pts)
    assert extra["level_depths"].tolist() == [1, 0, 0]
    assert torch.equal(out_maps[1], maps[1]) and torch.equal(out_maps[2], maps[2])
    assert level_pcd[0] is level_pcd[1] is level_pcd[2]  # the score map then uses the finest level's points only
    assert (level_pcd[0] - pts).abs().max() > 1e-5


@pytest.mark.parametrize("layer_type,order", [("mamba", "paper"), ("mamba", "column"), ("mamba", "bidirectional"),
                                              ("transformer", "paper"), ("swin", "paper")])
def test_layer_types_run_forward_backward(layer_type, order):
    torch.manual_seed(0)
    hi = HierarchicalInteraction(tiny_cfg(depth=2, layer_type=layer_type, token_order=order), SIZES)
    maps, pts = _inputs()
    pts.requires_grad_(True)
    out_maps, level_pcd, _ = hi(maps, pts)
    assert [m.shape for m in out_maps] == [m.shape for m in maps]
    assert all(p.shape == pts.shape for p in level_pcd)
    loss = sum(m.square().mean() for m in out_maps) + sum(p.square().mean() for p in level_pcd)
    loss.backward()
    assert pts.grad is not None and torch.isfinite(pts.grad).all()
    for name, p in hi.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    if layer_type == "swin":  # odd layers use shifted windows where there is more than one window
        assert hi.levels[0][1].sweep.shift == 1 and hi.levels[0][0].sweep.shift == 0
        assert hi.levels[2][1].sweep.shift == 0  # window 1: o // 2 = 0, nothing to shift


@pytest.mark.parametrize("layer_type,order", [("mamba", "paper"), ("mamba", "bidirectional"), ("transformer", "paper"),
                                              ("swin", "paper")])
def test_identity_init_starts_every_layer_as_the_identity_and_learns(layer_type, order):
    torch.manual_seed(0)
    hi = HierarchicalInteraction(tiny_cfg(depth=2, layer_type=layer_type, token_order=order, identity_init=True),
                                 SIZES)
    maps, pts = _inputs()
    out_maps, level_pcd, _ = hi(maps, pts)
    for a, b in zip(out_maps, maps):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
    for p in level_pcd:  # Σ_u λ_u copy_u with λ = 1/t: the points up to rounding
        torch.testing.assert_close(p, pts, rtol=0, atol=1e-6)
    # the zero projections get gradients: one SGD step moves the layers away from the identity
    opt = torch.optim.SGD(hi.parameters(), lr=0.1)
    target = [torch.randn_like(m) for m in maps]
    sum((m - y).square().mean() for m, y in zip(out_maps, target)).backward()
    opt.step()
    with torch.no_grad():
        after, _, _ = hi(maps, pts)
    assert all((a - b).abs().max() > 1e-4 for a, b in zip(after, maps))
    # without the switch the same layers are not the identity
    torch.manual_seed(0)
    plain, _, _ = HierarchicalInteraction(tiny_cfg(depth=2, layer_type=layer_type, token_order=order), SIZES)(maps, pts)
    assert all((a - b).abs().max() > 1e-4 for a, b in zip(plain, maps))


# ------------------------------------------------------------------------------------------------ assembled model
@pytest.fixture(scope="module")
def batch():
    return toy_batch()


ABLATIONS = {  # Table 2: (focus, sweep, hts, dlas)
    1: (False, False, True, False), 2: (False, False, False, False), 3: (False, True, True, False),
    4: (True, True, True, False), 5: (True, False, True, False), 6: (True, True, False, True),
    7: (True, True, True, True)}


def _train_step(cfg, batch):
    torch.manual_seed(0)
    model = build_model(cfg)
    out = model(batch)
    losses = model.compute_loss(batch, out)
    assert all(v.dim() == 0 for v in losses.values())
    losses["loss"].backward()
    used = [(n, p) for n, p in model.named_parameters() if p.grad is not None]
    for name, p in used:
        assert torch.isfinite(p.grad).all(), name
    return model, out, losses, dict(used)


@pytest.mark.parametrize("m", sorted(ABLATIONS))
def test_ablation_configs_train_on_the_toy_pair(m, batch):
    focus, sweep, hts, dlas = ABLATIONS[m]
    cfg = toy_named_config(f"ablation-m{m}")
    ic = cfg.interaction
    assert (ic.focus, ic.sweep, ic.hts, cfg.policy.enabled) == (focus, sweep, hts, dlas)
    model, out, losses, used = _train_step(cfg, batch)
    if not (focus or sweep):
        assert model.interaction is None and "level_depths" not in out
        return
    depths = out["level_depths"]
    assert depths.shape == (3,) and depths.dtype == torch.long
    if dlas:
        assert {"policy_loss", "reward", "baseline", "depth_level1"} <= set(losses)
        assert any(n.startswith("interaction.policy.") for n in used)
    else:
        assert depths.tolist() == ([2, 2, 2] if hts else [2, 0, 0])
    # every MLayer that ran got a gradient (Focus' SS2D only through its zero-init gate: zero, but present)
    for k, n in enumerate(depths.tolist()):
        for i in range(n):
            assert any(name.startswith(f"interaction.levels.{k}.{i}.") for name in used), (k, i)


def test_fsi2p_started_from_a_baseline_computes_the_baseline(batch):
    """FS-I2P (M7: Focus, Sweep, HTS, DLAS) with identity_init, started from a baseline's weights (init_strict off):
    the baseline's matches and scores exactly, before any training step; without identity_init it differs."""
    from fsi2p.engine.checkpoint import load_model_state

    torch.manual_seed(0)
    base = build_model(toy_named_config("ablation-m1")).eval()
    with torch.no_grad():
        want = base(batch)
    state = base.state_dict()
    outs = {}
    for identity in (True, False):
        torch.manual_seed(1)
        model = build_model(toy_named_config("ablation-m7", interaction__identity_init=identity)).eval()
        with pytest.raises(FsI2PError, match="missing"):
            load_model_state(model, state)
        new = load_model_state(model, state, allow_missing=True)
        assert new and all(k.startswith("interaction.") for k in new)
        with torch.no_grad():
            for head in model.interaction.policy.heads:  # the policy runs two layers per level (eval: argmax)
                head[-1].bias.copy_(torch.tensor([0, 0, 5.0, 0]))
            outs[identity] = model(batch)
    got = outs[True]
    assert got["level_depths"].tolist() == [2, 2, 2]
    torch.testing.assert_close(got["similarity"], want["similarity"], rtol=0, atol=1e-5)
    assert torch.equal(got["coarse_img_idx"], want["coarse_img_idx"])
    assert torch.equal(got["coarse_pcd_idx"], want["coarse_pcd_idx"])
    torch.testing.assert_close(got["corr_pixels"], want["corr_pixels"])
    torch.testing.assert_close(got["corr_scores"], want["corr_scores"], rtol=0, atol=1e-5)
    assert (outs[False]["similarity"] - want["similarity"]).abs().max() > 1e-3


@pytest.mark.parametrize("layer_type", ["transformer", "swin"])
def test_attention_layer_types_train_on_the_toy_pair(layer_type, batch):
    cfg = toy_named_config("ablation-m4", interaction__layer_type=layer_type)
    _, out, losses, used = _train_step(cfg, batch)
    assert torch.isfinite(losses["loss"]) and out["level_depths"].tolist() == [2, 2, 2]
    assert any(".sweep.mixer.layer." in n for n in used)


def test_paper_configs_load():
    from fsi2p.config import load_config

    for name in ("fsi2p-7scenes", "fsi2p-rgbdv2", "fsi2p-cpu-small"):
        cfg = load_config(name)
        ic, pc = cfg.model.interaction, cfg.model.policy
        assert ic.enabled and ic.focus and ic.sweep and ic.hts and pc.enabled and pc.l_max == 3
        assert ic.window_sizes == (8, 4, 2) and cfg.train.find_unused_parameters
    assert load_config("fsi2p-rgbdv2").model.matching.coarse_topk == 5  # RGB-D V2 matching numbers inherited
    small = load_config("fsi2p-cpu-small").model
    assert (small.interaction.d_state, small.interaction.expand, small.transformer.d_model) == (8, 1.0, 128)


def test_dinov2_needs_local_weights(tmp_path):
    from safetensors.torch import save_file

    from fsi2p.models.dinov2 import load_dinov2_weights

    cfg = toy_named_config("baseline-cpu-small")
    cfg.backbone.image_encoder = "dinov2"
    with pytest.raises(FsI2PError, match="DINOv2 weights not found at None.*no download at run time"):
        build_model(cfg)
    cfg.backbone.dinov2_checkpoint = str(tmp_path / "missing.pth")
    with pytest.raises(FsI2PError, match="missing.pth"):
        build_model(cfg)
    path = tmp_path / "dinov2.safetensors"
    save_file({"pos_embed": torch.zeros(1, 2, 3)}, str(path))
    assert set(load_dinov2_weights(str(path))) == {"pos_embed"}
    cfg.backbone.dinov2_checkpoint = str(path)
    with pytest.raises(FsI2PError, match="not a DINOv2 ViT state dict"):
        build_model(cfg)


def _tiny_dinov2_state(dim: int = 64, depth: int = 2, patch: int = 14, grid: int = 4, registers: int = 0,
                       seed: int = 0) -> dict[str, torch.Tensor]:
    """A random state dict in the official DINOv2 layout (what a real ViT-S/14 file holds, at toy width)."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *shape: torch.randn(*shape, generator=g) * 0.05  # noqa: E731
    st = {"patch_embed.proj.weight": r(dim, 3, patch, patch), "patch_embed.proj.bias": r(dim),
          "cls_token": r(1, 1, dim), "pos_embed": r(1, 1 + grid * grid, dim), "mask_token": r(1, dim),
          "norm.weight": 1 + r(dim), "norm.bias": r(dim)}
    if registers:
        st["register_tokens"] = r(1, registers, dim)
    for i in range(depth):
        p = f"blocks.{i}."
        st.update({p + "norm1.weight": 1 + r(dim), p + "norm1.bias": r(dim), p + "attn.qkv.weight": r(3 * dim, dim),
                   p + "attn.qkv.bias": r(3 * dim), p + "attn.proj.weight": r(dim, dim), p + "attn.proj.bias": r(dim),
                   p + "ls1.gamma": 1 + r(dim), p + "norm2.weight": 1 + r(dim), p + "norm2.bias": r(dim),
                   p + "mlp.fc1.weight": r(4 * dim, dim), p + "mlp.fc1.bias": r(4 * dim),
                   p + "mlp.fc2.weight": r(dim, 4 * dim), p + "mlp.fc2.bias": r(dim), p + "ls2.gamma": 1 + r(dim)})
    return st


def _vit_reference(st: dict[str, torch.Tensor], x: torch.Tensor, heads: int, registers: int = 0) -> torch.Tensor:
    """Direct ViT forward from the state dict with explicit softmax attention (oracle for DinoViT)."""
    import torch.nn.functional as F

    w = st["patch_embed.proj.weight"]
    p, d = w.shape[-1], w.shape[0]
    t = F.conv2d(x, w, st["patch_embed.proj.bias"], stride=p)
    b, _, h, wd = t.shape
    t = torch.cat([st["cls_token"].expand(b, -1, -1), t.flatten(2).transpose(1, 2)], 1) + st["pos_embed"]
    if registers:
        t = torch.cat([t[:, :1], st["register_tokens"].expand(b, -1, -1), t[:, 1:]], 1)
    depth = 1 + max(int(k.split(".")[1]) for k in st if k.startswith("blocks."))
    for i in range(depth):
        q = lambda n: st[f"blocks.{i}.{n}"]  # noqa: E731
        y = F.layer_norm(t, (d,), q("norm1.weight"), q("norm1.bias"), 1e-6)
        qkv = (y @ q("attn.qkv.weight").t() + q("attn.qkv.bias")).view(b, -1, 3, heads, d // heads)
        qq, kk, vv = qkv.unbind(2)
        att = torch.softmax(torch.einsum("bihc,bjhc->bhij", qq, kk) / (d // heads) ** 0.5, -1)
        a = torch.einsum("bhij,bjhc->bihc", att, vv).reshape(b, -1, d)
        t = t + (a @ q("attn.proj.weight").t() + q("attn.proj.bias")) * q("ls1.gamma")
        y = F.layer_norm(t, (d,), q("norm2.weight"), q("norm2.bias"), 1e-6)
        m = F.gelu(y @ q("mlp.fc1.weight").t() + q("mlp.fc1.bias")) @ q("mlp.fc2.weight").t() + q("mlp.fc2.bias")
        t = t + m * q("ls2.gamma")
    t = F.layer_norm(t, (d,), st["norm.weight"], st["norm.bias"], 1e-6)[:, 1 + registers:]
    return t.transpose(1, 2).reshape(b, d, h, wd)


@pytest.mark.parametrize("registers", [0, 4])
def test_dinov2_vit_matches_a_direct_forward(registers):
    from fsi2p.models.dinov2 import vit_from_state

    st = _tiny_dinov2_state(registers=registers)
    vit = vit_from_state(st)
    x = torch.randn(2, 3, 56, 56, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        got = vit(x)
    assert got.shape == (2, 64, 4, 4)
    assert torch.allclose(got, _vit_reference(st, x, heads=1, registers=registers), atol=1e-5)
    with torch.no_grad():  # another grid: the position embedding is resized, tokens follow the grid
        assert vit(torch.randn(1, 3, 42, 70)).shape == (1, 64, 3, 5)


def test_dinov2_encoder_is_frozen_zero_at_init_and_trains_its_projection(tmp_path):
    from safetensors.torch import save_file

    path = tmp_path / "dinov2_vits14.safetensors"
    save_file(_tiny_dinov2_state(), str(path))
    cfg = toy_named_config("baseline-cpu-small")
    torch.manual_seed(0)
    plain = build_model(cfg)
    cfg.backbone.image_encoder = "dinov2"
    cfg.backbone.dinov2_checkpoint = str(path)
    torch.manual_seed(0)
    model = build_model(cfg)
    batch = toy_batch()
    plain.eval(), model.eval()
    with torch.no_grad():  # zero-initialised projection: exactly the ResNet-only model
        a, b = plain(batch), model(batch)
    assert torch.equal(a["img_feats_c"], b["img_feats_c"])
    model.train()
    assert not model.dino.vit.training  # frozen ViT stays in inference mode
    out = model(batch)
    model.compute_loss(batch, out)["loss"].backward()
    assert all(p.grad is None for p in model.dino.vit.parameters())
    assert model.dino.proj.weight.grad is not None and torch.isfinite(model.dino.proj.weight.grad).all()
    assert model.dino.proj.weight.grad.abs().sum() > 0


def test_dinov2_sees_the_absolute_imagenet_normalised_image(tmp_path):
    """The collate removes the image's mean (the baseline's convention) and keeps it in the Batch; the ViT must
    see the absolute image, ImageNet-normalised: channel means (raw - mean_c) / std_c, not (0 - mean_c) / std_c."""
    from safetensors.torch import save_file

    from fsi2p.data.collate import image_tensor
    from fsi2p.models.dinov2 import IMAGENET_MEAN, IMAGENET_STD

    image, mean = image_tensor(np.full((32, 48, 3), 153, np.uint8))  # Y = 0.6 for grey pixels
    assert abs(mean - 0.6) < 1e-6 and image.abs().max() < 1e-6
    path = tmp_path / "dinov2_vits14.safetensors"
    save_file(_tiny_dinov2_state(), str(path))
    cfg = toy_named_config("baseline-cpu-small")
    cfg.backbone.image_encoder = "dinov2"
    cfg.backbone.dinov2_checkpoint = str(path)
    model = build_model(cfg).eval()
    seen = []
    model.dino.vit.register_forward_pre_hook(lambda m, args: seen.append(args[0]))
    batch = toy_batch()
    with torch.no_grad():
        model(batch)
    x = seen[0]
    raw = batch.image + batch.image_mean.view(-1, 1, 1, 1)  # what the ViT input must come from
    assert float(batch.image.mean()) == pytest.approx(0.0, abs=1e-5) and float(batch.image_mean) > 0.05
    for c in range(3):  # interpolation keeps the mean; ImageNet statistics per channel
        expect = (float(raw.mean()) - IMAGENET_MEAN[c]) / IMAGENET_STD[c]
        assert float(x[0, c].mean()) == pytest.approx(expect, abs=2e-3)
