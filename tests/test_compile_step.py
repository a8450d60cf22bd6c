"""``EnvCfg.compile_step``: the step's graphed phases under ``torch.compile`` give the plain step's outputs and state
to float rounding, on the CPU (Inductor's C++ kernels; on CUDA its Triton kernels, captured by the step graph)."""

from __future__ import annotations

import torch
import torch._dynamo
from conftest import make_env
from test_step_graph import _actions, _tensors


def test_the_compiled_step_is_the_plain_step():
    """20 steps with 6-step episodes (resets with real masks) through the step graph, the same actions: the same
    dones every step, observations, rewards and every state tensor within float32 rounding, and the phases were
    compiled (dynamo made graphs of them)."""
    kw = {"episode_length": 6, "sync_free_resets": True, "cuda_graph_step": True}
    plain = make_env("thin_obstacle", 4, **kw)
    torch._dynamo.reset()
    torch._dynamo.utils.counters.clear()
    compiled = make_env("thin_obstacle", 4, compile_step=True, **kw)
    for a in _actions(4, 20, plain.num_actions):
        (op, rp, dp, _), (oc, rc, dc, _) = plain.step(a), compiled.step(a)
        assert torch.equal(dp, dc)
        for k in op.keys():  # noqa: SIM118 (a TensorDict)
            assert torch.allclose(op[k], oc[k], rtol=1e-5, atol=1e-5), k
        assert torch.allclose(rp, rc, rtol=1e-5, atol=1e-6)
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] > 0
    tp, tc = _tensors(plain), _tensors(compiled)
    assert tp.keys() == tc.keys()
    for path, x in tp.items():
        y = tc[path]
        if x.dtype.is_floating_point:
            assert torch.allclose(x, y, rtol=1e-4, atol=1e-5, equal_nan=True), path
        else:
            assert torch.equal(x, y), path


def test_a_second_compiled_env_of_another_size_steps():
    """Two compiled envs of different sizes in one process (a benchmark's levers, evaluation over tasks): the
    second recompiles the phases for its own shapes (static shapes: a dynamic-shape recompile of the phases fails
    in Inductor on the Warp-backed tensors) and steps like a plain env of its size."""
    kw = {"episode_length": 6, "sync_free_resets": True, "cuda_graph_step": True}
    torch._dynamo.reset()
    first = make_env("thin_obstacle", 4, compile_step=True, **kw)
    for a in _actions(4, 3, first.num_actions):
        first.step(a)
    plain = make_env("thin_obstacle", 6, **kw)
    second = make_env("thin_obstacle", 6, compile_step=True, **kw)
    for a in _actions(6, 8, plain.num_actions):
        (op, rp, dp, _), (oc, rc, dc, _) = plain.step(a), second.step(a)
        assert torch.equal(dp, dc)
        assert torch.allclose(rp, rc, rtol=1e-5, atol=1e-6)
        assert torch.allclose(op["proprio"], oc["proprio"], rtol=1e-5, atol=1e-5)
