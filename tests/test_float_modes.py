"""Floating-point modes: loading the compiled CPU scan leaves the process's FP environment alone (no
flush-to-zero), and a float64 model computes in float64 throughout (Mamba layer and scans)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest
import torch

HAS_CC = shutil.which(os.environ.get("CC") or "cc") is not None or shutil.which("gcc") is not None
needs_cc = pytest.mark.skipif(not HAS_CC, reason="the compiled CPU scan needs a C compiler")

_DENORMAL_PROBE = r"""
import numpy as np, torch
from loco_warp.models import cpu_scan
from loco_warp.models.scan import selective_scan

def survive():
    t = torch.tensor(1e-310, dtype=torch.float64)
    return [bool((t * 1.0).item() != 0.0),                                    # denormal input kept (no DAZ)
            bool((torch.tensor(1e-300, dtype=torch.float64) * 1e-10).item() != 0.0),  # denormal result (no FTZ)
            bool(np.float64(1e-310) * 1.0 != 0.0),
            bool(np.float64(1e-300) * np.float64(1e-10) != 0.0),
            bool((torch.full((4096,), 1e-310, dtype=torch.float64) * 1.0).ne(0).all())]

before = survive()
assert cpu_scan.available()
g = torch.Generator().manual_seed(0)
xs = [torch.randn(*s, generator=g).requires_grad_() for s in ((4, 33, 8), (4, 33, 8), (8,), (8, 16),
                                                             (4, 33, 16), (4, 33, 16), (8,), (4, 8, 16))]
y, h = selective_scan(*xs, impl="cpu")
(y.square().sum() + h.sum()).backward()
print("BEFORE", before)
print("AFTER", survive())
"""


@needs_cc
def test_loading_the_compiled_scan_keeps_denormals_in_torch_and_numpy():
    """A fresh process that builds/loads the C scan and runs it forward and backward still has denormals in
    torch and numpy (the library's link must not pull in crtfastmath.o, which sets FTZ/DAZ on load)."""
    r = subprocess.run([sys.executable, "-c", _DENORMAL_PROBE], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    lines = dict(ln.split(" ", 1) for ln in r.stdout.splitlines() if ln.startswith(("BEFORE", "AFTER")))
    assert lines["BEFORE"] == str([True] * 5), r.stdout
    assert lines["AFTER"] == str([True] * 5), r.stdout


# --- float64 models ------------------------------------------------------------------------------------------
def _obs(n, seed=0, dtype=torch.float64):
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    return TensorDict({"proprio": torch.randn(n, 93, generator=g, dtype=dtype),
                       "depth": torch.rand(n, 4, 64, 64, generator=g, dtype=dtype)}, batch_size=[n])


def _actor_critic(**kw):
    from rsl_rl.utils import resolve_class

    from loco_warp.models import model_cfgs

    actor_cfg, critic_cfg, _ = model_cfgs("mamba", shared_trunk=False, d_model=32, num_tokens=32,
                                          proprio_hidden=(32,), head_hidden=(32,), **kw)
    groups = {"actor": ["proprio", "depth"], "critic": ["proprio", "depth"]}
    models = []
    for role, cfg, out in (("actor", actor_cfg, 12), ("critic", critic_cfg, 1)):
        cls, cfg = resolve_class(cfg)
        models.append(cls(_obs(4, dtype=torch.float32), groups, role, out, **cfg))
    return models


def _float_outputs(module, seen):
    def hook(mod, args, out):
        for t in (out if isinstance(out, (tuple, list)) else (out,)):
            if torch.is_tensor(t) and t.is_floating_point():
                seen.append((type(mod).__name__, t.dtype))
    return [m.register_forward_hook(hook) for m in module.modules()]


def test_double_mamba_actor_critic_runs_and_trains_in_float64():
    """``.double()`` of the Mamba actor and critic: rollout steps with the carried state and an update over
    packed trajectories (episode starts inside) run forward and backward in float64 in every module, with
    finite float64 gradients of every parameter; ``auto`` picks a float64 scan (not the fp32 C or Warp one)."""
    from loco_warp.models.storage import EPISODE_START

    torch.manual_seed(0)
    actor, critic = (m.double() for m in _actor_critic())
    seen: list = []
    hooks = _float_outputs(actor, seen) + _float_outputs(critic, seen)
    n, t = 4, 2
    with torch.no_grad():
        start = actor.get_hidden_state()
        for step in range(t):
            a = actor(_obs(n, step), stochastic_output=True)
            v = critic(_obs(n, step))
            assert a.dtype == v.dtype == torch.float64
        assert all(h.dtype == torch.float64 for h in actor.get_hidden_state() + critic.get_hidden_state())
    assert start is None
    h0 = tuple(torch.randn_like(h) * 0.1 for h in actor.get_hidden_state())
    batch = torch.stack([_obs(n, s) for s in range(t)])  # [T, N]
    batch.set(EPISODE_START, torch.tensor([[False] * n, [False, True, False, False]]))
    masks = torch.ones(t, n, dtype=torch.bool)
    actor(batch, masks=masks, hidden_state=h0, stochastic_output=True)
    lp = actor.get_output_log_prob(torch.rand(t, n, 12, dtype=torch.float64) * 1.8 - 0.9)
    v = critic(batch, masks=masks, hidden_state=h0)
    assert lp.dtype == v.dtype == torch.float64
    (lp.sum() + v.square().sum()).backward()
    for h in hooks:
        h.remove()
    assert seen and {d for _, d in seen} == {torch.float64}, sorted({x for x in seen if x[1] != torch.float64})
    for m in (actor, critic):
        for name, p in m.named_parameters():
            assert p.dtype == torch.float64, name
            assert p.grad is not None and p.grad.dtype == torch.float64, name
            assert torch.isfinite(p.grad).all(), name
    backbone_grads = [p.grad.abs().sum() for p in actor.backbone.parameters()]
    assert sum(backbone_grads) > 0


@pytest.mark.parametrize("scan_impl", ["cpu", "fused", "warp"])
def test_double_model_with_a_float32_only_scan_is_refused_in_one_line(scan_impl):
    from loco_warp.models.mamba import MambaBackbone
    from loco_warp.models.scan import selective_scan

    net = MambaBackbone(8, num_layers=1, scan_impl=scan_impl).double()
    with pytest.raises(ValueError, match=f"'{scan_impl}' computes in float32 only") as e:
        net(torch.randn(2, 5, 8, dtype=torch.float64), net.zero_state(2, "cpu"))
    assert "\n" not in str(e.value)
    xs = [torch.randn(*s, dtype=torch.float64) for s in ((2, 5, 8), (2, 5, 8), (8,), (8, 16), (2, 5, 16),
                                                         (2, 5, 16), (8,), (2, 8, 16))]
    with pytest.raises(ValueError, match="float32 only"):
        selective_scan(*xs, impl=scan_impl)


def test_auto_scan_of_float64_inputs_is_a_float64_scan():
    from loco_warp.models.scan import auto_impl, selective_scan

    assert auto_impl(False, 16, torch.float64) == "chunked" and auto_impl(True, 16, torch.float64) == "chunked"
    xs = [torch.randn(*s, dtype=torch.float64) for s in ((2, 5, 8), (2, 5, 8), (8,), (8, 16), (2, 5, 16),
                                                         (2, 5, 16), (8,), (2, 8, 16))]
    xs[3] = -xs[3].abs()
    y, h = selective_scan(*xs)
    assert y.dtype == h.dtype == torch.float64


@pytest.mark.parametrize("scan_impl", ["chunked", "reference"])
def test_float64_mamba_layer_passes_gradcheck(scan_impl):
    """Finite differences in float64 agree with the analytic gradients of a tiny Mamba layer (the chunked scan's
    hand-written backward included): input tokens, carried ssm and conv states, with an episode start."""
    from loco_warp.models.mamba import MambaLayer

    torch.manual_seed(0)
    layer = MambaLayer(4, d_state=4, expand=2, scan_impl=scan_impl).double()
    h = torch.randn(2, 6, 4, dtype=torch.float64, requires_grad=True)
    ssm = torch.randn(2, 8, 4, dtype=torch.float64, requires_grad=True)
    conv = torch.randn(2, 8, 3, dtype=torch.float64, requires_grad=True)
    keep = torch.ones(2, 6, dtype=torch.float64)
    keep[1, 3] = 0.0
    assert torch.autograd.gradcheck(lambda *x: layer(*x, keep=keep), (h, ssm, conv), eps=1e-6, atol=1e-6)


def test_chunked_scan_passes_gradcheck_in_float64():
    from loco_warp.models.scan import ChunkedScan

    g = torch.Generator().manual_seed(1)
    bt, L, e, n = 2, 19, 3, 4  # more than one chunk of 16 tokens
    xs = [torch.randn(*s, generator=g, dtype=torch.float64) for s in ((bt, L, e), (bt, L, e), (e,), (e, n),
                                                                      (bt, L, n), (bt, L, n), (e,), (bt, e, n))]
    xs[3] = -xs[3].abs() - 0.1
    xs = [x.requires_grad_() for x in xs]
    keep = torch.ones(bt, L, dtype=torch.float64)
    keep[0, 17] = 0.0
    assert torch.autograd.gradcheck(lambda *x: ChunkedScan.apply(*x, keep), xs, eps=1e-6, atol=1e-6)
