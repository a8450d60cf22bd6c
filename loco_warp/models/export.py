"""Deployment exports of a :class:`TokenModel` actor.

* :class:`StatelessPolicy` (ONNX): ``forward(proprio, depth, ssm_in, conv_in) -> (action, ssm_out, conv_out)``
  for the recurrent Mamba policies, ``forward(proprio, depth) -> action`` for the others. The caller owns
  the state (zeros at an episode start); shapes ``[L, B, E*N]`` and ``[L, B, E*(K-1)]``.
* :class:`JitPolicy` (TorchScript): keeps the state inside (batch fixed at export), ``forward(proprio, depth)``
  advances it, ``reset()`` zeroes it.

Both run the plain torch reference scan, so they need neither Warp nor a GPU.
"""

from __future__ import annotations

import torch
import torch.nn as nn


def _export_copy(model) -> nn.Module:
    m = model.clone_for_export()
    if m.is_recurrent:
        for layer in m.backbone.layers:
            layer.scan_impl = "reference"
    return m


class StatelessPolicy(nn.Module):
    """Deterministic actor with explicit recurrent state inputs/outputs."""

    def __init__(self, model, batch_size: int = 1):
        super().__init__()
        self.model = _export_copy(model)
        self.is_recurrent = self.model.is_recurrent
        self.batch_size = batch_size
        self.proprio_dim = getattr(self.model, "proprio_dim", 93)
        self.depth_shape = getattr(self.model, "depth_shape", (4, 64, 64))

    def forward(self, proprio: torch.Tensor, depth: torch.Tensor, *state: torch.Tensor):
        m = self.model
        p = proprio if m.proprio_key is not None else None
        d = depth if m.depth_key is not None else None
        feat, new_state = m.features(p, d, tuple(state) if self.is_recurrent else None)
        y = m.head(feat)
        action = m.distribution.deterministic_output(y) if m.distribution is not None else y
        if self.is_recurrent:
            return action, new_state[0], new_state[1]
        return action

    def zero_state(self) -> tuple[torch.Tensor, ...]:
        if not self.is_recurrent:
            return ()
        return self.model.backbone.zero_state(self.batch_size, "cpu")

    def get_dummy_inputs(self) -> tuple[torch.Tensor, ...]:
        b = self.batch_size
        return (torch.zeros(b, self.proprio_dim), torch.zeros(b, *self.depth_shape), *self.zero_state())

    @property
    def input_names(self) -> list[str]:
        return ["proprio", "depth"] + (["ssm_in", "conv_in"] if self.is_recurrent else [])

    @property
    def output_names(self) -> list[str]:
        return ["actions"] + (["ssm_out", "conv_out"] if self.is_recurrent else [])


class _WithState(nn.Module):
    """Gives a stateless policy the recurrent signature, so one TorchScript wrapper serves both kinds."""

    def __init__(self, core: StatelessPolicy):
        super().__init__()
        self.core = core

    def forward(self, proprio, depth, ssm, conv):
        return self.core(proprio, depth), ssm, conv


class JitPolicy(nn.Module):
    """TorchScript-able policy with internal state and ``reset()``."""

    def __init__(self, model, batch_size: int = 1):
        super().__init__()
        core = StatelessPolicy(model, batch_size).eval()
        state = core.zero_state() if core.is_recurrent else (torch.zeros(1), torch.zeros(1))
        traced = core if core.is_recurrent else _WithState(core)
        with torch.no_grad():
            self.core = torch.jit.trace(traced, (*core.get_dummy_inputs()[:2], *state), check_trace=False)
        self.register_buffer("ssm", state[0].clone())
        self.register_buffer("conv", state[1].clone())

    def forward(self, proprio: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        action, ssm, conv = self.core(proprio, depth, self.ssm, self.conv)
        self.ssm.copy_(ssm)
        self.conv.copy_(conv)
        return action

    @torch.jit.export
    def reset(self) -> None:
        self.ssm.zero_()
        self.conv.zero_()


def export_onnx(model, path: str, batch_size: int = 1) -> StatelessPolicy:
    policy = StatelessPolicy(model, batch_size).eval()
    with torch.no_grad():
        torch.onnx.export(
            policy, policy.get_dummy_inputs(), path, input_names=policy.input_names,
            output_names=policy.output_names, opset_version=18, dynamo=False,
        )
    return policy


def export_jit(model, path: str, batch_size: int = 1) -> torch.jit.ScriptModule:
    scripted = torch.jit.script(JitPolicy(model, batch_size).eval())
    scripted.save(path)
    return scripted
