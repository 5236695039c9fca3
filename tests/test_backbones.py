"""Image and point backbones: shapes, widths, paper-size parameter counts and gradients."""

from __future__ import annotations

import pytest
import torch

from fsi2p.models.image_backbone import ImageBackbone
from fsi2p.models.layers import BasicBlock, ConvBlock, count_parameters
from fsi2p.models.point_backbone import PointBackbone

# --- a small synthetic pyramid (simple voxel-mean subsampling + brute-force radius search) -----------------------


def grid_subsample(points: torch.Tensor, voxel: float) -> torch.Tensor:
    """Mean of the points in each voxel (origin floor(min / voxel) * voxel), sorted by voxel key."""
    origin = torch.floor(points.min(0).values / voxel) * voxel
    keys = torch.floor((points - origin) / voxel).long()
    _, inverse = torch.unique(keys, dim=0, return_inverse=True)
    sums = torch.zeros(int(inverse.max()) + 1, 3, dtype=points.dtype).index_add_(0, inverse, points)
    counts = torch.bincount(inverse).to(points.dtype)
    return sums / counts[:, None]


def radius_search(q: torch.Tensor, s: torch.Tensor, radius: float, limit: int) -> torch.Tensor:
    """(M, limit) neighbours in s, nearest first, strict d < r, padded with len(s)."""
    d2 = torch.cdist(q.double(), s.double()) ** 2
    d2 = torch.where(d2 < radius ** 2, d2, torch.full_like(d2, float("inf")))
    k = min(limit, s.shape[0])
    dist, order = torch.topk(d2, k, dim=1, largest=False)
    out = torch.where(dist.isfinite(), order, torch.full_like(order, s.shape[0]))
    if k < limit:
        out = torch.cat([out, out.new_full((q.shape[0], limit - k), s.shape[0])], dim=1)
    return out


def build_pyramid(points: torch.Tensor, num_stages: int = 4, voxel: float = 0.025, radius: float = 0.0625,
                  limits: tuple[int, ...] = (16, 16, 16, 16)):
    pts = [points]
    vs = voxel
    for _ in range(1, num_stages):
        vs *= 2
        pts.append(grid_subsample(pts[-1], vs))
    neighbors, subsampling, upsampling = [], [], []
    r = radius
    for i in range(num_stages):
        neighbors.append(radius_search(pts[i], pts[i], r, limits[i]))
        if i < num_stages - 1:
            subsampling.append(radius_search(pts[i + 1], pts[i], r, limits[i]))
            upsampling.append(radius_search(pts[i], pts[i + 1], 2 * r, limits[i + 1]))
        r *= 2
    return pts, neighbors, subsampling, upsampling


def synthetic_cloud(n: int, seed: int = 0) -> torch.Tensor:
    """Points on two orthogonal 1.2 m planes (a wall and a floor), float32 metres."""
    g = torch.Generator().manual_seed(seed)
    a = torch.rand(n // 2, 2, generator=g) * 1.2
    b = torch.rand(n - n // 2, 2, generator=g) * 1.2
    wall = torch.stack([a[:, 0], a[:, 1], torch.zeros(n // 2)], 1)
    floor = torch.stack([b[:, 0], torch.zeros(n - n // 2), b[:, 1]], 1)
    return torch.cat([wall, floor]) + torch.randn(n, 3, generator=g) * 0.002


def assert_finite_grads(module: torch.nn.Module) -> None:
    for name, p in module.named_parameters():
        assert p.grad is not None, f"{name} got no gradient"
        assert torch.isfinite(p.grad).all(), f"{name} has a non-finite gradient"


# --- parameter counts by formula (independent of the module code) -------------------------------------------------

def conv_params(cin: int, cout: int, k: int, gn: bool) -> int:
    return cin * cout * k * k + cout + (2 * cout if gn else 0)


def basic_params(cin: int, cout: int, stride: int) -> int:
    n = conv_params(cin, cout, 3, True) + conv_params(cout, cout, 3, True)
    return n + (conv_params(cin, cout, 3, True) if stride != 1 else 0)


def image_backbone_params(cin: int, b: int, out: int) -> int:
    n = conv_params(cin, b, 7, True)
    n += 2 * basic_params(b, b, 1)
    n += basic_params(b, 2 * b, 2) + basic_params(2 * b, 2 * b, 1)
    n += basic_params(2 * b, 4 * b, 2) + basic_params(4 * b, 4 * b, 1)
    n += conv_params(4 * b, 4 * b, 1, False)
    n += conv_params(2 * b, 4 * b, 1, False) + conv_params(4 * b, 4 * b, 3, True) + conv_params(4 * b, 2 * b, 3, False)
    n += conv_params(b, 2 * b, 1, False) + conv_params(2 * b, 2 * b, 3, True) + conv_params(2 * b, b, 3, False)
    n += conv_params(b, b, 1, False) + conv_params(b, b, 3, True) + conv_params(b, b, 3, False)
    return n + conv_params(b, out, 1, False)


def unary_params(cin: int, cout: int) -> int:
    return cin * cout + cout + 2 * cout


def kpconv_block_params(cin: int, cout: int, k: int = 15) -> int:
    return k * cin * cout + cout + 2 * cout


def kpres_params(cin: int, cout: int) -> int:
    mid = cout // 4
    n = unary_params(cin, mid) + kpconv_block_params(mid, mid) + unary_params(mid, cout)
    return n + (unary_params(cin, cout) if cin != cout else 0)


def point_backbone_params(cin: int, c: int, out: int) -> int:
    n = kpconv_block_params(cin, c) + kpres_params(c, 2 * c)
    for w in (2 * c, 4 * c, 8 * c):
        n += kpres_params(w, w) + kpres_params(w, 2 * w) + kpres_params(2 * w, 2 * w)
    n += unary_params(24 * c, 8 * c) + unary_params(12 * c, 4 * c) + unary_params(6 * c, 2 * c)
    return n + 2 * c * out + out


# --- image backbone ---------------------------------------------------------------------------------------------

def test_image_backbone_shapes_at_96x128():
    torch.manual_seed(0)
    net = ImageBackbone(in_channels=1, base_channels=32, out_channels=64)
    with torch.no_grad():
        feats = net(torch.randn(1, 1, 96, 128))
    assert [tuple(f.shape) for f in feats] == [(1, 64, 96, 128), (1, 32, 48, 64), (1, 64, 24, 32), (1, 128, 12, 16)]
    assert all(torch.isfinite(f).all() for f in feats)


def test_image_backbone_odd_sizes_and_rgb():
    torch.manual_seed(0)
    net = ImageBackbone(in_channels=3, base_channels=16, out_channels=8)
    with torch.no_grad():
        feats = net(torch.randn(1, 3, 50, 70))
    assert [tuple(f.shape[-2:]) for f in feats] == [(50, 70), (25, 35), (13, 18), (7, 9)]


def test_image_backbone_paper_size_parameter_count():
    net = ImageBackbone(1, 128, 128)
    n = count_parameters(net)
    assert n == image_backbone_params(1, 128, 128)
    print(f"ImageBackbone(1, 128, 128) parameters: {n}")
    # widths and norms as the spec's table: GN on 3x3 convs, none on the 1x1 decoder convs
    assert net.encoder1.conv.kernel_size == (7, 7) and net.encoder1.conv.stride == (2, 2)
    assert net.encoder1.norm.num_groups == 16 and net.encoder4[0].conv1.norm.num_groups == 32
    assert isinstance(net.decoder4_1.norm, torch.nn.Identity) and isinstance(net.decoder3_2[1].norm, torch.nn.Identity)
    assert net.encoder2[0].identity.__class__ is torch.nn.Identity
    assert isinstance(net.encoder3[0].identity, ConvBlock) and net.encoder3[0].identity.conv.stride == (2, 2)
    assert net.encoder1.act.negative_slope == 0.2 and net.encoder1.conv.bias is not None


def test_image_backbone_gradients_finite():
    torch.manual_seed(1)
    net = ImageBackbone(1, 16, 16)
    feats = net(torch.randn(1, 1, 32, 48))
    sum(f.square().mean() for f in feats).backward()
    assert_finite_grads(net)


def test_basic_block_rules():
    with pytest.raises(ValueError):
        BasicBlock(16, 32, stride=1)
    torch.manual_seed(0)
    block = BasicBlock(16, 32, stride=2)
    x = torch.randn(1, 16, 9, 12)
    y = block(x)
    assert y.shape == (1, 32, 5, 6)
    with torch.no_grad():  # output = LReLU(residual + identity)
        expect = torch.nn.functional.leaky_relu(block.conv2(block.conv1(x)) + block.identity(x), 0.2)
    assert torch.allclose(y, expect)


# --- point backbone ---------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def pyramid():
    return build_pyramid(synthetic_cloud(1500))


def test_point_backbone_shapes_on_synthetic_pyramid(pyramid):
    pts, nbr, sub, up = pyramid
    sizes = [p.shape[0] for p in pts]
    assert sizes[0] > sizes[1] > sizes[2] > sizes[3] > 1
    torch.manual_seed(0)
    net = PointBackbone(in_channels=1, init_channels=32, out_channels=64)
    with torch.no_grad():
        out = net(torch.ones(sizes[0], 1), pts, nbr, sub, up)
    assert [tuple(o.shape) for o in out] == [(sizes[0], 64), (sizes[1], 128), (sizes[2], 256), (sizes[3], 512)]
    assert all(torch.isfinite(o).all() for o in out)
    with pytest.raises(ValueError):
        net(torch.ones(sizes[0], 2), pts, nbr, sub, up)
    with pytest.raises(ValueError):
        net(torch.ones(sizes[0], 1), pts[:3], nbr[:3], sub[:2], up[:2])


def test_point_backbone_block_table_and_paper_parameter_count():
    net = PointBackbone(1, 64, 128, 15, 0.0625, 0.05, 4)
    n = count_parameters(net)
    assert n == point_backbone_params(1, 64, 128)
    print(f"PointBackbone(1, 64, 128) parameters: {n}")
    table = {  # block: (in, out, radius, sigma, strided)
        "encoder1_2": (64, 128, 0.0625, 0.05, False), "encoder2_1": (128, 128, 0.0625, 0.05, True),
        "encoder2_2": (128, 256, 0.125, 0.1, False), "encoder2_3": (256, 256, 0.125, 0.1, False),
        "encoder3_1": (256, 256, 0.125, 0.1, True), "encoder3_2": (256, 512, 0.25, 0.2, False),
        "encoder3_3": (512, 512, 0.25, 0.2, False), "encoder4_1": (512, 512, 0.25, 0.2, True),
        "encoder4_2": (512, 1024, 0.5, 0.4, False), "encoder4_3": (1024, 1024, 0.5, 0.4, False),
    }
    for name, (cin, cout, r, s, strided) in table.items():
        block = getattr(net, name)
        assert (block.in_channels, block.out_channels, block.strided) == (cin, cout, strided), name
        assert (block.conv.conv.radius, block.conv.conv.sigma) == (r, s), name
        assert block.conv.conv.kernel_points.norm(dim=1).max() < 0.7 * r, name  # scaled by the block's radius
    assert (net.encoder1_1.conv.in_channels, net.encoder1_1.conv.out_channels) == (1, 64)
    assert net.decoder3.mlp.in_features == 1536 and net.decoder3.mlp.out_features == 512
    assert net.decoder2.mlp.in_features == 768 and net.decoder1.mlp.in_features == 384
    assert net.out_proj.in_features == 128 and net.out_proj.out_features == 128


def test_point_backbone_gradients_finite_and_three_stages(pyramid):
    pts, nbr, sub, up = pyramid
    torch.manual_seed(2)
    net = PointBackbone(1, 16, 32)
    out = net(torch.ones(pts[0].shape[0], 1), pts, nbr, sub, up)
    sum(o.square().mean() for o in out).backward()
    assert_finite_grads(net)
    net3 = PointBackbone(1, 16, 32, num_stages=3)
    with torch.no_grad():
        out3 = net3(torch.ones(pts[0].shape[0], 1), pts, nbr, sub, up)
    assert [o.shape[1] for o in out3] == [32, 64, 128] and out3[-1].shape[0] == pts[2].shape[0]
