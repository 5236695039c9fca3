"""Mamba-1 block, VMamba's SS2D and the VSS blocks built on them (Mamba-1; VMamba v0).

Our own code after the designs of Mamba (Gu & Dao 2023, state-spaces/mamba ``mamba_simple.py``) and VMamba
(Liu et al. 2024, MzeroMiko/VMamba ``vmamba.py``, v0 "vanilla" configuration).

- :class:`SSMCore`: the selective-SSM parameters of K scan directions (x_proj, dt_proj, A_log, D) with Mamba's init,
  run as ONE grouped :func:`selective_scan` over K·E channels (groups = directions).
- :class:`MambaBlock`: Mamba-1 mixer on (B, L, C): in_proj → (x, z), causal depthwise conv1d, SiLU, selective scan
  gated by SiLU(z), out_proj. ``out_norm=True`` gives the VSS variant of design §5.2 (LayerNorm(E) on y, then the
  gate, as SS2D does) for the Sweep stream.
- :func:`cross_scan` / :func:`cross_merge`: VMamba's "cross2d" four scan orders and their exact inverse (sum).
- :class:`SS2D`: VMamba 2-D selective scan on (B, H, W, C): in_proj, depthwise 3×3 conv, 4 directions in one scan,
  merge, LayerNorm(E), gate SiLU(z), out_proj.
- :class:`VSSBlock` / :class:`VSSLayer`: pre-norm residual SS2D (+ optional MLP) on (B, H, W, C), and a stack.
- :class:`VSSBlock1D`: the same shell around ``MambaBlock(out_norm=True)`` for 1-D streams (B, L, C).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from fsi2p.models.ssm.ops import selective_scan


def resolve_dt_rank(d_model: int, dt_rank: int | str) -> int:
    """``"auto"`` → ceil(d_model / 16) (Mamba / VMamba)."""
    if dt_rank == "auto":
        return math.ceil(d_model / 16)
    if not isinstance(dt_rank, int) or dt_rank < 1:
        raise ValueError(f"dt_rank must be 'auto' or a positive int, got {dt_rank!r}")
    return dt_rank


def inverse_softplus_dt(
    n: int,
    dt_min: float = 1e-3,
    dt_max: float = 0.1,
    dt_init_floor: float = 1e-4,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Mamba's dt_proj bias (n,): dt ~ exp(U(log dt_min, log dt_max)) clamped ≥ floor, bias = softplus⁻¹(dt)."""
    u = torch.rand(n, generator=generator, dtype=torch.float64)
    dt = torch.exp(u * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min)).clamp(min=dt_init_floor)
    return (dt + torch.log(-torch.expm1(-dt))).float()  # inverse of softplus


def _no_weight_decay(p: nn.Parameter) -> nn.Parameter:
    p._no_weight_decay = True  # type: ignore[attr-defined]  # Mamba convention: excluded from weight decay
    return p


class SSMCore(nn.Module):
    """Selective-SSM parameters for K directions over E channels, one grouped scan call.

    Parameters (Mamba init): ``x_proj_weight`` (K, R+2N, E) ~ U(±E^-½) (nn.Linear default); ``dt_proj_weight``
    (K, E, R) ~ U(±dt_scale·R^-½) ("random") or = dt_scale·R^-½ ("constant"); ``dt_proj_bias`` (K, E) = inverse
    softplus of dt ∈ [dt_min, dt_max] log-uniform; ``A_log`` (K·E, N) = log(1..N) (S4D-real, A = −exp(A_log));
    ``D`` (K·E,) = 1. A_log, D and dt_proj_bias are flagged ``_no_weight_decay``.
    """

    def __init__(
        self,
        d_inner: int,
        d_state: int = 16,
        dt_rank: int = 16,
        directions: int = 1,
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        dt_init: str = "random",
        dt_scale: float = 1.0,
        dt_init_floor: float = 1e-4,
        backend: str = "auto",
    ) -> None:
        super().__init__()
        if dt_init not in ("random", "constant"):
            raise ValueError(f"dt_init must be 'random' or 'constant', got {dt_init!r}")
        E, N, R, K = d_inner, d_state, dt_rank, directions
        self.d_inner, self.d_state, self.dt_rank, self.directions, self.backend = E, N, R, K, backend
        bound = E**-0.5
        self.x_proj_weight = nn.Parameter(torch.empty(K, R + 2 * N, E).uniform_(-bound, bound))
        std = R**-0.5 * dt_scale
        w = torch.full((K, E, R), std) if dt_init == "constant" else torch.empty(K, E, R).uniform_(-std, std)
        self.dt_proj_weight = nn.Parameter(w)
        bias = inverse_softplus_dt(K * E, dt_min, dt_max, dt_init_floor).view(K, E)
        self.dt_proj_bias = _no_weight_decay(nn.Parameter(bias))
        self.dt_proj_bias._no_reinit = True  # type: ignore[attr-defined]
        A_log = torch.log(torch.arange(1, N + 1, dtype=torch.float32)).repeat(K * E, 1)
        self.A_log = _no_weight_decay(nn.Parameter(A_log))
        self.D = _no_weight_decay(nn.Parameter(torch.ones(K * E)))

    def forward(
        self, xs: Tensor, z: Tensor | None = None, h0: Tensor | None = None, return_last_state: bool = False
    ) -> Tensor | tuple[Tensor, Tensor]:
        """xs (B, K, E, L) [z (B, K, E, L): gate inside the scan; h0 (B, K·E, N)] → ys (B, K, E, L)
        [, last state (B, K·E, N)]."""
        b, K, E, L = xs.shape
        R, N = self.dt_rank, self.d_state
        x_dbl = torch.einsum("bkel,kce->bkcl", xs, self.x_proj_weight)  # (B, K, R+2N, L)
        dt, Bs, Cs = torch.split(x_dbl, [R, N, N], dim=2)
        dt = torch.einsum("bkrl,ker->bkel", dt, self.dt_proj_weight)  # (B, K, E, L); bias goes into the scan
        out = selective_scan(
            xs.reshape(b, K * E, L),
            dt.reshape(b, K * E, L),
            -torch.exp(self.A_log.float()),
            Bs,  # (B, K, N, L): group k serves direction k's E channels
            Cs,
            self.D.float(),
            z=None if z is None else z.reshape(b, K * E, L),
            delta_bias=self.dt_proj_bias.reshape(-1).float(),
            delta_softplus=True,
            h0=h0,
            return_last_state=return_last_state,
            backend=self.backend,
        )
        if return_last_state:
            y, last = out
            return y.reshape(b, K, E, L), last
        return out.reshape(b, K, E, L)


class _ScanBackend:
    """``backend`` of a block = the selective-scan backend of its ``self.core`` (:class:`SSMCore`)."""

    core: "SSMCore"

    @property
    def backend(self) -> str:
        return self.core.backend

    @backend.setter
    def backend(self, name: str) -> None:
        self.core.backend = name


class MambaBlock(_ScanBackend, nn.Module):
    """Mamba-1 mixer, (B, L, C) → (B, L, C); causal (output t depends on inputs ≤ t only).

    E = expand·C, R = ceil(C/16) for ``dt_rank="auto"``. Parameters: in_proj (2E, C), conv1d depthwise (E, 1,
    d_conv) with padding d_conv−1 (first L outputs kept), SSMCore (K=1), out_proj (C, E). With the defaults and
    C=256 that is 437,760 parameters. ``out_norm=True``: y → LayerNorm(E) → ·SiLU(z) outside the scan.
    """

    def __init__(
        self,
        d_model: int,
        d_state: int = 16,
        d_conv: int = 4,
        expand: float = 2,
        dt_rank: int | str = "auto",
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        dt_init: str = "random",
        dt_scale: float = 1.0,
        dt_init_floor: float = 1e-4,
        conv_bias: bool = True,
        bias: bool = False,
        out_norm: bool = False,
        backend: str = "auto",
    ) -> None:
        super().__init__()
        E = int(expand * d_model)
        self.d_model, self.d_inner, self.d_conv = d_model, E, d_conv
        self.in_proj = nn.Linear(d_model, 2 * E, bias=bias)
        self.conv1d = nn.Conv1d(E, E, d_conv, groups=E, padding=d_conv - 1, bias=conv_bias)
        self.core = SSMCore(
            E, d_state, resolve_dt_rank(d_model, dt_rank), 1, dt_min, dt_max, dt_init, dt_scale, dt_init_floor, backend
        )
        self.out_norm = nn.LayerNorm(E) if out_norm else None
        self.out_proj = nn.Linear(E, d_model, bias=bias)

    def forward(
        self, x: Tensor, h0: Tensor | None = None, return_last_state: bool = False
    ) -> Tensor | tuple[Tensor, Tensor]:
        """x (B, L, C) [h0 (B, E, N)] → (B, L, C) [, last SSM state (B, E, N)]."""
        L = x.shape[1]
        xs, z = self.in_proj(x).chunk(2, dim=-1)  # (B, L, E) each
        xs = F.silu(self.conv1d(xs.transpose(1, 2))[..., :L])  # causal: keep the first L outputs
        gate_inside = self.out_norm is None
        out = self.core(
            xs[:, None], z=z.transpose(1, 2)[:, None] if gate_inside else None, h0=h0, return_last_state=True
        )
        y, last = out
        y = y[:, 0].transpose(1, 2)  # (B, L, E)
        if not gate_inside:
            y = self.out_norm(y) * F.silu(z)
        y = self.out_proj(y)
        return (y, last) if return_last_state else y


# --------------------------------------------------------------------------------------------- cross scan (2-D)
def cross_scan(x: Tensor, directions: int = 4) -> Tensor:
    """x (B, E, H, W) → xs (B, K, E, H·W) in VMamba's "cross2d" order.

    K=4: [row-major, column-major, row-major reversed, column-major reversed]; K=2: [row-major, reversed];
    K=1: [row-major]. Column-major index j·H + i holds x[..., i, j].
    """
    b, E, H, W = x.shape
    rows = x.reshape(b, E, H * W)
    if directions == 1:
        return rows[:, None]
    if directions == 2:
        return torch.stack([rows, rows.flip(-1)], dim=1)
    if directions == 4:
        cols = x.transpose(2, 3).reshape(b, E, H * W)
        hw = torch.stack([rows, cols], dim=1)
        return torch.cat([hw, hw.flip(-1)], dim=1)
    raise ValueError(f"directions must be 1, 2 or 4, got {directions}")


def cross_merge(ys: Tensor, H: int, W: int) -> Tensor:
    """ys (B, K, E, H·W) in :func:`cross_scan` order → (B, E, H·W) row-major: the sum of the un-permuted
    directions, so ``cross_merge(cross_scan(x), H, W) == K·x`` exactly."""
    b, K, E, L = ys.shape
    if L != H * W:
        raise ValueError(f"cross_merge: length {L} != H·W = {H}·{W}")
    if K == 1:
        return ys[:, 0]
    if K == 2:
        return ys[:, 0] + ys[:, 1].flip(-1)
    if K == 4:
        ys = ys[:, :2] + ys[:, 2:].flip(-1)  # undo the reversals
        cols = ys[:, 1].reshape(b, E, W, H).transpose(2, 3).reshape(b, E, L)  # column-major → row-major
        return ys[:, 0] + cols
    raise ValueError(f"cross_merge: K must be 1, 2 or 4, got {K}")


class SS2D(_ScanBackend, nn.Module):
    """VMamba 2-D selective scan, (B, H, W, C) → (B, H, W, C).

    in_proj C→2E (x, z) · depthwise Conv2d(d_conv, 'same') · SiLU · cross_scan (K directions) · one grouped
    selective scan over K·E channels (D inside, no z) · cross_merge · LayerNorm(E) · ·SiLU(z) · out_proj ·
    dropout.
    E = ssm_ratio·C; defaults are VMamba v0 (d_state 16, ratio 2, d_conv 3): 567,296 parameters at C=256.
    """

    def __init__(
        self,
        d_model: int,
        d_state: int = 16,
        ssm_ratio: float = 2.0,
        dt_rank: int | str = "auto",
        d_conv: int = 3,
        conv_bias: bool = True,
        bias: bool = False,
        directions: int = 4,
        dropout: float = 0.0,
        dt_min: float = 1e-3,
        dt_max: float = 0.1,
        dt_init: str = "random",
        dt_scale: float = 1.0,
        dt_init_floor: float = 1e-4,
        backend: str = "auto",
    ) -> None:
        super().__init__()
        if directions not in (1, 2, 4):
            raise ValueError(f"SS2D: directions must be 1, 2 or 4, got {directions}")
        if d_conv > 1 and d_conv % 2 == 0:
            raise ValueError(f"SS2D: d_conv must be odd for a 'same' 2-D convolution, got {d_conv}")
        E = int(ssm_ratio * d_model)
        self.d_model, self.d_inner, self.directions = d_model, E, directions
        self.in_proj = nn.Linear(d_model, 2 * E, bias=bias)
        self.conv2d = (
            nn.Conv2d(E, E, d_conv, groups=E, padding=(d_conv - 1) // 2, bias=conv_bias) if d_conv > 1 else None
        )
        self.core = SSMCore(
            E, d_state, resolve_dt_rank(d_model, dt_rank), directions,
            dt_min, dt_max, dt_init, dt_scale, dt_init_floor, backend,
        )
        self.out_norm = nn.LayerNorm(E)
        self.out_proj = nn.Linear(E, d_model, bias=bias)
        self.dropout = nn.Dropout(dropout) if dropout > 0 else nn.Identity()

    def forward(
        self, x: Tensor, h0: Tensor | None = None, return_last_state: bool = False
    ) -> Tensor | tuple[Tensor, Tensor]:
        """x (B, H, W, C) [h0 (B, K·E, N)] → (B, H, W, C) [, last states (B, K·E, N)]."""
        b, H, W, _ = x.shape
        xs, z = self.in_proj(x).chunk(2, dim=-1)  # (B, H, W, E)
        xs = xs.permute(0, 3, 1, 2)  # (B, E, H, W)
        if self.conv2d is not None:
            xs = self.conv2d(xs)
        xs = F.silu(xs)
        ys, last = self.core(cross_scan(xs, self.directions), h0=h0, return_last_state=True)
        y = cross_merge(ys, H, W).transpose(1, 2).reshape(b, H, W, self.d_inner)
        y = self.out_norm(y) * F.silu(z)
        y = self.dropout(self.out_proj(y))
        return (y, last) if return_last_state else y


# --------------------------------------------------------------------------------------------- VSS shells
def drop_path(x: Tensor, p: float, training: bool) -> Tensor:
    """Stochastic depth: zero whole samples with probability p, rescale the rest by 1/(1−p)."""
    if p <= 0.0 or not training:
        return x
    keep = x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(1.0 - p)
    return x * keep / (1.0 - p)


class DropPath(nn.Module):
    def __init__(self, p: float = 0.0) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: Tensor) -> Tensor:
        return drop_path(x, self.p, self.training)


class Mlp(nn.Module):
    """Linear(C, hidden) · GELU · Linear(hidden, C) on the last dimension."""

    def __init__(self, d_model: int, hidden: int) -> None:
        super().__init__()
        self.fc1, self.act, self.fc2 = nn.Linear(d_model, hidden), nn.GELU(), nn.Linear(hidden, d_model)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.act(self.fc1(x)))


class VSSBlock(nn.Module):
    """VMamba VSSBlock, pre-norm: ``x + DropPath(SS2D(LN(x)))`` then, if mlp_ratio > 0, ``x + DropPath(MLP(LN(x)))``.

    x (B, H, W, C) → (B, H, W, C). Defaults = VMamba v0 "vanilla" (no MLP); ``**ss2d_kwargs`` go to :class:`SS2D`.
    """

    def __init__(self, d_model: int, mlp_ratio: float = 0.0, drop_path: float = 0.0, **ss2d_kwargs) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(d_model)
        self.op = SS2D(d_model, **ss2d_kwargs)
        self.drop_path = DropPath(drop_path)
        self.mlp = Mlp(d_model, int(d_model * mlp_ratio)) if mlp_ratio > 0 else None
        self.norm2 = nn.LayerNorm(d_model) if mlp_ratio > 0 else None

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.drop_path(self.op(self.norm(x)))
        if self.mlp is not None:
            x = x + self.drop_path(self.mlp(self.norm2(x)))
        return x


class VSSLayer(nn.Module):
    """``depth`` VSSBlocks in sequence (a VMamba stage without its downsampling), (B, H, W, C) → same.

    ``drop_path`` may be one rate or one per block."""

    def __init__(self, d_model: int, depth: int, drop_path: float | list[float] = 0.0, **block_kwargs) -> None:
        super().__init__()
        rates = drop_path if isinstance(drop_path, (list, tuple)) else [drop_path] * depth
        if len(rates) != depth:
            raise ValueError(f"VSSLayer: {len(rates)} drop_path rates for depth {depth}")
        self.blocks = nn.ModuleList(VSSBlock(d_model, drop_path=r, **block_kwargs) for r in rates)

    def forward(self, x: Tensor) -> Tensor:
        for blk in self.blocks:
            x = blk(x)
        return x


class VSSBlock1D(nn.Module):
    """Pre-norm residual 1-D VSS block (design §5.2 ``VSSBlock1D``) for token streams, (B, L, C) → (B, L, C):
    ``x + DropPath(MambaBlock_outnorm(LN(x)))`` [+ ``DropPath(MLP(LN2(x)))``]. Causal along L (K=1, causal conv1d).
    ``**mamba_kwargs`` go to :class:`MambaBlock` (out_norm is forced on: LayerNorm(E) then the SiLU(z) gate)."""

    def __init__(self, d_model: int, mlp_ratio: float = 0.0, drop_path: float = 0.0, **mamba_kwargs) -> None:
        super().__init__()
        mamba_kwargs["out_norm"] = True
        self.norm = nn.LayerNorm(d_model)
        self.op = MambaBlock(d_model, **mamba_kwargs)
        self.drop_path = DropPath(drop_path)
        self.mlp = Mlp(d_model, int(d_model * mlp_ratio)) if mlp_ratio > 0 else None
        self.norm2 = nn.LayerNorm(d_model) if mlp_ratio > 0 else None

    def forward(
        self, x: Tensor, h0: Tensor | None = None, return_last_state: bool = False
    ) -> Tensor | tuple[Tensor, Tensor]:
        """x (B, L, C) [h0 (B, E, N)] → (B, L, C) [, last SSM state (B, E, N)] (the optional cross-layer carry)."""
        y, last = self.op(self.norm(x), h0=h0, return_last_state=True)
        x = x + self.drop_path(y)
        if self.mlp is not None:
            x = x + self.drop_path(self.mlp(self.norm2(x)))
        return (x, last) if return_last_state else x
