"""Tests of fsi2p.models.matching: mutual top-k, coarse matching rule, fine matching, unique pairs."""

import math

import pytest
import torch
import torch.nn.functional as F

from fsi2p.models import matching as Mt


@pytest.mark.parametrize("k", [1, 3, 7])
@pytest.mark.parametrize("largest", [True, False])
@pytest.mark.parametrize("mutual", [True, False])
def test_mutual_topk_matches_brute_force(k, largest, mutual):
    g = torch.Generator().manual_seed(k * 10 + largest * 2 + mutual)
    for trial in range(3):
        s = torch.rand(9, 6, generator=g, dtype=torch.float64)  # k=7 > 6 columns: clamped
        rm = torch.rand(9, generator=g) < 0.7
        cm = torch.rand(6, generator=g) < 0.7
        thr = [None, 0.5][trial % 2]
        masks = (rm, cm) if trial == 2 else (None, None)
        fast = Mt.mutual_topk_select(s, k, largest, thr, mutual, *masks)
        ref = Mt.mutual_topk_select_ref(s, k, largest, thr, mutual, *masks)
        assert torch.equal(fast[0], ref[0]) and torch.equal(fast[1], ref[1])


def test_mutual_topk_known_case():
    s = torch.tensor([[0.9, 0.1, 0.2], [0.8, 0.7, 0.3], [0.1, 0.2, 0.6]])
    # row top-1: (0,0) (1,0) (2,2); col top-1: (0,0) (1,1) (2,2) -> mutual (0,0), (2,2)
    r, c = Mt.mutual_topk_select(s, 1)
    assert list(zip(r.tolist(), c.tolist())) == [(0, 0), (2, 2)]
    r, c = Mt.mutual_topk_select(s, 1, threshold=0.7)  # strict '>'
    assert list(zip(r.tolist(), c.tolist())) == [(0, 0)]
    # masks are applied after the top-k (reference semantics): masking column 0 does not promote (1,1) for row 1
    r, c = Mt.mutual_topk_select(s, 1, col_masks=torch.tensor([False, True, True]))
    assert list(zip(r.tolist(), c.tolist())) == [(2, 2)]


def test_batch_mutual_topk_matches_brute_force():
    g = torch.Generator().manual_seed(5)
    s = torch.rand(4, 7, 5, generator=g, dtype=torch.float64)
    rm = torch.rand(4, 7, generator=g) < 0.8
    cm = torch.rand(4, 5, generator=g) < 0.8
    for k in (1, 2):
        for thr in (None, 0.4):
            fast = Mt.batch_mutual_topk_select(s, k, True, thr, True, rm, cm)
            ref = Mt.batch_mutual_topk_select_ref(s, k, True, thr, True, rm, cm)
            for a, b in zip(fast, ref):
                assert torch.equal(a, b)
            # batched = per-slice
            for b in range(4):
                r, c = Mt.mutual_topk_select(s[b], k, True, thr, True, rm[b], cm[b])
                sel = fast[0] == b
                assert torch.equal(fast[1][sel], r) and torch.equal(fast[2][sel], c)


def _coarse_feats(dists):
    """pcd_j = e_j; img_i = cos(t) e_i + sin(t) e_{n+i} with |img_i - pcd_i| = dists[i], others at sqrt(2)."""
    n = len(dists)
    pcd = torch.eye(n, 2 * n, dtype=torch.float64)
    img = torch.zeros(n, 2 * n, dtype=torch.float64)
    for i, d in enumerate(dists):
        c = 1.0 - d * d / 2.0
        img[i, i] = c
        img[i, n + i] = math.sqrt(1.0 - c * c)
    return img, pcd


def test_coarse_matching_threshold_rule_both_branches():
    dists = [0.2, 0.1, 0.9, 1.0, 1.2, 1.1]
    img, pcd = _coarse_feats(dists)
    # branch 1: 2 mutual pairs under 0.75 >= n = min(2, 6) -> keep those (row-major order)
    ii, jj, sc = Mt.coarse_matching(img, pcd, num_correspondences=2, k=1, distance_threshold=0.75)
    assert ii.tolist() == [0, 1] and jj.tolist() == [0, 1]
    torch.testing.assert_close(sc, torch.tensor([0.2, 0.1], dtype=torch.float64), atol=1e-6, rtol=0)
    # ... and more than num_correspondences when more are good
    ii, jj, sc = Mt.coarse_matching(img, pcd, num_correspondences=1, k=1, distance_threshold=0.75)
    assert ii.tolist() == [0, 1]
    # branch 2: only 2 under the threshold < n = 4 -> the 4 smallest, increasing distance
    ii, jj, sc = Mt.coarse_matching(img, pcd, num_correspondences=4, k=1, distance_threshold=0.75)
    assert ii.tolist() == [1, 0, 2, 3] and jj.tolist() == [1, 0, 2, 3]
    torch.testing.assert_close(sc, torch.tensor([0.1, 0.2, 0.9, 1.0], dtype=torch.float64), atol=1e-6, rtol=0)
    # n is capped by the number of mutual pairs (6)
    ii, _, _ = Mt.coarse_matching(img, pcd, num_correspondences=96, k=1, distance_threshold=0.75)
    assert ii.tolist() == [1, 0, 2, 3, 5, 4]
    # no threshold: all mutual pairs
    ii, _, _ = Mt.coarse_matching(img, pcd, k=1, distance_threshold=None)
    assert ii.tolist() == list(range(6))


def test_coarse_matching_masks_and_distance_formula():
    dists = [0.2, 0.1, 0.9, 1.0, 1.2, 1.1]
    img, pcd = _coarse_feats(dists)
    img_masks = torch.tensor([True, False, True, True, True, True])
    pcd_masks = torch.tensor([True, True, True, False, True, True])
    ii, jj, sc = Mt.coarse_matching(img, pcd, img_masks, pcd_masks, num_correspondences=3, k=1)
    # valid pairs left: 0 (0.2), 2 (0.9), 4 (1.2), 5 (1.1); only 1 good < n=3 -> 3 smallest, original indices
    assert ii.tolist() == [0, 2, 5] and jj.tolist() == [0, 2, 5]
    d = Mt.feature_distance(img, pcd)
    assert d[0, 1].item() == pytest.approx(math.sqrt(2.0 + 1e-8))
    assert d[1, 1].item() == pytest.approx(math.sqrt(0.01 + 1e-8))


def test_coarse_matching_k3_mutual_pairs_vs_brute_force():
    g = torch.Generator().manual_seed(3)
    img = F.normalize(torch.randn(30, 8, generator=g, dtype=torch.float64), dim=1)
    pcd = F.normalize(torch.randn(20, 8, generator=g, dtype=torch.float64), dim=1)
    ii, jj, sc = Mt.coarse_matching(img, pcd, num_correspondences=1000, k=3, distance_threshold=0.0)
    d = Mt.feature_distance(img, pcd)
    r, c = Mt.mutual_topk_select_ref(d, 3, largest=False)
    order = torch.sort(d[r, c]).indices  # fallback branch: all mutual pairs in increasing distance
    assert torch.equal(ii, r[order]) and torch.equal(jj, c[order])
    torch.testing.assert_close(sc, d[ii, jj])


def test_unique_pairs():
    pix = torch.tensor([5, 2, 5, 2, 0])
    pt = torch.tensor([1, 3, 1, 4, 9])
    sc = torch.tensor([0.5, 0.6, 0.5, 0.7, 0.8])
    up, ut, us = Mt.unique_pairs(pix, pt, 10, sc)
    assert up.tolist() == [0, 2, 2, 5] and ut.tolist() == [9, 3, 4, 1]
    assert us.tolist() == pytest.approx([0.8, 0.6, 0.7, 0.5])


def test_fine_matching_recovers_identical_features():
    g = torch.Generator().manual_seed(7)
    hw, n, c = 40, 12, 64
    img_f = F.normalize(torch.randn(hw, c, generator=g, dtype=torch.float64), dim=1)
    pcd_f = F.normalize(torch.randn(n, c, generator=g, dtype=torch.float64), dim=1)
    truth = {(3, 0), (7, 2), (10, 5), (21, 6), (30, 9), (31, 11)}
    for p, q in truth:
        pcd_f[q] = img_f[p]
    # two patch pairs; pair 2 repeats a pixel/point pair of pair 0 (dedup), padding index n with mask False
    img_patches = torch.tensor([[1, 3, 7, 10, 12], [20, 21, 22, 30, 31], [3, 4, 5, 6, 8]])
    pcd_patches = torch.tensor([[0, 1, 2, 5, n, n], [6, 7, 9, 11, 8, n], [0, 3, 4, n, n, n]])
    pcd_masks = pcd_patches < n
    pix, pt, sc = Mt.fine_matching(img_patches, pcd_patches, pcd_masks, img_f, pcd_f, k=1, threshold=0.75)
    assert set(zip(pix.tolist(), pt.tolist())) == truth
    assert pix.tolist() == sorted(pix.tolist())  # unique and sorted by key
    torch.testing.assert_close(sc, torch.ones_like(sc))
    # chunking over patch pairs gives the same
    out = Mt.fine_matching(img_patches, pcd_patches, pcd_masks, img_f, pcd_f, k=1, max_elements=1)
    assert torch.equal(out[0], pix) and torch.equal(out[1], pt)
    # a threshold above the largest similarity (1, up to rounding) removes everything
    assert Mt.fine_matching(img_patches, pcd_patches, pcd_masks, img_f, pcd_f, threshold=1.001)[0].numel() == 0


def test_fine_matching_matches_reference_pipeline_random():
    g = torch.Generator().manual_seed(11)
    hw, n, c = 50, 30, 4  # low dimension: many similarities above 0.75
    img_f = F.normalize(torch.randn(hw, c, generator=g, dtype=torch.float64), dim=1)
    pcd_f = F.normalize(torch.randn(n, c, generator=g, dtype=torch.float64), dim=1)
    img_patches = torch.randint(0, hw, (4, 6), generator=g)
    pcd_patches = torch.randint(0, n + 1, (4, 5), generator=g)
    pcd_masks = pcd_patches < n
    for k in (1, 2):
        pix, pt, sc = Mt.fine_matching(img_patches, pcd_patches, pcd_masks, img_f, pcd_f, k=k)
        pad = torch.cat([pcd_f, torch.zeros(1, c, dtype=torch.float64)])
        pairs = set()
        for b in range(4):
            sim = 0.5 * (img_f[img_patches[b]] @ pad[pcd_patches[b]].T + 1)
            r, cc = Mt.mutual_topk_select_ref(sim, k, True, 0.75, True, None, pcd_masks[b])
            pairs |= {(int(img_patches[b, i]), int(pcd_patches[b, j])) for i, j in zip(r, cc)}
        assert set(zip(pix.tolist(), pt.tolist())) == pairs and len(pairs) == pix.numel() > 0
        torch.testing.assert_close(sc, (img_f[pix] * pcd_f[pt]).sum(1))
