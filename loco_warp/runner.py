"""Glue between a task, the env and rsl-rl's ``OnPolicyRunner``: configs from the task and the flags, the env,
the runner, a run's ``config.json``, and a trained policy loaded back (the scripts and :mod:`loco_warp.commands`)."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
from dataclasses import dataclass
from typing import Any

from .checkpoints import find_checkpoint, run_checkpoint, run_config_of
from .cli import apply_override, get_task_or_fail, warp_compile_count, warp_compile_report
from .config import to_dict
from .errors import UserError


def build_configs(args, play: bool = False):
    """Task factories + CLI flags -> (task spec, EnvCfg, TrainCfg)."""
    spec = get_task_or_fail(args.task)
    env_cfg = spec.make_env_cfg(play=play)
    train_cfg = spec.make_train_cfg()
    if getattr(args, "num_envs", None) is not None:
        env_cfg.num_envs = args.num_envs
    if getattr(args, "seed", None) is not None:
        env_cfg.seed = args.seed
    if getattr(args, "device", None) is not None:
        env_cfg.device = args.device
    if getattr(args, "policy", None):
        from .models import POLICIES

        if args.policy not in POLICIES:
            raise UserError(f"unknown policy '{args.policy}'; available: {', '.join(POLICIES)}")
        train_cfg.policy = args.policy
    if play:  # evaluate.py and play.py read the episode ends on the host at every step anyway (their counts)
        env_cfg.sync_free_resets = False
        env_cfg.cuda_graph_step = False  # the synced step has no graph
    if getattr(args, "max_iterations", None) is not None:
        train_cfg.max_iterations = args.max_iterations
    if getattr(args, "max_minutes", None) is not None:
        train_cfg.max_minutes = args.max_minutes
    if getattr(args, "logger", None):
        train_cfg.logger = args.logger
    if getattr(args, "log_project_name", None):  # as Isaac Lab: the project of either service
        train_cfg.wandb_project = train_cfg.neptune_project = args.log_project_name
    for assignment in getattr(args, "set", []) or []:
        apply_override({"env": env_cfg, "train": train_cfg}, assignment)
    env_cfg.steps_per_iteration = train_cfg.num_steps_per_env
    if not 0.0 < train_cfg.torch_memory_fraction <= 1.0:
        raise UserError(f"train.torch_memory_fraction must be in (0, 1], got {train_cfg.torch_memory_fraction}")
    from .validation import validate_configs

    validate_configs(env_cfg, train_cfg)  # types, ranges and choices of every field, before anything is built
    return spec, env_cfg, train_cfg


NEPTUNE_ENV = ("NEPTUNE_API_TOKEN", "NEPTUNE_USERNAME")
"""Environment variables rsl-rl's Neptune writer reads its credentials from."""


def check_log_writer(train_cfg) -> None:
    """A one-line :class:`UserError` when the writer of ``train.logger`` cannot start for want of its package
    (``wandb``, ``neptune``: the modules rsl-rl's writers import) or, for Neptune, of its credentials
    (:data:`NEPTUNE_ENV`). Nothing for tensorboard. Call before the env is built."""
    import importlib

    logger = train_cfg.logger
    if logger == "tensorboard":
        return
    try:
        importlib.import_module(logger)
    except ImportError:
        raise UserError(f"--logger {logger} needs the {logger} package: pip install {logger} (or pip install -e "
                        f"\".[{logger}]\" in the checkout)") from None
    if logger == "neptune":
        missing = [v for v in NEPTUNE_ENV if not os.environ.get(v)]
        if missing:
            raise UserError(f"--logger neptune needs {' and '.join(missing)} in the environment")
    project = train_cfg.wandb_project if logger == "wandb" else train_cfg.neptune_project
    if not project.strip():
        raise UserError(f"--logger {logger} needs a project name: --log_project_name NAME")


def make_env(env_cfg):
    import robots

    from .env import LocoEnv

    try:
        robot = robots.get_robot(env_cfg.robot)
    except KeyError as e:
        raise UserError(e.args[0]) from None
    before = warp_compile_count()
    try:
        env = LocoEnv(env_cfg, robot)
    except ValueError as e:
        raise UserError(str(e)) from None
    report = warp_compile_report(before)  # None when every Warp module came from the kernel cache
    if report:
        print(report, flush=True)
    return env


def configure_torch() -> None:
    """TF32 matmuls/convolutions on Ampere+ GPUs (float32 storage, faster GEMMs at a precision PPO tolerates), and
    flush-to-zero on the CPU (the scan's decays exp(Delta * A) underflow towards denormals)."""
    import torch

    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    torch.set_flush_denormal(True)


def make_runner(env, train_cfg, log_dir: str | None, run_name: str = "", keep_checkpoints: int = 5):
    """A :class:`~loco_warp.loco_runner.LocoRunner` for ``env``. The global torch RNG is seeded from
    ``env.cfg.seed`` first: initial weights, action noise, mini-batch shuffles and random episode starts then
    repeat per seed."""
    import torch

    configure_torch()
    torch.backends.cudnn.benchmark = bool(train_cfg.cudnn_benchmark)  # one setting for the process
    from .train_cfg import to_rsl_rl

    frac = train_cfg.torch_memory_fraction
    if str(env.device).startswith("cuda") and frac < 1.0:
        torch.cuda.set_per_process_memory_fraction(frac, torch.device(env.device))

    rsl_cfg = to_rsl_rl(train_cfg, env.num_envs, run_name)
    torch.manual_seed(int(getattr(env.cfg, "seed", 0)))
    runner = loco_runner_class()(env, rsl_cfg, log_dir=log_dir, device=env.device, keep_checkpoints=keep_checkpoints)
    log_git_state(runner)
    return runner, rsl_cfg


def git_work_tree(path: str) -> str | None:
    """The work tree of the git repository holding ``path`` (searching its parents; a worktree counts), or None
    when there is none, it has no commit yet, or git cannot be run."""
    try:
        import git

        repo = git.Repo(path, search_parent_directories=True)
        repo.head.commit  # noqa: B018  (raises without a commit)
        return repo.working_dir
    except Exception:
        return None


def log_git_state(runner) -> None:
    """Have rsl-rl's logger save the git state of this code with the run: when training starts it writes
    ``<run>/git/<work tree folder>.diff`` (the commit, ``git status`` and the diff against it) for the
    repository of the loco_warp package and, as rsl-rl does anyway, of rsl-rl. Code that is not in a git
    repository is left out quietly (rsl-rl would print a line for it), and so is code installed as a package
    (under site-packages or dist-packages: a git repository above it, such as a pyenv clone, is not its own).
    Nothing without a run folder."""
    logger = runner.logger
    if logger.log_dir is None or getattr(logger, "disable_logs", False):
        return
    paths = [*logger.git_status_repos, os.path.dirname(os.path.abspath(__file__))]
    installed = {"site-packages", "dist-packages"}
    logger.git_status_repos = [p for p in paths if not installed & set(os.path.abspath(p).split(os.sep))
                               and git_work_tree(p)]


def loco_runner_class():
    """:class:`~loco_warp.loco_runner.LocoRunner`, imported on first use (importing rsl-rl takes seconds; the
    scripts check their inputs first)."""
    from .loco_runner import LocoRunner

    return LocoRunner


def __getattr__(name: str):
    if name == "LocoRunner":  # loco_warp.runner.LocoRunner, without importing rsl-rl with this module
        return loco_runner_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def save_run_config(log_dir: str, env, env_cfg, train_cfg, rsl_cfg, resumed_from: dict | None = None,
                    distributed: dict | None = None) -> None:
    """Write ``config.json``: the resolved configs, observation shapes and, for a resumed run, ``resumed_from``
    (``checkpoint`` path, parent ``run`` folder name, ``iteration``, training ``wall_clock_s`` up to it), which
    lets :func:`~loco_warp.runs.chain_runs` draw a run continued over several sessions as one curve; for
    a distributed run ``distributed`` (``world_size``, ``backend``, ``num_envs_per_rank``, ``seed_of_rank_0``:
    ``env.num_envs`` is per rank, an iteration collects ``world_size`` times as many samples)."""
    obs = env.get_observations()
    data = {
        "task": env_cfg.task,
        "policy": train_cfg.policy,
        "obs_shapes": {k: list(v.shape[1:]) for k, v in obs.items()},
        "obs_terms": env.observation_manager.term_names(),
        "num_actions": env.num_actions,
        "env": to_dict(env_cfg),
        "train": to_dict(train_cfg),
        "rsl_rl": to_dict(rsl_cfg),
    }
    if resumed_from:
        data["resumed_from"] = resumed_from
    if distributed:
        data["distributed"] = distributed
    with open(os.path.join(log_dir, "config.json"), "w") as f:
        json.dump(data, f, indent=2)


def load_into_runner(runner, path: str, ckpt: dict, load_optimizer: bool) -> dict:
    """Load a checkpoint read by :func:`~loco_warp.checkpoints.load_checkpoint` into ``runner``. ``load_optimizer=True``
    resumes training: optimizer state, iteration counter and the env's curriculum are restored too; a
    checkpoint with the weights only (``bank.py --release``) resumes with a fresh optimizer, said on stderr.
    Returns the checkpoint's ``infos``."""
    if load_optimizer and "optimizer_state_dict" not in ckpt:
        print(f"note: {path} holds the weights only (no optimizer state): the optimizer starts fresh",
              file=sys.stderr)
        runner.load_dict(path, ckpt, {"actor": True, "critic": True, "optimizer": False, "iteration": True,
                                      "curriculum": True})
        return ckpt.get("infos") or {}
    return runner.load_dict(path, ckpt, {"actor": True, "critic": True, "optimizer": load_optimizer,
                                         "iteration": True, "curriculum": load_optimizer})


def check_obs_compatible(path: str, run_cfg: dict | None, env) -> None:
    """Zero-shot evaluation needs the observation spaces of the training task, its proprioceptive set (the
    "base" and "paper" sets have the same shape and different meanings; a run saved before ``env.proprio``
    existed used "base") and, where the run saved them, the same observation terms per group."""
    if not run_cfg:
        return
    trained = (run_cfg.get("env") or {}).get("proprio", "base")
    if trained != env.cfg.proprio:
        raise UserError(f"checkpoint '{path}' was trained with the '{trained}' proprioceptive set; task "
                        f"'{env.cfg.task}' gives '{env.cfg.proprio}' (--set env.proprio={trained} to evaluate anyway)")
    terms = env.observation_manager.term_names()
    if "obs_terms" in run_cfg and run_cfg["obs_terms"] != terms:
        raise UserError(f"checkpoint '{path}' was trained with the observation terms {run_cfg['obs_terms']}; task "
                        f"'{env.cfg.task}' gives {terms}")
    if "obs_shapes" not in run_cfg:
        return
    obs = env.get_observations()
    here = {k: list(v.shape[1:]) for k, v in obs.items()}
    if here != run_cfg["obs_shapes"] or run_cfg.get("num_actions", env.num_actions) != env.num_actions:
        raise UserError(
            f"checkpoint '{path}' was trained with observations {run_cfg['obs_shapes']} and "
            f"{run_cfg.get('num_actions')} actions; task '{env.cfg.task}' has {here} and {env.num_actions}"
        )


def saved_model(run_cfg: dict):
    """The :class:`~loco_warp.train_cfg.ModelCfg` of a saved run config (its ``train.model``), or None where it
    holds none. ValueError (one line) for a key that names no field."""
    from .train_cfg import model_cfg_from_dict

    model = (run_cfg.get("train") or {}).get("model")
    if not isinstance(model, dict):
        return None
    try:
        return model_cfg_from_dict(model)
    except ValueError as e:
        raise ValueError(f"train.model: {e}") from None


def find_trained_policy(args, task_name: str, train_cfg):
    """Checkpoint of ``--checkpoint`` (file or run folder), of ``--load_run`` (with ``--checkpoint`` a file
    name in that run; :func:`~loco_warp.checkpoints.run_checkpoint`) or the newest run of the task; the policy
    settings saved beside it (``policy``, ``train.model``, ``shared_trunk``) replace the task's defaults and the
    ``--set`` ones. Returns (path, checkpoint dict, saved run config or None)."""
    from .validation import validate_model

    checkpoint = run_checkpoint(getattr(args, "load_run", None), args.checkpoint, args.log_root, task_name)
    path, ckpt = find_checkpoint(checkpoint, args.log_root, task_name)
    run_cfg = run_config_of(path)
    if run_cfg:
        train_cfg.policy = run_cfg.get("policy", train_cfg.policy)
        where = f"the run config beside checkpoint '{path}'"
        try:
            model = saved_model(run_cfg)
        except ValueError as e:
            raise UserError(f"{where}: {e}") from None
        if model is not None:
            train_cfg.model = model
            try:
                validate_model(train_cfg)
            except UserError as e:
                raise UserError(f"{where} (train.model): {e}") from None
        # Runs from before the shared trunk existed had separate actor and critic backbones.
        train_cfg.shared_trunk = bool(run_cfg.get("train", {}).get("shared_trunk", False))
    return path, ckpt, run_cfg


def section_overrides(args, section: str, root: str = "env") -> set[str]:
    """Names of the fields of ``<root>.<section>`` (e.g. "env.camera", "train.model") that ``--set
    <root>.<section>.<field>=...`` sets."""
    names = set()
    prefix = f"{root}.{section}."
    for assignment in getattr(args, "set", []) or []:
        path = assignment.partition("=")[0].strip()
        if path.startswith(prefix):
            names.add(path.removeprefix(prefix).split(".")[0])
    return names


def camera_overrides(args) -> set[str]:
    """Names of the :class:`~loco_warp.config.CameraCfg` fields that ``--set env.camera.<field>=...`` sets."""
    return section_overrides(args, "camera")


def _restore_section(env_cfg, saved: dict | None, path: str, section: str, skip: set[str], keep: set[str],
                     what: str) -> None:
    """Set each field of ``env_cfg.<section>`` but ``skip`` and ``keep`` from ``saved`` (a run config's
    ``env.<section>``; a field it lacks takes the field's default); nothing without a saved section."""
    if not isinstance(saved, dict):
        return
    current = getattr(env_cfg, section)
    default = type(current)()
    changed = []
    for f in dataclasses.fields(current):
        if f.name in skip or f.name in keep:
            continue
        value = saved.get(f.name, getattr(default, f.name))
        value = tuple(value) if isinstance(value, list) else value
        if value != getattr(current, f.name):
            changed.append(f"{f.name} {value!r} (task: {getattr(current, f.name)!r})")
            setattr(current, f.name, value)
    if changed:
        print(f"note: the {what} of the run beside '{path}' replaces the task's: {', '.join(changed)}")


def restore_camera(env_cfg, run_cfg: dict | None, path: str, keep: set[str] = frozenset()) -> None:
    """The camera a checkpoint's policy was trained with replaces the task's (a policy is tied to its sensor): each
    :class:`~loco_warp.config.CameraCfg` field but ``enabled`` and those in ``keep`` (the ones the command line set,
    :func:`camera_overrides`) takes its value from the ``env.camera`` of the run config beside the checkpoint, and
    a field that config lacks (a run from before the field existed) takes the field's default, which is what such a
    run rendered with. Prints a note naming the fields that changed; nothing happens for a checkpoint without a
    saved camera."""
    saved = ((run_cfg or {}).get("env") or {}).get("camera")
    _restore_section(env_cfg, saved, path, "camera", {"enabled"}, set(keep), "camera")


def restore_actions(env_cfg, run_cfg: dict | None, path: str, keep: set[str] = frozenset()) -> None:
    """The action space a checkpoint's policy was trained with replaces the task's (its outputs mean nothing in
    another), as :func:`restore_camera` does for the camera: each :class:`~loco_warp.config.ActionCfg` field not in
    ``keep`` (set on the command line, ``section_overrides(args, "actions")``) from the saved ``env.actions``; a run
    saved before the field existed drove the joint offsets, the default. Nothing happens without a saved env."""
    env = (run_cfg or {}).get("env")
    if isinstance(env, dict):  # a run from before action spaces has none saved: the defaults, the joint offsets
        _restore_section(env_cfg, env.get("actions", {}), path, "actions", set(), set(keep), "action space")


ARCHITECTURE_FIELDS = ("d_model", "num_tokens", "proprio_hidden", "head_hidden", "num_layers", "d_state", "d_conv",
                       "expand", "num_heads", "activation", "proprio_normalization")
"""The :class:`~loco_warp.train_cfg.ModelCfg` fields the weights are tied to (their shapes, or what the layers
compute with them); the others (scan, layer checkpointing) only change how the same weights run."""


def restore_model(train_cfg, run_cfg: dict | None, path: str, keep: set[str] = frozenset()) -> None:
    """The architecture a checkpoint was trained with replaces the defaults when training resumes from it, as
    :func:`restore_camera` does for the camera: each of :data:`ARCHITECTURE_FIELDS` takes its value from the saved
    ``train.model``, with a note naming what changed. A field in ``keep`` (set on the command line,
    ``section_overrides(args, "model", "train")``) that differs from the saved value is refused with a one-line
    :class:`UserError`: those weights do not fit it. ``state_reset_every`` (how long the policy remembers) is
    taken from the saved model too, 0 where it lacks the field, unless ``keep`` names it. Nothing happens without
    a saved model."""
    try:
        saved = saved_model(run_cfg or {})
    except ValueError as e:
        raise UserError(f"the run config beside checkpoint '{path}': {e}") from None
    if saved is None:
        return
    changed = []
    for name in ARCHITECTURE_FIELDS:
        value, current = getattr(saved, name), getattr(train_cfg.model, name)
        if value == current:
            continue
        if name in keep:
            what = f"{value} MLPs" if name == "activation" else f"train.model.{name}={value!r}"
            raise UserError(f"checkpoint '{path}' was trained with {what}, this run sets train.model.{name}="
                            f"{current!r}: its weights do not fit; drop that --set to resume it")
        changed.append(f"{name} {value!r} (default: {current!r})")
        setattr(train_cfg.model, name, value)
    # The memory the policy was trained with (a run saved before the field existed carried its state: 0), unless
    # the command line sets another.
    every = saved.state_reset_every
    if "state_reset_every" not in keep and every != train_cfg.model.state_reset_every:
        changed.append(f"state_reset_every {every!r} (default: {train_cfg.model.state_reset_every!r})")
        train_cfg.model.state_reset_every = every
    if changed:
        print(f"note: the model of the run beside '{path}' replaces the defaults: {', '.join(changed)}")


def restore_policy_interface(env_cfg, run_cfg: dict | None, path: str, args) -> None:
    """:func:`restore_camera` and :func:`restore_actions`, keeping what ``args.set`` sets."""
    restore_camera(env_cfg, run_cfg, path, keep=camera_overrides(args))
    restore_actions(env_cfg, run_cfg, path, keep=section_overrides(args, "actions"))


@dataclass
class TrainedPolicy:
    """What :func:`load_trained_policy` returns."""

    spec: Any
    """The task's :class:`~loco_warp.registry.TaskSpec`."""
    env_cfg: Any
    """The env's resolved config."""
    train_cfg: Any
    """The resolved train config, with the run's saved policy settings."""
    path: str
    """The checkpoint file."""
    ckpt: dict
    """The checkpoint dict (weights-only loaded)."""
    run_cfg: dict | None
    """The run's ``config.json``, None where there is none beside the checkpoint."""
    env: Any
    """The env (:class:`~loco_warp.env.LocoEnv`)."""
    runner: Any
    """The :class:`~loco_warp.loco_runner.LocoRunner` holding the weights."""


def load_trained_policy(args) -> TrainedPolicy:
    """A trained policy ready to roll out (play.py, evaluate.py): the play configs of ``args``
    (:func:`build_configs`), the checkpoint it names with the policy settings saved beside it
    (:func:`find_trained_policy`), its camera and action space (:func:`restore_policy_interface`), the env
    (checked to give the observations the policy was trained on) and a runner without a run folder holding the
    checkpoint's weights."""
    spec, env_cfg, train_cfg = build_configs(args, play=True)
    path, ckpt, run_cfg = find_trained_policy(args, spec.name, train_cfg)
    restore_policy_interface(env_cfg, run_cfg, path, args)
    env = make_env(env_cfg)
    check_obs_compatible(path, run_cfg, env)
    runner, _ = make_runner(env, train_cfg, log_dir=None)
    load_into_runner(runner, path, ckpt, load_optimizer=False)
    return TrainedPolicy(spec, env_cfg, train_cfg, path, ckpt, run_cfg, env, runner)
