"""Mamba-1 layer with explicit carried state (ssm state and causal-conv state).

Per layer (E = expand * d_model, N = d_state, K = d_conv, R = dt_rank)::

    [x_in, z] = W_in x                          x_in, z: [B, L, E]
    xc        = SiLU(causal depthwise conv(x_in))   conv state = last K-1 x_in (pre-conv) of the previous call
    [dt, B, C] = W_x xc ;  dt <- W_dt dt        Delta = softplus(dt + b_dt)
    y         = selective_scan(xc, dt, b_dt, A = -exp(A_log), B, C, D, h0)
    out       = W_out (y * SiLU(z))

The block is wrapped as ``H <- LN(out + H)`` (post-norm residual, as in the paper). States never change in
place: every call returns new tensors (rsl-rl stores the state that went *into* a step).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch.utils.checkpoint import checkpoint

from .causal_conv import K_CONV, WarpCausalConv
from .scan import FP32_ONLY, REDUCTIONS, auto_impl, selective_scan, tiled_bwd_kernel


class MambaLayer(nn.Module):
    def __init__(self, d_model: int, d_state: int = 16, d_conv: int = 4, expand: int = 2, scan_impl: str = "auto",
                 scan_block: int = 256, scan_chunk: int = 16, scan_reduce: str = "shuffle", scan_state_split: int = 1,
                 scan_max_registers: int = 0):
        super().__init__()
        self.d_model, self.d_state, self.d_conv = d_model, d_state, d_conv
        self.d_inner = e = expand * d_model
        self.dt_rank = r = math.ceil(d_model / 16)
        self.scan_impl = scan_impl
        self.scan_block = scan_block  # channels per block of the fused scan's backward
        self.scan_chunk = scan_chunk  # tokens between the states the fused scan stores for its backward
        if scan_reduce not in REDUCTIONS:  # checked here too: on the CPU the fused scan never runs to check it
            raise ValueError(f"unknown scan_reduce '{scan_reduce}'; available: {', '.join(REDUCTIONS)}")
        self.scan_reduce = scan_reduce  # how the fused backward sums dB/dC over channels (scan.REDUCTIONS)
        # the fused backward's passes over the states and register cap (0: the compiler's); built now, before
        # the scan module's first launch, and checked here too (on the CPU the fused scan never runs)
        self.scan_state_split, self.scan_max_registers = scan_state_split, scan_max_registers or None
        tiled_bwd_kernel(scan_state_split, self.scan_max_registers)
        self.in_proj = nn.Linear(d_model, 2 * e, bias=False)
        self.conv_weight = nn.Parameter(torch.empty(e, d_conv).uniform_(-1 / math.sqrt(d_conv), 1 / math.sqrt(d_conv)))
        self.conv_bias = nn.Parameter(torch.zeros(e))
        self.x_proj = nn.Linear(e, r + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(r, e, bias=False)
        dt = torch.exp(torch.rand(e) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
        self.dt_bias = nn.Parameter(dt + torch.log(-torch.expm1(-dt)))  # inverse softplus
        self.A_log = nn.Parameter(torch.log(torch.arange(1, d_state + 1, dtype=torch.float32)).repeat(e, 1))
        self.D = nn.Parameter(torch.ones(e))
        self.out_proj = nn.Linear(e, d_model, bias=False)
        self.norm = nn.LayerNorm(d_model)

    def state_dims(self) -> tuple[int, int]:
        """Flattened widths of (ssm state, conv state) per env."""
        return self.d_inner * self.d_state, self.d_inner * (self.d_conv - 1)

    def causal_conv(self, x_in: torch.Tensor, conv: torch.Tensor, shifted: bool, keep: torch.Tensor | None = None):
        """SiLU(causal depthwise conv) of ``x_in [B, L, E]`` continued from ``conv [B, E, K-1]`` (the previous
        call's last K-1 inputs) -> (``xc [B, L, E]``, new conv state). ``shifted``: as K shifted multiply-adds in
        ``[B, L, E]`` (no transposes; faster on the CPU: docs/benchmarking.md#cpu) instead of
        ``F.conv1d`` on ``[B, E, L]`` (cuDNN on the GPU). Both give the same values. ``keep [B, L]``: 0 at tokens
        that start a new episode; the inputs before such a token are masked out of its window and the later ones
        (and out of the new conv state), always on the shifted path."""
        L, K = x_in.shape[1], self.d_conv
        if not shifted and keep is None:
            xp = torch.cat([conv, x_in.transpose(1, 2)], dim=-1)  # [B, E, K-1+L]
            new_conv = xp[..., xp.shape[-1] - (K - 1) :].contiguous()
            xc = F.conv1d(xp, self.conv_weight[:, None, :], self.conv_bias, groups=self.d_inner).transpose(1, 2)
            return F.silu(xc), new_conv
        xp = torch.cat([conv.transpose(1, 2), x_in], dim=1)  # [B, K-1+L, E]
        if keep is None:
            new_conv = xp[:, L:].transpose(1, 2).contiguous()
            xc = torch.addcmul(self.conv_bias, xp[:, :L], self.conv_weight[:, 0])
            for k in range(1, K):
                xc = torch.addcmul(xc, xp[:, k : k + L], self.conv_weight[:, k])
            return F.silu(xc), new_conv
        # age: tokens since the last episode start (>= K-1 where there is none); xp_{t+k} is visible iff K-1-k <= age
        idx = torch.arange(L, device=x_in.device)
        last = torch.cummax(torch.where(keep == 0, idx, -(L + K)), dim=1).values
        age = (idx - last)[..., None]  # [B, L, 1]
        xc = self.conv_bias + xp[:, :L] * self.conv_weight[:, 0] * (age >= K - 1)
        for k in range(1, K):
            xc = xc + xp[:, k : k + L] * self.conv_weight[:, k] * (age >= K - 1 - k)
        j = torch.arange(K - 1, device=x_in.device)
        new_conv = (xp[:, L:] * (age[:, -1:] >= K - 2 - j[:, None])).transpose(1, 2).contiguous()
        return F.silu(xc), new_conv

    def forward(self, h: torch.Tensor, ssm: torch.Tensor, conv: torch.Tensor, keep: torch.Tensor | None = None):
        """``h [B, L, d]``, ``ssm [B, E, N]``, ``conv [B, E, K-1]`` -> (``[B, L, d]``, new ssm, new conv).
        ``keep [B, L]`` (optional): 0 at tokens where a new episode starts; neither the ssm state nor the conv
        window carries anything across such a token."""
        # The scan runs in fp32 whatever autocast made of its inputs (bf16 cannot hold the state's decay), in
        # fp64 in a float64 model (``.double()``: the torch scans; the Warp and C kernels are fp32 only).
        sdt = torch.float64 if self.A_log.dtype == torch.float64 else torch.float32
        impl = auto_impl(h.is_cuda, self.d_state, sdt) if self.scan_impl == "auto" else self.scan_impl
        if sdt == torch.float64 and impl in FP32_ONLY:
            raise ValueError(f"scan_impl '{impl}' computes in float32 only; a float64 model needs scan_impl "
                             f"'auto', 'chunked' or 'reference'")
        x_in, z = self.in_proj(h).chunk(2, dim=-1)
        if impl == "fused" and self.d_conv == K_CONV:  # one Warp kernel each way
            xc, new_conv = WarpCausalConv.apply(x_in, conv, self.conv_weight, self.conv_bias, keep)
        else:
            xc, new_conv = self.causal_conv(x_in, conv, shifted=not h.is_cuda, keep=keep)
        dt, B, C = torch.split(self.x_proj(xc), [self.dt_rank, self.d_state, self.d_state], dim=-1)
        dt = self.dt_proj(dt)
        A = -torch.exp(self.A_log.to(sdt))
        gated, new_ssm = selective_scan(  # y * SiLU(z)
            *(x.to(sdt).contiguous() for x in (xc, dt)), self.dt_bias.to(sdt), A, B.to(sdt).contiguous(),
            C.to(sdt).contiguous(), self.D.to(sdt), ssm.to(sdt), impl=impl, z=z, keep=keep,
            block=self.scan_block, chunk=self.scan_chunk, reduce=self.scan_reduce, split=self.scan_state_split,
            max_registers=self.scan_max_registers,
        )
        out = self.out_proj(gated)
        return self.norm(out + h), new_ssm, new_conv


class MambaBackbone(nn.Module):
    """``num_layers`` stacked :class:`MambaLayer` with the state carried across calls.

    State layout (rsl-rl wants each hidden tensor as ``[L, N, D]``): a tuple
    ``(ssm [num_layers, B, E*N], conv [num_layers, B, E*(K-1)])``.
    """

    def __init__(self, d_model: int, num_layers: int = 2, **kw):
        super().__init__()
        self.layers = nn.ModuleList(MambaLayer(d_model, **kw) for _ in range(num_layers))

    def zero_state(self, batch: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        """Zeros in the layers' dtype (float32, float64 after ``.double()``)."""
        ds, dc = self.layers[0].state_dims()
        n, dtype = len(self.layers), self.layers[0].A_log.dtype
        return (torch.zeros(n, batch, ds, device=device, dtype=dtype),
                torch.zeros(n, batch, dc, device=device, dtype=dtype))

    def forward(self, tokens: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor], checkpoint_layers: bool = False,
                keep: torch.Tensor | None = None):
        """``tokens [B, L, d]`` -> (``[B, L, d]``, new state); ``keep [B, L]``: see :meth:`MambaLayer.forward`.

        ``checkpoint_layers`` keeps only each layer's input for backward and recomputes the layer (activation
        checkpointing): ~13 KB per token per layer less memory for ~1/3 more compute, what lets PPO train on
        1024+ padded trajectories of 24 x 65 tokens per mini-batch.
        """
        ssm_all, conv_all = state
        b = tokens.shape[0]
        new_ssm, new_conv = [], []
        h = tokens
        for i, layer in enumerate(self.layers):
            ssm = ssm_all[i].view(b, layer.d_inner, layer.d_state)
            conv = conv_all[i].view(b, layer.d_inner, layer.d_conv - 1)
            if checkpoint_layers and torch.is_grad_enabled():
                h, s, c = checkpoint(layer, h, ssm, conv, keep, use_reentrant=False)
            else:
                h, s, c = layer(h, ssm, conv, keep)
            new_ssm.append(s.reshape(b, -1))
            new_conv.append(c.reshape(b, -1))
        return h, (torch.stack(new_ssm), torch.stack(new_conv))
