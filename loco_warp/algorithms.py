"""The PPO algorithms that train the policies of :mod:`loco_warp.models` (rsl-rl's ``algorithm.class_name``):
:class:`LocoPPO`, rsl-rl's PPO with a bounded learning rate, packed recurrent mini-batches and an action-noise
ceiling, and :class:`SharedTrunkPPO`, the same for the paper's shared trunk (a
:class:`~loco_warp.models.shared.SharedValueHead` critic on the actor's features).

Both plug into rsl-rl through its construction hooks, not by changing its objects: the runner builds the
algorithm with the configured class's ``construct_algorithm`` (:meth:`LocoPPO.construct_algorithm` picks the
rollout storage class), and the learning-rate bounds are an optimizer step pre-hook.
"""

from __future__ import annotations

import math

import torch
from rsl_rl.algorithms import PPO
from rsl_rl.extensions import resolve_rnd_config, resolve_symmetry_config
from rsl_rl.storage import RolloutStorage
from rsl_rl.utils import resolve_class, resolve_obs_groups
from tensordict import TensorDict

from .act_graph import ActGraph
from .models.actor_critic import TokenModel
from .models.shared import SharedValueHead
from .models.storage import PackedRolloutStorage


def _learned_std(dist) -> float | None:
    """Mean std of an rsl-rl Gaussian's learned parameter (before any forward pass), None for other outputs."""
    if getattr(dist, "std_type", None) == "log":
        return float(dist.log_std_param.detach().exp().mean())
    if hasattr(dist, "std_param"):
        return float(dist.std_param.detach().mean())
    return None


def _fused(optimizer: torch.optim.Optimizer) -> torch.optim.Optimizer:
    """``optimizer`` (fresh: no state yet) rebuilt with ``fused=True``, same parameter groups and settings; a clear
    error for an optimizer class without a fused implementation."""
    cls = type(optimizer)
    if "fused" not in optimizer.defaults:
        raise ValueError(f"train.ppo.fused_optimizer: {cls.__name__} has no fused implementation (Adam and AdamW do)")
    groups = [{k: v for k, v in g.items() if k not in ("fused", "foreach")} for g in optimizer.param_groups]
    return cls(groups, fused=True)


class LocoPPO(PPO):
    """rsl-rl PPO whose learning rate stays in ``[min_learning_rate, max_learning_rate]``, with packed recurrent
    mini-batches and an action-noise ceiling.

    * Learning-rate bounds: rsl-rl's adaptive (KL) schedule multiplies the rate by 1.5 per mini-batch up to its
      own 1e-2, i.e. to the cap within one iteration; an optimizer step pre-hook (:meth:`bound_learning_rate`)
      clamps the rate rsl-rl just wrote before each step uses it, so the optimizer and the logged
      ``Optimizer/learning_rate`` never leave the bounds (docs/design.md#ppo-learning-rate).
    * ``packed_trajectories``: recurrent mini-batches as whole env rows with the episode starts marked
      (:class:`~loco_warp.models.storage.PackedRolloutStorage`, chosen by :meth:`storage_class` when
      :meth:`construct_algorithm` builds the storage), not rsl-rl's padded trajectory pieces.
    * ``noise_std_final`` / ``noise_std_iterations``: :meth:`anneal_noise` (docs/design.md#action-noise-ceiling).
    * ``noise_std_restart``: :meth:`restart_noise`, called by the runner when it resumes a run.
    * ``fused_optimizer``: the optimizer rsl-rl built, rebuilt with ``fused=True`` (one kernel per step).
    * ``sync_free_update``: :meth:`update` without a host synchronisation per mini-batch
      (:meth:`_update_without_host_sync`; implies ``fused_optimizer``); rsl-rl's update where RND or symmetry is
      on.
    * the actor's ``state_reset_every`` (a recurrent TokenModel's; ``train.model.state_reset_every``):
      :meth:`drop_state_on_schedule`.
    * ``cuda_graph_act``: :meth:`act` replays the act step from one CUDA graph
      (:class:`~loco_warp.act_graph.ActGraph`; True: eagerly through the same buffers on the CPU; None: on a CUDA
      device only); with ``torch.compile`` refused (True) or dropped (None) by :meth:`compile`.
    """

    def __init__(self, actor, critic, storage, max_learning_rate: float = 1e-2, min_learning_rate: float = 1e-5,
                 packed_trajectories: bool = True, noise_std_final: float = 0.0, noise_std_iterations: int = 250,
                 noise_std_restart: float = 0.0, cuda_graph_act: bool | None = None, fused_optimizer: bool = False,
                 sync_free_update: bool = False, **kwargs) -> None:
        want = self.storage_class(actor, packed_trajectories)
        if isinstance(storage, PackedRolloutStorage) != (want is PackedRolloutStorage):
            raise TypeError(f"{type(self).__name__}(packed_trajectories={packed_trajectories}) needs a "
                            f"{want.__name__} for this actor, got a {type(storage).__name__} (build it with "
                            f"{type(self).__name__}.storage_class)")
        self.min_learning_rate, self.max_learning_rate = float(min_learning_rate), float(max_learning_rate)
        # Exploration-noise ceiling (off when noise_std_final is 0): see anneal_noise().
        self.noise_std_final, self.noise_std_iterations = float(noise_std_final), int(noise_std_iterations)
        self.noise_iteration = 0  # updates done; the runner sets it from a checkpoint's iteration on resume
        self.noise_std_restart = float(noise_std_restart)
        steps, every = storage.num_transitions_per_env, int(getattr(actor, "state_reset_every", 0))
        if every % steps:
            raise ValueError(f"the actor's state_reset_every must be 0 or a multiple of the rollout length "
                             f"({steps}), got {every}")
        self.state_reset_every = every
        """The actor's schedule of state drops [control steps] (0: none), read by :meth:`drop_state_on_schedule`."""
        self._noise_std_init = _learned_std(getattr(actor, "distribution", None))
        super().__init__(actor, critic, storage, **kwargs)
        self.sync_free_update = bool(sync_free_update)
        self._lr_tensor: torch.Tensor | None = None  # the device's rate while a sync-free update runs
        if fused_optimizer or self.sync_free_update:
            self.optimizer = _fused(self.optimizer)
        self.optimizer.register_step_pre_hook(lambda optimizer, args, kwargs: self.bound_learning_rate())
        self.bound_learning_rate()
        self.cuda_graph_act_auto = cuda_graph_act is None
        """``cuda_graph_act`` was left to the device (None): :meth:`compile` then drops the graph instead of
        refusing."""
        if cuda_graph_act is None:
            cuda_graph_act = torch.device(self.device).type == "cuda"
        self.act_graph = ActGraph(self.actor, self.critic) if cuda_graph_act else None
        """The act step's graph with ``cuda_graph_act`` (None: on CUDA), else None (rsl-rl's eager act)."""

    def act(self, obs: TensorDict) -> torch.Tensor:
        """rsl-rl's ``act``, after :meth:`drop_state_on_schedule`; with ``cuda_graph_act`` computed by
        :attr:`act_graph`: the same transition (actions, values, log-prob, distribution parameters, the hidden
        states that went into the step, the observations) and the same recurrent states carried to the next step.
        The transition's tensors other than the actions are the graph's buffers, valid until the next act
        (``process_env_step`` stores them before); the actions returned are a copy, the env's to keep."""
        self.drop_state_on_schedule()
        if self.act_graph is None:
            return super().act(obs)
        if self.actor is not self.act_graph.actor or self.critic is not self.act_graph.critic:
            raise ValueError("cuda_graph_act captures the eager act step; the actor or critic was replaced "
                             "(torch.compile?) after the algorithm was built")
        step = self.act_graph(obs)
        t = self.transition
        t.hidden_states = step.hidden_states
        t.actions = step.actions.clone()
        t.values = step.values
        t.actions_log_prob = step.actions_log_prob
        t.distribution_params = step.distribution_params
        t.observations = obs
        return t.actions

    def drop_state_on_schedule(self) -> None:
        """With the actor's ``state_reset_every`` K: at the first step of a rollout that starts a multiple of K
        steps into the run (``noise_iteration`` updates of ``num_transitions_per_env`` steps each), reset the
        actor's and the critic's carried state for every env, as evaluate.py's schedule does after every K steps.
        The rollout's stored start states are then zeros, so the update replays the memory the rollout acted
        with; nothing else changes."""
        if not self.state_reset_every or self.storage.step != 0:
            return
        steps = self.noise_iteration * self.storage.num_transitions_per_env
        if steps == 0 or steps % self.state_reset_every:
            return
        every_env = torch.ones(self.storage.num_envs, dtype=torch.bool, device=self.device)
        self.actor.reset(every_env)
        self.critic.reset(every_env)

    def compile(self, mode: str | None = None) -> None:
        """rsl-rl's ``compile``. With a mode, the act step's graph (it captures the eager modules) is dropped where
        ``cuda_graph_act`` was left to the device (None) and refused (ValueError) where it was asked for (True)."""
        if mode is not None and getattr(self, "act_graph", None) is not None:
            if self.cuda_graph_act_auto:  # left to the device: the compiled modules run the act step eagerly
                self.act_graph = None
                return super().compile(mode)
            raise ValueError(f"train.ppo.cuda_graph_act and torch_compile_mode={mode!r} do not combine: the act "
                             f"step's CUDA graph captures the eager actor and critic; drop one of them")
        super().compile(mode)

    @staticmethod
    def storage_class(actor, packed_trajectories: bool = True) -> type[RolloutStorage]:
        """The rollout storage for ``actor``: :class:`PackedRolloutStorage` for a recurrent TokenModel with
        ``packed_trajectories`` (only TokenModel actors, and the critics beside them, read the episode starts),
        else rsl-rl's ``RolloutStorage``. Both take ``RolloutStorage``'s constructor arguments."""
        if packed_trajectories and getattr(actor, "is_recurrent", False) and isinstance(actor, TokenModel):
            return PackedRolloutStorage
        return RolloutStorage

    @staticmethod
    def construct_algorithm(obs: TensorDict, env, cfg: dict, device: str) -> PPO:
        """rsl-rl's ``PPO.construct_algorithm`` (the hook ``OnPolicyRunner`` builds the algorithm with): the same
        steps in the same order (actor, critic, storage, algorithm, compile), with the storage of
        :meth:`storage_class` for the configured ``packed_trajectories``."""
        alg_class, alg_cfg = resolve_class(cfg["algorithm"])
        actor_class, actor_cfg = resolve_class(cfg["actor"])
        critic_class, critic_cfg = resolve_class(cfg["critic"])
        default_sets = ["actor", "critic"]
        if alg_cfg.get("rnd_cfg") is not None:
            default_sets.append("rnd_state")
        cfg["obs_groups"] = resolve_obs_groups(obs, cfg["obs_groups"], default_sets)
        alg_cfg = resolve_rnd_config(alg_cfg, obs, cfg["obs_groups"], env)
        alg_cfg = resolve_symmetry_config(alg_cfg, env)
        actor = actor_class(obs, cfg["obs_groups"], "actor", env.num_actions, **actor_cfg).to(device)
        print(f"Actor Model: {actor}")
        critic = critic_class(obs, cfg["obs_groups"], "critic", 1, **critic_cfg).to(device)
        print(f"Critic Model: {critic}")
        storage_class = alg_class.storage_class(actor, alg_cfg.get("packed_trajectories", True))
        storage = storage_class("rl", env.num_envs, cfg["num_steps_per_env"], obs, [env.num_actions], device)
        alg = alg_class(actor, critic, storage, device=device, **alg_cfg, multi_gpu_cfg=cfg["multi_gpu"])
        alg.compile(cfg.get("torch_compile_mode"))
        return alg

    def bound_learning_rate(self) -> None:
        """Clamp the rate (rsl-rl's ``learning_rate`` and every parameter group's) to ``[min_learning_rate,
        max_learning_rate]``. Runs before every optimizer step (a step pre-hook), after construction and after
        :meth:`load`. During a sync-free update the rate is the device tensor every group holds, clamped in place
        (no host sync)."""
        if self._lr_tensor is not None:
            self._lr_tensor.clamp_(self.min_learning_rate, self.max_learning_rate)
            return
        lr = min(self.max_learning_rate, max(self.min_learning_rate, float(self.learning_rate)))
        self.learning_rate = lr
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    def load(self, loaded_dict: dict, load_cfg: dict | None, strict: bool) -> bool:
        """rsl-rl's ``load``; a resumed optimizer's rate is then bounded like every other."""
        load_iteration = super().load(loaded_dict, load_cfg, strict)
        self.bound_learning_rate()
        return load_iteration

    def update(self):
        self._zero_missing_start_states()
        if self.sync_free_update and not self.rnd and not self.symmetry:
            out = self._update_without_host_sync()
        else:
            out = super().update()
        self.noise_iteration += 1
        self.anneal_noise()
        return out

    def _update_without_host_sync(self) -> tuple[dict[str, float], dict[str, float]]:
        """rsl-rl's ``PPO.update`` (rsl-rl-lib 6.1; without RND and symmetry) with nothing that waits for the
        device inside the mini-batch loop: the adaptive schedule's rate lives in a float32 device tensor that every
        parameter group holds during the update (Adam's fused step reads it there), changed by ``torch.where`` on
        the mini-batch's mean KL (rsl-rl: a Python ``if`` on it), bounded in place by :meth:`bound_learning_rate`;
        the losses are summed on the device. After the loop the rate, the loss sums and the policy's std are read
        back (the first read waits for the loop's work, the others find it done) and the float rate, clamped to its
        bounds, goes back into the groups (checkpoints and the log see floats, as before; on an exception too). Same
        mini-batches, losses and steps as rsl-rl's, the rate rounded to float32 (tests/test_sync_free_update.py)."""
        dev = self.device
        sums = torch.zeros(3, device=dev)  # value, surrogate, entropy
        lr = torch.tensor(float(self.learning_rate), device=dev, dtype=torch.float32)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self._lr_tensor = lr
        if self.actor.is_recurrent or self.critic.is_recurrent:
            generator = self.storage.recurrent_mini_batch_generator(self.num_mini_batches, self.num_learning_epochs)
        else:
            generator = self.storage.mini_batch_generator(self.num_mini_batches, self.num_learning_epochs)
        adaptive = self.desired_kl is not None and self.schedule == "adaptive"
        try:
            for batch in generator:
                if self.normalize_advantage_per_mini_batch and batch.advantages.numel() > 1:
                    with torch.no_grad():
                        batch.advantages = (batch.advantages - batch.advantages.mean()) / (
                            batch.advantages.std() + 1e-8)
                with torch.amp.autocast(device_type=torch.device(dev).type, enabled=self.use_mixed_precision,
                                        dtype=torch.bfloat16):
                    self.actor(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[0],
                               stochastic_output=True)
                    actions_log_prob = self.actor.get_output_log_prob(batch.actions)
                    values = self.critic(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[1])
                    distribution_params = self.actor.output_distribution_params
                    entropy = self.actor.output_entropy
                    if adaptive:
                        with torch.no_grad():
                            kl_mean = torch.mean(self.actor.get_kl_divergence(batch.old_distribution_params,
                                                                              distribution_params))
                            if self.is_multi_gpu:
                                torch.distributed.all_reduce(kl_mean, op=torch.distributed.ReduceOp.SUM)
                                kl_mean /= self.gpu_world_size
                            down = torch.clamp(lr / 1.5, min=1e-5)
                            up = torch.clamp(lr * 1.5, max=1e-2)
                            grow = (kl_mean < self.desired_kl / 2.0) & (kl_mean > 0.0)
                            lr.copy_(torch.where(kl_mean > self.desired_kl * 2.0, down, torch.where(grow, up, lr)))
                            if self.is_multi_gpu:  # rank 0's rate, as rsl-rl broadcasts it
                                torch.distributed.broadcast(lr, src=0)
                    ratio = torch.exp(actions_log_prob - batch.old_actions_log_prob.squeeze(-1))
                    surrogate = -batch.advantages.squeeze(-1) * ratio
                    surrogate_clipped = -batch.advantages.squeeze(-1) * torch.clamp(
                        ratio, 1.0 - self.clip_param, 1.0 + self.clip_param)
                    surrogate_loss = torch.max(surrogate, surrogate_clipped).mean()
                    if self.use_clipped_value_loss:
                        value_clipped = batch.values + (values - batch.values).clamp(-self.clip_param, self.clip_param)
                        value_loss = torch.max((values - batch.returns).pow(2),
                                               (value_clipped - batch.returns).pow(2)).mean()
                    else:
                        value_loss = (batch.returns - values).pow(2).mean()
                    entropy_loss = -entropy.mean()
                    loss = surrogate_loss + self.value_loss_coef * value_loss + self.entropy_coef * entropy_loss
                self.optimizer.zero_grad()
                loss.backward()
                if self.is_multi_gpu:
                    self.reduce_parameters()
                torch.nn.utils.clip_grad_norm_(self.actor.parameters(), self.max_grad_norm)
                torch.nn.utils.clip_grad_norm_(self.critic.parameters(), self.max_grad_norm)
                self.optimizer.step()
                sums += torch.stack([value_loss.detach(), surrogate_loss.detach(), entropy_loss.detach()]).float()
        finally:
            self._lr_tensor = None
            self.learning_rate = float(lr)  # the first read of the device: it waits for the mini-batch loop
            self.bound_learning_rate()  # float groups again, the bounds exact (a float32 3e-4 is above 3e-4)
        obs = self.storage.observations.flatten(0, 1)
        self.actor.update_normalization(obs)
        self.critic.update_normalization(obs)
        value, surrogate, entropy = (sums / (self.num_learning_epochs * self.num_mini_batches)).tolist()
        stats = {"Optimizer/learning_rate": self.learning_rate,
                 "Model/mean_policy_std": self.actor.output_std.mean().item()}
        self.storage.clear()
        return {"value": value, "surrogate": surrogate, "entropy": entropy}, stats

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
    def restart_noise(self) -> bool:
        """With ``noise_std_restart`` > 0: set the learned std to it (every action dimension) and run the ceiling's
        schedule again from it, down to ``noise_std_final`` over the next ``noise_std_iterations`` updates, i.e. a
        new exploration phase for a resumed run whose std sits at the ceiling. Returns whether it did anything
        (off at 0, or for an actor without a learned std)."""
        dist = getattr(self.actor, "distribution", None)
        if self.noise_std_restart <= 0.0 or _learned_std(dist) is None:
            return False
        if getattr(dist, "std_type", None) == "log":
            dist.log_std_param.fill_(math.log(self.noise_std_restart))
        else:
            dist.std_param.fill_(self.noise_std_restart)
        self._noise_std_init = self.noise_std_restart
        self.noise_iteration = 0
        return True

    @torch.no_grad()
    def anneal_noise(self) -> None:
        """Clamp the learned std to :meth:`noise_std_ceiling` (it may still learn to go lower): left to the
        learning alone the std does not shrink, and the behaviour stays in the sampled actions instead of the mean
        (docs/design.md#action-noise-ceiling)."""
        bound = self.noise_std_ceiling(self.noise_iteration)
        dist = getattr(self.actor, "distribution", None)
        if bound is None or dist is None:
            return
        if getattr(dist, "std_type", None) == "log":
            dist.log_std_param.clamp_(max=math.log(bound))
        elif hasattr(dist, "std_param"):
            dist.std_param.clamp_(max=bound)


class SharedTrunkPPO(LocoPPO):
    """rsl-rl PPO for a :class:`TokenModel` actor and a :class:`SharedValueHead` critic (one trunk)."""

    def __init__(self, actor, critic, storage, **kwargs) -> None:
        if not isinstance(critic, SharedValueHead):
            raise TypeError("SharedTrunkPPO needs critic class loco_warp.models:SharedValueHead")
        critic.attach(actor)  # before PPO builds the optimizer: trunk parameters come once, from the actor
        super().__init__(actor, critic, storage, **kwargs)
