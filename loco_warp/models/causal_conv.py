"""Causal depthwise conv + SiLU of the Mamba layer as one Warp kernel each way, with the carried conv state.

    xp     = [conv_state (K-1 inputs of the previous call) ; x_in]      [B, K-1+L, E]
    xc_t   = SiLU(bias + sum_k w_k * xp_{t+k})                          [B, L, E]
    state' = last K-1 rows of xp

:class:`WarpCausalConv` computes this with one thread per (batch, channel) walking the tokens with the last
K-1 inputs in registers: x_in is read once (a strided view of in_proj's output is fine) and xc written once,
where the torch path concatenates, transposes, convolves and applies SiLU as separate passes. The backward
recomputes the pre-activations and forms dx, the conv-state gradient and per-batch partial dw, db (summed
over the batch by torch). Same values as ``MambaLayer.causal_conv`` (checked in float64 by the tests).
"""

from __future__ import annotations

import torch
import warp as wp

from .scan import _launch, _warp_device

K_CONV = 4
"""Kernel width the Warp kernels are compiled for (Mamba's d_conv)."""
_win = wp.types.vector(length=K_CONV, dtype=wp.float32)


NO_RESET = wp.constant(1 << 20)
"""Age (tokens since an episode start) standing for "no start in this call"."""


@wp.kernel(enable_backward=False)
def _conv_fwd_kernel(
    x: wp.array3d[wp.float32],
    state: wp.array3d[wp.float32],
    w: wp.array2d[wp.float32],
    bias: wp.array[wp.float32],
    keep: wp.array2d[wp.float32],
    use_keep: int,
    xc: wp.array3d[wp.float32],
    new_state: wp.array3d[wp.float32],
):
    b, e = wp.tid()
    L = x.shape[1]
    wk = _win()
    win = _win()  # win[k]: xp_{t+k} once the token's input is in win[K-1]
    for k in range(K_CONV):
        wk[k] = w[e, k]
    for k in range(K_CONV - 1):
        win[k + 1] = state[b, e, k]
    c0 = bias[e]
    for t in range(L):
        if use_keep != 0:  # noqa: SIM102 (nested: keep is a 1x1 placeholder when unused, never index it)
            if keep[b, t] == 0.0:  # an episode starts here: no earlier input is visible
                win = _win()
        for k in range(K_CONV - 1):
            win[k] = win[k + 1]
        win[K_CONV - 1] = x[b, t, e]
        pre = c0
        for k in range(K_CONV):
            pre += wk[k] * win[k]
        xc[b, t, e] = pre / (1.0 + wp.exp(-pre))
    for k in range(K_CONV - 1):
        new_state[b, e, k] = win[k + 1]


@wp.func
def _xp(x: wp.array3d[wp.float32], state: wp.array3d[wp.float32], b: int, s: int, e: int):
    """xp_s: the carried inputs for s < K-1, then x_in."""
    if s < K_CONV - 1:
        return state[b, e, s]
    return x[b, s - (K_CONV - 1), e]


@wp.func
def _emit(g_x: wp.array3d[wp.float32], g_state: wp.array3d[wp.float32], b: int, s: int, e: int, g: float):
    """Write dL/dxp_s to the carried state's or x_in's gradient."""
    if s < K_CONV - 1:
        g_state[b, e, s] = g
    else:
        g_x[b, s - (K_CONV - 1), e] = g


@wp.kernel(enable_backward=False)
def _conv_bwd_kernel(
    x: wp.array3d[wp.float32],
    state: wp.array3d[wp.float32],
    w: wp.array2d[wp.float32],
    bias: wp.array[wp.float32],
    keep: wp.array2d[wp.float32],
    use_keep: int,
    g_xc: wp.array3d[wp.float32],
    g_new_state: wp.array3d[wp.float32],
    g_x: wp.array3d[wp.float32],
    g_state: wp.array3d[wp.float32],
    g_w_part: wp.array3d[wp.float32],
    g_b_part: wp.array2d[wp.float32],
):
    """Tokens in order; token t scatters w_k g_pre_t into dL/dxp_{t+k} (``acc[k]``), for the k whose input it
    sees (xp_{t+k} is visible iff K-1-k <= age, the tokens since the last episode start). xp_t is complete after
    token t; the last K-1 rows (the new conv state) after the last token."""
    b, e = wp.tid()
    L = x.shape[1]
    wk = _win()
    gw = _win()
    acc = _win()
    for k in range(K_CONV):
        wk[k] = w[e, k]
    c0 = bias[e]
    gb = float(0.0)
    age = int(NO_RESET)
    for t in range(L):
        if age < NO_RESET:
            age += 1
        if use_keep != 0:  # noqa: SIM102 (as above)
            if keep[b, t] == 0.0:
                age = 0
        pre = c0
        for k in range(K_CONV):
            if K_CONV - 1 - k <= age:
                pre += wk[k] * _xp(x, state, b, t + k, e)
        sg = 1.0 / (1.0 + wp.exp(-pre))
        gp = g_xc[b, t, e] * sg * (1.0 + pre * (1.0 - sg))
        gb += gp
        for k in range(K_CONV):
            if K_CONV - 1 - k <= age:
                acc[k] += wk[k] * gp
                gw[k] += gp * _xp(x, state, b, t + k, e)
        _emit(g_x, g_state, b, t, e, acc[0])
        for k in range(K_CONV - 1):
            acc[k] = acc[k + 1]
        acc[K_CONV - 1] = 0.0
    for j in range(K_CONV - 1):  # xp_{L+j} = new_state[j], visible to the next call iff K-2-j <= age
        g = acc[j]
        if K_CONV - 2 - j <= age:
            g += g_new_state[b, e, j]
        _emit(g_x, g_state, b, L + j, e, g)
    for k in range(K_CONV):
        g_w_part[b, e, k] = gw[k]
    g_b_part[b, e] = gb


class WarpCausalConv(torch.autograd.Function):
    """``(x_in [B, L, E], state [B, E, K-1], weight [E, K], bias [E], keep [B, L] or None)`` ->
    ``(xc [B, L, E], new state)``. ``keep`` 0 at a token that starts a new episode: no input before it is seen
    (nor kept in the new state)."""

    @staticmethod
    def forward(ctx, x_in, state, weight, bias, keep=None):
        wp.init()
        bt, L, e = x_in.shape
        if weight.shape[-1] != K_CONV:
            raise ValueError(f"WarpCausalConv is compiled for d_conv={K_CONV}, got {weight.shape[-1]}")
        x = x_in.detach().float()
        st, w, bb = (t.detach().contiguous().float() for t in (state, weight, bias))
        kp = torch.ones(1, 1, device=x_in.device) if keep is None else keep.detach().float().contiguous()
        ctx.use_keep = int(keep is not None)
        xc = torch.empty(bt, L, e, device=x_in.device)
        new_state = torch.empty(bt, e, K_CONV - 1, device=x_in.device)
        _launch(_conv_fwd_kernel, (bt, e), [*(wp.from_torch(t) for t in (x, st, w, bb, kp)), ctx.use_keep,
                                            wp.from_torch(xc), wp.from_torch(new_state)], _warp_device(x_in))
        ctx.save_for_backward(x, st, w, bb, kp)
        return xc, new_state

    @staticmethod
    def backward(ctx, g_xc, g_new_state):
        x, st, w, bb, kp = ctx.saved_tensors
        bt, L, e = x.shape
        g_xc = torch.zeros(bt, L, e, device=x.device) if g_xc is None else g_xc.detach().contiguous().float()
        g_ns = (torch.zeros_like(st) if g_new_state is None else g_new_state.detach().contiguous().float())
        g_x, g_state = torch.empty(bt, L, e, device=x.device), torch.empty_like(st)
        g_w_part = torch.empty(bt, e, K_CONV, device=x.device)
        g_b_part = torch.empty(bt, e, device=x.device)
        _launch(_conv_bwd_kernel, (bt, e),
                [*(wp.from_torch(t) for t in (x, st, w, bb, kp)), ctx.use_keep,
                 *(wp.from_torch(t) for t in (g_xc, g_ns, g_x, g_state, g_w_part, g_b_part))], _warp_device(x))
        return g_x, g_state, g_w_part.sum(0), g_b_part.sum(0), None
