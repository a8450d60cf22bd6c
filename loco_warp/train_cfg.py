"""PPO / runner configuration (dataclasses) and its translation into rsl-rl's ``train_cfg`` dict."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any


@dataclass(kw_only=True)
class PPOCfg:
    """PPO hyper-parameters (the paper's where it gives them)."""

    gamma: float = 0.99
    """Discount factor."""
    lam: float = 0.95
    """GAE lambda."""
    clip_param: float = 0.2
    """PPO ratio clip."""
    entropy_coef: float = 0.005
    """Entropy bonus."""
    learning_rate: float = 2e-4
    """Adam learning rate (the paper's); with the adaptive schedule only the starting value."""
    num_learning_epochs: int = 3
    """Passes over the rollout per iteration."""
    mini_batch_size: int = 12288
    """Largest mini-batch [samples]: ``num_mini_batches = max(min_mini_batches, ceil(samples / mini_batch_size))``
    (at most one env per mini-batch). At 4096 envs x 24 steps: 8 mini-batches of 12288 samples; the paper's
    1024 would make 96 per epoch."""
    min_mini_batches: int = 4
    """Fewest mini-batches per epoch, so small runs (CPU, 64 envs) still take several gradient steps."""
    value_loss_coef: float = 1.0
    """Value loss weight."""
    max_grad_norm: float = 1.0
    """Gradient-norm clip."""
    schedule: str = "adaptive"
    """Learning-rate schedule: "adaptive" (KL-based, rsl-rl's: x1.5 / 1.5 per mini-batch to hold desired_kl) or
    "fixed". Adaptive because the mini-batches are larger than the paper's (docs/design.md#ppo-learning-rate)."""
    desired_kl: float = 0.02
    """Target KL of the adaptive schedule; twice rsl-rl's 0.01, which moves the policy half as far per iteration
    (docs/design.md#ppo-learning-rate)."""
    max_learning_rate: float = 1e-3
    """Ceiling of the adaptive schedule (rsl-rl's own is 1e-2, at which the policy heads died;
    docs/design.md#ppo-learning-rate)."""
    min_learning_rate: float = 1e-5
    """Floor of the adaptive schedule (rsl-rl's)."""
    use_clipped_value_loss: bool = True
    """Clip the value update like the policy update."""
    normalize_advantage_per_mini_batch: bool = False
    """Normalize advantages per mini-batch instead of over the whole rollout (always normalized)."""
    packed_trajectories: bool = True
    """Recurrent policies: mini-batches of whole env rollouts whose state restarts inside the scan at episode
    starts (no padding; :class:`~loco_warp.models.storage.PackedRolloutStorage`), instead of rsl-rl's
    trajectory pieces padded to the rollout length. Same samples and gradients, less work."""
    noise_std_final: float = 0.2
    """Ceiling of the action noise's std (pre-tanh) after ``noise_std_iterations`` updates, lowered log-linearly
    from ``TrainCfg.init_noise_std``; the learned std may go lower. 0 = off (the std is only learned; on its own
    it does not shrink: docs/design.md#action-noise-ceiling)."""
    noise_std_iterations: int = 250
    """Updates over which the noise ceiling falls to ``noise_std_final``."""


@dataclass(kw_only=True)
class TrainCfg:
    """Runner settings; ``policy`` picks a model from :data:`loco_warp.models.POLICIES`."""

    policy: str = "mamba"
    """Actor-critic architecture (``--policy``)."""
    shared_trunk: bool = True
    """One backbone whose h_t feeds a policy head and a value head (the paper's model, trained by
    ``SharedTrunkPPO``); False builds a separate critic with its own encoders and backbone."""
    init_noise_std: float = 0.6
    """Initial std of the pre-tanh Gaussian of the actions (learned afterwards; rsl-rl's ``init_noise_std``)."""
    mixed_precision: bool = False
    """bf16 autocast of the policy trunk in the rollout and the update (matmuls and convs in bf16; the scan,
    layer norms, recurrent state, heads and distribution in fp32). Off by default until a learning curve
    shows it matches fp32."""
    policy_kwargs: dict[str, Any] = field(default_factory=dict)
    """Overrides of the model's constructor arguments (sizes, token count...)."""
    num_steps_per_env: int = 24
    """Rollout length per env per iteration."""
    max_iterations: int = 1500
    """Learning iterations."""
    save_interval: int = 50
    """Checkpoint every this many iterations (and at the end)."""
    init_at_random_ep_len: bool = True
    """Start with random episode lengths so time-outs are spread out."""
    logger: str = "tensorboard"
    """rsl-rl log writer."""
    torch_memory_fraction: float = 1.0
    """Share of the GPU's memory PyTorch may keep (``torch.cuda.set_per_process_memory_fraction``), in (0, 1];
    1.0 = no cap. A cap leaves room for the temporaries Warp's captured simulation graphs allocate at every
    launch, at a cost in update speed (docs/design.md#gpu-memory-cap)."""
    ppo: PPOCfg = field(default_factory=PPOCfg)
    """PPO hyper-parameters."""


def to_rsl_rl(cfg: TrainCfg, num_envs: int, run_name: str = "") -> dict:
    """Build the dict ``OnPolicyRunner`` expects."""
    from .models import model_cfgs  # local import: models pull in torch modules only when training

    p = cfg.ppo
    samples = num_envs * cfg.num_steps_per_env
    kwargs = {"mixed_precision": True, **cfg.policy_kwargs} if cfg.mixed_precision else dict(cfg.policy_kwargs)
    actor, critic, algorithm = model_cfgs(cfg.policy, shared_trunk=cfg.shared_trunk,
                                          init_noise_std=cfg.init_noise_std, **kwargs)
    num_mini_batches = min(num_envs, max(p.min_mini_batches, math.ceil(samples / p.mini_batch_size)))
    return {
        "num_steps_per_env": cfg.num_steps_per_env,
        "save_interval": cfg.save_interval,
        "run_name": run_name,
        "logger": cfg.logger,
        "check_for_nan": True,
        "obs_groups": {"actor": ["proprio", "depth"], "critic": ["proprio", "depth"]},
        "algorithm": {
            "class_name": algorithm,
            "gamma": p.gamma,
            "lam": p.lam,
            "clip_param": p.clip_param,
            "entropy_coef": p.entropy_coef,
            "learning_rate": p.learning_rate,
            "num_learning_epochs": p.num_learning_epochs,
            "num_mini_batches": num_mini_batches,
            "value_loss_coef": p.value_loss_coef,
            "max_grad_norm": p.max_grad_norm,
            "schedule": p.schedule,
            "desired_kl": p.desired_kl,
            "max_learning_rate": p.max_learning_rate,
            "min_learning_rate": p.min_learning_rate,
            "use_clipped_value_loss": p.use_clipped_value_loss,
            "normalize_advantage_per_mini_batch": p.normalize_advantage_per_mini_batch,
            "packed_trajectories": p.packed_trajectories,
            "noise_std_final": p.noise_std_final,
            "noise_std_iterations": p.noise_std_iterations,
        },
        "actor": actor,
        "critic": critic,
    }
