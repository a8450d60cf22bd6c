"""Selective scan of Mamba-1 with an initial state, five implementations behind one contract:

    y, h_L = selective_scan(u, dt, dt_bias, A, B, C, D, h0, keep=None, z=None)

    u, dt : [Bt, L, E]   input (after conv + SiLU) and raw (pre-softplus) step sizes
    dt_bias: [E]         Delta = softplus(dt + dt_bias)
    A     : [E, N]       negative diagonal state matrix
    B, C  : [Bt, L, N]   input-dependent input / output projections
    D     : [E]          skip
    h0    : [Bt, E, N]   state before the first token
    keep  : [Bt, L]      optional; 0 where a new episode starts at token t (the state before it is dropped)
    h_t   = exp(Delta_t A) * keep_t * h_{t-1} + Delta_t B_t u_t ;  y_t = <C_t, h_t> + D u_t

``keep`` folds into the decay (``exp(Delta_t A) keep_t``), so every implementation's forward and backward treat
it as part of the decay: no state and no gradient crosses a reset.

* :func:`scan_reference` -- plain autograd loop (``unbind``, no ``x[:, t]`` slicing); the oracle of the tests.
* :class:`ChunkedScan` -- memory-lean autograd.Function: the forward keeps only the states at chunk starts,
  the backward recomputes one chunk at a time. Never materializes ``[Bt, L, E, N]``.
* :class:`WarpScan` -- the same algorithm as fused Warp kernels (one thread per (batch, channel), the
  state in registers, chunk checkpoints); the backward runs one kernel per chunk that recomputes the chunk's
  states and writes the per-channel terms of dB and the states channel-last (coalesced), and torch reduces
  them over channels to dB and dC. Runs on CUDA and on the Warp CPU device. (Why not one launch with atomics on
  dB/dC: docs/benchmarking.md#where-does-the-updates-time-go.)
* :class:`WarpTiledScan` (``impl="fused"``) -- WarpScan's forward, the backward in one tiled launch whose
  blocks reduce dB and dC over channels token by token (no per-channel terms in memory), and optionally the
  Mamba gate fused in (``z``: returns ``y * SiLU(z)``); the CUDA default (docs/benchmarking.md).

* :class:`loco_warp.models.cpu_scan.CpuScan` (``impl="cpu"``) -- ChunkedScan's algorithm as compiled C for the
  CPU (OpenMP over the trajectories, SIMD over the states); built on first use when a C compiler exists.

With ``z`` the other implementations apply the gate in torch. ``impl="auto"`` (:func:`auto_impl`) picks
WarpTiledScan on CUDA when ``N == 16`` (the compiled state width) and the inputs are fp32, CpuScan on the CPU
(fp32, a C compiler present), else ChunkedScan.
"""

from __future__ import annotations

import contextlib
import inspect

import torch
import torch.nn.functional as F
import warp as wp

CHUNK = 16
"""Tokens between stored states (memory of the stored states: L / CHUNK x [Bt, E, N])."""
REDUCTIONS = ("tile", "shuffle")
"""How the fused backward sums dB_t and dC_t over a block's channels each token: ``"tile"``, Warp's
``tile_sum`` (any device); ``"shuffle"``, a warp reduce-scatter (31 shuffles for the 32 values) and one
barrier (CUDA, blocks of whole warps; elsewhere it falls back to ``"tile"``)."""


def scan_reference(u, dt, dt_bias, A, B, C, D, h0, keep=None):
    """Sequential reference; autograd through every step (memory O(L * Bt * E * N))."""
    delta = F.softplus(dt + dt_bias)
    h = h0
    ys = []
    keeps = keep.unbind(1) if keep is not None else [None] * u.shape[1]
    for u_t, d_t, b_t, c_t, k_t in zip(u.unbind(1), delta.unbind(1), B.unbind(1), C.unbind(1), keeps, strict=True):
        if k_t is not None:
            h = h * k_t[:, None, None]
        h = torch.exp(d_t[..., None] * A) * h + (d_t * u_t)[..., None] * b_t[:, None, :]
        ys.append((h * c_t[:, None, :]).sum(-1) + D * u_t)
    return torch.stack(ys, dim=1), h


def _chunk_states(delta, du, A, B, h, t0, t1, dA, hs, keep=None):
    """Decays ``exp(Delta_t A)`` (times ``keep [L, Bt]``, time-major) into ``dA[:k]`` and states
    ``h_t = exp(Delta_t A) h_{t-1} + Delta_t u_t B_t``
    into ``hs[:k]`` of the time-major tokens ``[t0, t1)`` (k of them) from state ``h``: the decays and inputs of
    the chunk at once, then one fused multiply-add per token."""
    k = t1 - t0
    dA, hs = dA[:k], hs[:k]
    torch.mul(delta[t0:t1, :, :, None], A, out=dA).exp_()
    if keep is not None:
        dA.mul_(keep[t0:t1, :, None, None])
    torch.mul(du[t0:t1, :, :, None], B[t0:t1, :, None, :], out=hs)
    for i in range(k):
        hs[i].addcmul_(dA[i], h)
        h = hs[i]
    return dA, hs


class ChunkedScan(torch.autograd.Function):
    """Chunk-checkpointed scan in plain torch (CPU fallback and any d_state).

    Time-major ``[L, Bt, ...]`` inside, so that every token's ``[Bt, E, N]`` state is contiguous. Forward: chunk
    by chunk (CHUNK tokens), :func:`_chunk_states` and the chunk's outputs at once; only the states at chunk
    starts are kept. Backward: per chunk (last first), the chunk's decays and states are recomputed the same way,
    the state adjoint runs back one token at a time (two fused ops per token), and the chunk's gradients are
    formed from its states and adjoints at once (the analytic gradient of :func:`scan_reference`). Extra memory:
    four ``[CHUNK, Bt, E, N]`` buffers.
    """

    @staticmethod
    def forward(ctx, u, dt, dt_bias, A, B, C, D, h0, keep=None):
        with torch.no_grad():
            bt, L, e = u.shape
            n = A.shape[-1]
            pre = (dt.transpose(0, 1) + dt_bias).contiguous()  # time-major [L, Bt, E]
            delta = F.softplus(pre)
            u_tm = u.transpose(0, 1).contiguous()
            du = delta * u_tm
            B_tm, C_tm = B.transpose(0, 1).contiguous(), C.transpose(0, 1).contiguous()
            keep_tm = None if keep is None else keep.to(u.dtype).t().contiguous()
            y = torch.empty(L, bt, e, dtype=u.dtype, device=u.device)
            dA = torch.empty(CHUNK, bt, e, n, dtype=u.dtype, device=u.device)
            hs = torch.empty(2, CHUNK, bt, e, n, dtype=u.dtype, device=u.device)  # alternating: h is the last one
            kept, h = [], h0
            for c, t0 in enumerate(range(0, L, CHUNK)):
                t1 = min(L, t0 + CHUNK)
                kept.append(h if c == 0 else h.clone())
                _, hs_c = _chunk_states(delta, du, A, B_tm, h, t0, t1, dA, hs[c % 2], keep_tm)
                torch.matmul(hs_c, C_tm[t0:t1, :, :, None], out=y[t0:t1, :, :, None])  # <C_t, h_t>
                h = hs_c[-1]
            y.addcmul_(u_tm, D)
            h = h.clone()
        ctx.has_keep = keep_tm is not None
        ctx.save_for_backward(u_tm, pre, A, B_tm, C_tm, D, *([keep_tm] if ctx.has_keep else []), *kept)
        return y.transpose(0, 1).contiguous(), h

    @staticmethod
    def backward(ctx, gy, gh_last):
        u_tm, pre, A, B_tm, C_tm, D, *kept = ctx.saved_tensors  # time-major [L, Bt, ...]
        keep_tm = kept.pop(0) if ctx.has_keep else None
        L, bt, e = u_tm.shape
        n = A.shape[-1]
        delta = F.softplus(pre)
        du = delta * u_tm
        gy_tm = torch.zeros_like(u_tm) if gy is None else gy.transpose(0, 1).contiguous()
        gdelta, gu = torch.empty_like(delta), torch.empty_like(u_tm)
        gB, gC = torch.empty_like(B_tm), torch.empty_like(C_tm)
        gA = torch.zeros_like(A)
        g = gh_last.clone() if gh_last is not None else torch.zeros_like(kept[0])  # adjoint of the last state
        g_buf = torch.empty_like(g)
        dA_buf, hs_buf, G_buf, P_buf = (torch.empty(CHUNK, bt, e, n, dtype=u_tm.dtype, device=u_tm.device)
                                        for _ in range(4))
        for c in range(len(kept) - 1, -1, -1):
            t0, t1 = c * CHUNK, min(L, (c + 1) * CHUNK)
            k = t1 - t0
            h_start = kept[c]
            dA, hs = _chunk_states(delta, du, A, B_tm, h_start, t0, t1, dA_buf, hs_buf, keep_tm)
            G, P = G_buf[:k], P_buf[:k]
            # adjoint of h_t: G_t = C_t gy_t + exp(Delta_{t+1} A) G_{t+1}; g is the part from the later tokens
            torch.mul(gy_tm[t0:t1, :, :, None], C_tm[t0:t1, :, None, :], out=G)
            for i in range(k - 1, -1, -1):
                G[i].add_(g)
                g = torch.mul(G[i], dA[i], out=P[i])
            g = g_buf.copy_(g)  # adjoint of the state before the chunk
            P[0].mul_(h_start)  # P_t = G_t exp(Delta_t A) h_{t-1} = dL/d(Delta_t A_en)
            P[1:].mul_(hs[: k - 1])
            gdelta_c = (P * A).sum(-1)  # [k, Bt, E]
            gA += (P * delta[t0:t1, :, :, None]).sum((0, 1))
            GB = torch.matmul(G, B_tm[t0:t1, :, :, None]).squeeze(-1)  # sum_n G_t B_t
            gdelta[t0:t1] = torch.addcmul(gdelta_c, u_tm[t0:t1], GB)
            gu[t0:t1] = torch.addcmul(gy_tm[t0:t1] * D, delta[t0:t1], GB)
            torch.matmul(du[t0:t1, :, None, :], G, out=gB[t0:t1, :, None, :])
            torch.matmul(gy_tm[t0:t1, :, None, :], hs, out=gC[t0:t1, :, None, :])
        gdt = torch.ops.aten.softplus_backward(gdelta, pre, 1.0, 20.0)
        gbias = gdt.sum((0, 1))
        gD = (gy_tm * u_tm).sum((0, 1))
        return (gu.transpose(0, 1), gdt.transpose(0, 1), gbias, gA, gB.transpose(0, 1), gC.transpose(0, 1), gD,
                g.clone(), None)


# ----------------------------------------------------------------------------------------------
# Warp kernels (d_state fixed at 16)
N_STATE = 16
_vec = wp.types.vector(length=N_STATE, dtype=wp.float32)


@wp.func
def _softplus(x: float):
    if x > 20.0:
        return x
    return wp.log(1.0 + wp.exp(x))


@wp.kernel(enable_backward=False)
def _scan_fwd_kernel(
    u: wp.array3d[wp.float32],
    dt: wp.array3d[wp.float32],
    dt_bias: wp.array[wp.float32],
    A: wp.array2d[wp.float32],
    Bm: wp.array3d[wp.float32],
    Cm: wp.array3d[wp.float32],
    D: wp.array[wp.float32],
    h0: wp.array3d[wp.float32],
    keep: wp.array2d[wp.float32],
    use_keep: int,
    z: wp.array3d[wp.float32],
    gated: int,
    chunk: int,
    save: int,
    y: wp.array3d[wp.float32],
    h_ck: wp.array4d[wp.float32],
    h_last: wp.array3d[wp.float32],
):
    """One thread per (batch, channel) over all tokens; ``gated``: writes ``y * SiLU(z)`` (z may be a strided
    view; a placeholder otherwise). ``save``: the states at chunk starts into ``h_ck``."""
    b, e = wp.tid()
    L = u.shape[1]
    h = _vec()
    a = _vec()
    for n in range(N_STATE):
        h[n] = h0[b, e, n]
        a[n] = A[e, n]
    bias = dt_bias[e]
    d_skip = D[e]
    for t in range(L):
        if save != 0 and t % chunk == 0:
            for n in range(N_STATE):
                h_ck[b, t // chunk, e, n] = h[n]
        x = u[b, t, e]
        d = _softplus(dt[b, t, e] + bias)
        kp = float(1.0)
        if use_keep != 0:
            kp = keep[b, t]
        acc = float(0.0)
        for n in range(N_STATE):
            hn = wp.exp(d * a[n]) * kp * h[n] + d * x * Bm[b, t, n]
            h[n] = hn
            acc += hn * Cm[b, t, n]
        val = acc + d_skip * x
        if gated != 0:
            zz = z[b, t, e]
            val = val * zz / (1.0 + wp.exp(-zz))
        y[b, t, e] = val
    for n in range(N_STATE):
        h_last[b, e, n] = h[n]


@wp.kernel(enable_backward=False)
def _scan_bwd_chunk_kernel(
    u: wp.array3d[wp.float32],
    dt: wp.array3d[wp.float32],
    dt_bias: wp.array[wp.float32],
    A: wp.array2d[wp.float32],
    Bm: wp.array3d[wp.float32],
    Cm: wp.array3d[wp.float32],
    D: wp.array[wp.float32],
    h_ck: wp.array4d[wp.float32],
    gy: wp.array3d[wp.float32],
    keep: wp.array2d[wp.float32],
    use_keep: int,
    c: int,
    t0: int,
    t1: int,
    hs: wp.array4d[wp.float32],
    gh: wp.array3d[wp.float32],
    gu: wp.array3d[wp.float32],
    gdt: wp.array3d[wp.float32],
    gB_part: wp.array4d[wp.float32],
    gA_part: wp.array3d[wp.float32],
    gD_part: wp.array2d[wp.float32],
    gbias_part: wp.array2d[wp.float32],
):
    """One chunk [t0, t1) of the backward sweep, for every (batch, channel).

    Writes the chunk's states ``hs[b, t - t0, n, e]`` (the caller forms dC from them) and the per-channel
    terms of dB ``gB_part[b, t - t0, n, e]`` (summed over channels by the caller): channel-last, so the
    threads of a warp (consecutive channels) write consecutive addresses, and no atomics. ``gh`` carries the
    state adjoint from chunk to chunk; ``gA_part``, ``gD_part`` and ``gbias_part`` accumulate over chunks."""
    b, e = wp.tid()
    a = _vec()
    g = _vec()
    h = _vec()
    ga = _vec()
    for n in range(N_STATE):
        a[n] = A[e, n]
        g[n] = gh[b, e, n]
        h[n] = h_ck[b, c, e, n]
        ga[n] = gA_part[b, e, n]
    bias = dt_bias[e]
    d_skip = D[e]
    for t in range(t0, t1):
        x = u[b, t, e]
        d = _softplus(dt[b, t, e] + bias)
        kp = float(1.0)
        if use_keep != 0:
            kp = keep[b, t]
        for n in range(N_STATE):
            h[n] = wp.exp(d * a[n]) * kp * h[n] + d * x * Bm[b, t, n]
            hs[b, t - t0, n, e] = h[n]
    gd_acc = float(0.0)
    gbias_acc = float(0.0)
    for tt in range(t1 - t0):
        t = t1 - 1 - tt
        x = u[b, t, e]
        pre = dt[b, t, e] + bias
        d = _softplus(pre)
        g_y = gy[b, t, e]
        gd_acc += g_y * x
        gx = g_y * d_skip
        gdelta = float(0.0)
        kp = float(1.0)
        if use_keep != 0:
            kp = keep[b, t]
        for n in range(N_STATE):
            h_prev = float(0.0)
            if t > t0:
                h_prev = hs[b, t - t0 - 1, n, e]
            else:
                h_prev = h_ck[b, c, e, n]
            b_n = Bm[b, t, n]
            g_h = g[n] + g_y * Cm[b, t, n]
            gB_part[b, t - t0, n, e] = g_h * d * x
            da = wp.exp(d * a[n]) * kp
            gdelta += g_h * (a[n] * da * h_prev + x * b_n)
            gx += g_h * d * b_n
            ga[n] += g_h * da * d * h_prev
            g[n] = g_h * da
        g_pre = gdelta / (1.0 + wp.exp(-pre))
        gdt[b, t, e] = g_pre
        gbias_acc += g_pre
        gu[b, t, e] = gx
    for n in range(N_STATE):
        gh[b, e, n] = g[n]
        gA_part[b, e, n] = ga[n]
    gD_part[b, e] += gd_acc
    gbias_part[b, e] += gbias_acc


SUB = wp.constant(4)
"""Tokens whose states the tiled backward keeps in registers at once (a sub-chunk of a CHUNK)."""
STATE_SPLITS = (1, 2, 4)
"""Passes the tiled backward may split the N_STATE states into (``state_split``): each pass sweeps the sequence
for N_STATE / split of them, so a thread holds that many states' registers (sm_90 cubin, NVRTC: 255 registers
and a 320-byte stack frame with all 16 at once, i.e. one 256-thread block per SM; scripts/gpu_host/kernel_regs.py)."""


@wp.func
def _keep(keep: wp.array2d[wp.float32], use_keep: int, b: int, t: int):
    if use_keep != 0:
        return keep[b, t]
    return 1.0


_SHUFFLE_REDUCE = """
#if defined(__CUDA_ARCH__)
    // Block sum of the M floats of v, one result per component: a reduce-scatter within each warp (M - 1
    // shuffles; after the step of offset o a lane keeps the half of its values whose index has bit o equal to
    // its own, so lane l ends with the sum over its group of M lanes of component l % M), a butterfly over the
    // 32 / M groups, then the warps' sums through shared memory. Two buffers by call parity: the next call's
    // writes cannot race this call's reads (one sync a call; the caller alternates the parity).
    constexpr int M = @M@;
    __shared__ float part[2][32][M];
    const int lane = tid & 31, warp = tid >> 5, nwarps = nthreads >> 5;
    float w[M];
    #pragma unroll
    for (int i = 0; i < M; ++i) w[i] = v[i];
    #pragma unroll
    for (int o = M / 2; o >= 1; o >>= 1) {
        const bool up = (lane & o) != 0;
        #pragma unroll
        for (int i = 0; i < o; ++i) {
            const float send = up ? w[i] : w[i + o];
            const float keep = up ? w[i + o] : w[i];
            w[i] = keep + __shfl_xor_sync(0xffffffffu, send, o);
        }
    }
    #pragma unroll
    for (int o = M; o < 32; o <<= 1) w[0] += __shfl_xor_sync(0xffffffffu, w[0], o);
    if (lane < M) part[parity][warp][lane] = w[0];
    __syncthreads();
    if (warp == 0 && lane < M) {
        float acc = 0.0f;
        for (int k = 0; k < nwarps; ++k) acc += part[parity][k][lane];
        out[base + lane] = acc;
    }
#endif
"""


def _make_scan_bwd_tiled_kernel(ns: int, max_registers: int | None = None):
    """The tiled backward for passes of ``ns`` states each (N_STATE / ns passes, a launch argument checks it);
    ``max_registers``: CUDA's per-thread register cap (``__maxnreg__``) for it, None = the compiler's choice."""
    vec_h = wp.types.vector(length=ns, dtype=wp.float32)
    sub_h = wp.types.matrix(shape=(5, ns), dtype=wp.float32)  # SUB + 1 rows: the state before, then SUB
    vec_bc = wp.types.vector(length=2 * ns, dtype=wp.float32)

    def shuffle_reduce(v: vec_bc, tid: int, nthreads: int, parity: int, out: wp.array[wp.float32], base: int):
        """CUDA only (a no-op elsewhere): ``out[base + i] = sum over the block's threads of v[i]``, i < 2 ns,
        for a block of ``nthreads`` (a multiple of 32, at most 1024) threads; ``tid``: the thread's index in the
        block. Every thread of the block must call it (a barrier inside)."""
        ...

    # the stub's body never names vec_bc, so its (postponed) annotations cannot see it: give them as types
    shuffle_reduce.__annotations__ = {"v": vec_bc, "tid": int, "nthreads": int, "parity": int,
                                      "out": wp.array[wp.float32], "base": int}
    shuffle_reduce = wp.func_native(_SHUFFLE_REDUCE.replace("@M@", str(2 * ns)))(shuffle_reduce)

    @wp.func
    def advance(h: vec_h, a: vec_h, d: float, x: float, kp: float, Bm: wp.array3d[wp.float32], b: int, t: int,
                n0: int):
        """One token of the state recursion for states n0..n0+ns: ``exp(d a) * keep * h + d x B_t``."""
        out = vec_h()
        for n in range(ns):
            out[n] = wp.exp(d * a[n]) * kp * h[n] + d * x * Bm[b, t, n0 + n]
        return out

    def kernel(
        u: wp.array3d[wp.float32],
        dt: wp.array3d[wp.float32],
        dt_bias: wp.array[wp.float32],
        A: wp.array2d[wp.float32],
        Bm: wp.array3d[wp.float32],
        Cm: wp.array3d[wp.float32],
        D: wp.array[wp.float32],
        h_ck: wp.array4d[wp.float32],
        gy: wp.array3d[wp.float32],
        keep: wp.array2d[wp.float32],
        use_keep: int,
        z: wp.array3d[wp.float32],
        gated: int,
        chunk: int,
        n_pass: int,
        gh: wp.array3d[wp.float32],
        gu: wp.array3d[wp.float32],
        gdt: wp.array3d[wp.float32],
        gBC: wp.array3d[vec_bc],
        gA_part: wp.array3d[wp.float32],
        gD_part: wp.array2d[wp.float32],
        gbias_part: wp.array2d[wp.float32],
        gz: wp.array3d[wp.float32],
        shuffle: int,
        gBC_flat: wp.array[wp.float32],
    ):
        b, grp, lane = wp.tid()
        e = grp * wp.block_dim() + lane
        L = u.shape[1]
        bias = dt_bias[e]
        d_skip = D[e]
        gd_acc = float(0.0)
        gbias_acc = float(0.0)
        n_chunks = (L + chunk - 1) // chunk
        calls = int(0)  # block reductions so far: their parity picks the shuffle path's shared buffer
        for p in range(n_pass):  # a runtime bound: one copy of the body, registers for ns states
            n0 = p * ns
            first = p == 0  # the terms outside the sum over states (D, the skip path) go in once
            a = vec_h()
            g = vec_h()
            ga = vec_h()
            for n in range(ns):
                a[n] = A[e, n0 + n]
                g[n] = gh[b, e, n0 + n]
            for cc in range(n_chunks):
                c = n_chunks - 1 - cc
                t0 = c * chunk
                t1 = wp.min(L, t0 + chunk)
                n_sub = (t1 - t0 + SUB - 1) // SUB
                for ss in range(n_sub):
                    s0 = t0 + (n_sub - 1 - ss) * SUB
                    h = vec_h()
                    for n in range(ns):
                        h[n] = h_ck[b, c, e, n0 + n]
                    for t in range(t0, s0):
                        h = advance(h, a, _softplus(dt[b, t, e] + bias), u[b, t, e], _keep(keep, use_keep, b, t),
                                    Bm, b, t, n0)
                    H = sub_h()  # H[0]: the state before the sub-chunk, H[i + 1]: after its token i
                    for n in range(ns):
                        H[0, n] = h[n]
                    for i in range(SUB):
                        t = s0 + i
                        if t < t1:
                            h = advance(h, a, _softplus(dt[b, t, e] + bias), u[b, t, e],
                                        _keep(keep, use_keep, b, t), Bm, b, t, n0)
                            for n in range(ns):
                                H[i + 1, n] = h[n]
                    for ii in range(SUB):
                        i = SUB - 1 - ii
                        t = s0 + i
                        if t < t1:  # the same for every thread of the block: all reach the reduction below
                            x = u[b, t, e]
                            pre = dt[b, t, e] + bias
                            d = _softplus(pre)
                            g_y = gy[b, t, e]
                            if gated != 0:  # out = y SiLU(z): dL/dy = g SiLU(z), dL/dz = g y SiLU'(z)
                                y_t = float(0.0)  # this pass's share of y_t (linear in it, so is dL/dz)
                                if first:
                                    y_t = d_skip * x
                                for n in range(ns):
                                    y_t += Cm[b, t, n0 + n] * H[i + 1, n]
                                zz = z[b, t, e]
                                sg = 1.0 / (1.0 + wp.exp(-zz))
                                gz_t = g_y * y_t * sg * (1.0 + zz * (1.0 - sg))
                                if first:
                                    gz[b, t, e] = gz_t
                                else:
                                    gz[b, t, e] = gz[b, t, e] + gz_t
                                g_y = g_y * zz * sg
                            gx = float(0.0)
                            if first:
                                gd_acc += g_y * x
                                gx = g_y * d_skip
                            gdelta = float(0.0)
                            kp = _keep(keep, use_keep, b, t)
                            v = vec_bc()
                            for n in range(ns):
                                h_prev = H[i, n]
                                b_n = Bm[b, t, n0 + n]
                                g_h = g[n] + g_y * Cm[b, t, n0 + n]
                                da = wp.exp(d * a[n]) * kp
                                v[n] = g_h * d * x  # this channel's term of dB_t
                                v[ns + n] = g_y * H[i + 1, n]  # and of dC_t
                                gdelta += g_h * (a[n] * da * h_prev + x * b_n)
                                gx += g_h * d * b_n
                                ga[n] += g_h * da * d * h_prev
                                g[n] = g_h * da
                            slot = grp * n_pass + p
                            if shuffle != 0:  # CUDA: warp shuffles (the same for every thread of the block)
                                shuffle_reduce(v, lane, wp.block_dim(), calls % 2, gBC_flat,
                                               ((b * L + t) * gBC.shape[2] + slot) * (2 * ns))
                            else:
                                wp.tile_store(gBC[b, t], wp.tile_sum(wp.tile(v, preserve_type=True)), offset=(slot,))
                            calls += 1
                            g_pre = gdelta / (1.0 + wp.exp(-pre))
                            gbias_acc += g_pre
                            if first:
                                gdt[b, t, e] = g_pre
                                gu[b, t, e] = gx
                            else:
                                gdt[b, t, e] = gdt[b, t, e] + g_pre
                                gu[b, t, e] = gu[b, t, e] + gx
            for n in range(ns):
                gh[b, e, n0 + n] = g[n]
                gA_part[b, e, n0 + n] = ga[n]
        gD_part[b, e] = gd_acc
        gbias_part[b, e] = gbias_acc

    kernel.__doc__ = f"""The whole backward sweep in one launch ({ns} of the N_STATE states per pass): one block
    per (batch row, group of block_dim channels), one thread per channel.

    Per pass (``n_pass = N_STATE / {ns}``; the state adjoints of different states are independent), per chunk
    (last first) and per sub-chunk of SUB tokens (last first), each thread recomputes its states from the
    chunk's checkpoint up to the sub-chunk and keeps the sub-chunk's SUB states in registers, then runs the
    state adjoint back through them. The pass's dB_t and dC_t (sums over channels) are block reductions, one
    per token, written as ``gBC[b, t, group * n_pass + pass]``, summed over the block's channels (the caller
    sums the groups): no per-channel ``[Bt, L, E, N]`` terms go through memory. The per-token gradients (du,
    ddt, dz) are sums over states: the first pass writes them, the others add to them. ``gh`` holds the adjoint
    of the last state on entry and that of ``h0`` on exit. ``gated``: ``gy`` is the gradient of
    ``y * SiLU(z)``; y is recomputed from the states and ``gz`` written."""
    name = f"_scan_bwd_tiled_kernel_{ns}" + (f"_r{max_registers}" if max_registers else "")
    return wp.kernel(kernel, name=name, enable_backward=False, cuda_max_registers=max_registers), vec_bc


_SCAN_BWD_TILED = {(1, None): _make_scan_bwd_tiled_kernel(N_STATE)}
"""(state split, register cap) -> (tiled backward kernel, its dB/dC vector type); the default at import, so the
module's content (and its kernel-cache entry) is that of the default unless a model asks for another."""


def tiled_bwd_kernel(split: int = 1, max_registers: int | None = None):
    """The tiled backward for ``split`` passes over the states (:data:`STATE_SPLITS`) under a per-thread register
    cap (``max_registers``, 32..255; None: the compiler's choice), built on first use. Ask for it before the
    first launch of the module (a model does so when built): a new kernel makes Warp rebuild the module."""
    if split not in STATE_SPLITS:
        raise ValueError(f"the fused scan's state_split must be one of {STATE_SPLITS}, got {split}")
    if max_registers is not None and not 32 <= max_registers <= 255:
        raise ValueError(f"the fused scan's max_registers must be in 32..255 (or none), got {max_registers}")
    key = (split, max_registers)
    if key not in _SCAN_BWD_TILED:
        _SCAN_BWD_TILED[key] = _make_scan_bwd_tiled_kernel(N_STATE // split, max_registers)
    return _SCAN_BWD_TILED[key]


def set_fast_math(enabled: bool) -> None:
    """CUDA fast math for this module's Warp kernels (``--use_fast_math``: approximate exp, log and division,
    denormals flushed to zero); off by default, ignored on the CPU. It is a Warp module option, so one setting
    holds for every model of the process, the last one asked for (a change rebuilds the module once, from the
    kernel cache when it has that variant)."""
    if wp.get_module_options(__name__).get("fast_math", False) != bool(enabled):
        wp.set_module_options({"fast_math": bool(enabled)}, module=__name__)


_CAPTURE_STREAMS: dict[int, wp.Stream] = {}
"""Warp streams of the torch streams a :class:`WarpCapture` is open on, by CUDA stream handle."""


def _torch_stream_scope():
    """``wp.ScopedStream`` on torch's current stream. Outside a capture it first waits for the work queued on
    Warp's own stream (as ``ScopedStream`` does by default); inside a torch CUDA-graph capture it does not (a
    capturing stream may not wait on an event recorded outside the capture) and uses the Warp stream that
    :class:`WarpCapture` registered, if any."""
    ts = torch.cuda.current_stream()
    if not torch.cuda.is_current_stream_capturing():
        return wp.ScopedStream(wp.stream_from_torch(ts))
    ws = _CAPTURE_STREAMS.get(ts.cuda_stream)
    return wp.ScopedStream(ws if ws is not None else wp.stream_from_torch(ts), sync_enter=False)


class WarpCapture:
    """Open inside ``torch.cuda.graph(graph, stream=torch_stream)`` around code that launches this module's (and
    :mod:`~loco_warp.models.causal_conv`'s) Warp kernels: the capture is registered with Warp as an external one,
    so Warp keeps the modules the captured launches use loaded (a module rebuilt later, e.g. by new kernels or
    options, does not unload them) for as long as the Warp graph lives; the launches use one Warp stream for
    ``torch_stream``, made here (make this object before the capture begins). After the block, ``graph`` is that
    Warp graph: keep it as long as the torch graph. ``mode`` is the capture mode the torch capture was opened with
    (``torch.cuda.graph``'s ``capture_error_mode``: "global", its default, or "thread_local")."""

    def __init__(self, torch_stream: torch.cuda.Stream, mode: str = "global"):
        if mode not in ("global", "thread_local"):
            raise ValueError(f"WarpCapture: mode must be 'global' or 'thread_local', got {mode!r}")
        wp.init()
        self.torch_stream = torch_stream
        self.stream = wp.stream_from_torch(torch_stream)  # registers the stream with Warp, outside the capture
        self.mode = mode
        self.graph = None

    def __enter__(self) -> WarpCapture:
        kind = wp.CaptureMode.GLOBAL if self.mode == "global" else wp.CaptureMode.THREAD_LOCAL
        mode = ({"capture_mode": kind} if "capture_mode" in inspect.signature(wp.capture_begin).parameters else {})
        wp.capture_begin(stream=self.stream, external=True, **mode)
        _CAPTURE_STREAMS[self.torch_stream.cuda_stream] = self.stream
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        _CAPTURE_STREAMS.pop(self.torch_stream.cuda_stream, None)
        if exc_type is None:
            self.graph = wp.capture_end(stream=self.stream)
        else:
            with contextlib.suppress(Exception):
                wp.capture_end(stream=self.stream)


def _launch(kernel, dim, inputs, device):
    with wp.ScopedDevice(device):
        if device.startswith("cuda"):
            with _torch_stream_scope():
                wp.launch(kernel, dim=dim, inputs=inputs)
        else:
            wp.launch(kernel, dim=dim, inputs=inputs)


def _launch_tiled(kernel, blocks, block_dim: int, inputs, device):
    """``wp.launch_tiled`` on torch's current stream; on the Warp CPU device the block's threads run as
    cooperative fibers (``warp.config.enable_cpu_blocks``, switched on for this launch only)."""
    with wp.ScopedDevice(device):
        if device.startswith("cuda"):
            with _torch_stream_scope():
                wp.launch_tiled(kernel, dim=blocks, inputs=inputs, block_dim=block_dim)
            return
        old, wp.config.enable_cpu_blocks = wp.config.enable_cpu_blocks, True
        try:
            wp.launch_tiled(kernel, dim=blocks, inputs=inputs, block_dim=block_dim)
        finally:
            wp.config.enable_cpu_blocks = old


def _keep_args(keep, u: torch.Tensor):
    """Kernel arguments (keep array, use_keep) for an optional ``keep [Bt, L]``; a 1x1 placeholder if None."""
    if keep is None:
        return torch.ones(1, 1, device=u.device), 0
    return keep.detach().float().contiguous(), 1


def _warp_device(t: torch.Tensor) -> str:
    return "cpu" if t.device.type == "cpu" else f"cuda:{t.device.index or 0}"


class WarpScan(torch.autograd.Function):
    """Fused Warp scan (forward in one launch; backward by chunk recomputation, one launch per chunk)."""

    @staticmethod
    def forward(ctx, u, dt, dt_bias, A, B, C, D, h0, keep=None):
        wp.init()
        bt, L, e = u.shape
        dev = _warp_device(u)
        tensors = [x.detach().contiguous().float() for x in (u, dt, dt_bias, A, B, C, D, h0)]
        keep_t, use_keep = _keep_args(keep, u)
        n_chunks = (L + CHUNK - 1) // CHUNK
        save = bool(ctx.needs_input_grad and any(ctx.needs_input_grad))
        y = torch.empty(bt, L, e, device=u.device)
        h_last = torch.empty(bt, e, N_STATE, device=u.device)
        h_ck = torch.empty(bt, n_chunks if save else 1, e, N_STATE, device=u.device)
        _launch(
            _scan_fwd_kernel, (bt, e),
            [*(wp.from_torch(x) for x in tensors), wp.from_torch(keep_t), use_keep, wp.from_torch(y), 0, CHUNK,
             int(save), wp.from_torch(y), wp.from_torch(h_ck), wp.from_torch(h_last)],
            dev,
        )
        if save:
            ctx.use_keep = use_keep
            ctx.save_for_backward(*tensors[:7], h_ck, keep_t)
        return y, h_last

    @staticmethod
    def backward(ctx, gy, gh_last):
        u, dt, dt_bias, A, B, C, D, h_ck, keep_t = ctx.saved_tensors
        bt, L, e = u.shape
        dev = _warp_device(u)
        gy = torch.zeros_like(u) if gy is None else gy.detach().contiguous().float()
        gh = (torch.zeros(bt, e, N_STATE, device=u.device) if gh_last is None
              else gh_last.detach().contiguous().float().clone())
        hs = torch.empty(bt, CHUNK, N_STATE, e, device=u.device)
        gB_part = torch.empty_like(hs)
        gu, gdt = torch.empty_like(u), torch.empty_like(dt)
        gB, gC = torch.empty_like(B), torch.empty_like(C)
        gA_part = torch.zeros(bt, e, N_STATE, device=u.device)
        gD_part = torch.zeros(bt, e, device=u.device)
        gbias_part = torch.zeros(bt, e, device=u.device)
        ins = [*(wp.from_torch(x) for x in (u, dt, dt_bias, A, B, C, D, h_ck, gy, keep_t)), ctx.use_keep]
        outs = [wp.from_torch(x) for x in (hs, gh, gu, gdt, gB_part, gA_part, gD_part, gbias_part)]
        for c in range((L + CHUNK - 1) // CHUNK - 1, -1, -1):
            t0, t1 = c * CHUNK, min(L, (c + 1) * CHUNK)
            k = t1 - t0
            _launch(_scan_bwd_chunk_kernel, (bt, e), [*ins, c, t0, t1, *outs], dev)
            gB[:, t0:t1] = gB_part[:, :k].sum(-1)
            gC[:, t0:t1] = torch.einsum("bte,btne->btn", gy[:, t0:t1], hs[:, :k])  # dC_t = sum_e dy_t,e h_t,e
        return gu, gdt, gbias_part.sum(0), gA_part.sum(0), gB, gC, gD_part.sum(0), gh, None


class WarpTiledScan(torch.autograd.Function):
    """Fused Warp scan whose backward is one tiled launch (:func:`_scan_bwd_tiled_kernel`): a block of E threads
    per batch row reduces dB and dC over channels per token, so nothing of size ``[Bt, L, E, N]`` (nor a chunk of
    it) goes through memory and no torch op runs per chunk. ``block`` channels per block (one thread each; E
    if it does not divide E, at most 1024): smaller blocks reduce over fewer threads and leave E / block
    partial sums per token for torch to add.

    With ``z [Bt, L, E]`` (may be a strided view) the Mamba gate is fused too: it returns ``y * SiLU(z)`` and
    never stores y, SiLU(z) or their product; the backward recomputes y from the states.

    ``chunk``: tokens between the states the forward stores for the backward (``ceil(L / chunk) x [Bt, E, N]``
    fp32). The backward recomputes each state from the last stored one, sub-chunk by sub-chunk of SUB tokens:
    ``(ceil(chunk / SUB) - 1) / 2 + 1`` extra state advances per token (2.5 at 16, 1 at SUB = 4) for
    ``16 / chunk`` times the stored states' memory of ``chunk = 16`` (0.8 GB per layer at 512 x 1560 tokens).

    ``reduce``: how those per-token sums over the block's channels run (:data:`REDUCTIONS`). ``split`` and
    ``max_registers``: the backward's passes over the states and its CUDA register cap (:func:`tiled_bwd_kernel`)."""

    @staticmethod
    def forward(ctx, u, dt, dt_bias, A, B, C, D, h0, z=None, keep=None, block: int = 256, chunk: int = CHUNK,
                reduce: str = "tile", split: int = 1, max_registers: int | None = None):
        wp.init()
        bt, L, e = u.shape
        if A.shape[-1] != N_STATE or min(e, block) > 1024:
            raise ValueError(f"the fused scan needs d_state={N_STATE} and <= 1024 channels per block, got "
                             f"{A.shape[-1]}, {min(e, block)}")
        if chunk < 1:
            raise ValueError(f"the fused scan's chunk must be >= 1 token, got {chunk}")
        if reduce not in REDUCTIONS:
            raise ValueError(f"unknown reduction '{reduce}' of the fused scan; available: {', '.join(REDUCTIONS)}")
        tiled_bwd_kernel(split, max_registers)  # checks both
        dev = _warp_device(u)
        tensors = [x.detach().contiguous().float() for x in (u, dt, dt_bias, A, B, C, D, h0)]
        zf = None if z is None else z.detach().float()
        keep_t, use_keep = _keep_args(keep, u)
        n_chunks = (L + chunk - 1) // chunk
        save = bool(ctx.needs_input_grad and any(ctx.needs_input_grad))
        out = torch.empty(bt, L, e, device=u.device)
        h_last = torch.empty(bt, e, N_STATE, device=u.device)
        h_ck = torch.empty(bt, n_chunks if save else 1, e, N_STATE, device=u.device)
        ins = [*(wp.from_torch(x) for x in tensors), wp.from_torch(keep_t), use_keep]
        outs = [chunk, int(save), wp.from_torch(out), wp.from_torch(h_ck), wp.from_torch(h_last)]
        gate = [wp.from_torch(out), 0] if zf is None else [wp.from_torch(zf), 1]  # z: a placeholder if ungated
        _launch(_scan_fwd_kernel, (bt, e), [*ins, *gate, *outs], dev)
        if save:
            ctx.gated, ctx.use_keep, ctx.block, ctx.chunk = zf is not None, use_keep, block, chunk
            ctx.reduce, ctx.split, ctx.max_registers = reduce, split, max_registers
            ctx.save_for_backward(*tensors[:7], h_ck, keep_t, *([zf] if zf is not None else []))
        return out, h_last

    @staticmethod
    def backward(ctx, gy, gh_last):
        u, dt, dt_bias, A, B, C, D, h_ck, keep_t, *zs = ctx.saved_tensors
        bt, L, e = u.shape
        gy = torch.zeros_like(u) if gy is None else gy.detach().contiguous().float()
        gh = (torch.zeros(bt, e, N_STATE, device=u.device) if gh_last is None
              else gh_last.detach().contiguous().float().clone())
        gu, gdt = torch.empty_like(u), torch.empty_like(dt)
        block = ctx.block if e % ctx.block == 0 else e  # channels per block; the groups are summed below
        split = ctx.split
        kernel, vec_bc = tiled_bwd_kernel(split, ctx.max_registers)
        # per (group, pass): (dB, dC) of the pass's N_STATE / split states, summed over the group's channels
        gBC = torch.empty(bt, L, e // block * split, 2 * N_STATE // split, device=u.device)
        gA_part = torch.empty(bt, e, N_STATE, device=u.device)
        gD_part, gbias_part = torch.empty(bt, e, device=u.device), torch.empty(bt, e, device=u.device)
        z = zs[0] if ctx.gated else gy  # gy: a placeholder the kernel does not read
        gz = torch.empty_like(u) if ctx.gated else gu
        ins = [*(wp.from_torch(x) for x in (u, dt, dt_bias, A, B, C, D, h_ck, gy, keep_t)), ctx.use_keep,
               wp.from_torch(z)]
        outs = [wp.from_torch(gh), wp.from_torch(gu), wp.from_torch(gdt), wp.from_torch(gBC, dtype=vec_bc),
                *(wp.from_torch(x) for x in (gA_part, gD_part, gbias_part, gz))]
        # warp shuffles need whole warps and CUDA; the tile reduction runs anywhere
        shuffle = int(ctx.reduce == "shuffle" and u.is_cuda and block % 32 == 0)
        _launch_tiled(kernel, [bt, e // block], block,
                      [*ins, int(ctx.gated), ctx.chunk, split, *outs, shuffle, wp.from_torch(gBC.view(-1))],
                      _warp_device(u))
        gBC = gBC.view(bt, L, e // block, split, 2, N_STATE // split)
        gBC = gBC[:, :, 0] if e == block else gBC.sum(2)  # [bt, L, split, 2, N / split]
        gB, gC = gBC.transpose(2, 3).reshape(bt, L, 2, N_STATE).unbind(2)
        return (gu, gdt, gbias_part.sum(0), gA_part.sum(0), gB, gC, gD_part.sum(0), gh,
                gz if ctx.gated else None, None, None, None, None, None, None)


FP32_ONLY = ("fused", "warp", "cpu")
"""Implementations that compute in float32 only (Warp and C kernels); float64 inputs are refused."""


def auto_impl(is_cuda: bool, n_state: int, dtype=torch.float32) -> str:
    """What ``impl="auto"`` runs, the fastest measured per device (docs/benchmarking.md): the fused Warp kernels
    on CUDA; on the CPU the compiled C scan (:mod:`loco_warp.models.cpu_scan`) when a C compiler built it, else
    torch's chunked loop; float64 inputs always get the chunked loop."""
    if is_cuda:
        return "fused" if n_state == N_STATE and dtype == torch.float32 else "chunked"
    from .cpu_scan import available

    return "cpu" if dtype == torch.float32 and available() else "chunked"


def selective_scan(u, dt, dt_bias, A, B, C, D, h0, impl: str = "auto", z=None, keep=None, block: int = 256,
                   chunk: int = CHUNK, reduce: str = "tile", split: int = 1, max_registers: int | None = None):
    """Dispatch: ``impl`` in {"auto", "warp", "fused", "chunked", "cpu", "reference"}. With ``z [Bt, L, E]`` the
    output is the gated ``y * SiLU(z)`` (fused into the kernels by "fused", in torch otherwise). ``keep [Bt, L]``:
    0 at tokens that start a new episode (see the module docstring). ``block``: channels per block of the fused
    backward (its dB/dC reductions run inside blocks of that many threads; a divisor of E, else E). ``chunk``:
    tokens between the states the fused forward stores for its backward (see :class:`WarpTiledScan`); the
    other implementations keep ``CHUNK``. ``reduce``: how the fused backward sums dB/dC over a block's channels
    (:data:`REDUCTIONS`). ``split``, ``max_registers``: passes of the fused backward over the states and its
    register cap (:func:`tiled_bwd_kernel`)."""
    if impl == "auto":
        impl = auto_impl(u.is_cuda, A.shape[-1], u.dtype)
    if impl in FP32_ONLY and u.dtype == torch.float64:
        raise ValueError(f"the '{impl}' scan computes in float32 only, got float64 inputs; use impl 'auto', "
                         f"'chunked' or 'reference'")
    if impl == "fused":
        return WarpTiledScan.apply(u, dt, dt_bias, A, B, C, D, h0, z, keep, block, chunk, reduce, split,
                                   max_registers)
    if impl == "warp":
        y, h = WarpScan.apply(u, dt, dt_bias, A, B, C, D, h0, keep)
    elif impl == "chunked":
        y, h = ChunkedScan.apply(u, dt, dt_bias, A, B, C, D, h0, keep)
    elif impl == "cpu":
        from .cpu_scan import CpuScan

        y, h = CpuScan.apply(u, dt, dt_bias, A, B, C, D, h0, keep)
    elif impl == "reference":
        y, h = scan_reference(u, dt, dt_bias, A, B, C, D, h0, keep)
    else:
        raise ValueError(f"unknown scan implementation '{impl}'")
    return (y if z is None else y * F.silu(z)), h
