"""Policies for rsl-rl, selectable by ``--policy``; registered as ``class_name="loco_warp.models:TokenModel"``.

=====================  ==========================================================================
``mamba`` (default)    LocoMamba: proprio + depth tokens, 2 Mamba layers, state carried across steps
``transformer``        Transformer Proprio-Vision: self-attention over the same tokens
``concat``             same encoders, [proprio feature ; projected mean depth feature], no fusion
``proprio_mlp``        93-D proprioception only
``mamba_vision``       depth tokens only, Mamba
``transformer_vision`` depth tokens only, self-attention
=====================  ==========================================================================
"""

from __future__ import annotations

from .actor_critic import DepthTokenizer, TokenModel
from .distributions import TanhGaussianDistribution
from .shared import SharedValueHead

POLICIES: dict[str, dict] = {
    "mamba": {"backbone": "mamba"},
    "transformer": {"backbone": "transformer"},
    "concat": {"backbone": "concat"},
    "proprio_mlp": {"backbone": "concat", "use_depth": False},
    "mamba_vision": {"backbone": "mamba", "use_proprio": False},
    "transformer_vision": {"backbone": "transformer", "use_proprio": False},
}
"""Constructor arguments of :class:`TokenModel` per ``--policy`` name."""

_CLASS = "loco_warp.models:TokenModel"
_DIST = {"class_name": "loco_warp.models:TanhGaussianDistribution"}


def model_cfgs(policy: str, shared_trunk: bool = True, init_noise_std: float = 0.6,
               **overrides) -> tuple[dict, dict, str]:
    """rsl-rl ``actor`` and ``critic`` config dicts for ``policy`` and the algorithm class to train them.

    ``shared_trunk`` (the paper's model): the critic is a value head on the actor's trunk, trained by
    :class:`~loco_warp.algorithms.SharedTrunkPPO`. Otherwise the critic is a second, separate TokenModel (same
    structure, scalar output) and :class:`~loco_warp.algorithms.LocoPPO` (rsl-rl's PPO with a bounded adaptive
    rate) trains both.
    """
    if policy not in POLICIES:
        raise KeyError(f"unknown policy '{policy}'; available: {', '.join(POLICIES)}")
    base = {"class_name": _CLASS, **POLICIES[policy], "activation": "elu", **overrides}
    actor = {**base, "distribution_cfg": {**_DIST, "init_std": init_noise_std}}
    if shared_trunk:
        critic = {**base, "class_name": "loco_warp.models:SharedValueHead"}
        return actor, critic, "loco_warp.algorithms:SharedTrunkPPO"
    return actor, dict(base), "loco_warp.algorithms:LocoPPO"


__all__ = ["POLICIES", "DepthTokenizer", "SharedValueHead", "TanhGaussianDistribution", "TokenModel", "model_cfgs"]
