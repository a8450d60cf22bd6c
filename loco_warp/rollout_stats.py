"""Statistics of one rollout that rsl-rl does not log: how much the mean action varies across envs, and how much
of a padded recurrent mini-batch would be padding."""

from __future__ import annotations

BLIND_SPREAD = 1e-4
"""Action spread below which the policy counts as blind (its mean action the same for every state)."""


def action_spread(storage) -> float | None:
    """Std across envs of the mean action ``tanh(mu)`` of the last rollout, averaged over steps and joints.

    0 means a constant policy (e.g. dead ReLU heads, docs/design.md#elu-mlps), which rsl-rl's
    ``mean_policy_std`` does not show. None when the storage holds no distribution parameters yet.
    """
    params = getattr(storage, "distribution_params", None)
    if not params:
        return None
    mean = params[0]  # [T, N, A] pre-squash mean
    if mean.dim() != 3 or mean.shape[1] < 2:
        return None
    return float(mean.tanh().std(dim=1).mean())


def padding_waste(dones) -> float:
    """Share of the positions rsl-rl's padded recurrent mini-batches would scan that are padding: rsl-rl cuts
    the rollout's ``[T, N]`` env sequences at every done into trajectories and pads each to the longest (T when
    any env ran the whole rollout), so ``1 - T N / (K T)`` with K trajectories = N + dones in steps 0..T-2.
    The packed mini-batches (``train.ppo.packed_trajectories``, the default) scan none of it: this is what
    they save."""
    d = dones.reshape(dones.shape[0], -1)
    n = d.shape[1]
    k = n + int(d[:-1].bool().sum())
    return 1.0 - n / k
