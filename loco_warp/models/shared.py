"""The paper's shared trunk: one backbone computes h_t, a policy head and a value head consume it.

LocoMamba: "Two MLP heads consume h_t". rsl-rl builds an actor and a critic model separately, so the shared
model is split the same way:

* the actor is a :class:`~loco_warp.models.actor_critic.TokenModel` (encoders + backbone + pooling = the trunk,
  plus the policy head and the tanh-Gaussian);
* the critic is a :class:`SharedValueHead`: only the value MLP, reading the actor's h_t. It owns no trunk
  parameters (none appears twice in the optimizer or in a checkpoint) and stores no recurrent state;
* :class:`~loco_warp.algorithms.SharedTrunkPPO` (``algorithm.class_name="loco_warp.algorithms:SharedTrunkPPO"``)
  is rsl-rl's PPO that attaches the value head to the actor before the optimizer is built.

PPO calls ``actor(obs, ...)`` and then ``critic(obs, ...)`` on the same observations, in the rollout and in
every mini-batch; the critic then reuses the features the actor just computed, so the trunk runs once per
control step and once per mini-batch, and the value loss back-propagates into the trunk through them. Called
on observations the actor has not just seen (the bootstrap value after a rollout), the critic runs the trunk
itself from the actor's carried state, without advancing it.
"""

from __future__ import annotations

import torch.nn as nn
from tensordict import TensorDict

from .actor_critic import ACTIVATIONS, TokenModel, _mlp, select_groups


class SharedValueHead(nn.Module):
    """rsl-rl critic: ``V(h_t)`` with h_t from the attached actor's trunk; ``[N, 1]`` (rollout) or ``[K, 1]``."""

    is_recurrent: bool = False

    def __init__(
        self,
        obs: TensorDict,
        obs_groups: dict[str, list[str]],
        obs_set: str,
        output_dim: int,
        use_proprio: bool = True,
        use_depth: bool = True,
        d_model: int = 128,
        head_hidden: tuple[int, ...] = (256, 256),
        activation: str = "elu",
        **trunk_kwargs,  # the rest of the actor's settings; the trunk lives in the actor
    ) -> None:
        super().__init__()
        p, d = select_groups(obs, obs_groups[obs_set], use_proprio, use_depth)
        self.in_dim = d_model * ((p is not None) + (d is not None))
        act = ACTIVATIONS[activation]
        self.head = nn.Sequential(_mlp((self.in_dim, *head_hidden), act), nn.Linear(head_hidden[-1], output_dim))
        self._trunk: list[TokenModel] = []  # a list, so the actor is not registered as a sub-module

    def attach(self, actor: TokenModel) -> None:
        """Read h_t from ``actor`` (a TokenModel whose pooled feature width matches this head)."""
        if getattr(actor, "feature_dim", None) != self.in_dim:
            raise ValueError(f"value head expects {self.in_dim}-D features, actor gives "
                             f"{getattr(actor, 'feature_dim', None)}")
        actor._share_features = True
        self._trunk = [actor]

    @property
    def actor(self) -> TokenModel:
        if not self._trunk:
            raise RuntimeError("SharedValueHead has no trunk: use algorithm class loco_warp.algorithms:SharedTrunkPPO "
                               "(or call attach)")
        return self._trunk[0]

    def forward(self, obs: TensorDict, masks=None, hidden_state=None, stochastic_output: bool = False):
        actor = self.actor
        cache = actor._feature_cache
        actor._feature_cache = None
        if cache is not None and cache[0] is obs and cache[1] is masks:
            feat = cache[2]
        elif masks is None:
            feat = actor.trunk(obs, advance=False)
        else:
            raise RuntimeError("shared critic called on a mini-batch the actor has not just processed")
        return actor.unpad(self.head(feat), masks, obs)

    # The recurrent state is the actor's; the value head keeps none.
    def get_hidden_state(self):
        return None

    def reset(self, dones=None, hidden_state=None) -> None:
        pass

    def detach_hidden_state(self, dones=None) -> None:
        pass

    def update_normalization(self, obs) -> None:
        pass
