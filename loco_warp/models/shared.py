"""The paper's shared trunk: one backbone computes h_t, a policy head and a value head consume it.

LocoMamba: "Two MLP heads consume h_t". rsl-rl builds an actor and a critic model separately, so the shared
model is split the same way:

* the actor is a :class:`~loco_warp.models.actor_critic.TokenModel` (encoders + backbone + pooling = the trunk,
  plus the policy head and the tanh-Gaussian);
* the critic is a :class:`SharedValueHead`: only the value MLP, reading the actor's h_t. It owns no trunk
  parameters (none appears twice in the optimizer or in a checkpoint) and stores no recurrent state;
* :class:`SharedTrunkPPO` (``algorithm.class_name="loco_warp.models:SharedTrunkPPO"``) is rsl-rl's PPO that
  attaches the value head to the actor before the optimizer is built.

PPO calls ``actor(obs, ...)`` and then ``critic(obs, ...)`` on the same observations, in the rollout and in
every mini-batch; the critic then reuses the features the actor just computed, so the trunk runs once per
control step and once per mini-batch, and the value loss back-propagates into the trunk through them. Called
on observations the actor has not just seen (the bootstrap value after a rollout), the critic runs the trunk
itself from the actor's carried state, without advancing it.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
from rsl_rl.algorithms import PPO
from tensordict import TensorDict

from .actor_critic import ACTIVATIONS, TokenModel, _mlp, select_groups
from .storage import PackedRolloutStorage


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
            raise RuntimeError("SharedValueHead has no trunk: use algorithm class SharedTrunkPPO (or call attach)")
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
        return actor.unpad(self.head(feat), masks)

    # The recurrent state is the actor's; the value head keeps none.
    def get_hidden_state(self):
        return None

    def reset(self, dones=None, hidden_state=None) -> None:
        pass

    def detach_hidden_state(self, dones=None) -> None:
        pass

    def update_normalization(self, obs) -> None:
        pass


def _learned_std(dist) -> float | None:
    """Mean std of an rsl-rl Gaussian's learned parameter (before any forward pass), None for other outputs."""
    if getattr(dist, "std_type", None) == "log":
        return float(dist.log_std_param.detach().exp().mean())
    if hasattr(dist, "std_param"):
        return float(dist.std_param.detach().mean())
    return None


class LocoPPO(PPO):
    """rsl-rl PPO whose adaptive learning rate stays in ``[min_learning_rate, max_learning_rate]``.

    ``packed_trajectories``: recurrent mini-batches as whole env rows with the episode starts marked
    (:class:`~loco_warp.models.storage.PackedRolloutStorage`), not rsl-rl's padded trajectory pieces.

    rsl-rl's KL schedule multiplies the rate by 1.5 per mini-batch while the KL is below half its target and
    caps it at 1e-2, i.e. it reaches the cap within one iteration of 24 mini-batches. Measured on an H100
    (thin_obstacle, 4096 envs, Mamba): the rate sat at 1e-2 from iteration 2 to 50, the heads' ReLUs died
    (no unit of the policy head's second layer fired on any state) and every episode ended in a fall.
    """

    def __init__(self, actor, critic, storage, max_learning_rate: float = 1e-2, min_learning_rate: float = 1e-5,
                 packed_trajectories: bool = True, noise_std_final: float = 0.0, noise_std_iterations: int = 250,
                 **kwargs) -> None:
        self._lr_bounds = (min_learning_rate, max_learning_rate)
        # Exploration-noise ceiling (off when noise_std_final is 0): see anneal_noise().
        self.noise_std_final, self.noise_std_iterations = float(noise_std_final), int(noise_std_iterations)
        self.noise_iteration = 0  # updates done; the runner sets it from a checkpoint's iteration on resume
        self._noise_std_init = _learned_std(getattr(actor, "distribution", None))
        if packed_trajectories and getattr(actor, "is_recurrent", False) and isinstance(actor, TokenModel):
            # rsl-rl builds a plain RolloutStorage before the algorithm; only its mini-batch generator changes
            # (same fields), and only TokenModel actors (and the critics beside them) read the episode starts.
            storage.__class__ = PackedRolloutStorage
        super().__init__(actor, critic, storage, **kwargs)

    def update(self):
        self._zero_missing_start_states()
        out = super().update()
        self.noise_iteration += 1
        self.anneal_noise()
        return out

    def _zero_missing_start_states(self) -> None:
        """Give the storage zero start states where a recurrent model had none to store: a model's state is None
        until its first step, so a 1-step rollout (``num_steps_per_env=1``) of a fresh run stores none, and the
        recurrent mini-batches would hand the model None. The rollout started from zeros; so does the update."""
        st = self.storage
        steps = 1 if isinstance(st, PackedRolloutStorage) else st.num_transitions_per_env
        for attr, model in (("saved_hidden_state_a", self._raw_actor), ("saved_hidden_state_c", self._raw_critic)):
            zero_state = getattr(getattr(model, "backbone", None), "zero_state", None)
            if getattr(st, attr) is not None or not getattr(model, "is_recurrent", False) or zero_state is None:
                continue
            setattr(st, attr, [torch.zeros(steps, *z.shape, dtype=z.dtype, device=z.device)
                               for z in zero_state(st.num_envs, st.device)])

    def noise_std_ceiling(self, iteration: int) -> float | None:
        """Upper bound of the action noise's std after ``iteration`` updates: log-linear from the initial std to
        ``noise_std_final`` over ``noise_std_iterations``, then constant; None when annealing is off."""
        if self.noise_std_final <= 0.0 or self._noise_std_init is None:
            return None
        frac = min(1.0, iteration / max(1, self.noise_std_iterations))
        return self._noise_std_init * (self.noise_std_final / self._noise_std_init) ** frac

    @torch.no_grad()
    def anneal_noise(self) -> None:
        """Clamp the learned std to :meth:`noise_std_ceiling` (it may still learn to go lower). Why: in every CPU
        run the learned std stayed at its initial 0.6 for 1000 iterations, and the gait lived in the sampled
        actions while the mean action stood; a shrinking ceiling makes the mean carry the behaviour."""
        bound = self.noise_std_ceiling(self.noise_iteration)
        dist = getattr(self.actor, "distribution", None)
        if bound is None or dist is None:
            return
        if getattr(dist, "std_type", None) == "log":
            dist.log_std_param.clamp_(max=math.log(bound))
        elif hasattr(dist, "std_param"):
            dist.std_param.clamp_(max=bound)

    @property
    def learning_rate(self) -> float:
        return self._learning_rate

    @learning_rate.setter
    def learning_rate(self, value: float) -> None:
        # rsl-rl writes the new rate here and then copies it into the optimizer: clamping here bounds both.
        lo, hi = getattr(self, "_lr_bounds", (0.0, float("inf")))
        self._learning_rate = min(hi, max(lo, float(value)))


class SharedTrunkPPO(LocoPPO):
    """rsl-rl PPO for a :class:`TokenModel` actor and a :class:`SharedValueHead` critic (one trunk)."""

    def __init__(self, actor, critic, storage, **kwargs) -> None:
        if not isinstance(critic, SharedValueHead):
            raise TypeError("SharedTrunkPPO needs critic class loco_warp.models:SharedValueHead")
        critic.attach(actor)  # before PPO builds the optimizer: trunk parameters come once, from the actor
        super().__init__(actor, critic, storage, **kwargs)
