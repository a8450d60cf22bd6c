"""PPO / runner / model configuration (dataclasses) and its translation into rsl-rl's ``train_cfg`` dict."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

SCAN_IMPLS = ("auto", "fused", "cpu", "chunked", "warp", "reference")
"""Selective-scan implementations (:func:`loco_warp.models.scan.selective_scan`)."""


@dataclass(kw_only=True)
class ExperimentalScanCfg:
    """Levers of the fused CUDA scan's backward, each built and checked against the reference
    (scripts/gpu_host/scancheck.py). A lever is on by default once a GPU timing shows a gain and a learning curve
    shows it learns as before: the shuffle reduction is; fast math, the state split and the register cap are off
    (docs/benchmarking.md#two-epochs-and-the-shuffle-reduction)."""

    fast_math: bool = False
    """CUDA fast math (approximate exp, log and division; denormals flushed) for the Warp scan kernels. A Warp
    module option, so one setting holds for the whole process (the last model built sets it); ignored on the
    CPU."""
    reduce: str = "shuffle"
    """How the fused backward sums dB and dC over a block's channels per token: "shuffle" (warp shuffles and one
    barrier; CUDA only, elsewhere it runs "tile") or "tile" (Warp's ``tile_sum``). "shuffle": a 4-7% shorter
    update at 1024 envs, the same sums up to the order of the float additions, learning as "tile" does
    (docs/benchmarking.md#two-epochs-and-the-shuffle-reduction)."""
    state_split: int = 1
    """Passes of the fused backward over the SSM states, 1, 2 or 4: fewer registers per thread, one sweep of the
    sequence per pass (docs/benchmarking.md#registers-of-the-scans-backward)."""
    max_registers: int | None = None
    """CUDA register cap per thread of the fused backward (``__maxnreg__``, 32..255); None: the compiler's choice."""


@dataclass(kw_only=True)
class ScanCfg:
    """Selective scan of the Mamba layers (:mod:`loco_warp.models.scan`): which implementation runs it, and the
    fused CUDA scan's sizes. None of it changes the weights: a checkpoint plays with any scan."""

    impl: str = "auto"
    """One of :data:`SCAN_IMPLS`. "auto": "fused" (Warp kernels) on CUDA with d_state 16 and fp32, else "cpu" (the
    compiled C scan) on the CPU when a C compiler built it, else "chunked" (torch). "warp": the unfused Warp
    kernels; "reference": the autograd loop the tests compare against (memory O(tokens x states))."""
    block: int = 256
    """Channels per block of the fused backward [channels], at most 1024 (a divisor of the Mamba inner width,
    else the whole width)."""
    chunk: int = 16
    """Tokens between the states the fused forward stores for its backward [tokens]: fewer stored states for more
    recompute (docs/benchmarking.md#scan-chunk-measured-not-worth-it)."""
    experimental: ExperimentalScanCfg = field(default_factory=ExperimentalScanCfg)
    """Untimed levers of the fused backward, off by default."""


@dataclass(kw_only=True)
class ModelCfg:
    """Sizes and settings of the policy (:class:`~loco_warp.models.TokenModel`: actor, and critic or value head).
    The backbone and which observation groups it reads come from ``TrainCfg.policy``."""

    d_model: int = 128
    """Token width d."""
    num_tokens: int = 16
    """Depth tokens per control step: 16 (4x4 patches of 16x16 px, the reference LocoTransformer's grid; a step's
    sequence is 17 tokens), 32 (8x4), 64 (8x8) or 256 (16x16). 16: a faster PPO iteration than 64, learning as 64
    does (docs/benchmarking.md#how-many-visual-tokens)."""
    proprio_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the proprioception MLP (before its projection to d); at least one."""
    head_hidden: tuple[int, ...] = (256, 256)
    """Hidden widths of the policy and value heads; at least one."""
    num_layers: int = 2
    """Mamba layers (mamba policies) or self-attention layers (transformer policies)."""
    d_state: int = 16
    """SSM state size N per channel (the fused CUDA scan is compiled for 16)."""
    d_conv: int = 4
    """Kernel width of the Mamba layers' causal convolution [tokens]."""
    expand: int = 2
    """Mamba inner width E = expand x d."""
    num_heads: int = 4
    """Attention heads of the transformer policies (d_model must be a multiple of it)."""
    proprio_normalization: bool = False
    """Feed the proprioception through a running mean / std normalization (rsl-rl's ``EmpiricalNormalization``,
    as the reference code normalizes its proprioception), its statistics updated from every rollout after the
    update. Off: the raw values are O(1) by construction, and one seed with it is no clear gain
    (docs/learning.md#does-the-references-camera-free-it)."""
    activation: str = "elu"
    """MLP activation, "elu" or "relu": ReLU heads can die and leave a constant action (docs/design.md#elu-mlps)."""
    channels_last: bool | None = None
    """Run the depth CNN on channels-last (NHWC) images. None: on the CPU only (oneDNN is faster so,
    docs/design.md#cpu-only-choices); True also on CUDA (cuDNN's tensor-core convolutions prefer NHWC;
    docs/benchmarking.md#the-update-levers-at-16-tokens); False: never. The same convolutions, to rounding."""
    state_reset_every: int = 0
    """Drop a recurrent policy's carried state for every env every this many control steps [steps], on top of the
    episode starts: in training at the start of every (``state_reset_every`` / ``num_steps_per_env``)-th rollout,
    so a multiple of ``num_steps_per_env``, and on the same schedule in evaluate.py and play.py, so the policy
    acts with at most this much memory wherever it runs. 0: never, the state is carried over the whole episode
    (the paper's model). Ignored by policies without a state (docs/learning.md#a-bounded-memory)."""
    checkpoint_layers: bool = False
    """Recompute each Mamba layer in the backward instead of keeping its activations: less GPU memory, more
    time; ignored on the CPU."""
    scan: ScanCfg = field(default_factory=ScanCfg)
    """Selective scan of the Mamba layers."""

    def kwargs(self) -> dict[str, Any]:
        """The :class:`~loco_warp.models.TokenModel` constructor arguments of this config (flat, as rsl-rl's
        actor and critic config dicts pass them): :data:`MODEL_ARGS`' names."""
        out = {arg: _get(self, path) for arg, path in MODEL_ARGS.items()}
        out["scan_max_registers"] = out["scan_max_registers"] or 0  # TokenModel: 0 = the compiler's choice
        return out


MODEL_ARGS: dict[str, str] = {
    **{name: name for name in ("d_model", "num_tokens", "proprio_hidden", "head_hidden", "num_layers", "d_state",
                               "d_conv", "expand", "num_heads", "activation", "checkpoint_layers",
                               "proprio_normalization", "channels_last", "state_reset_every")},
    "scan_impl": "scan.impl", "scan_block": "scan.block", "scan_chunk": "scan.chunk",
    "scan_fast_math": "scan.experimental.fast_math", "scan_reduce": "scan.experimental.reduce",
    "scan_state_split": "scan.experimental.state_split", "scan_max_registers": "scan.experimental.max_registers",
}
"""TokenModel constructor argument -> field path in :class:`ModelCfg`."""


def _get(obj: Any, path: str) -> Any:
    for name in path.split("."):
        obj = getattr(obj, name)
    return obj


def set_field(root: Any, path: str, value: Any) -> None:
    """Set the dataclass field at dotted ``path`` under ``root``; a list becomes a tuple where the field holds a
    tuple (JSON has no tuples). ValueError for a path that names no field."""
    *parents, leaf = path.split(".")
    obj = root
    for name in parents:
        obj = getattr(obj, name, None)
        if not dataclasses.is_dataclass(obj):
            raise ValueError(f"unknown config field '{path}'")
    if leaf not in {f.name for f in dataclasses.fields(obj)}:
        raise ValueError(f"unknown config field '{path}'")
    if isinstance(getattr(obj, leaf), tuple) and isinstance(value, list):
        value = tuple(value)
    setattr(obj, leaf, value)


def model_cfg_from_dict(data: dict[str, Any]) -> ModelCfg:
    """A :class:`ModelCfg` from its :func:`~loco_warp.config.to_dict` form (a saved run's ``train.model``); fields
    it lacks keep their defaults, but ``state_reset_every``: 0, since a run saved before the field existed carried
    its state. ValueError for a key that names no field."""
    model = ModelCfg()
    model.state_reset_every = 0

    def visit(d: dict, prefix: str) -> None:
        for key, value in d.items():
            path = f"{prefix}{key}"
            if isinstance(value, dict) and dataclasses.is_dataclass(_get_or_none(model, path)):
                visit(value, f"{path}.")
            else:
                set_field(model, path, value)

    visit(data, "")
    return model


def _get_or_none(obj: Any, path: str) -> Any:
    try:
        return _get(obj, path)
    except AttributeError:
        return None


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
    num_learning_epochs: int = 2
    """Passes over the rollout per iteration. 2 (the paper's 3): at 1024 envs on a GPU the update takes two thirds of
    the time and learns per iteration as three passes do (docs/learning.md#two-ppo-epochs-or-three-at-1024-envs)."""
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
    noise_std_restart: float = 0.0
    """When a run resumes from a checkpoint: set the learned std to this value and let the ceiling fall from it to
    ``noise_std_final`` again over ``noise_std_iterations`` updates (a new exploration phase). 0 = off: the resumed
    run keeps the checkpoint's std and the ceiling's schedule goes on where it was."""
    fused_optimizer: bool = False
    """Adam's fused implementation (``torch.optim.Adam(fused=True)``: one kernel for the whole parameter update,
    instead of rsl-rl's default multi-tensor one): the same update to rounding, fewer launches per mini-batch
    (docs/benchmarking.md#the-update-levers-at-16-tokens)."""
    sync_free_update: bool = True
    """The PPO update without a host synchronisation per mini-batch: the adaptive learning rate follows the KL on
    the device (a tensor rate into Adam's fused step, so this implies ``fused_optimizer``) and the losses are summed
    there, read once at the end; rsl-rl's update waits for the device three times a mini-batch (the KL test, the
    loss logs). The same update to float32 rounding of the rate (tests/test_sync_free_update.py). On by default: the
    update a sixth shorter at the GPU default (docs/benchmarking.md#the-defaults-on-an-h100); False is rsl-rl's
    own update."""
    cuda_graph_act: bool | None = None
    """Replay the rollout's act step (actor forward and sampling, critic value, log-prob, distribution parameters,
    the recurrent state carried on) from one CUDA graph captured at the first step, instead of launching its
    couple of hundred torch ops every control step (:class:`~loco_warp.act_graph.ActGraph`); the env step is not
    in it. Same transitions and states. None (default): on for a CUDA device unless ``torch.compile`` is asked
    for, off on the CPU (the graph's buffers would only add copies there; the rollout is faster on CUDA:
    docs/benchmarking.md#the-act-step-as-one-cuda-graph). True: on for any device (the CPU runs the same buffers
    eagerly), an error with ``torch.compile``; False: rsl-rl's eager act."""


@dataclass(kw_only=True)
class TrainCfg:
    """Runner settings; ``policy`` picks a model from :data:`loco_warp.models.POLICIES`."""

    policy: str = "mamba"
    """Actor-critic architecture (``--policy``)."""
    model: ModelCfg = field(default_factory=ModelCfg)
    """Sizes and settings of the policy's model (``--set train.model.<field>=...``)."""
    shared_trunk: bool = True
    """One backbone whose h_t feeds a policy head and a value head (the paper's model, trained by
    ``SharedTrunkPPO``); False builds a separate critic with its own encoders and backbone."""
    init_noise_std: float = 0.6
    """Initial std of the pre-tanh Gaussian of the actions (learned afterwards; rsl-rl's ``init_noise_std``)."""
    mixed_precision: bool = False
    """bf16 autocast of the policy trunk in the rollout and the update (matmuls and convs in bf16; the scan,
    layer norms, recurrent state, heads and distribution in fp32). Off by default until a learning curve
    shows it matches fp32."""
    num_steps_per_env: int = 24
    """Rollout length per env per iteration."""
    max_iterations: int = 1500
    """Learning iterations."""
    max_minutes: float | None = None
    """Training time budget [min] (``--max_minutes``): training ends after the first iteration that finishes this
    long after this run's first iteration began (the env's build and the kernels' compile before it do not count;
    a resumed run counts from its own start), with that iteration's checkpoint written, as a normal end. None: no
    budget, ``max_iterations`` alone ends the run. For runs that ask what a given number of minutes trains."""
    save_interval: int = 50
    """Checkpoint every this many iterations (and at the end)."""
    init_at_random_ep_len: bool = True
    """Start with random episode lengths so time-outs are spread out."""
    logger: str = "tensorboard"
    """rsl-rl log writer, one of :data:`LOGGERS` (``--logger``): "tensorboard", "wandb" (Weights & Biases;
    ``pip install -e ".[wandb]"``, then ``wandb login``) or "neptune" (``pip install -e ".[neptune]"``, with
    NEPTUNE_API_TOKEN and NEPTUNE_USERNAME set). The W&B and Neptune writers write the tensorboard files
    too, so plot.py and evaluate.py read every run."""
    wandb_project: str = "loco_warp"
    """W&B project of the runs logged with ``logger="wandb"`` (``--log_project_name``)."""
    neptune_project: str = "loco_warp"
    """Neptune project (under NEPTUNE_USERNAME) of the runs logged with ``logger="neptune"``
    (``--log_project_name``)."""
    cudnn_benchmark: bool = False
    """Let cuDNN time its convolution algorithms at the first call of each input shape and keep the fastest
    (``torch.backends.cudnn.benchmark``, one setting for the whole process): the depth CNN's shapes are fixed (the
    rollout's batch, the update's mini-batch), so the timing is paid once
    (docs/benchmarking.md#the-update-levers-at-16-tokens). The algorithms differ only in rounding."""
    torch_memory_fraction: float = 1.0
    """Share of the GPU's memory PyTorch may keep (``torch.cuda.set_per_process_memory_fraction``), in (0, 1];
    1.0 = no cap. A cap leaves room for the temporaries Warp's captured simulation graphs allocate at every
    launch, at a cost in update speed (docs/design.md#gpu-memory-cap)."""
    ppo: PPOCfg = field(default_factory=PPOCfg)
    """PPO hyper-parameters."""


LOGGERS = ("tensorboard", "wandb", "neptune")
"""Values of :attr:`TrainCfg.logger`."""

LOG_WRITERS = {"wandb": "WandbLogWriter", "neptune": "NeptuneLogWriter"}
"""rsl-rl's writer class (``rsl_rl.utils``) of each logger other than tensorboard."""


def writer_cfg(cfg: TrainCfg) -> str | dict:
    """rsl-rl's ``train_cfg["logger"]``: "tensorboard", or ``{"class_name": <writer>, "project_name": <project>}``
    for W&B and Neptune (rsl-rl's ``Logger`` constructs the writer with these as its arguments)."""
    if cfg.logger not in LOG_WRITERS:
        return cfg.logger
    project = cfg.wandb_project if cfg.logger == "wandb" else cfg.neptune_project
    return {"class_name": LOG_WRITERS[cfg.logger], "project_name": project}


def to_rsl_rl(cfg: TrainCfg, num_envs: int, run_name: str = "") -> dict:
    """Build the dict ``OnPolicyRunner`` expects."""
    from .models import model_cfgs  # local import: models pull in torch modules only when training

    p = cfg.ppo
    samples = num_envs * cfg.num_steps_per_env
    actor, critic, algorithm = model_cfgs(cfg.policy, shared_trunk=cfg.shared_trunk, init_noise_std=cfg.init_noise_std,
                                          mixed_precision=cfg.mixed_precision, **cfg.model.kwargs())
    num_mini_batches = min(num_envs, max(p.min_mini_batches, math.ceil(samples / p.mini_batch_size)))
    return {
        "num_steps_per_env": cfg.num_steps_per_env,
        "save_interval": cfg.save_interval,
        "max_minutes": cfg.max_minutes,
        "run_name": run_name,
        "logger": writer_cfg(cfg),
        "wandb_project": cfg.wandb_project,
        "neptune_project": cfg.neptune_project,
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
            "noise_std_restart": p.noise_std_restart,
            "cuda_graph_act": p.cuda_graph_act,
            "fused_optimizer": p.fused_optimizer,
            "sync_free_update": p.sync_free_update,
        },
        "actor": actor,
        "critic": critic,
    }
