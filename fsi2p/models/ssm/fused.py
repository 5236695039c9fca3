"""Fused CPU selective scan on numba (``backend="fused"``): fp32/fp64, full autograd, O(b·E·(L + L/T·N)) memory.

Forward, in parallel over (batch, channel): one pass over t keeps the state (N values) in a small buffer and
writes only the outputs, the states at chunk boundaries (every T steps, (b, E, L/T, N)), the last state and — with
a gate and when a backward will follow — the pre-gate output, dt, softplus'(delta + bias) and sigmoid(z) (each
(b, E, L)), so the backward runs no exp outside the recurrence. Nothing of size (L, E, N) is
ever materialised. Kernels are compiled per state size N for N in :data:`SPECIALISED_N` (N a compile-time
constant: the N loops become whole vectors), generic otherwise (:func:`kernels`).

Backward, in parallel over (batch, group, channel tile): each pair of the tile's channels visits the chunks last to
first; for each chunk the pair's states and decays are recomputed from the stored start states into (T+1, N)
buffers, then the adjoint ``g_t = dy_t C_t + dA_{t+1} g_{t+1}`` runs back through the chunk for both channels at
once. Channel pairs outside and chunks inside, so every (b, E, L) row is read as one backward stream. Per-channel
sums (dA, D, delta_bias) are kept per batch and summed afterwards; dB/dC sum over the channels of a group, so each
tile writes its own partial (L, N) buffer (no races, no atomics) that is summed afterwards.

Parallelism: the forward kernel is ``nogil`` and runs on disjoint channel ranges from a small thread pool
(``torch.get_num_threads()`` workers; numba's ``parallel=True`` doubled its compile time for nothing). The
backward is a numba ``prange`` over (batch, group, channel tile) jobs on numba's threads (``NUMBA_NUM_THREADS``,
``numba.set_num_threads``), because only a parfor body gets ``noalias`` arguments (see :func:`_bwd_kernel`).

Exp and softplus are our own vectorisable versions (``_exp``, ``_softplus``): numba cannot vectorise ``math.exp``
without Intel SVML, and the exp of every (t, e, n) element dominates the scan. Their accuracy and the kernels'
measured speed are in docs/performance.md ("Selective scan").

numba is optional: without it :data:`AVAILABLE` is False and :func:`selective_scan_fused` raises FsI2PError.
Kernels use ``cache=True``: the first call per dtype compiles, later processes load them from numba's cache (see
:func:`warmup`). Their arguments are bundled in the named tuples below.
"""

from __future__ import annotations

import os
import time
from collections import namedtuple
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
from torch import Tensor

from fsi2p.errors import FsI2PError
from fsi2p.models.ssm.ref import check_inputs, compute_dtype

try:  # numba is an optional dependency (extra "fast")
    import numba
    from llvmlite import ir as _ir
    from numba import njit, prange, types
    from numba.extending import intrinsic, overload

    AVAILABLE = True
    IMPORT_ERROR: str | None = None
except Exception as exc:  # pragma: no cover - exercised only without numba
    AVAILABLE = False
    IMPORT_ERROR = f"{type(exc).__name__}: {exc}"

DEFAULT_CHUNK = 64  # recompute window of the backward: a (T, N) buffer stays in L1
_FASTMATH = {"reassoc", "contract", "nsz"}

# The kernels' arguments, bundled and named (numba passes namedtuples of arrays and scalars by value; the kernels
# unpack them on entry, before any parallel loop, so the backward's parfor still sees plain array arguments).
ScanInputs = namedtuple("ScanInputs", "u delta A B C D z delta_bias h0")
"""u, delta, z: (b, E, L); A: (E, N); B, C: (b, G, L, N); D, delta_bias: (E,); h0: (b, E, N) (dummies when absent)."""
ScanOptions = namedtuple("ScanOptions", "one has_z has_h0 softplus chunk keep")
"""one: [1] in the compute dtype (numba types literals as fp64); chunk: T; keep: a backward will follow."""
ScanOutputs = namedtuple("ScanOutputs", "y y_pregate chunk_states last_state dt softplus_grad sigmoid_z")
"""y: (b, E, L); chunk_states: (b, E, L/T, N); last_state: (b, E, N); kept for the backward (each (b, E, L), written
only when ``keep``): y_pregate (with z), dt, softplus_grad = softplus'(delta + bias) (with softplus), sigmoid_z."""
BackwardInputs = namedtuple("BackwardInputs", "u dt softplus_grad sigmoid_z A B C D z y_pregate chunk_states "
                                              "grad_y grad_last")
"""The forward's inputs and kept arrays, and the output gradients grad_y (b, E, L), grad_last (b, E, N)."""
BackwardOptions = namedtuple("BackwardOptions", "one has_z softplus chunk tiles")
ScanGrads = namedtuple("ScanGrads", "du ddelta dz dA dD dbias dB dC dh0")
"""du, ddelta, dz: (b, E, L); dA (b, E, N), dD, dbias (b, E) per batch; dB, dC (b, G, tiles, L, N) per channel tile
(the caller sums both); dh0 (b, E, N)."""
BackwardScratch = namedtuple("BackwardScratch", "states decays carry dA_acc skip_bias_acc step")
"""Per job and channel slot s ∈ {0, 1}: states, decays (jobs, 2, T+1, N); carry, dA_acc (jobs, ts, N); skip_bias_acc
(jobs, ts, 2); step (jobs, 2, 6, T): dt, dt·u, softplus', dy, sum_n g·B, sum_n A·w of the chunk's steps."""


def _require() -> None:
    if not AVAILABLE:
        raise FsI2PError(
            "selective_scan backend 'fused' needs numba, which failed to import "
            f"({IMPORT_ERROR}); install it (pip install 'fsi2p[fast]') or use backend='torch'"
        )


if AVAILABLE:

    # ---------------------------------------------------------------- scalar helpers (typed per dtype)
    @intrinsic
    def _i32_as_f32(typingctx, x):  # reinterpret int32 bits as float32 (vectorises to a no-op)
        sig = types.float32(types.int32)

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], _ir.FloatType())

        return sig, codegen

    @intrinsic
    def _i64_as_f64(typingctx, x):  # reinterpret int64 bits as float64
        sig = types.float64(types.int64)

        def codegen(context, builder, signature, args):
            return builder.bitcast(args[0], _ir.DoubleType())

        return sig, codegen

    def _exp(x):  # pragma: no cover - typed stub, implemented by the overload below
        raise NotImplementedError

    def _exp_f32(x):
        # exp(x) = 2^k · exp(r), k = round(x / ln2), r = x - k·ln2 (two-part ln2, Cody & Waite), |r| <= ln2/2.
        # clamp so 2^k stays normal; written as selects that let NaN through (min/max would turn it into a number)
        x = np.float32(-87.33) if x < np.float32(-87.33) else x
        x = np.float32(88.7) if x > np.float32(88.7) else x
        k = np.floor(x * np.float32(1.4426950408889634) + np.float32(0.5))
        r = x - k * np.float32(0.693359375)
        r = r - k * np.float32(-2.12194440e-4)
        # degree-6 minimax polynomial for exp on [-ln2/2, ln2/2] (our Remez fit, relative error 1.9e-9; the
        # degree-7 Taylor polynomial it replaces needed one more FMA for 5e-9)
        p = np.float32(0.0013836845755577087)
        p = p * r + np.float32(0.008374815806746483)
        p = p * r + np.float32(0.04166822507977486)
        p = p * r + np.float32(0.16666419804096222)
        p = p * r + np.float32(0.49999991059303284)
        p = p * r + np.float32(1.0)
        p = p * r + np.float32(1.0)
        return p * _i32_as_f32(np.int32((np.int32(k) + np.int32(127)) << np.int32(23)))  # NaN: p is NaN

    def _exp_f64(x):
        x = -708.39 if x < -708.39 else x
        x = 709.7 if x > 709.7 else x
        k = np.floor(x * 1.4426950408889634 + 0.5)
        r = x - k * 6.93147180369123816490e-01
        r = r - k * 1.90821492927058770002e-10
        p = 1.0 / 6227020800.0  # 1/13!
        p = p * r + 1.0 / 479001600.0
        p = p * r + 1.0 / 39916800.0
        p = p * r + 1.0 / 3628800.0
        p = p * r + 1.0 / 362880.0
        p = p * r + 1.0 / 40320.0
        p = p * r + 1.0 / 5040.0
        p = p * r + 1.0 / 720.0
        p = p * r + 1.0 / 120.0
        p = p * r + 1.0 / 24.0
        p = p * r + 1.0 / 6.0
        p = p * r + 0.5
        p = p * r + 1.0
        p = p * r + 1.0
        return p * _i64_as_f64(np.int64((np.int64(k) + np.int64(1023)) << np.int64(52)))

    @overload(_exp, jit_options={"forceinline": True, "error_model": "numpy"})
    def _exp_ov(x):
        if x == types.float32:
            return _exp_f32
        if x == types.float64:
            return _exp_f64
        return None

    def _softplus(x):  # pragma: no cover - typed stub
        raise NotImplementedError

    def _softplus_f32(x):
        # softplus(x) = max(x, 0) + log1p(e), e = exp(-|x|) in (0, 1]; log1p(e) = 2·atanh(s), s = e / (2 + e)
        # <= 1/3 (no 1 + e is formed, so tiny e stays exact). torch's threshold: x > 20 -> x.
        e = _exp(-abs(x))
        s = e / (np.float32(2.0) + e)
        s2 = s * s
        p = np.float32(1.0 / 13.0)
        p = p * s2 + np.float32(1.0 / 11.0)
        p = p * s2 + np.float32(1.0 / 9.0)
        p = p * s2 + np.float32(1.0 / 7.0)
        p = p * s2 + np.float32(1.0 / 5.0)
        p = p * s2 + np.float32(1.0 / 3.0)
        p = p * s2 + np.float32(1.0)
        r = max(x, np.float32(0.0)) + np.float32(2.0) * s * p
        return x if x > np.float32(20.0) else r

    def _softplus_f64(x):
        e = _exp(-abs(x))
        s = e / (2.0 + e)
        s2 = s * s
        p = 1.0 / 33.0
        for k in range(15, -1, -1):  # 1/(2k+1), k = 15..0; unrolled by LLVM
            p = p * s2 + 1.0 / (2 * k + 1)
        r = max(x, 0.0) + 2.0 * s * p
        return x if x > 20.0 else r

    @overload(_softplus, jit_options={"forceinline": True, "error_model": "numpy"})
    def _softplus_ov(x):
        if x == types.float32:
            return _softplus_f32
        if x == types.float64:
            return _softplus_f64
        return None

    @njit(cache=True, forceinline=True, error_model="numpy")
    def _sigmoid(x, one):
        return one / (one + _exp(-x))

    @njit(cache=True, error_model="numpy")
    def exp_array(x, out):
        """out = _exp(x) elementwise (1-D arrays); exposed for accuracy tests."""
        for i in range(x.size):
            out[i] = _exp(x[i])

    @njit(cache=True, error_model="numpy")
    def softplus_array(x, out):
        """out = _softplus(x) elementwise (1-D arrays); exposed for accuracy tests."""
        for i in range(x.size):
            out[i] = _softplus(x[i])

    def _make_kernels(NS: int):
        """(forward, backward) kernels for state size N = NS, a compile-time constant, so LLVM unrolls the N loops
        into whole vectors with no trip-count checks or remainder loops (measured: backward 16 % faster at N=16);
        NS = 0 gives the generic kernels that read N from A. numba caches each closure variant on disk."""

        # ---------------------------------------------------------------- forward
        @njit(nogil=True, fastmath=_FASTMATH, error_model="numpy", cache=True)
        def _fwd_kernel(j0, j1, inputs, options, outputs):
            """Jobs [j0, j1) of (batch, channel) pairs. ``inputs`` :class:`ScanInputs`, ``options``
            :class:`ScanOptions`, ``outputs`` :class:`ScanOutputs` (shapes there); the kept arrays are written only
            when ``keep``, so the backward recomputes no per-step exp. Flags are runtime values so each dtype compiles
            once. Per chunk: a pre-pass over t (dt, dt·u), the sequential pass (vectorised over n), a post-pass
            (skip, gate) — the t-passes vectorise over t."""
            u, delta, A, Bm, Cm, Dv, z, bias, h0 = inputs
            cst, has_z, has_h0, softplus, T, keep = options
            out, y_pregate, chunk_states, last, dt_kept, softplus_grad, sigmoid_z = outputs
            nb, E, L = u.shape
            N = A.shape[1] if NS == 0 else NS  # NS: compile-time constant (0 = generic)
            G = Bm.shape[1]
            Eg = E // G
            nc = chunk_states.shape[2]
            one = cst[0]
            zero = one - one
            for bd in range(j0, j1):  # jobs = (batch, channel) pairs; threads get disjoint ranges
                b = bd // E
                d = bd % E
                Bg = Bm[b, d // Eg]
                Cg = Cm[b, d // Eg]
                h = np.zeros(N, A.dtype)
                if has_h0:
                    for n in range(N):
                        h[n] = h0[b, d, n]
                dtb = np.empty(T, A.dtype)
                dtub = np.empty(T, A.dtype)
                yb = np.empty(T, A.dtype)
                Ad = A[d]
                Dd = Dv[d]
                bias_d = bias[d]
                ub = u[b, d]
                for c in range(nc):
                    t0 = c * T
                    t0u = np.uint64(t0)  # unsigned index: no wrap-around select, so the t-passes vectorise
                    tc = min(L, t0 + T) - t0
                    for n in range(N):
                        chunk_states[b, d, c, n] = h[n]
                    db = delta[b, d, t0:t0 + tc]
                    for i in range(tc):
                        ti = t0u + np.uint64(i)
                        raw = db[i] + bias_d
                        dt = _softplus(raw) if softplus else raw
                        dtb[i] = dt
                        dtub[i] = dt * ub[ti]
                    if keep:  # for the backward: dt and softplus'(raw) = sigmoid(raw), so it runs no exp for them
                        dsb = dt_kept[b, d, t0:t0 + tc]
                        for i in range(tc):
                            dsb[i] = dtb[i]
                        if softplus:
                            spb = softplus_grad[b, d, t0:t0 + tc]
                            for i in range(tc):
                                raw = db[i] + bias_d
                                spb[i] = one if raw > 20.0 else _sigmoid(raw, one)
                    for i in range(tc):
                        dt = dtb[i]
                        dtu = dtub[i]
                        y = zero
                        for n in range(N):
                            hn = _exp(dt * Ad[n]) * h[n] + dtu * Bg[t0 + i, n]
                            h[n] = hn
                            y += Cg[t0 + i, n] * hn
                        yb[i] = y
                    ob = out[b, d, t0:t0 + tc]
                    if has_z:
                        zb = z[b, d, t0:t0 + tc]
                        if keep:  # the pre-gate output and sigmoid(z) are kept for the backward
                            yzb = y_pregate[b, d, t0:t0 + tc]
                            sgb = sigmoid_z[b, d, t0:t0 + tc]
                            for i in range(tc):
                                ti = t0u + np.uint64(i)
                                v = yb[i] + Dd * ub[ti]
                                yzb[i] = v
                                zt = zb[i]
                                sg = _sigmoid(zt, one)
                                sgb[i] = sg
                                ob[i] = v * zt * sg
                        else:
                            for i in range(tc):
                                ti = t0u + np.uint64(i)
                                zt = zb[i]
                                ob[i] = (yb[i] + Dd * ub[ti]) * zt * _sigmoid(zt, one)
                    else:
                        for i in range(tc):
                            ti = t0u + np.uint64(i)
                            ob[i] = yb[i] + Dd * ub[ti]
                for n in range(N):
                    last[b, d, n] = h[n]

        # ---------------------------------------------------------------- backward
        @njit(parallel=True, fastmath=_FASTMATH, error_model="numpy", cache=True)
        def _bwd_kernel(inputs, options, grads, scratch):
            """Gradients of the scan, in parallel (prange) over jobs = (batch, group, channel tile).

            ``inputs`` :class:`BackwardInputs`, ``options`` :class:`BackwardOptions`, ``grads`` :class:`ScanGrads`
            (written here; per-batch and per-tile partials summed by the caller), ``scratch`` :class:`BackwardScratch`
            (one slice per job and channel slot, passed in, not allocated here).

            Why prange and the scratch arguments: numba marks the arguments of a parfor body ``noalias`` when the
            body makes no array views, and only then can LLVM vectorise the fused adjoint loop (which writes six
            arrays) without per-row runtime overlap checks (measured 3x faster). Channels go through the adjoint in
            pairs: one read-modify-write of dB/dC serves two channels and two carry chains overlap (1.5x faster)."""
            u, dt_kept, softplus_grad, sigmoid_z, A, Bm, Cm, Dv, z, y_pregate, chunk_states, gout, glast = inputs
            cst, has_z, softplus, T, ntiles = options
            du, ddelta, dz, dA_b, dD_b, dbias_b, dB_t, dC_t, dh0 = grads
            states, decays, carry, dA_acc, skip_bias_acc, step = scratch
            nb, E, L = u.shape
            N = A.shape[1] if NS == 0 else NS  # NS: compile-time constant (0 = generic)
            G = Bm.shape[1]
            Eg = E // G
            nc = chunk_states.shape[2]
            ts = -(-Eg // ntiles)  # channels per tile
            one = cst[0]
            zero = one - one
            njobs = nb * G * ntiles
            for job in prange(njobs):
                b = job // (G * ntiles)
                g = (job // ntiles) % G
                j = job % ntiles
                d_lo = g * Eg + min(Eg, j * ts)
                nd = g * Eg + min(Eg, (j + 1) * ts) - d_lo
                for k in range(nd):
                    for n in range(N):
                        carry[job, k, n] = glast[b, d_lo + k, n]
                        dA_acc[job, k, n] = zero
                    skip_bias_acc[job, k, 0] = zero
                    skip_bias_acc[job, k, 1] = zero
                # channel pairs outside, chunks inside: each pass streams its channels' (b, E, L) rows backwards
                # (chunks outside read 256-byte pieces of 8 arrays at a page stride per channel: 1.15x slower)
                for k0 in range(0, nd, 2):
                    m = min(2, nd - k0)  # channels in this pass (2, or 1 for an odd tail)
                    for c in range(nc - 1, -1, -1):
                        t0 = c * T
                        # unsigned time index for the t-passes: numba wraps negative (signed) indices, and since LLVM
                        # cannot prove t0 >= 0 in this reversed loop the t-passes would not vectorise (measured 3.5x)
                        t0u = np.uint64(t0)
                        tc = min(L, t0 + T) - t0
                        for s in range(m):
                            d = d_lo + k0 + s
                            # t-passes over the chunk (vectorise over t): dt, dt·u, softplus', dy, dz — dt, softplus'
                            # and sigmoid(z) come from the forward, so no exp runs here
                            for i in range(tc):
                                ti = t0u + np.uint64(i)
                                step[job, s, 0, i] = dt_kept[b, d, ti]
                            if softplus:
                                for i in range(tc):
                                    ti = t0u + np.uint64(i)
                                    step[job, s, 2, i] = softplus_grad[b, d, ti]
                            for i in range(tc):
                                ti = t0u + np.uint64(i)
                                step[job, s, 1, i] = step[job, s, 0, i] * u[b, d, ti]
                            if has_z:
                                for i in range(tc):
                                    ti = t0u + np.uint64(i)
                                    zt = z[b, d, ti]
                                    sg = sigmoid_z[b, d, ti]
                                    go = gout[b, d, ti]
                                    dz[b, d, ti] = go * y_pregate[b, d, ti] * sg * (one + zt * (one - sg))
                                    step[job, s, 3, i] = go * zt * sg
                            else:
                                for i in range(tc):
                                    ti = t0u + np.uint64(i)
                                    step[job, s, 3, i] = gout[b, d, ti]
                            # recompute the chunk's decays and states from its stored start state
                            for n in range(N):
                                states[job, s, 0, n] = chunk_states[b, d, c, n]
                            for i in range(tc):
                                dt = step[job, s, 0, i]
                                dtu = step[job, s, 1, i]
                                for n in range(N):
                                    a = _exp(dt * A[d, n])
                                    decays[job, s, i, n] = a
                                    states[job, s, i + 1, n] = a * states[job, s, i, n] + dtu * Bm[b, g, t0 + i, n]
                        # adjoint back through the chunk, every gradient term in one pass per step
                        if m == 2:
                            k1 = k0 + 1
                            d0 = d_lo + k0
                            d1 = d0 + 1
                            for i in range(tc - 1, -1, -1):
                                t = t0 + i
                                dt0 = step[job, 0, 0, i]
                                dtu0 = step[job, 0, 1, i]
                                dy0 = step[job, 0, 3, i]
                                dt1 = step[job, 1, 0, i]
                                dtu1 = step[job, 1, 1, i]
                                dy1 = step[job, 1, 3, i]
                                sgB0 = zero
                                sAw0 = zero
                                sgB1 = zero
                                sAw1 = zero
                                for n in range(N):
                                    cc = Cm[b, g, t, n]
                                    bb = Bm[b, g, t, n]
                                    gh0 = carry[job, k0, n] + dy0 * cc  # dL/dh_t
                                    gh1 = carry[job, k1, n] + dy1 * cc
                                    dC_t[b, g, j, t, n] += (dy0 * states[job, 0, i + 1, n]
                                                            + dy1 * states[job, 1, i + 1, n])
                                    dB_t[b, g, j, t, n] += gh0 * dtu0 + gh1 * dtu1
                                    sgB0 += gh0 * bb
                                    sgB1 += gh1 * bb
                                    a0 = decays[job, 0, i, n]
                                    a1 = decays[job, 1, i, n]
                                    w0 = gh0 * a0 * states[job, 0, i, n]
                                    w1 = gh1 * a1 * states[job, 1, i, n]
                                    dA_acc[job, k0, n] += dt0 * w0
                                    dA_acc[job, k1, n] += dt1 * w1
                                    sAw0 += A[d0, n] * w0
                                    sAw1 += A[d1, n] * w1
                                    carry[job, k0, n] = gh0 * a0  # dL/dh_{t-1} through h_t
                                    carry[job, k1, n] = gh1 * a1
                                step[job, 0, 4, i] = sgB0
                                step[job, 0, 5, i] = sAw0
                                step[job, 1, 4, i] = sgB1
                                step[job, 1, 5, i] = sAw1
                        else:
                            d0 = d_lo + k0
                            for i in range(tc - 1, -1, -1):
                                t = t0 + i
                                dt0 = step[job, 0, 0, i]
                                dtu0 = step[job, 0, 1, i]
                                dy0 = step[job, 0, 3, i]
                                sgB0 = zero
                                sAw0 = zero
                                for n in range(N):
                                    gh0 = carry[job, k0, n] + dy0 * Cm[b, g, t, n]
                                    dC_t[b, g, j, t, n] += dy0 * states[job, 0, i + 1, n]
                                    dB_t[b, g, j, t, n] += gh0 * dtu0
                                    sgB0 += gh0 * Bm[b, g, t, n]
                                    a0 = decays[job, 0, i, n]
                                    w0 = gh0 * a0 * states[job, 0, i, n]
                                    dA_acc[job, k0, n] += dt0 * w0
                                    sAw0 += A[d0, n] * w0
                                    carry[job, k0, n] = gh0 * a0
                                step[job, 0, 4, i] = sgB0
                                step[job, 0, 5, i] = sAw0
                        # t-pass: du, d(delta) and the dD / dbias sums from the per-step sums (vectorises over t)
                        for s in range(m):
                            d = d_lo + k0 + s
                            Dd = Dv[d]
                            for i in range(tc):
                                ti = t0u + np.uint64(i)
                                du[b, d, ti] = step[job, s, 3, i] * Dd + step[job, s, 0, i] * step[job, s, 4, i]
                            if softplus:
                                for i in range(tc):
                                    ti = t0u + np.uint64(i)
                                    ddt = step[job, s, 5, i] + u[b, d, ti] * step[job, s, 4, i]
                                    ddelta[b, d, ti] = ddt * step[job, s, 2, i]
                            else:
                                for i in range(tc):
                                    ti = t0u + np.uint64(i)
                                    ddelta[b, d, ti] = step[job, s, 5, i] + u[b, d, ti] * step[job, s, 4, i]
                            sD = zero
                            sb = zero
                            for i in range(tc):
                                ti = t0u + np.uint64(i)
                                sD += step[job, s, 3, i] * u[b, d, ti]
                                sb += ddelta[b, d, ti]
                            skip_bias_acc[job, k0 + s, 0] += sD
                            skip_bias_acc[job, k0 + s, 1] += sb
                for k in range(nd):
                    d = d_lo + k
                    dD_b[b, d] = skip_bias_acc[job, k, 0]
                    dbias_b[b, d] = skip_bias_acc[job, k, 1]
                    for n in range(N):
                        dA_b[b, d, n] = dA_acc[job, k, n]
                        dh0[b, d, n] = carry[job, k, n]

        return _fwd_kernel, _bwd_kernel


SPECIALISED_N = (8, 16)  # the state sizes of the shipped configs (cpu-small d_state 8, paper 16)
_KERNELS: dict[int, tuple] = {}


def kernels(N: int) -> tuple:
    """The (forward, backward) kernel pair for state size N (specialised for :data:`SPECIALISED_N`)."""
    key = int(N) if int(N) in SPECIALISED_N else 0
    if key not in _KERNELS:
        _KERNELS[key] = _make_kernels(key)
    return _KERNELS[key]


def _np(x: Tensor) -> np.ndarray:
    return x.detach().contiguous().numpy()


_POOL: tuple[int, int, ThreadPoolExecutor] | None = None  # (pid, workers, pool)


def num_threads() -> int:
    """Worker threads of the forward kernel: torch's intra-op thread count (``torch.set_num_threads``)."""
    return max(1, torch.get_num_threads())


def _run_jobs(kernel, njobs: int, *args) -> None:
    """Run ``kernel(j0, j1, *args)`` over [0, njobs) split into contiguous ranges, one per worker thread.

    Used for the forward kernel: it is ``nogil``, so plain Python threads run it in parallel, at half the compile
    time of numba's ``parallel=True``."""
    global _POOL
    workers = min(num_threads(), njobs)
    if workers <= 1:
        kernel(0, njobs, *args)
        return
    if _POOL is None or _POOL[0] != os.getpid() or _POOL[1] < workers:  # new after fork or when threads grow
        _POOL = (os.getpid(), workers, ThreadPoolExecutor(max_workers=workers, thread_name_prefix="fsi2p-scan"))
    bounds = [njobs * w // workers for w in range(workers + 1)]
    futures = [_POOL[2].submit(kernel, bounds[w], bounds[w + 1], *args) for w in range(1, workers)]
    kernel(bounds[0], bounds[1], *args)  # the calling thread takes the first range
    for f in futures:
        f.result()


def _tiles(batch: int, groups: int, Eg: int) -> int:
    """Channel tiles per group for the backward: about two jobs per numba thread (the backward is a numba
    ``prange``), few enough that the partial dB/dC buffers stay small."""
    threads = numba.get_num_threads() if AVAILABLE else 1
    return max(1, min(Eg, -(-2 * threads // (batch * groups))))


class _FusedScanFn(torch.autograd.Function):
    """autograd wrapper; all tensors arrive contiguous, in the compute dtype, B/C as (b, G, L, N)."""

    @staticmethod
    def forward(ctx, u, delta, A, Bt, Ct, D, z, delta_bias, h0, softplus: bool, chunk: int):  # type: ignore[override]
        nb, E, L = u.shape
        N = A.shape[1]
        T = max(1, min(int(chunk), L))
        nc = -(-L // T)
        dummy = u.new_zeros(1, 1, 1)
        Dv = D if D is not None else u.new_zeros(E)
        bias = delta_bias if delta_bias is not None else u.new_zeros(E)
        npdt = _np(u).dtype
        out = np.empty((nb, E, L), npdt)
        hs = np.empty((nb, E, nc, N), npdt)
        last = np.empty((nb, E, N), npdt)
        keep = any(ctx.needs_input_grad)
        tiny = (1, 1, 1)

        def kept(needed: bool) -> np.ndarray:  # (b, E, L), kept for the backward
            return np.empty((nb, E, L) if needed else tiny, npdt)

        gated = keep and z is not None
        outputs = ScanOutputs(y=out, y_pregate=kept(gated), chunk_states=hs, last_state=last, dt=kept(keep),
                              softplus_grad=kept(keep and softplus), sigmoid_z=kept(gated))
        inputs = ScanInputs(_np(u), _np(delta), _np(A), _np(Bt), _np(Ct), _np(Dv), _np(z if z is not None else dummy),
                            _np(bias), _np(h0 if h0 is not None else dummy))
        options = ScanOptions(one=np.ones(1, npdt), has_z=z is not None, has_h0=h0 is not None,
                              softplus=bool(softplus), chunk=T, keep=keep)
        fwd, _ = kernels(N)
        _run_jobs(fwd, nb * E, inputs, options, outputs)
        ctx.save_for_backward(u, A, Bt, Ct, Dv, z if z is not None else dummy)
        ctx.kept = outputs
        ctx.flags = (z is not None, D is not None, delta_bias is not None, h0 is not None, bool(softplus), T)
        return torch.from_numpy(out), torch.from_numpy(last)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gout, glast):  # type: ignore[override]
        u, A, Bt, Ct, Dv, z = ctx.saved_tensors
        has_z, has_D, has_bias, has_h0, softplus, T = ctx.flags
        nb, E, L = u.shape
        N = A.shape[1]
        G = Bt.shape[1]
        # numba's OpenMP layer shares libgomp with torch: starting it (even numba.get_num_threads) sets the
        # OpenMP thread count to NUMBA_NUM_THREADS (all cores). Follow torch's count and restore it afterwards.
        torch_threads = torch.get_num_threads()
        numba.set_num_threads(max(1, min(torch_threads, numba.config.NUMBA_NUM_THREADS)))
        ntiles = _tiles(nb, G, E // G)
        dtype = _np(u).dtype
        du = np.empty((nb, E, L), dtype)
        ddelta = np.empty((nb, E, L), dtype)
        dz = np.empty((nb, E, L) if has_z else (1, 1, 1), dtype)
        dA_b = np.empty((nb, E, N), dtype)
        dD_b = np.empty((nb, E), dtype)
        dbias_b = np.empty((nb, E), dtype)
        dB_t = np.zeros((nb, G, ntiles, L, N), dtype)
        dC_t = np.zeros((nb, G, ntiles, L, N), dtype)
        dh0 = np.empty((nb, E, N), dtype)
        gl = glast if glast is not None else u.new_zeros(nb, E, N)
        go = gout if gout is not None else torch.zeros_like(u)
        njobs, ts = nb * G * ntiles, -(-(E // G) // ntiles)
        _, bwd = kernels(N)
        k = ctx.kept
        bwd(
            BackwardInputs(_np(u), k.dt, k.softplus_grad, k.sigmoid_z, _np(A), _np(Bt), _np(Ct), _np(Dv), _np(z),
                           k.y_pregate, k.chunk_states, _np(go.to(u.dtype)), _np(gl.to(u.dtype))),
            BackwardOptions(one=np.ones(1, dtype), has_z=has_z, softplus=softplus, chunk=T, tiles=ntiles),
            ScanGrads(du, ddelta, dz, dA_b, dD_b, dbias_b, dB_t, dC_t, dh0),
            BackwardScratch(states=np.empty((njobs, 2, T + 1, N), dtype), decays=np.empty((njobs, 2, T + 1, N), dtype),
                            carry=np.empty((njobs, ts, N), dtype), dA_acc=np.empty((njobs, ts, N), dtype),
                            skip_bias_acc=np.empty((njobs, ts, 2), dtype), step=np.empty((njobs, 2, 6, T), dtype)),
        )
        torch.set_num_threads(torch_threads)
        t = torch.from_numpy
        return (
            t(du), t(ddelta), t(dA_b.sum(0)), t(dB_t.sum(2)), t(dC_t.sum(2)),
            t(dD_b.sum(0)) if has_D else None, t(dz) if has_z else None,
            t(dbias_b.sum(0)) if has_bias else None, t(dh0) if has_h0 else None, None, None,
        )


def selective_scan_fused(
    u: Tensor,
    delta: Tensor,
    A: Tensor,
    B: Tensor,
    C: Tensor,
    D: Tensor | None = None,
    z: Tensor | None = None,
    delta_bias: Tensor | None = None,
    delta_softplus: bool = False,
    h0: Tensor | None = None,
    return_last_state: bool = False,
    chunk_size: int = DEFAULT_CHUNK,
) -> Tensor | tuple[Tensor, Tensor]:
    """Same contract as :func:`fsi2p.models.ssm.ref.selective_scan_ref`, on CPU tensors only.

    y (b, E, L) in u's dtype [, last state (b, E, N) in the compute dtype]. ``chunk_size`` T is the backward's
    recompute window; memory kept for the backward is the inputs, the (b, E, ceil(L/T), N) chunk-start states
    and, with z, the pre-gate output (b, E, L).
    """
    _require()
    B, C = check_inputs(u, delta, A, B, C, D, z, delta_bias, h0)
    if u.device.type != "cpu":
        raise FsI2PError(f"selective_scan backend 'fused' runs on CPU tensors, got device {u.device}")
    out_dtype, cd = u.dtype, compute_dtype(u)

    def prep(x: Tensor | None) -> Tensor | None:
        return None if x is None else x.to(cd).contiguous()

    Bt = B.to(cd).transpose(-1, -2).contiguous()  # (b, G, L, N): the N-loop reads contiguous memory
    Ct = C.to(cd).transpose(-1, -2).contiguous()
    y, last = _FusedScanFn.apply(
        prep(u), prep(delta), prep(A), Bt, Ct, prep(D), prep(z), prep(delta_bias), prep(h0),
        bool(delta_softplus), int(chunk_size),
    )
    y = y.to(out_dtype)
    return (y, last) if return_last_state else y


def warmup(dtypes: tuple[torch.dtype, ...] = (torch.float32,)) -> dict[str, float]:
    """Compile (or load from the numba cache) the kernels for ``dtypes``; returns seconds per dtype."""
    _require()
    times = {}
    for dt in dtypes:
        t0 = time.perf_counter()
        g = torch.Generator().manual_seed(0)
        u = torch.randn(1, 2, 3, dtype=dt, generator=g, requires_grad=True)
        delta = torch.rand(1, 2, 3, dtype=dt, generator=g)
        A = -torch.rand(2, 2, dtype=dt, generator=g)
        Bm = torch.randn(1, 2, 3, dtype=dt, generator=g)
        y = selective_scan_fused(u, delta, A, Bm, Bm, z=delta, delta_softplus=True)
        y.sum().backward()
        times[str(dt).replace("torch.", "")] = time.perf_counter() - t0
    return times


def cache_dir() -> str | None:
    """Where numba caches the compiled kernels (None when numba is missing)."""
    if not AVAILABLE:
        return None
    return os.environ.get("NUMBA_CACHE_DIR") or os.path.join(os.path.dirname(__file__), "__pycache__")
