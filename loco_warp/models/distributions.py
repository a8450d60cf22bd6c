"""Tanh-squashed Gaussian for rsl-rl (actions in [-1, 1], the env's action limits)."""

from __future__ import annotations

import torch
import torch.nn as nn
from rsl_rl.modules.distribution import GaussianDistribution

_EPS = 1e-6


class _Tanh(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(x)


class TanhGaussianDistribution(GaussianDistribution):
    """a = tanh(u), u ~ N(mean, std) with a learned state-independent log-std.

    ``log_prob(a) = log N(atanh(a)) - sum log(1 - a^2)`` (change of variables). The KL between two squashed
    Gaussians equals the KL of the underlying Gaussians (tanh is a bijection), so the KL uses ``params``
    (mean, std of u). ``entropy`` reports the entropy of u (the squashed entropy has no closed form).
    """

    def __init__(self, output_dim: int, init_std: float = 1.0, std_range=(1e-3, 10.0), **kw):
        super().__init__(output_dim, init_std=init_std, std_range=std_range, std_type="log", **kw)

    def sample(self) -> torch.Tensor:
        return torch.tanh(self._distribution.sample())

    def deterministic_output(self, mlp_output: torch.Tensor) -> torch.Tensor:
        return torch.tanh(mlp_output)

    def as_deterministic_output_module(self) -> nn.Module:
        return _Tanh()

    def log_prob(self, outputs: torch.Tensor) -> torch.Tensor:
        a = outputs.clamp(-1.0 + _EPS, 1.0 - _EPS)
        u = torch.atanh(a)
        return (self._distribution.log_prob(u) - torch.log1p(-a * a + _EPS)).sum(dim=-1)

    @property
    def mean(self) -> torch.Tensor:
        """Squashed mean action tanh(mean(u))."""
        return torch.tanh(self._distribution.mean)

    @property
    def params(self) -> tuple[torch.Tensor, ...]:
        return (self._distribution.mean, self._distribution.stddev)
