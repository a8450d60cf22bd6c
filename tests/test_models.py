"""Mamba scan and block correctness, carried state, rsl-rl round trip, tanh-Gaussian, export."""

from __future__ import annotations

import os
import shutil

import pytest
import torch
from rsl_rl.storage import RolloutStorage
from rsl_rl.utils import resolve_class
from tensordict import TensorDict

from loco_warp.models import model_cfgs
from loco_warp.models.cpu_scan import CpuScan
from loco_warp.models.distributions import TanhGaussianDistribution
from loco_warp.models.mamba import MambaBackbone, MambaLayer
from loco_warp.models.scan import ChunkedScan, WarpScan, WarpTiledScan, scan_reference, selective_scan, set_fast_math

HAS_CC = shutil.which(os.environ.get("CC") or "cc") is not None or shutil.which("gcc") is not None
needs_cc = pytest.mark.skipif(not HAS_CC, reason="the compiled CPU scan needs a C compiler")
CPU_SCAN = pytest.param("cpu", marks=needs_cc)


def _scan_inputs(bt=3, L=37, E=8, N=16, bias_shift=0.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    f = lambda *s: torch.randn(*s, generator=g, dtype=torch.float64)
    u, dt, B, C = f(bt, L, E), f(bt, L, E), f(bt, L, N), f(bt, L, N)
    bias = f(E) * 0.5 + bias_shift
    A = -torch.rand(E, N, generator=g, dtype=torch.float64) * 3 - 0.1
    return [u, dt, bias, A, B, C, f(E), f(bt, E, N)]


@pytest.mark.parametrize("impl", [ChunkedScan.apply, pytest.param(CpuScan.apply, marks=needs_cc), WarpScan.apply,
                                  WarpTiledScan.apply],
                         ids=["chunked", "cpu", "warp", "fused"])
@pytest.mark.parametrize("bias_shift,L", [(0.0, 37), (3.0, 16), (6.0, 5), (0.0, 65), (0.0, 1)])
def test_fast_scans_match_float64_reference(impl, bias_shift, L):
    ref = [x.requires_grad_() for x in _scan_inputs(L=L, bias_shift=bias_shift)]
    y, h = scan_reference(*ref)
    gy, gh = torch.randn_like(y), torch.randn_like(h)
    g_ref = torch.autograd.grad((y, h), ref, (gy, gh))
    xs = [x.detach().float().requires_grad_() for x in ref]
    y2, h2 = impl(*xs)
    assert torch.isfinite(y2).all()
    assert (y2.double() - y).abs().max() <= 1e-4 * max(1.0, y.abs().max().item())
    assert (h2.double() - h).abs().max() <= 1e-4 * max(1.0, h.abs().max().item())
    g2 = torch.autograd.grad((y2, h2), xs, (gy.float(), gh.float()))
    for a, b in zip(g2, g_ref, strict=True):
        assert (a.double() - b).abs().max() <= 1e-4 * max(1.0, b.abs().max().item())


@needs_cc
def test_auto_picks_the_compiled_cpu_scan_on_the_cpu():
    """With a C compiler the CPU's default is the compiled C scan; fused on CUDA."""
    from loco_warp.models.cpu_scan import available
    from loco_warp.models.scan import auto_impl

    assert available()
    assert auto_impl(False, 16) == "cpu" and auto_impl(False, 16, torch.float64) == "chunked"
    assert auto_impl(True, 16) == "fused" and auto_impl(True, 8) == "chunked"


def test_cpu_scan_without_a_compiler_falls_back_to_the_torch_scan(monkeypatch, tmp_path):
    """A failing compiler is a one-line error from the build and a warning from available(); auto then runs the
    torch scan, and nothing is left in the cache."""
    import loco_warp.models.cpu_scan as cs
    from loco_warp.models.scan import auto_impl

    monkeypatch.setenv("CC", "false")
    monkeypatch.setenv("LOCO_WARP_CACHE", str(tmp_path))
    with pytest.raises(RuntimeError, match="false failed"):
        cs._build()
    monkeypatch.setattr(cs, "_lib", None)
    monkeypatch.setattr(cs, "_tried", False)
    with pytest.warns(UserWarning, match="not available"):
        assert not cs.available()
    assert auto_impl(False, 16) == "chunked"
    assert list(tmp_path.iterdir()) == []


def test_reference_scan_reset_starts_from_a_zero_state():
    """keep_t = 0 drops the state before token t: the same as a fresh scan from h = 0 from there on."""
    u, dt, bias, A, B, C, D, h0 = _scan_inputs(L=20)
    keep = torch.ones(3, 20, dtype=torch.float64)
    keep[1, 7] = 0.0
    y, h = scan_reference(u, dt, bias, A, B, C, D, h0, keep)
    y2, h2 = scan_reference(u[1:2, 7:], dt[1:2, 7:], bias, A, B[1:2, 7:], C[1:2, 7:], D, torch.zeros_like(h0[:1]))
    assert (y[1:2, 7:] - y2).abs().max() < 1e-12 and (h[1:2] - h2).abs().max() < 1e-12
    y3, _ = scan_reference(u, dt, bias, A, B, C, D, h0)
    assert torch.equal(y[[0, 2]], y3[[0, 2]]) and torch.equal(y[1, :7], y3[1, :7])


@pytest.mark.parametrize("impl", ["chunked", CPU_SCAN, "warp", "fused"])
@pytest.mark.parametrize("L", [37, 5])
def test_scans_with_resets_match_float64_reference(impl, L):
    """Episode starts inside a sequence (keep = 0, first token included): values and gradients; the fused
    backward also with blocks of 4 channels (two partial sums per token)."""
    ref = [x.requires_grad_() for x in _scan_inputs(L=L, bias_shift=1.0)]
    keep = (torch.rand(3, L, generator=torch.Generator().manual_seed(3)) > 0.2).double()
    keep[0, 0] = keep[2, L - 1] = 0.0
    y, h = scan_reference(*ref, keep)
    gy, gh = torch.randn_like(y), torch.randn_like(h)
    g_ref = torch.autograd.grad((y, h), ref, (gy, gh))
    xs = [x.detach().float().requires_grad_() for x in ref]
    y2, h2 = selective_scan(*xs, impl=impl, keep=keep.float(), block=4)
    assert (y2.double() - y).abs().max() <= 1e-4 * max(1.0, y.abs().max().item())
    assert (h2.double() - h).abs().max() <= 1e-4 * max(1.0, h.abs().max().item())
    for a, b in zip(torch.autograd.grad((y2, h2), xs, (gy.float(), gh.float())), g_ref, strict=True):
        assert (a.double() - b).abs().max() <= 1e-4 * max(1.0, b.abs().max().item())


def _gated_reference(L, seed, z_seed, keep_seed, start_row):
    """Float64 reference of a gated scan with episode starts (``keep``; row ``start_row`` starts at token 0):
    (inputs, z, keep, out, h_L, d_out, d_h, the gradients of inputs and z)."""
    ref = [x.requires_grad_() for x in _scan_inputs(L=L, bias_shift=1.0, seed=seed)]
    zz = torch.randn(3, L, 8, dtype=torch.float64, generator=torch.Generator().manual_seed(z_seed)).requires_grad_()
    keep = (torch.rand(3, L, generator=torch.Generator().manual_seed(keep_seed)) > 0.2).double()
    keep[start_row, 0] = 0.0
    y, h = scan_reference(*ref, keep)
    out = y * torch.nn.functional.silu(zz)
    g_out, gh = torch.randn_like(out), torch.randn_like(h)
    return ref, zz, keep, out, h, g_out, gh, torch.autograd.grad((out, h), [*ref, zz], (g_out, gh))


@pytest.mark.parametrize("chunk", [1, 4, 5, 64])
def test_fused_scan_any_chunk_matches_float64_reference(chunk):
    """The fused scan's stored-state spacing (chunk = SUB, not a multiple of SUB, longer than the sequence)
    changes memory and recompute, never values or gradients: gate, episode starts, blocks of 4 channels."""
    ref, zz, keep, out, h, g_out, gh, g_ref = _gated_reference(37, seed=0, z_seed=2, keep_seed=4, start_row=1)
    xs = [x.detach().float().requires_grad_() for x in ref]
    z32 = zz.detach().float().requires_grad_()
    out2, h2 = selective_scan(*xs, impl="fused", z=z32, keep=keep.float(), block=4, chunk=chunk)
    assert (out2.double() - out).abs().max() <= 1e-4 * max(1.0, out.abs().max().item())
    assert (h2.double() - h).abs().max() <= 1e-4 * max(1.0, h.abs().max().item())
    for a, b in zip(torch.autograd.grad((out2, h2), [*xs, z32], (g_out.float(), gh.float())), g_ref, strict=True):
        assert (a.double() - b).abs().max() <= 1e-4 * max(1.0, b.abs().max().item())
    with pytest.raises(ValueError, match="chunk must be >= 1"):
        selective_scan(*xs, impl="fused", chunk=0)


@pytest.mark.parametrize("split", [2, 4])
def test_fused_scan_state_split_matches_float64_reference_and_unsplit_values(split):
    """The fused backward in passes over the states (``split``: N_STATE / split per pass; fewer registers a
    thread) gives the gradients of the float64 reference, and within float rounding those of one pass: gate,
    episode starts, blocks of 4 channels (two groups), a chunk that is not a multiple of SUB."""
    ref, zz, keep, out, h, g_out, gh, g_ref = _gated_reference(29, seed=5, z_seed=6, keep_seed=7, start_row=2)
    grads = {}
    for s in (1, split):
        xs = [x.detach().float().requires_grad_() for x in ref]
        z32 = zz.detach().float().requires_grad_()
        out2, h2 = selective_scan(*xs, impl="fused", z=z32, keep=keep.float(), block=4, chunk=5, split=s)
        assert (out2.double() - out).abs().max() <= 1e-4 * max(1.0, out.abs().max().item())
        grads[s] = torch.autograd.grad((out2, h2), [*xs, z32], (g_out.float(), gh.float()))
        for a, b in zip(grads[s], g_ref, strict=True):
            assert (a.double() - b).abs().max() <= 1e-4 * max(1.0, b.abs().max().item())
    for a, b in zip(grads[split], grads[1], strict=True):  # same math, sums over states in another order
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-5 * max(1.0, b.abs().max().item()))
    with pytest.raises(ValueError, match="state_split must be one of"):
        selective_scan(*xs, impl="fused", split=3)
    with pytest.raises(ValueError, match="max_registers must be in 32..255"):
        _model(scan_max_registers=16)
    if split == 4:  # a register cap is CUDA's (__maxnreg__): on the CPU the capped kernel gives the same values
        model = _model(scan_state_split=4, scan_max_registers=128)
        assert [(layer.scan_state_split, layer.scan_max_registers) for layer in model.backbone.layers] == [(4, 128)] * 2
        xs = [x.detach().float().requires_grad_() for x in ref]
        z32 = zz.detach().float().requires_grad_()
        out3, h3 = selective_scan(*xs, impl="fused", z=z32, keep=keep.float(), block=4, chunk=5, split=4,
                                  max_registers=128)
        g3 = torch.autograd.grad((out3, h3), [*xs, z32], (g_out.float(), gh.float()))
        assert all(torch.equal(a, b) for a, b in zip(g3, grads[4], strict=True))


def test_shuffle_reduction_falls_back_on_the_cpu_and_bad_names_fail():
    """``reduce="shuffle"`` is CUDA-only: on the CPU the fused scan gives the tile reduction's values and
    gradients; an unknown reduction is a clear error; the policy kwarg reaches every layer."""
    ref = [x.float().requires_grad_() for x in _scan_inputs(L=11, bias_shift=1.0)]
    grads = []
    for reduce in ("tile", "shuffle"):
        y, h = selective_scan(*ref, impl="fused", block=4, reduce=reduce)
        grads.append(torch.autograd.grad((y, h), ref, (torch.ones_like(y), torch.ones_like(h))))
    for a, b in zip(*grads, strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ValueError, match="unknown reduction 'warp'"):
        selective_scan(*ref, impl="fused", reduce="warp")
    model = _model(scan_reduce="shuffle")
    assert [layer.scan_reduce for layer in model.backbone.layers] == ["shuffle", "shuffle"]


def test_scan_fast_math_is_set_by_the_policy_and_keeps_cpu_values():
    """``scan_fast_math`` of a mamba policy switches the scan module's Warp option (one per process, the last
    model built sets it); the CPU ignores the option, so the fused scan's values stay those of the reference."""
    import warp as wp

    def option():
        return wp.get_module_options("loco_warp.models.scan")["fast_math"]

    try:
        _model(scan_fast_math=True)
        assert option() is True
        ref = _scan_inputs(L=9, bias_shift=1.0)
        y, h = scan_reference(*ref)
        y2, h2 = selective_scan(*(x.float() for x in ref), impl="fused")
        assert (y2.double() - y).abs().max() <= 1e-4 * max(1.0, y.abs().max().item())
        _model()
        assert option() is False
    finally:
        set_fast_math(False)


@pytest.mark.parametrize("impl", ["chunked", CPU_SCAN, "warp", "fused"])
@pytest.mark.parametrize("L", [37, 1])
def test_gated_scan_matches_float64_reference(impl, L):
    """selective_scan(..., z=z) = y * SiLU(z) with its gradients, z a strided view (half of in_proj's output);
    fused fuses the gate into its kernels."""
    ref = [x.requires_grad_() for x in _scan_inputs(L=L, bias_shift=1.0)]
    zz = torch.randn(3, L, 16, dtype=torch.float64, generator=torch.Generator().manual_seed(1)).requires_grad_()
    y, h = scan_reference(*ref)
    out = y * torch.nn.functional.silu(zz[..., 8:])
    g_out, gh = torch.randn_like(out), torch.randn_like(h)
    g_ref = torch.autograd.grad((out, h), [*ref, zz], (g_out, gh))
    xs = [x.detach().float().requires_grad_() for x in ref]
    z32 = zz.detach().float().requires_grad_()
    out2, h2 = selective_scan(*xs, impl=impl, z=z32[..., 8:])
    assert (out2.double() - out).abs().max() <= 1e-4 * max(1.0, out.abs().max().item())
    g2 = torch.autograd.grad((out2, h2), [*xs, z32], (g_out.float(), gh.float()))
    for a, b in zip(g2, g_ref, strict=True):
        assert (a.double() - b).abs().max() <= 1e-4 * max(1.0, b.abs().max().item())


@pytest.mark.parametrize("L", [1, 2, 9])  # shorter than, equal to and longer than the K-1 = 3 carried inputs
def test_shifted_causal_conv_equals_conv1d(L):
    torch.manual_seed(0)
    layer = MambaLayer(8).double()
    x = torch.randn(3, L, layer.d_inner, dtype=torch.float64, requires_grad=True)
    conv = torch.randn(3, layer.d_inner, layer.d_conv - 1, dtype=torch.float64)
    ref, ref_state = layer.causal_conv(x, conv, shifted=False)
    out, state = layer.causal_conv(x, conv, shifted=True)
    assert (out - ref).abs().max() < 1e-12 and torch.equal(state, ref_state)
    g = torch.randn_like(ref)
    params = [x, layer.conv_weight, layer.conv_bias]
    for a, b in zip(torch.autograd.grad(out, params, g), torch.autograd.grad(ref, params, g), strict=True):
        assert (a - b).abs().max() < 1e-12


@pytest.mark.parametrize("L", [1, 2, 9])
@pytest.mark.parametrize("starts", [(), (0,), (1, 5), (8,)])
def test_warp_causal_conv_equals_conv1d(L, starts):
    """The fused Warp conv + SiLU (scan_impl="fused") against the float64 torch path (conv1d, or the masked
    shifted conv with episode starts): values, new conv state and the gradients of input (a strided view),
    carried state, weight and bias, new-state gradient included."""
    from loco_warp.models.causal_conv import WarpCausalConv

    torch.manual_seed(0)
    layer = MambaLayer(8).double()
    proj = torch.randn(3, L, 2 * layer.d_inner, dtype=torch.float64, requires_grad=True)
    conv = torch.randn(3, layer.d_inner, layer.d_conv - 1, dtype=torch.float64, requires_grad=True)
    keep = None
    if starts:
        keep = torch.ones(3, L, dtype=torch.float64)
        for t in starts:
            keep[1, min(t, L - 1)] = 0.0
    ref, ref_state = layer.causal_conv(proj[..., : layer.d_inner], conv, shifted=False, keep=keep)
    g, g_state = torch.randn_like(ref), torch.randn_like(ref_state)
    params = [proj, conv, layer.conv_weight, layer.conv_bias]
    g_ref = torch.autograd.grad((ref, ref_state), params, (g, g_state))
    p32 = [t.detach().float().requires_grad_() for t in params]
    out, state = WarpCausalConv.apply(p32[0][..., : layer.d_inner], *p32[1:], keep)
    assert (out.double() - ref).abs().max() < 1e-5 and (state.double() - ref_state).abs().max() < 1e-6
    for a, b in zip(torch.autograd.grad((out, state), p32, (g.float(), g_state.float())), g_ref, strict=True):
        assert (a.double() - b).abs().max() < 1e-5 * max(1.0, b.abs().max().item())


@pytest.mark.parametrize("scan_impl", ["chunked", CPU_SCAN, "fused"])
def test_episode_start_inside_a_call_equals_a_fresh_start(scan_impl):
    """Layers called on [episode A's tail ; episode B] with keep = 0 at B's first token give B exactly what a
    fresh call from the zero state gives (outputs, final states, the gradients into B's inputs), and A's part
    is unchanged; torch layers (masked shifted conv, chunked scan) and the fused Warp kernels."""
    torch.manual_seed(0)
    net = MambaBackbone(16, num_layers=2, scan_impl=scan_impl)
    x = torch.randn(2, 30, 16, requires_grad=True)
    state = tuple(torch.randn_like(s) for s in net.zero_state(2, "cpu"))
    for start in (11, 1, 29):  # includes a start within the first K-1 tokens and on the last token
        keep = torch.ones(2, 30)
        keep[1, start] = 0.0
        y, s_end = net(x, state, keep=keep)
        y_a, _ = net(x[:, :start], state)
        y_b, s_b = net(x[1:, start:], net.zero_state(1, "cpu"))
        assert (y[:, :start] - y_a).abs().max() < 1e-5
        assert (y[1:, start:] - y_b).abs().max() < 1e-5
        assert all((a[:, 1:] - b).abs().max() < 1e-5 for a, b in zip(s_end, s_b, strict=True))
        g = torch.randn_like(y_b)
        (gx,) = torch.autograd.grad(y[1:, start:], x, g)
        (gx_b,) = torch.autograd.grad(y_b, x, g)
        assert (gx - gx_b).abs().max() < 1e-5 and gx[1, :start].abs().max() == 0.0


@pytest.mark.parametrize("scan_impl", ["chunked", CPU_SCAN, "warp", "fused"])
def test_step_by_step_with_carried_state_equals_one_call(scan_impl):
    torch.manual_seed(0)
    net = MambaBackbone(16, num_layers=2, scan_impl=scan_impl)
    x = torch.randn(3, 40, 16, requires_grad=True)
    y_full, s_full = net(x, net.zero_state(3, "cpu"))
    pieces, state, start = [], net.zero_state(3, "cpu"), 0
    for n in (1, 2, 13, 4, 20):  # includes 1-token calls and calls shorter than d_conv - 1
        y, state = net(x[:, start:start + n], state)
        pieces.append(y)
        start += n
    y_steps = torch.cat(pieces, dim=1)
    assert (y_steps - y_full).abs().max() < 1e-5
    assert all((a - b).abs().max() < 1e-5 for a, b in zip(state, s_full, strict=True))
    g = torch.randn_like(y_full)
    (gx_full,) = torch.autograd.grad(y_full, x, g)
    (gx_steps,) = torch.autograd.grad(y_steps, x, g)
    assert (gx_full - gx_steps).abs().max() < 1e-5


def test_fused_layers_equal_the_torch_layers():
    """scan_impl="fused" (Warp conv + SiLU, tiled scan with the gate) computes the same Mamba layers as the
    plain torch path: outputs, carried states and every parameter's gradient."""
    torch.manual_seed(0)
    ref = MambaBackbone(16, num_layers=2, scan_impl="reference")
    fused = MambaBackbone(16, num_layers=2, scan_impl="fused")
    fused.load_state_dict(ref.state_dict())
    x = torch.randn(3, 21, 16)
    state = tuple(torch.randn_like(s) for s in ref.zero_state(3, "cpu"))
    outs = [net(x, state) for net in (ref, fused)]
    assert (outs[0][0] - outs[1][0]).abs().max() < 1e-5
    assert all((a - b).abs().max() < 1e-5 for a, b in zip(outs[0][1], outs[1][1], strict=True))
    g = torch.randn_like(outs[0][0])
    grads = [torch.autograd.grad(y, list(net.parameters()), g) for net, (y, _) in zip((ref, fused), outs, strict=True)]
    for a, b in zip(*grads, strict=True):
        assert (a - b).abs().max() < 1e-4 * max(1.0, b.abs().max().item())


def _obs(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"proprio": torch.randn(n, 93, generator=g),
                       "depth": torch.rand(n, 4, 64, 64, generator=g)}, batch_size=[n])


def _model(policy="mamba", role="actor", n=4, num_tokens=32, **kw):
    # Separate critic: a full TokenModel with a scalar output (the shared value head has tests of its own).
    actor_cfg, critic_cfg, _ = model_cfgs(policy, shared_trunk=False, d_model=32, num_tokens=num_tokens,
                                          proprio_hidden=(32,), head_hidden=(32,), **kw)
    cls, cfg = resolve_class(actor_cfg if role == "actor" else critic_cfg)
    groups = {"actor": ["proprio", "depth"], "critic": ["proprio", "depth"]}
    return cls(_obs(n), groups, role, 12 if role == "actor" else 1, **cfg)


def test_reset_zeroes_done_envs_and_keeps_others():
    torch.manual_seed(0)
    m = _model()
    for s in range(3):
        m(_obs(4, s))
    before = m.get_hidden_state()
    kept = tuple(h.clone() for h in before)
    m.reset(torch.tensor([False, True, False, True]))
    after = m.get_hidden_state()
    for b, a, k in zip(before, after, kept, strict=True):
        assert torch.equal(b, k)  # the old state object was not modified in place
        assert torch.equal(a[:, [0, 2]], k[:, [0, 2]]) and (a[:, [1, 3]] == 0).all()
    # A reset env now behaves like a fresh model on the same observation.
    fresh = _model()
    fresh.load_state_dict(m.state_dict())
    obs = _obs(4, 9)
    assert torch.allclose(m(obs)[1], fresh(obs)[1], atol=1e-5)


def test_forward_does_not_modify_stored_state_in_place():
    m = _model()
    m(_obs(4, 0))
    h = m.get_hidden_state()
    copy = tuple(x.clone() for x in h)
    m(_obs(4, 1))
    assert all(torch.equal(a, b) for a, b in zip(h, copy, strict=True))


def test_rollout_log_prob_equals_update_log_prob():
    torch.manual_seed(0)
    n, t = 6, 10
    actor, critic = _model("mamba", "actor", n), _model("mamba", "critic", n)
    storage = RolloutStorage("rl", n, t, _obs(n), [12])
    g = torch.Generator().manual_seed(1)
    with torch.inference_mode():
        for step in range(t):
            obs = _obs(n, step)
            tr = RolloutStorage.Transition()
            tr.hidden_states = (actor.get_hidden_state(), critic.get_hidden_state())
            tr.actions = actor(obs, stochastic_output=True)
            tr.actions_log_prob = actor.get_output_log_prob(tr.actions)
            tr.distribution_params = actor.output_distribution_params
            tr.values = critic(obs)
            tr.observations = obs
            tr.rewards = torch.zeros(n)
            tr.dones = (torch.rand(n, generator=g) < 0.25)
            storage.add_transition(tr)
            actor.reset(tr.dones)
            critic.reset(tr.dones)
    storage.returns = torch.zeros_like(storage.values)
    storage.advantages = torch.zeros_like(storage.values)
    for batch in storage.recurrent_mini_batch_generator(2, 1):
        actor(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[0], stochastic_output=True)
        lp = actor.get_output_log_prob(batch.actions)
        assert (lp - batch.old_actions_log_prob.squeeze(-1)).abs().max() < 1e-4
        v = critic(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[1])
        assert (v - batch.values).abs().max() < 1e-4


@pytest.mark.parametrize("num_tokens,grid", [(16, (4, 4)), (32, (8, 4)), (64, (8, 8)), (256, (16, 16))])
def test_depth_tokens_tile_the_image_row_major(num_tokens, grid):
    """Tokens ``[B, T, d]``, row-major over the grid: a change in the image's top-left corner (10 x 10 px, inside the
    first patch's receptive field and outside its neighbours') moves the first token only."""
    from loco_warp.models import DepthTokenizer

    torch.manual_seed(0)
    enc = DepthTokenizer(4, 8, num_tokens)
    depth = torch.rand(2, 4, 64, 64)
    tokens = enc(depth)
    assert tokens.shape == (2, num_tokens, 8) and grid[0] * grid[1] == num_tokens
    moved = depth.clone()
    moved[:, :, :10, :10] = torch.rand(2, 4, 10, 10)
    changed = (enc(moved) - tokens).abs().amax(dim=(0, 2)) > 0
    if num_tokens == 16:  # one 16 x 16 px patch holds the whole corner
        assert changed.tolist() == [True] + [False] * 15
    assert changed[0] and not changed[-1]


def test_the_reference_grid_of_16_tokens_runs_rollout_and_update_alike():
    """The 4x4 grid (17 tokens a step with the proprio token) carries state over steps as one call over them does."""
    torch.manual_seed(0)
    m = _model("mamba", n=3, num_tokens=16)
    obs = [_obs(3, s) for s in range(4)]
    with torch.inference_mode():
        steps = torch.stack([m(o) for o in obs])  # [T, N, 12], state carried from step to step
    m.reset(torch.ones(3, dtype=torch.bool))
    seq = TensorDict({k: torch.stack([o[k] for o in obs]) for k in ("proprio", "depth")}, batch_size=[4, 3])
    whole = m(seq, masks=torch.ones(4, 3, dtype=torch.bool), hidden_state=m.get_hidden_state())
    assert whole.shape == (4, 3, 12)
    assert (whole - steps).abs().max() < 1e-4


def test_tanh_gaussian_log_prob_matches_monte_carlo():
    torch.manual_seed(0)
    d = TanhGaussianDistribution(1, init_std=0.8)
    d.update(torch.tensor([[0.3]]))
    samples = torch.stack([d.sample() for _ in range(20000)]).flatten()
    assert samples.abs().max() < 1.0
    grid = torch.linspace(-0.999, 0.999, 4001)[:, None]
    d.update(torch.full((4001, 1), 0.3))
    density = d.log_prob(grid).exp()
    dx = grid[1, 0] - grid[0, 0]
    assert abs(float(density.sum() * dx) - 1.0) < 0.01  # integrates to one
    for lo, hi in [(-0.5, 0.0), (0.2, 0.6), (0.8, 0.99)]:
        sel = (grid[:, 0] >= lo) & (grid[:, 0] < hi)
        p_model = float(density[sel].sum() * dx)
        p_mc = float(((samples >= lo) & (samples < hi)).float().mean())
        assert abs(p_model - p_mc) < 0.015, (lo, hi, p_model, p_mc)


@pytest.mark.parametrize("policy", ["mamba", "transformer", "concat", "proprio_mlp", "mamba_vision",
                                    "transformer_vision"])
def test_every_policy_builds_and_runs_both_modes(policy):
    m = _model(policy)
    a = m(_obs(4), stochastic_output=True)
    assert a.shape == (4, 12) and a.abs().max() <= 1.0
    assert torch.isfinite(m.get_output_log_prob(a)).all()
    assert m.is_recurrent == policy.startswith("mamba")
    if policy == "proprio_mlp":
        assert not any("depth" in k for k in m.state_dict())
    if policy.endswith("_vision"):
        assert not any("proprio" in k for k in m.state_dict())


@pytest.mark.parametrize("policy", ["mamba", "concat", "mamba_normalized"])
def test_export_onnx_and_torchscript_match_eager_over_30_steps(tmp_path, policy):
    """``mamba_normalized``: with ``proprio_normalization`` and learned statistics, which the exports carry."""
    import onnxruntime as ort

    from loco_warp.models.export import export_jit, export_onnx

    torch.manual_seed(0)
    normalized = policy.endswith("_normalized")
    m = _model(policy.removesuffix("_normalized"), n=1, proprio_normalization=normalized)
    if normalized:
        m.update_normalization(TensorDict({"proprio": torch.randn(256, 93) * 3.0 + 1.0}, batch_size=[256]))
        assert m.proprio_norm.mean.abs().max() > 0.1
    m.eval()
    export_onnx(m, str(tmp_path / "p.onnx"))
    jit = export_jit(m, str(tmp_path / "p.pt"))
    jit = torch.jit.load(str(tmp_path / "p.pt"))
    sess = ort.InferenceSession(str(tmp_path / "p.onnx"))
    state = m.backbone.zero_state(1, "cpu") if m.is_recurrent else ()
    state = tuple(s.numpy() for s in state)
    with torch.no_grad():
        for step in range(30):
            obs = _obs(1, step)
            eager = m(obs)
            feeds = {"proprio": obs["proprio"].numpy(), "depth": obs["depth"].numpy()}
            if m.is_recurrent:
                feeds.update(ssm_in=state[0], conv_in=state[1])
            out = sess.run(None, feeds)
            if m.is_recurrent:
                state = (out[1], out[2])
            assert abs(out[0] - eager.numpy()).max() < 1e-4
            assert (jit(obs["proprio"], obs["depth"]) - eager).abs().max() < 1e-4
            if step in (9, 19):  # episode resets
                m.reset(torch.tensor([True]))
                jit.reset()
                if m.is_recurrent:
                    state = tuple(s * 0 for s in state)


CUDA_SCANS = ["warp", "fused", "fused_shuffle", "fused_s2", "fused_shuffle_s4", "fused_shuffle_s4_r128"]
"""impl, then the fused backward's options: ``shuffle`` reduction, ``sK`` state split, ``rK`` register cap."""


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU (run on the GPU machine)")
@pytest.mark.parametrize("impl", CUDA_SCANS)
@pytest.mark.parametrize("shape", [(5, 130, 64), (3, 1560, 256), (2, 65, 256)])  # the training / rollout shapes
@pytest.mark.parametrize("fast_math", [False, True])
def test_cuda_warp_scan_matches_reference(monkeypatch, impl, shape, fast_math):
    """The CUDA kernels (gate and episode starts included) against the float64 reference on the CPU, also
    with CUDA fast math (approximate exp and division); ``fused_shuffle``: the fused backward's dB/dC
    reduction by warp shuffles; ``_sK`` / ``_rK``: its passes over the states and register cap."""
    # The backward reduces dC with a matmul: compare at full fp32 (training may run it in TF32).
    monkeypatch.setattr(torch.backends.cuda.matmul, "allow_tf32", False)
    set_fast_math(fast_math)
    try:
        _check_cuda_scan(impl, shape)
    finally:
        set_fast_math(False)


def _check_cuda_scan(impl, shape):
    impl, *opts = impl.split("_")
    reduce = "shuffle" if "shuffle" in opts else "tile"
    split = next((int(o[1:]) for o in opts if o[0] == "s" and o[1:].isdigit()), 1)
    regs = next((int(o[1:]) for o in opts if o[0] == "r" and o[1:].isdigit()), None)
    bt, L, E = shape
    ref = [x.requires_grad_() for x in _scan_inputs(bt=bt, L=L, E=E, bias_shift=1.0)]
    zz = torch.randn(bt, L, 2 * E, dtype=torch.float64).requires_grad_()
    keep = (torch.rand(bt, L) > 0.05).double()
    y, h = scan_reference(*ref, keep)
    out = y * torch.nn.functional.silu(zz[..., E:])
    gy, gh = torch.randn_like(out), torch.randn_like(h)
    g_ref = torch.autograd.grad((out, h), [*ref, zz], (gy, gh))
    xs = [x.detach().float().cuda().requires_grad_() for x in [*ref, zz]]
    out2, h2 = selective_scan(*xs[:-1], impl=impl, z=xs[-1][..., E:], keep=keep.float().cuda(), reduce=reduce,
                              split=split, max_registers=regs)
    g2 = torch.autograd.grad((out2, h2), xs, (gy.float().cuda(), gh.float().cuda()))
    assert (out2.double().cpu() - out).abs().max() <= 1e-4 * max(1.0, out.abs().max().item())
    for a, b in zip(g2, g_ref, strict=True):
        assert (a.double().cpu() - b).abs().max() <= 1e-4 * max(1.0, b.abs().max().item())


def test_activation_checkpointing_gives_the_same_gradients():
    torch.manual_seed(0)
    net = MambaBackbone(16, num_layers=2, scan_impl="chunked")
    x = torch.randn(2, 30, 16, requires_grad=True)
    grads = []
    for ckpt in (False, True):
        y, _ = net(x, net.zero_state(2, "cpu"), checkpoint_layers=ckpt)
        grads.append(torch.autograd.grad(y.square().sum(), [x, *net.parameters()]))
    for a, b in zip(*grads, strict=True):
        assert torch.allclose(a, b, atol=1e-6)


def test_uint8_depth_is_scaled_like_float_depth():
    m = _model("concat").eval()
    obs = _obs(2)
    q = (obs["depth"] * 255).round().to(torch.uint8)
    as_float = TensorDict({"proprio": obs["proprio"], "depth": q.float() / 255.0}, batch_size=[2])
    as_uint8 = TensorDict({"proprio": obs["proprio"], "depth": q}, batch_size=[2])
    assert torch.allclose(m(as_float), m(as_uint8), atol=1e-6)


def test_saturated_tanh_gaussian_keeps_actions_invertible_and_ratios_finite():
    """A head output deep in tanh's saturation must not produce actions of exactly +-1 (atanh = clamp value), which
    made PPO's ratio overflow and a training run's parameters NaN."""
    torch.manual_seed(0)
    d = TanhGaussianDistribution(12, init_std=0.6)
    d.update(torch.full((4096, 12), 50.0))
    a = d.sample()
    assert a.abs().max() < 1.0
    old = d.log_prob(a)
    d.update(torch.full((4096, 12), 40.0))  # an update that moves the head output, still saturated
    new = d.log_prob(a)
    assert torch.isfinite(old).all() and torch.isfinite(new).all()
    # Unbounded, both means map every sample to a = 1.0 and the log-ratio is ~1e4 (exp overflows).
    assert (new - old).abs().max() < 1.0
    assert torch.allclose(d.deterministic_output(torch.tensor([50.0])), torch.tanh(torch.tensor(3.0)))


@pytest.mark.parametrize("policy", ["mamba", "proprio_mlp"])
def test_proprio_normalization_learns_the_rollout_statistics_and_standardizes(policy):
    """``proprio_normalization``: update_normalization (train mode) moves the running mean / std to the rollout's;
    the normalized model then reads ``x`` as the raw model reads ``(x - mean) / std``; eval mode learns nothing;
    off by default (no normalizer in the state dict, so older checkpoints still load)."""
    torch.manual_seed(0)
    raw = _model(policy)
    norm = _model(policy, proprio_normalization=True)
    assert not any("proprio_norm" in k for k in raw.state_dict())
    missing = norm.load_state_dict(raw.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("proprio_norm.") for k in missing)
    shift, scale = torch.linspace(-3.0, 3.0, 93), torch.linspace(0.01, 5.0, 93)
    g = torch.Generator().manual_seed(1)
    rollout = torch.randn(24, 64, 93, generator=g) * scale + shift  # [T, N, 93]
    norm.eval()
    norm.update_normalization(TensorDict({"proprio": rollout.flatten(0, 1)}, batch_size=[24 * 64]))
    assert torch.equal(norm.proprio_norm.mean, torch.zeros(93))  # eval: no update
    norm.train()
    norm.update_normalization(TensorDict({"proprio": rollout.flatten(0, 1)}, batch_size=[24 * 64]))
    flat = rollout.flatten(0, 1)
    assert torch.allclose(norm.proprio_norm.mean, flat.mean(0), atol=1e-4)
    assert torch.allclose(norm.proprio_norm.std, flat.std(0, unbiased=False), rtol=1e-3)
    obs = _obs(4, seed=2)
    x = obs["proprio"] * scale + shift
    std = norm.proprio_norm.std + norm.proprio_norm.eps
    standardized = TensorDict({"proprio": (x - norm.proprio_norm.mean) / std, "depth": obs["depth"]},
                              batch_size=[4])
    raw.eval(), norm.eval()
    with torch.no_grad():
        a = norm(TensorDict({"proprio": x, "depth": obs["depth"]}, batch_size=[4]))
        b = raw(standardized)
    assert torch.allclose(a, b, atol=1e-5)
