"""Tests of fsi2p.models.patches: camera ops, point/image patches, bilateral-overlap ground truth."""

import numpy as np
import pytest
import torch

from fsi2p.errors import FsI2PError
from fsi2p.geometry import camera
from fsi2p.models import patches as P
from fsi2p.models.layers import gather_padded


def _K(fx=50.0, fy=55.0, cx=15.5, cy=11.5):
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


# --------------------------------------------------------------------------------------------------- camera


def test_back_project_matches_numpy_and_render_inverts_it():
    g = torch.Generator().manual_seed(0)
    h, w = 24, 32
    depth = torch.rand(h, w, generator=g, dtype=torch.float64) * 8.0
    depth[3, 5] = 0.0
    depth[7, 9] = float("nan")
    K = _K()
    pts, mask = camera.back_project(depth, K, depth_limit=6.0)
    assert pts.shape == (h, w, 3) and mask.shape == (h, w)
    ref_pts, ref_mask = camera.back_project(depth.numpy(), K.numpy(), depth_limit=6.0)
    assert np.array_equal(mask.numpy(), ref_mask)
    np.testing.assert_allclose(pts.numpy(), ref_pts, atol=1e-5)
    # depths beyond the limit are invalid and zeroed
    assert not mask[depth > 6.0].any() and torch.all(pts[~mask] == 0)
    # render(back_project(pixel)) = pixel (u, v) for valid pixels; grid[v, u] = (u, v)
    uv = P.render(pts[mask], K)
    grid = P.pixel_grid(h, w, dtype=torch.float64)
    assert grid[2, 7].tolist() == [7.0, 2.0]
    torch.testing.assert_close(uv, grid[mask], atol=1e-9, rtol=0)


def test_render_clamps_z():
    K = _K()
    uv = P.render(torch.tensor([[1.0, 2.0, 0.0], [1.0, 2.0, 2.0]], dtype=torch.float64), K)
    assert uv[0, 0] == pytest.approx(50.0 * 1.0 / 1e-8 + 15.5)
    assert uv[1].tolist() == pytest.approx([50 * 0.5 + 15.5, 55 * 1.0 + 11.5])


# --------------------------------------------------------------------------------------------------- patchify


def test_patchify_exact_indices_tiny_image():
    # 8x12 image, 2x3 grid -> 4x4 patches, stride 2 -> offsets {0, 2} in both directions
    idx = P.patchify(8, 12, 2, 3, stride=2)
    expected = [
        [0, 2, 24, 26],  # patch (0, 0): (v, u) = (0,0) (0,2) (2,0) (2,2)
        [4, 6, 28, 30],  # patch (0, 1): u + 4
        [8, 10, 32, 34],  # patch (0, 2): u + 8
        [48, 50, 72, 74],  # patch (1, 0): v + 4
        [52, 54, 76, 78],
        [56, 58, 80, 82],
    ]
    assert idx.tolist() == expected
    # stride 1 is the full patch, row-major
    assert P.patchify(4, 4, 2, 2, stride=1).tolist() == [[0, 1, 4, 5], [2, 3, 6, 7], [8, 9, 12, 13], [10, 11, 14, 15]]


def test_patchify_paper_sizes_and_errors():
    for (gh, gw), size in [((24, 32), 100), ((12, 16), 400), ((6, 8), 1600)]:
        idx = P.patchify(480, 640, gh, gw, stride=2)
        assert idx.shape == (gh * gw, size)
        assert torch.unique(idx).numel() == idx.numel()  # disjoint patches
        u, v = idx % 640, idx // 640
        assert torch.all(u % 2 == 0) and torch.all(v % 2 == 0)
        # every patch is compact: spans 640/gw - 2 pixels in u
        assert torch.all(u.max(1).values - u.min(1).values == 640 // gw - 2)
    with pytest.raises(FsI2PError, match="not divisible"):
        P.patchify(470, 640, 24, 32)
    with pytest.raises(FsI2PError):
        P.patchify(480, 640, 24, 32, stride=0)


# --------------------------------------------------------------------------------------------------- partition


@pytest.mark.parametrize("limit", [None, 4, 128])
def test_point_to_node_partition_matches_brute_force(limit):
    g = torch.Generator().manual_seed(1)
    pts = torch.rand(300, 3, generator=g, dtype=torch.float64)
    nodes = torch.rand(17, 3, generator=g, dtype=torch.float64)
    fast = P.point_to_node_partition(pts, nodes, point_limit=limit, max_elements=100)  # forces many chunks
    ref = P.point_to_node_partition_ref(pts, nodes, point_limit=limit)
    for a, b in zip(fast, ref):
        assert torch.equal(a, b)
    idx, msk, node_masks = fast
    if limit is None:
        # every point appears exactly once
        assert sorted(idx[msk].tolist()) == list(range(300))
    else:
        assert idx.shape[1] == min(limit, idx.shape[1])
    assert torch.all(idx[~msk] == 300)


def test_point_to_node_partition_node_masks():
    # node 0 owns 6 points, node 1 owns 5, node 2 none -> masks [True, False, False] (size > 5)
    pts = torch.cat([torch.zeros(6, 3) + 0.01 * torch.arange(6)[:, None], torch.ones(5, 3) * 10])
    nodes = torch.tensor([[0.0, 0, 0], [10.0, 10, 10], [-50.0, 0, 0]])
    idx, msk, node_masks = P.point_to_node_partition(pts, nodes, point_limit=128)
    assert node_masks.tolist() == [True, False, False]
    assert idx.shape == (3, 6)
    assert idx[0].tolist() == [0, 1, 2, 3, 4, 5]  # nearest first
    assert idx[1].tolist() == [6, 7, 8, 9, 10, 11] and msk[1].tolist() == [True] * 5 + [False]
    assert not msk[2].any()


# ------------------------------------------------------------------------------------------ node correspondences


def _random_scene(seed):
    """A bumpy surface seen by a 24x32 camera, a noisy partial cloud of it, patches at two image levels."""
    g = torch.Generator().manual_seed(seed)
    h, w = 24, 32
    K = _K(fx=30.0, fy=30.0)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    depth = 2.0 + 0.3 * torch.sin(u / 5.0) + 0.2 * torch.cos(v / 4.0)
    depth[torch.rand(h, w, generator=g) < 0.15] = 0.0  # holes
    img_points, img_masks = camera.back_project(depth, K)
    # cloud: samples of a slightly larger region of the same surface, in the camera frame, jittered
    su = torch.rand(600, generator=g, dtype=torch.float64) * 40 - 4
    sv = torch.rand(600, generator=g, dtype=torch.float64) * 30 - 3
    sz = 2.0 + 0.3 * torch.sin(su / 5.0) + 0.2 * torch.cos(sv / 4.0)
    pts = torch.stack([(su - K[0, 2]) * sz / K[0, 0], (sv - K[1, 2]) * sz / K[1, 1], sz], -1)
    pts = pts + 0.01 * torch.randn(pts.shape, generator=g, dtype=torch.float64)
    nodes = pts[torch.randperm(600, generator=g)[:25]]
    knn_idx, knn_msk, node_msk = P.point_to_node_partition(pts, nodes, point_limit=32)
    pcd_pix = P.render(pts, K)
    pcd = (gather_padded(pts, knn_idx, 1e10), gather_padded(pcd_pix, knn_idx, 1e10), knn_msk, node_msk)
    grid = P.pixel_grid(h, w, dtype=torch.float64)
    levels = []
    for gh, gw, stride in [(4, 4, 2), (2, 2, 2)]:
        pidx = P.patchify(h, w, gh, gw, stride=stride)
        levels.append(P.gather_image_patches(img_points, grid, img_masks, pidx))
    return levels, pcd


@pytest.mark.parametrize("seed", [0, 1])
def test_node_correspondences_match_loop_reference(seed):
    levels, (pp, px, pm, pnm) = _random_scene(seed)
    total = 0
    for ip, ix, im, inm in levels:
        ref = P.node_correspondences_ref(ip, ix, im, pp, px, pm, inm, pnm, r3d=0.05, r2d=3.0)
        # small max_elements: several chunks of candidates
        fast = P.node_correspondences(ip, ix, im, pp, px, pm, inm, pnm, r3d=0.05, r2d=3.0, max_elements=3000)
        assert torch.equal(fast[0], ref[0]) and torch.equal(fast[1], ref[1])
        torch.testing.assert_close(fast[2], ref[2], atol=1e-12, rtol=0)
        torch.testing.assert_close(fast[3], ref[3], atol=1e-12, rtol=0)
        total += fast[0].numel()
        assert torch.all((fast[2] > 0) & (fast[2] <= 1) & (fast[3] > 0) & (fast[3] <= 1))
    assert total > 5  # the scene really has overlapping patches


def test_candidate_pixel_box_prune_is_exact_and_prunes(monkeypatch):
    """The pixel-box test drops sphere candidates and the result equals the unpruned run's (the loop reference is
    compared in test_node_correspondences_match_loop_reference)."""
    levels, (pp, px, pm, pnm) = _random_scene(0)
    ip, ix, im, inm = levels[0]
    pruned = P._candidate_pairs(ip, ix, im, pp, px, pm, inm, pnm, 0.05, 3.0)[0].numel()
    fast = P.node_correspondences(ip, ix, im, pp, px, pm, inm, pnm, r3d=0.05, r2d=3.0)

    def everything(pix, masks):  # boxes spanning the whole plane: the sphere test alone
        return torch.full_like(pix[:, 0], -float("inf")), torch.full_like(pix[:, 0], float("inf"))

    monkeypatch.setattr(P, "_pixel_boxes", everything)
    spheres = P._candidate_pairs(ip, ix, im, pp, px, pm, inm, pnm, 0.05, 3.0)[0].numel()
    slow = P.node_correspondences(ip, ix, im, pp, px, pm, inm, pnm, r3d=0.05, r2d=3.0)
    assert pruned < spheres
    assert fast[0].numel() > 0 and all(torch.equal(a, b) for a, b in zip(fast, slow))


def _plane_case(hole_rows: int = 0, pixel_shift: float = 0.0):
    """One 10x20 image patch of a plane z=2 (0.1 m per pixel); one point patch covering u in [10, 30)."""
    h, w = 10, 20
    K = torch.tensor([[20.0, 0, 0], [0, 20.0, 0], [0, 0, 1]], dtype=torch.float64)
    depth = torch.full((h, w), 2.0, dtype=torch.float64)
    depth[:hole_rows] = 0.0
    img_points, img_masks = camera.back_project(depth, K)
    grid = P.pixel_grid(h, w, dtype=torch.float64)
    pidx = P.patchify(h, w, 1, 1, stride=1)
    ip, ix, im, inm = P.gather_image_patches(img_points, grid, img_masks, pidx)
    f64 = torch.float64
    v, u = torch.meshgrid(torch.arange(h, dtype=f64), torch.arange(10, 30, dtype=f64), indexing="ij")
    pts = torch.stack([u * 2.0 / 20.0, v * 2.0 / 20.0, torch.full_like(u, 2.0)], -1).reshape(-1, 3)
    pix = P.render(pts, K) + pixel_shift
    pcd = (pts[None], pix[None], torch.ones(1, pts.shape[0], dtype=torch.bool), torch.ones(1, dtype=torch.bool))
    return (ip, ix, im, inm), pcd


def test_node_correspondences_known_half_overlap():
    img, pcd = _plane_case()
    for fn in (P.node_correspondences, P.node_correspondences_ref):
        ii, jj, ri, rp = fn(*img[:3], *pcd[:3], img[3], pcd[3])
        assert ii.tolist() == [0] and jj.tolist() == [0]
        assert ri.item() == pytest.approx(0.5) and rp.item() == pytest.approx(0.5)


def test_node_correspondences_depth_holes_and_2d_radius():
    # top 5 rows without depth: image side 50 of 100 valid pixels overlap; point side only the 50 points below
    img, pcd = _plane_case(hole_rows=5)
    ii, jj, ri, rp = P.node_correspondences(*img[:3], *pcd[:3], img[3], pcd[3])
    assert ri.item() == pytest.approx(0.5) and rp.item() == pytest.approx(0.25)
    assert P.node_correspondences_ref(*img[:3], *pcd[:3], img[3], pcd[3])[3].item() == pytest.approx(0.25)
    # projections shifted by 9 px: 3D agrees but the 2D test fails -> no correspondence
    img, pcd = _plane_case(pixel_shift=9.0)
    assert P.node_correspondences(*img[:3], *pcd[:3], img[3], pcd[3])[0].numel() == 0
    # shifted by 5 px (< 8): still the same ratios
    img, pcd = _plane_case(pixel_shift=5.0)
    ri, rp = P.node_correspondences(*img[:3], *pcd[:3], img[3], pcd[3])[2:]
    assert ri.item() == pytest.approx(0.5) and rp.item() == pytest.approx(0.5)
