"""Selective scan backends against the oracle, and the Mamba / SS2D / VSS blocks (toy sizes)."""

from __future__ import annotations

import math

import pytest
import torch

from fsi2p.errors import FsI2PError
from fsi2p.models.ssm import (
    SS2D,
    MambaBlock,
    VSSBlock,
    VSSBlock1D,
    VSSLayer,
    available_backends,
    cross_merge,
    cross_scan,
    resolve_backend,
    selective_scan,
    selective_scan_ref,
)
from fsi2p.models.ssm import fused, ops
from fsi2p.models.ssm.chunked import selective_scan_chunked

HAVE_NUMBA = fused.AVAILABLE
CPU_BACKENDS = ["torch", "chunked"] + (["fused"] if HAVE_NUMBA else [])
NAMES = ["u", "delta", "A", "B", "C", "D", "z", "delta_bias", "h0"]


def make_inputs(
    b=2, E=8, L=37, N=4, GB=0, GC=0, z=True, D=True, bias=True, h0=True, softplus=True, dtype=torch.float64, seed=0
) -> tuple[dict, bool]:
    """Random scan inputs; GB/GC = 0 gives (b, N, L) B/C, else (b, G, N, L)."""
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g, dtype=dtype)  # noqa: E731
    delta = r(b, E, L) * 0.7 - 1.0 if softplus else torch.rand(b, E, L, generator=g, dtype=dtype) * 0.3
    args = dict(
        u=r(b, E, L),
        delta=delta,
        A=-torch.rand(E, N, generator=g, dtype=dtype) * 4 - 0.05,
        B=r(b, GB, N, L) if GB else r(b, N, L),
        C=r(b, GC, N, L) if GC else r(b, N, L),
        D=r(E) if D else None,
        z=r(b, E, L) if z else None,
        delta_bias=r(E) * 0.5 if bias else None,
        h0=r(b, E, N) if h0 else None,
    )
    return args, softplus


CONFIGS = {
    "grouped-all-options": dict(b=2, E=8, L=37, N=4, GB=2, GC=2),
    "plain-no-options": dict(b=1, E=6, L=70, N=3, z=False, D=False, bias=False, h0=False, softplus=False),
    "mixed-groups-z-h0": dict(b=2, E=12, L=19, N=5, GB=4, GC=2, D=False, bias=False),
    "single-step": dict(b=1, E=4, L=1, N=2, GB=1, GC=0),
    # fused specialises its kernels for these state sizes (fused.SPECIALISED_N): the same checks for them
    "specialised-N8": dict(b=2, E=6, L=45, N=8, GB=2, GC=0),
    "specialised-N16": dict(b=1, E=4, L=29, N=16, GB=1, GC=1, h0=False),
}


def to64(args: dict) -> dict:
    return {k: (v.double() if v is not None else None) for k, v in args.items()}


def rel(x: torch.Tensor, ref: torch.Tensor) -> float:
    """Normwise relative error max|x - ref| / max|ref|."""
    return ((x.double() - ref.double()).abs().max() / ref.double().abs().max().clamp_min(1e-300)).item()


def run_with_grads(fn, args: dict, softplus: bool, weights: tuple[torch.Tensor, torch.Tensor], dtype) -> dict:
    """y, last state and grads (of a fixed random projection of both) for every given input."""
    leaves = {k: (v.to(dtype).clone().requires_grad_(True) if v is not None else None) for k, v in args.items()}
    y, last = fn(**leaves, delta_softplus=softplus, return_last_state=True)
    wy, wl = weights
    loss = (y.double() * wy).sum() + (last.double() * wl).sum()
    names = [k for k in NAMES if leaves[k] is not None]
    grads = torch.autograd.grad(loss, [leaves[k] for k in names])
    return {"y": y.detach(), "last": last.detach(), **dict(zip(names, grads))}


def backend_fn(name: str, chunk: int | None = None):
    if name == "fused":
        return lambda **kw: fused.selective_scan_fused(**kw, chunk_size=chunk or fused.DEFAULT_CHUNK)
    if name == "chunked":
        return lambda **kw: selective_scan_chunked(**kw, chunk_size=chunk)
    return lambda **kw: selective_scan(**kw, backend=name)


@pytest.mark.parametrize("config", list(CONFIGS))
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["fp64", "fp32"])
@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_backend_matches_ref(backend: str, dtype: torch.dtype, config: str) -> None:
    args, softplus = make_inputs(**CONFIGS[config])
    g = torch.Generator().manual_seed(1)
    b, E, L = args["u"].shape
    N = args["A"].shape[1]
    weights = (
        torch.randn(b, E, L, generator=g, dtype=torch.float64),
        torch.randn(b, E, N, generator=g, dtype=torch.float64),
    )
    ref = run_with_grads(selective_scan_ref, args, softplus, weights, torch.float64)
    chunk = 8 if backend in ("fused", "chunked") else None  # L = 37, 70, 19, 1: never a multiple of 8 (but 1)
    got = run_with_grads(backend_fn(backend, chunk), args, softplus, weights, dtype)
    tol = 1e-10 if dtype == torch.float64 else 1e-5
    assert set(got) == set(ref)
    for k in ref:
        assert got[k].dtype == (dtype if k != "last" else dtype), k
        assert rel(got[k], ref[k]) <= tol, (k, rel(got[k], ref[k]))


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_dispatcher_default_chunking_matches_ref(backend: str) -> None:
    """The public entry point with each backend's default chunking (L = 150 > fused's 64-step chunk)."""
    args, sp = make_inputs(b=1, E=4, L=150, N=3, GB=1, GC=1, seed=3)
    y_ref, h_ref = selective_scan_ref(**args, delta_softplus=sp, return_last_state=True)
    y, h = selective_scan(**args, delta_softplus=sp, return_last_state=True, backend=backend)
    assert rel(y, y_ref) < 1e-12 and rel(h, h_ref) < 1e-12


def test_ref_matches_scalar_loops() -> None:
    """The oracle itself, against the formula written out element by element (grouped B/C, all options)."""
    a, _ = make_inputs(b=1, E=4, L=5, N=2, GB=2, GC=2, seed=7)
    y = selective_scan_ref(**a, delta_softplus=True)
    E, N, L = 4, 2, 5
    for d in range(E):
        g = d // 2  # E / G = 2 channels per group
        h = a["h0"][0, d].clone()
        for t in range(L):
            dt = math.log1p(math.exp(a["delta"][0, d, t] + a["delta_bias"][d]))
            for n in range(N):
                h[n] = math.exp(dt * a["A"][d, n]) * h[n] + dt * a["B"][0, g, n, t] * a["u"][0, d, t]
            yt = sum(a["C"][0, g, n, t] * h[n] for n in range(N)) + a["D"][d] * a["u"][0, d, t]
            zt = a["z"][0, d, t]
            yt = yt * zt / (1 + math.exp(-zt))
            assert abs(y[0, d, t].item() - float(yt)) < 1e-12


@pytest.mark.parametrize("backend", ["ref"] + CPU_BACKENDS)
def test_causality(backend: str) -> None:
    """Changing u at t0 changes no output before t0 (and does change the output at t0)."""
    args, sp = make_inputs(b=1, E=4, L=40, N=3, GB=2, GC=2, seed=5)
    y0 = selective_scan(**args, delta_softplus=sp, backend=backend)
    args["u"] = args["u"].clone()
    args["u"][:, :, 23] += 1.0
    y1 = selective_scan(**args, delta_softplus=sp, backend=backend)
    assert torch.equal(y0[..., :23], y1[..., :23])
    assert (y0[..., 23] - y1[..., 23]).abs().min() > 1e-6


def test_chunked_large_delta_is_finite() -> None:
    """dt ≈ softplus(3..10) with |A| up to 16 and 64-step chunks: the exp(-cumsum) trick would give NaN here."""
    args, _ = make_inputs(b=1, E=4, L=130, N=16, seed=2, dtype=torch.float32)
    args["delta"] = args["delta"].abs() * 3 + 3
    args["A"] = -torch.arange(1, 17, dtype=torch.float32).repeat(4, 1)
    y = selective_scan_chunked(**args, delta_softplus=True, chunk_size=64)
    y_ref = selective_scan_ref(**to64(args), delta_softplus=True)
    assert torch.isfinite(y).all()
    assert rel(y, y_ref) < 1e-5


def test_low_precision_inputs_compute_in_fp32() -> None:
    args, sp = make_inputs(b=1, E=4, L=12, N=2, dtype=torch.float32, seed=4)
    half = {k: (v.bfloat16() if v is not None else None) for k, v in args.items()}
    y = selective_scan(**half, delta_softplus=sp, backend="torch")
    y_ref = selective_scan_ref(**to64(half), delta_softplus=sp)
    assert y.dtype == torch.bfloat16
    assert rel(y, y_ref) < 1e-2  # bf16 rounding of the output only


# ------------------------------------------------------------------------------------------------ dispatcher
def test_auto_backend_choice(monkeypatch: pytest.MonkeyPatch) -> None:
    cpu = torch.device("cpu")
    assert resolve_backend("auto", cpu, False) == ("fused" if HAVE_NUMBA else "torch")
    assert resolve_backend("seq", cpu, True) == "torch"
    assert "mamba_ssm" not in available_backends("cpu")
    monkeypatch.setattr(fused, "AVAILABLE", False)
    monkeypatch.setattr(fused, "IMPORT_ERROR", "ModuleNotFoundError: No module named 'numba'")
    assert resolve_backend("auto", cpu, False) == "torch"
    assert "fused" not in available_backends("cpu")
    with pytest.raises(FsI2PError, match="numba"):
        resolve_backend("fused", cpu, False)
    args, sp = make_inputs(b=1, E=2, L=5, N=2, seed=6)
    y = selective_scan(**args, delta_softplus=sp)  # still works without numba
    assert torch.allclose(y, selective_scan_ref(**args, delta_softplus=sp), atol=1e-12)


def test_backend_errors() -> None:
    cpu = torch.device("cpu")
    with pytest.raises(FsI2PError, match="unknown backend"):
        resolve_backend("nope", cpu, False)
    with pytest.raises(FsI2PError, match="mamba_ssm"):
        resolve_backend("mamba_ssm", cpu, False)
    args, _ = make_inputs(b=1, E=6, L=5, N=2, GB=4, seed=0)
    with pytest.raises(ValueError, match="does not divide"):
        selective_scan_ref(**args)


def test_mamba_ssm_guard_does_not_raise() -> None:
    fn = ops.mamba_ssm_fn()
    assert fn is None or callable(fn)


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")
def test_fused_thread_count_does_not_change_results() -> None:
    """1 vs 2 worker threads (forward: torch's count; backward: numba's) — same numbers up to summation order."""
    import numba

    args, sp = make_inputs(b=1, E=16, L=50, N=4, GB=2, GC=2, dtype=torch.float64, seed=8)
    w = torch.randn(1, 16, 50, dtype=torch.float64)
    out = []
    n_torch, n_numba = torch.get_num_threads(), numba.get_num_threads()
    try:
        for n in (1, min(2, numba.config.NUMBA_NUM_THREADS)):
            torch.set_num_threads(n)
            numba.set_num_threads(n)
            zeros = torch.zeros(1, 16, 4, dtype=torch.float64)
            out.append(run_with_grads(backend_fn("fused", 16), args, sp, (w, zeros), torch.float64))
    finally:
        torch.set_num_threads(n_torch)
        numba.set_num_threads(n_numba)
    for k in out[0]:
        assert rel(out[0][k], out[1][k]) < 1e-13, k


# ------------------------------------------------------------------------------------------------ blocks
def _grads_finite(module: torch.nn.Module) -> None:
    for name, p in module.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name


def test_mamba_block_shapes_init_and_grads() -> None:
    torch.manual_seed(0)
    assert sum(p.numel() for p in MambaBlock(256).parameters()) == 437_760  # ssm-reference.md §1.2 (~439k)
    m = MambaBlock(16, d_state=4)  # E = 32, R = 1
    assert m.core.x_proj_weight.shape == (1, 1 + 8, 32) and m.core.dt_proj_weight.shape == (1, 32, 1)
    assert torch.allclose(m.core.A_log[0], torch.log(torch.arange(1.0, 5.0)))
    assert torch.equal(m.core.D, torch.ones(32))
    dt = torch.nn.functional.softplus(m.core.dt_proj_bias)
    assert dt.min() >= 1e-4 - 1e-9 and dt.max() <= 0.1 + 1e-6
    x = torch.randn(2, 21, 16, requires_grad=True)
    y, last = m(x, return_last_state=True)
    assert y.shape == (2, 21, 16) and last.shape == (2, 32, 4)
    (y.square().mean() + last.square().mean()).backward()
    _grads_finite(m)
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_mamba_block_causal_and_backends_agree() -> None:
    torch.manual_seed(1)
    m = MambaBlock(8, d_state=4, d_conv=4)
    x = torch.randn(1, 30, 8)
    y0 = m(x)
    x2 = x.clone()
    x2[:, 17] += 1.0
    y1 = m(x2)
    assert torch.allclose(y0[:, :17], y1[:, :17], atol=0, rtol=0)
    assert (y0[:, 17] - y1[:, 17]).abs().max() > 1e-4
    for name in CPU_BACKENDS:
        m.backend = name
        assert torch.allclose(m(x), y0, atol=1e-5), name


def test_state_carry_splits_the_scan() -> None:
    """Scanning the two halves with the first half's last state as h0 equals one pass — for the SSM part (the
    conv restarts, so compare at the scan level)."""
    args, sp = make_inputs(b=1, E=6, L=30, N=3, h0=False, seed=9)
    y, last = selective_scan(**args, delta_softplus=sp, return_last_state=True, backend="torch")
    cut = lambda v, s: None if v is None else (v[..., s] if v.dim() >= 3 and v.shape[-1] == 30 else v)  # noqa: E731
    first = {k: cut(v, slice(0, 12)) for k, v in args.items()}
    second = {k: cut(v, slice(12, 30)) for k, v in args.items()}
    y1, h1 = selective_scan(**first, delta_softplus=sp, return_last_state=True)
    second["h0"] = h1
    y2, h2 = selective_scan(**second, delta_softplus=sp, return_last_state=True)
    assert rel(torch.cat([y1, y2], -1), y) < 1e-12 and rel(h2, last) < 1e-12


@pytest.mark.parametrize("directions", [1, 2, 4])
def test_cross_scan_round_trip(directions: int) -> None:
    H, W = 3, 5
    x = torch.arange(2 * 4 * H * W, dtype=torch.float64).view(2, 4, H, W)
    xs = cross_scan(x, directions)
    assert xs.shape == (2, directions, 4, H * W)
    assert torch.equal(cross_merge(xs, H, W), directions * x.reshape(2, 4, H * W))
    flat = x.reshape(2, 4, H * W)
    for k in range(directions):  # each direction alone is an exact permutation, undone exactly by the merge
        assert torch.equal(xs[:, k].sort(-1).values, flat)
        only = torch.zeros_like(xs)
        only[:, k] = xs[:, k]
        assert torch.equal(cross_merge(only, H, W), flat)
    if directions == 4:  # the four orders themselves
        assert torch.equal(xs[:, 1], x.transpose(2, 3).reshape(2, 4, H * W))
        assert torch.equal(xs[:, 2], flat.flip(-1))
        assert xs[0, 1, 0, 1].item() == x[0, 0, 1, 0].item()  # column-major: (i=1, j=0) is second


def test_ss2d_one_grouped_scan_equals_four_scans() -> None:
    """SS2D's single grouped call over 4·E channels = four separate scans with each direction's parameters."""
    torch.manual_seed(2)
    m = SS2D(8, d_state=3, directions=4)
    core = m.core
    xs = torch.randn(1, 4, 16, 12, dtype=torch.float32)  # (B, K, E, L)
    ys = core(xs)
    E, N, R = 16, 3, core.dt_rank
    for k in range(4):
        x_dbl = torch.einsum("bel,ce->bcl", xs[:, k], core.x_proj_weight[k])
        dt, Bk, Ck = x_dbl.split([R, N, N], dim=1)
        dt = torch.einsum("brl,er->bel", dt, core.dt_proj_weight[k])
        sl = slice(k * E, (k + 1) * E)
        yk = selective_scan_ref(
            xs[:, k], dt, -torch.exp(core.A_log[sl]), Bk, Ck, core.D[sl],
            delta_bias=core.dt_proj_bias[k], delta_softplus=True,
        )
        assert torch.allclose(ys[:, k], yk, atol=2e-5), k


def test_ss2d_shapes_params_grads() -> None:
    torch.manual_seed(3)
    assert sum(p.numel() for p in SS2D(256).parameters()) == 567_296  # ssm-reference.md §5.4 (~0.57M)
    m = SS2D(12, d_state=4, ssm_ratio=2, d_conv=3)
    x = torch.randn(2, 4, 6, 12, requires_grad=True)
    y, last = m(x, return_last_state=True)
    assert y.shape == (2, 4, 6, 12) and last.shape == (2, 4 * 24, 4)
    y.square().mean().backward()
    _grads_finite(m)
    with pytest.raises(ValueError):
        SS2D(8, d_conv=4)


def test_vss_blocks() -> None:
    torch.manual_seed(4)
    blk = VSSBlock(8, mlp_ratio=2.0, d_state=2, drop_path=0.1)
    layer = VSSLayer(8, depth=2, d_state=2)
    x = torch.randn(1, 3, 4, 8, requires_grad=True)
    blk.eval()
    assert blk(x).shape == x.shape
    blk.train()
    (blk(x).sum() + layer(x).sum()).backward()
    _grads_finite(layer)
    one_d = VSSBlock1D(8, d_state=2, mlp_ratio=1.0)
    s = torch.randn(2, 25, 8)
    out, last = one_d(s, return_last_state=True)
    assert out.shape == s.shape and last.shape == (2, 16, 2)
    s2 = s.clone()
    s2[:, 10] += 1.0
    assert torch.equal(one_d(s2)[:, :10], out[:, :10])  # causal along the stream


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["fp32", "fp64"])
def test_fused_exp_and_softplus_accuracy(dtype: torch.dtype) -> None:
    """The kernels' own exp / softplus over their whole normal range, against fp64 torch."""
    import numpy as np

    lo = -87.0 if dtype == torch.float32 else -700.0
    x = torch.cat([torch.linspace(lo, -lo, 20001, dtype=dtype), torch.linspace(-1, 1, 2001, dtype=dtype)])
    out = np.empty(x.numel(), x.numpy().dtype)
    fused.exp_array(x.numpy(), out)
    ref = torch.exp(x.double())
    eps = torch.finfo(dtype).eps
    assert ((torch.from_numpy(out).double() - ref).abs() / ref).max() < 2 * eps
    xs = torch.linspace(-60, 40, 20001, dtype=dtype)
    fused.softplus_array(xs.numpy(), out[: xs.numel()])
    ref = torch.nn.functional.softplus(xs.double())
    assert ((torch.from_numpy(out[: xs.numel()]).double() - ref).abs() / ref).max() < 4 * eps


@pytest.mark.skipif(not HAVE_NUMBA, reason="numba not installed")
def test_fused_exp_inside_fastmath_kernel_stays_accurate() -> None:
    """Inlined into a kernel compiled with the kernels' fast-math flags, exp keeps its accuracy (a rounding trick
    that reassociation folds away once gave exp(x) = 2^round(x/ln2) there)."""
    import numpy as np
    from numba import njit

    @njit(fastmath={"reassoc", "contract", "nsz"}, error_model="numpy")
    def exp_fast(x, out):
        for i in range(x.size):
            out[i] = fused._exp(x[i])

    x = np.concatenate([np.linspace(-87, 87, 20001), np.linspace(-6, 0, 6001)]).astype(np.float32)
    out = np.empty_like(x)
    exp_fast(x, out)
    ref = np.exp(x.astype(np.float64))
    assert (np.abs(out - ref) / ref).max() < 3 * np.finfo(np.float32).eps


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_nan_propagates(backend: str) -> None:
    """A NaN in the input must not be hidden by the kernels' range clamps: outputs from there on are NaN."""
    args, sp = make_inputs(b=1, E=4, L=20, N=3, h0=False, dtype=torch.float32, seed=10)
    args["delta"] = args["delta"].clone()
    args["delta"][0, 1, 7] = float("nan")
    y = selective_scan(**args, delta_softplus=sp, backend=backend)
    assert torch.isnan(y[0, 1, 7:]).all() and torch.isfinite(y[0, 1, :7]).all()
    assert torch.isfinite(y[0, [0, 2, 3]]).all()


@pytest.mark.skipif(not fused.AVAILABLE, reason="numba is not installed")
def test_fused_backward_keeps_torch_thread_count():
    """numba's OpenMP layer must not change torch's intra-op thread count (it shares libgomp)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        u = torch.randn(1, 8, 20, requires_grad=True)
        y = selective_scan(u, torch.rand(1, 8, 20), -torch.rand(8, 4), torch.randn(1, 4, 20), torch.randn(1, 4, 20),
                           backend="fused")
        y.sum().backward()
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
