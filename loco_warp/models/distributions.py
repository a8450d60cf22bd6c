"""Tanh-squashed Gaussian for rsl-rl (actions in [-1, 1], the env's action limits)."""

from __future__ import annotations

import torch
import torch.nn as nn
from rsl_rl.modules.distribution import GaussianDistribution

_EPS = 1e-6
MEAN_BOUND = 3.0
"""Soft bound of the pre-tanh mean, ``mean = 3 tanh(m / 3)``: the mean action still reaches tanh(3) = 0.995."""
SAMPLE_BOUND = 6.5
"""Pre-tanh samples are clipped to +-6.5, where tanh is still invertible in float32 (1 - tanh(6.5) = 4.5e-6)."""


class _Tanh(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(MEAN_BOUND * torch.tanh(x / MEAN_BOUND))


class TanhGaussianDistribution(GaussianDistribution):
    """a = tanh(u), u ~ N(mean, std) with a learned state-independent log-std.

    ``log_prob(a) = log N(atanh(a)) - sum log(1 - a^2)`` (change of variables). The KL between two squashed
    Gaussians equals the KL of the underlying Gaussians (tanh is a bijection), so the KL uses ``params``
    (mean, std of u). ``entropy`` reports the entropy of u (the squashed entropy has no closed form).

    Bounded on purpose: a pre-tanh mean far in the saturated region makes every sample read a = +-1.0 in float32,
    whose atanh is then the clamp value, not the sample, and PPO's ratio exp(log p_new - log p_old) at such
    actions can overflow. The soft mean bound and the sample clip keep every stored action invertible
    (docs/design.md#bounded-tanh-gaussian).
    """

    def update(self, mlp_output: torch.Tensor) -> None:
        super().update(MEAN_BOUND * torch.tanh(mlp_output / MEAN_BOUND))

    def __init__(self, output_dim: int, init_std: float = 1.0, std_range=(1e-3, 10.0), **kw):
        super().__init__(output_dim, init_std=init_std, std_range=std_range, std_type="log", **kw)

    def sample(self) -> torch.Tensor:
        # mean + std * N(0, 1) rather than torch.normal, whose check of std >= 0 reads the GPU back: no host
        # sync in the rollout, and capturable in a CUDA graph (train.ppo.cuda_graph_act).
        d = self._distribution
        u = d.loc + d.scale * torch.randn_like(d.loc)
        return torch.tanh(u.clamp(-SAMPLE_BOUND, SAMPLE_BOUND))

    def deterministic_output(self, mlp_output: torch.Tensor) -> torch.Tensor:
        return torch.tanh(MEAN_BOUND * torch.tanh(mlp_output / MEAN_BOUND))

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
