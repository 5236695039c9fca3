"""Tests of fsi2p.models.losses: circle loss against a written-out formula, coarse and fine losses."""

import math

import pytest
import torch
import torch.nn.functional as F

from fsi2p.models import losses as L

COARSE = dict(pos_margin=0.1, neg_margin=1.4, pos_optimal=0.1, neg_optimal=1.4, log_scale=40.0)
FINE = dict(pos_margin=0.1, neg_margin=1.4, pos_optimal=0.1, neg_optimal=1.4, log_scale=24.0)


def circle_loss_direct(D, P, Q, S, pos_margin, neg_margin, pos_optimal, neg_optimal, log_scale):
    """The §4 formula with explicit loops, Python floats (fp64): every entry of a row/column enters its logsumexp."""
    m, n = len(D), len(D[0])
    wp = [[max(D[i][j] - pos_optimal, 0.0) * S[i][j] if P[i][j] else 0.0 for j in range(n)] for i in range(m)]
    wn = [[max(neg_optimal - D[i][j], 0.0) if Q[i][j] else 0.0 for j in range(n)] for i in range(m)]

    def lse(xs):
        mx = max(xs)
        return mx + math.log(sum(math.exp(x - mx) for x in xs))

    def softplus(x):  # torch's F.softplus (used by the reference): linear above threshold 20
        return x if x > 20.0 else math.log1p(math.exp(x))

    rows, cols = [], []
    for i in range(m):
        if any(P[i]) and any(Q[i]):
            lp = lse([log_scale * (D[i][j] - pos_margin) * wp[i][j] for j in range(n)])
            ln = lse([log_scale * (neg_margin - D[i][j]) * wn[i][j] for j in range(n)])
            rows.append(softplus(lp + ln) / log_scale)
    for j in range(n):
        if any(P[i][j] for i in range(m)) and any(Q[i][j] for i in range(m)):
            lp = lse([log_scale * (D[i][j] - pos_margin) * wp[i][j] for i in range(m)])
            ln = lse([log_scale * (neg_margin - D[i][j]) * wn[i][j] for i in range(m)])
            cols.append(softplus(lp + ln) / log_scale)
    return 0.5 * (sum(rows) / len(rows) + sum(cols) / len(cols))


def _random_case(seed, m=7, n=9):
    g = torch.Generator().manual_seed(seed)
    D = torch.rand(m, n, generator=g, dtype=torch.float64) * 2.0
    P = torch.rand(m, n, generator=g) < 0.25
    Q = (torch.rand(m, n, generator=g) < 0.6) & ~P
    S = torch.rand(m, n, generator=g, dtype=torch.float64)
    return D, P, Q, S


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("params", [COARSE, FINE])
def test_circle_loss_equals_direct_formula(seed, params):
    D, P, Q, S = _random_case(seed)
    got = L.circle_loss(D, P, Q, S, **params).item()
    want = circle_loss_direct(D.tolist(), P.tolist(), Q.tolist(), S.tolist(), **params)
    assert got == pytest.approx(want, rel=1e-13, abs=0)
    got = L.circle_loss(D, P, Q, **params).item()  # no scales
    want = circle_loss_direct(D.tolist(), P.tolist(), Q.tolist(), torch.ones_like(D).tolist(), **params)
    assert got == pytest.approx(want, rel=1e-13, abs=0)


def test_circle_loss_zero_weight_constant_count():
    # 1 row, n columns: one positive already inside pos_optimal and one negative beyond neg_optimal: all weights 0,
    # so each logsumexp is log(n) (every entry adds exp(0)) -> loss_row = softplus(2 log n) / lambda
    # = log(1 + n^2) / lambda
    for n in (2, 5, 11):
        D = torch.full((1, n), 0.7, dtype=torch.float64)
        D[0, 0], D[0, 1] = 0.05, 1.5
        P = torch.zeros(1, n, dtype=torch.bool)
        P[0, 0] = True
        Q = torch.zeros(1, n, dtype=torch.bool)
        Q[0, 1] = True
        # columns: col 0 has only a positive, col 1 only a negative -> no column qualifies (0 contribution)
        got = L.circle_loss(D, P, Q, **COARSE)
        assert got.item() == pytest.approx(0.5 * math.log(1 + n * n) / 40.0, rel=1e-14)
    # a column that is neither positive nor negative still changes the row term (count n) ...
    D, P, Q, S = _random_case(3)
    extra = torch.cat([D, torch.full((D.shape[0], 1), 0.5, dtype=torch.float64)], 1)
    Pe = torch.cat([P, torch.zeros(P.shape[0], 1, dtype=torch.bool)], 1)
    Qe = torch.cat([Q, torch.zeros(Q.shape[0], 1, dtype=torch.bool)], 1)
    Se = torch.cat([S, torch.ones(S.shape[0], 1, dtype=torch.float64)], 1)
    a = L.circle_loss(D, P, Q, S, **COARSE).item()
    b = L.circle_loss(extra, Pe, Qe, Se, **COARSE).item()
    assert b != pytest.approx(a, rel=1e-9)
    assert b == pytest.approx(circle_loss_direct(extra.tolist(), Pe.tolist(), Qe.tolist(), Se.tolist(), **COARSE))


def test_circle_loss_gradient_uses_detached_weights():
    D, P, Q, S = _random_case(4)
    D1 = D.clone().requires_grad_(True)
    L.circle_loss(D1, P, Q, S, **COARSE).backward()
    # finite difference of the loss with the weights frozen at D
    wp = torch.where(P, (D - 0.1).clamp(min=0) * S, torch.zeros_like(D))
    wn = torch.where(Q, (1.4 - D).clamp(min=0), torch.zeros_like(D))
    rows = P.any(1) & Q.any(1)
    cols = P.any(0) & Q.any(0)

    def frozen(x):
        lp, ln = 40 * (x - 0.1) * wp, 40 * (1.4 - x) * wn
        r = F.softplus(torch.logsumexp(lp, 1) + torch.logsumexp(ln, 1)) / 40
        c = F.softplus(torch.logsumexp(lp, 0) + torch.logsumexp(ln, 0)) / 40
        return 0.5 * (r[rows].mean() + c[cols].mean())

    D2 = D.clone().requires_grad_(True)
    frozen(D2).backward()
    torch.testing.assert_close(D1.grad, D2.grad, atol=1e-14, rtol=0)
    assert D1.grad.abs().sum() > 0


def test_circle_loss_empty_sides_give_zero_not_nan():
    D = torch.rand(3, 4, dtype=torch.float64, requires_grad=True)
    P = torch.zeros(3, 4, dtype=torch.bool)
    loss = L.circle_loss(D, P, ~P, **COARSE)
    assert loss.item() == 0.0
    loss.backward()
    assert torch.all(D.grad == 0)


def _unit_feats(seed, m, n, d=6):
    g = torch.Generator().manual_seed(seed)
    return (
        F.normalize(torch.randn(m, d, generator=g, dtype=torch.float64), dim=1),
        F.normalize(torch.randn(n, d, generator=g, dtype=torch.float64), dim=1),
    )


def test_coarse_loss_reference_overlap_bug_flag():
    img, pcd = _unit_feats(0, 5, 4)
    gi = torch.tensor([0, 0, 1, 2, 3])
    gp = torch.tensor([0, 1, 1, 2, 3])
    ri = torch.tensor([0.5, 0.1, 0.35, 0.25, 0.9], dtype=torch.float64)
    rp = torch.tensor([0.6, 0.9, 0.8, 0.25, 0.15], dtype=torch.float64)
    # min: .5 .1 .35 .25 .15 ; max: .6 .9 .8 .25 .9
    D = torch.sqrt((2 - 2 * img @ pcd.T).clamp(min=0) + 1e-8)
    min_ov = torch.zeros(5, 4, dtype=torch.float64)
    min_ov[gi, gp] = torch.minimum(ri, rp)
    P = torch.zeros(5, 4, dtype=torch.bool)
    P[0, 0] = P[1, 1] = True  # min > 0.3
    S = torch.sqrt(min_ov * P)
    Q_paper = torch.ones(5, 4, dtype=torch.bool)
    Q_paper[gi, gp] = False  # every GT pair has max overlap >= 0.2
    Q_bug = Q_paper.clone()
    Q_bug[0, 1] = Q_bug[3, 3] = True  # min overlap < 0.2
    got_paper = L.coarse_loss(img, pcd, gi, gp, ri, rp)
    got_bug = L.coarse_loss(img, pcd, gi, gp, ri, rp, reference_overlap_bug=True)
    want_paper = circle_loss_direct(D.tolist(), P.tolist(), Q_paper.tolist(), S.tolist(), **COARSE)
    want_bug = circle_loss_direct(D.tolist(), P.tolist(), Q_bug.tolist(), S.tolist(), **COARSE)
    assert got_paper.item() == pytest.approx(want_paper, rel=1e-12)
    assert got_bug.item() == pytest.approx(want_bug, rel=1e-12)
    assert abs(got_paper.item() - got_bug.item()) > 1e-4  # (0, 1) is a negative of anchor row 0 only with the bug


def _fine_scene(seed, h=8, w=12, n=40):
    """A plane z=2 at 0.05 m per pixel; n distinct pixels, each with a point near its back-projection (GT pair).

    Neighbouring pixels are 0.05 m apart: neither positive (< 0.0375) nor negative (> 0.1), so all three cases occur.
    """
    g = torch.Generator().manual_seed(seed)
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    z = torch.full_like(u, 2.0)
    img_points = torch.stack([(u - 5.5) * z / 40, (v - 3.5) * z / 40, z], -1)  # (H, W, 3)
    flat = torch.randperm(h * w, generator=g)[:n]
    corr_pixels = torch.stack([flat % w, flat // w], -1)  # (u, v)
    pts = img_points.reshape(-1, 3)[flat] + 0.01 * torch.randn(n, 3, generator=g, dtype=torch.float64)
    pix = pts[:, :2] / pts[:, 2:] * 40 + torch.tensor([5.5, 3.5], dtype=torch.float64)
    perm = torch.randperm(n, generator=g)  # the cloud's order differs from the GT list's
    pts_cloud, pix_cloud = torch.empty_like(pts), torch.empty_like(pix)
    pts_cloud[perm], pix_cloud[perm] = pts, pix
    return img_points, pts_cloud, pix_cloud, corr_pixels, perm


def _fine_direct(img_f, pcd_f, img_points, pts, pix, cpix, cidx):
    w = img_points.shape[1]
    flat = cpix[:, 1] * w + cpix[:, 0]
    ip = img_points.reshape(-1, 3)[flat]
    d3 = torch.cdist(ip, pts[cidx])
    d2 = torch.cdist(cpix.double(), pix[cidx])
    P = (d3 < 0.0375) & (d2 < 8)
    Q = (d3 > 0.1) | (d2 > 12)
    fi, fp = img_f[flat], pcd_f[cidx]
    D = ((fi[:, None] - fp[None]) ** 2).sum(-1)
    loss = circle_loss_direct(D.tolist(), P.tolist(), Q.tolist(), torch.ones_like(D).tolist(), **FINE)
    nn = D.argmin(1)
    recall = P[torch.arange(len(nn)), nn].sum().item() / (P.any(1).sum().item() + 1e-12)
    return loss, recall


def test_fine_loss_matches_direct_formula_and_recall():
    img_points, pts, pix, cpix, cidx = _fine_scene(0)
    h, w = img_points.shape[:2]
    g = torch.Generator().manual_seed(1)
    img_f = F.normalize(torch.randn(h * w, 8, generator=g, dtype=torch.float64), dim=1)
    pcd_f = F.normalize(torch.randn(pts.shape[0], 8, generator=g, dtype=torch.float64), dim=1)
    loss, recall = L.fine_loss(img_f, pcd_f, cpix, cidx, img_points, pts, pix)
    want_loss, want_recall = _fine_direct(img_f, pcd_f, img_points, pts, pix, cpix, cidx)
    assert loss.item() == pytest.approx(want_loss, rel=1e-12)
    assert recall.item() == pytest.approx(want_recall, rel=1e-12)
    # flat img_points with explicit width give the same
    loss2, _ = L.fine_loss(img_f, pcd_f, cpix, cidx, img_points.reshape(-1, 3), pts, pix, image_width=w)
    assert loss2.item() == pytest.approx(loss.item(), rel=1e-15)
    # features equal on the GT pairs: each row's nearest feature is its own (positive) point -> recall 1
    flat = cpix[:, 1] * w + cpix[:, 0]
    pcd_same = torch.empty_like(pcd_f)
    pcd_same[cidx] = img_f[flat]
    _, recall = L.fine_loss(img_f, pcd_same, cpix, cidx, img_points, pts, pix)
    assert recall.item() == pytest.approx(1.0)
    # the loss has gradients for both feature sets
    a, b = img_f.clone().requires_grad_(True), pcd_f.clone().requires_grad_(True)
    L.fine_loss(a, b, cpix, cidx, img_points, pts, pix)[0].backward()
    assert a.grad.abs().sum() > 0 and b.grad.abs().sum() > 0


def _sampled_scene():
    """A 60-correspondence fine scene with random unit features (seed 5): the sampling tests' input."""
    img_points, pts, pix, cpix, cidx = _fine_scene(2, n=60)
    h, w = img_points.shape[:2]
    g = torch.Generator().manual_seed(5)
    img_f = F.normalize(torch.randn(h * w, 8, generator=g, dtype=torch.float64), dim=1)
    pcd_f = F.normalize(torch.randn(60, 8, generator=g, dtype=torch.float64), dim=1)
    return img_points, pts, pix, cpix, cidx, img_f, pcd_f


def test_fine_loss_sampling_uses_generator_without_replacement():
    img_points, pts, pix, cpix, cidx, img_f, pcd_f = _sampled_scene()
    got, _ = L.fine_loss(img_f, pcd_f, cpix, cidx, img_points, pts, pix, max_samples=25,
                         generator=torch.Generator().manual_seed(9))
    sel = torch.randperm(60, generator=torch.Generator().manual_seed(9))[:25]
    assert torch.unique(sel).numel() == 25
    want, _ = _fine_direct(img_f, pcd_f, img_points, pts, pix, cpix[sel], cidx[sel])
    assert got.item() == pytest.approx(want, rel=1e-12)
    # same seed -> same loss; all samples when under the cap
    again, _ = L.fine_loss(img_f, pcd_f, cpix, cidx, img_points, pts, pix, max_samples=25,
                           generator=torch.Generator().manual_seed(9))
    assert again.item() == got.item()
    full, _ = L.fine_loss(img_f, pcd_f, cpix, cidx, img_points, pts, pix, max_samples=256)
    assert full.item() == pytest.approx(_fine_direct(img_f, pcd_f, img_points, pts, pix, cpix, cidx)[0], rel=1e-12)




def test_sample_correspondences_is_the_reference_draw():
    # exactly randperm(C)[:max_samples] under the same generator state; under the cap: everything (None)
    got = L.sample_correspondences(300, 40, torch.Generator().manual_seed(7))
    assert torch.equal(got, torch.randperm(300, generator=torch.Generator().manual_seed(7))[:40])
    assert L.sample_correspondences(300, 300) is None
