"""Glue between a task, the env and rsl-rl's ``OnPolicyRunner`` (used by train.py, play.py, benchmark.py)."""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import sys
import threading
import time

from .cli import (
    TrainingError,
    UserError,
    apply_override,
    check_state_dict,
    find_checkpoint,
    get_task_or_fail,
    load_checkpoint,
    run_config_of,
    warp_compile_count,
    warp_compile_report,
)
from .config import to_dict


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
    if getattr(args, "max_iterations", None) is not None:
        train_cfg.max_iterations = args.max_iterations
    for assignment in getattr(args, "set", []) or []:
        apply_override({"env": env_cfg, "train": train_cfg}, assignment)
    env_cfg.steps_per_iteration = train_cfg.num_steps_per_env
    if not 0.0 < train_cfg.torch_memory_fraction <= 1.0:
        raise UserError(f"train.torch_memory_fraction must be in (0, 1], got {train_cfg.torch_memory_fraction}")
    from .validation import validate_configs

    validate_configs(env_cfg, train_cfg)  # types, ranges and choices of every field, before anything is built
    return spec, env_cfg, train_cfg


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
    """TF32 matmuls/convolutions on Ampere+ GPUs (float32 storage, ~3x faster GEMMs; PPO does not notice), and
    flush-to-zero on the CPU (the scan's decays exp(Delta * A) underflow towards denormals)."""
    import torch

    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    torch.set_flush_denormal(True)


def make_runner(env, train_cfg, log_dir: str | None, run_name: str = "", keep_checkpoints: int = 5):
    """A :class:`LocoRunner` for ``env``. The global torch RNG is seeded from ``env.cfg.seed`` first: initial
    weights, action noise, mini-batch shuffles and random episode starts then repeat per seed."""
    import torch

    configure_torch()
    from .train_cfg import to_rsl_rl

    frac = train_cfg.torch_memory_fraction
    if str(env.device).startswith("cuda") and frac < 1.0:
        torch.cuda.set_per_process_memory_fraction(frac, torch.device(env.device))

    rsl_cfg = to_rsl_rl(train_cfg, env.num_envs, run_name)
    torch.manual_seed(int(getattr(env.cfg, "seed", 0)))
    runner = loco_runner_class()(env, rsl_cfg, log_dir=log_dir, device=env.device, keep_checkpoints=keep_checkpoints)
    return runner, rsl_cfg


def is_out_of_memory(e: BaseException) -> bool:
    """A GPU allocation failure from PyTorch, cuBLAS/cuDNN or Warp (a failed allocation or graph launch)."""
    import torch

    if isinstance(e, torch.cuda.OutOfMemoryError):
        return True
    if not isinstance(e, RuntimeError):
        return False
    text = str(e).lower()
    return ("out of memory" in text or "alloc_failed" in text
            or ("failed to allocate" in text and "cuda" in text))


_LOCO_RUNNER = None


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) stopped :meth:`LocoRunner.learn`; the message is one line saying where (``checkpoint``:
    the final checkpoint written, or None). A KeyboardInterrupt, so callers that do not know it treat it as one;
    scripts/train.py prints it and exits with code 130."""

    def __init__(self, message: str, checkpoint: str | None = None):
        super().__init__(message)
        self.checkpoint = checkpoint


class _StopAfterIteration(BaseException):
    """Raised by the interrupt check after the iteration that saw Ctrl-C, once its checkpoint is written."""

    def __init__(self, iteration: int, checkpoint: str | None):
        super().__init__(iteration, checkpoint)
        self.iteration, self.checkpoint = iteration, checkpoint


BLIND_SPREAD = 1e-4
"""Action spread below which the policy counts as blind (its mean action the same for every state)."""


def action_spread(storage) -> float | None:
    """Std across envs of the mean action ``tanh(mu)`` of the last rollout, averaged over steps and joints.

    0 means a constant policy: on an H100 run whose ReLU heads had died it read 0.0000 while rsl-rl's
    ``mean_policy_std`` looked healthy. None when the storage holds no distribution parameters yet.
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


def loco_runner_class():
    """:class:`LocoRunner`, defined on first use (importing rsl-rl takes seconds; the scripts check their
    inputs first)."""
    global _LOCO_RUNNER
    if _LOCO_RUNNER is not None:
        return _LOCO_RUNNER
    import math
    from itertools import chain

    import torch
    from rsl_rl.runners import OnPolicyRunner

    from .checkpoints import atomic_save, curriculum_state, list_checkpoints, prune_checkpoints, restore_curriculum

    class LocoRunner(OnPolicyRunner):
        """rsl-rl's ``OnPolicyRunner`` made crash-safe (docs/reliability.md): checkpoints are written atomically,
        the newest ``keep_checkpoints`` of the run are kept (0: all), and they carry the env's curriculum;
        loading never unpickles code; a non-finite policy, a GPU out-of-memory error or a checkpoint that cannot
        be written (disk full) stops training with one line (:class:`~loco_warp.cli.TrainingError`) and saves
        nothing over the last good checkpoint. Ctrl-C (SIGINT) finishes the iteration in progress, writes a
        final checkpoint of it and stops (:class:`TrainingInterrupted`); a second Ctrl-C abandons the iteration
        and stops at once, without a final checkpoint."""

        def __init__(self, env, train_cfg: dict, log_dir: str | None = None, device: str = "cpu",
                     keep_checkpoints: int = 5):
            super().__init__(env, train_cfg, log_dir=log_dir, device=device)
            self.keep_checkpoints = keep_checkpoints
            self.iteration_callbacks.append(LocoRunner._check_policy_finite)
            self.iteration_callbacks.append(LocoRunner._log_rollout_health)
            self.iteration_callbacks.append(LocoRunner._stop_if_interrupted)
            self._interrupted = False  # set by the SIGINT handler learn() installs
            self._blind_warned = False
            # Training wall-clock [s] of the runs this one resumed from (a checkpoint's infos["wall_clock_s"]);
            # checkpoints store it plus the time since this run's learn() started.
            self.wall_clock_offset = 0.0
            self._learn_t0 = time.time()

        # --- checkpoints -------------------------------------------------------------------------------
        def save(self, path: str, infos: dict | None = None) -> None:
            it = self.current_learning_iteration
            saved = self.alg.save()
            saved["iter"] = it
            saved["infos"] = {**(infos or {}), "curriculum": curriculum_state(self.env),
                              "wall_clock_s": self.wall_clock_offset + time.time() - self._learn_t0}
            try:
                atomic_save(saved, path, iteration=it)  # leaves nothing behind when it fails
            except OSError as e:
                code = errno.errorcode.get(e.errno, "") if e.errno else ""
                why = ": ".join(x for x in (code, e.strerror or str(e)) if x)
                raise TrainingError(f"training stopped in iteration {it}: could not write checkpoint '{path}' "
                                    f"({why}); the checkpoints written before are intact "
                                    f"({self._last_checkpoint()})") from None
            prune_checkpoints(os.path.dirname(os.path.abspath(path)), self.keep_checkpoints)
            self.logger.save_model(path, it)  # type: ignore[arg-type]

        def load(self, path: str, load_cfg: dict | None = None, strict: bool = True,
                 map_location: str | None = None) -> dict:
            """Like rsl-rl's ``load`` but with ``torch.load(weights_only=True)`` (``map_location`` is ignored:
            tensors load onto the CPU and are copied into the models and optimizer where they live)."""
            return self.load_dict(path, load_checkpoint(path), load_cfg, strict)

        def load_dict(self, path: str, ckpt: dict, load_cfg: dict | None = None, strict: bool = True) -> dict:
            """Load an already read checkpoint dict. ``load_cfg`` keys: actor, critic, optimizer, iteration (as
            rsl-rl) and curriculum (restore the env's curriculum state). Mismatches raise a one-line UserError
            before anything is changed."""
            cfg = load_cfg or {"actor": True, "critic": True, "optimizer": True, "iteration": True,
                               "curriculum": True}
            check_state_dict(path, "actor", ckpt["actor_state_dict"], self.alg.get_policy())
            check_state_dict(path, "critic", ckpt["critic_state_dict"], self.alg._raw_critic)
            for part in ("actor_state_dict", "critic_state_dict"):
                bad = [k for k, v in ckpt[part].items()
                       if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all())]
                if bad:
                    raise UserError(f"checkpoint '{path}' holds non-finite (NaN/Inf) values in {part} "
                                    f"({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''})")
            if cfg.get("optimizer"):
                opt = ckpt.get("optimizer_state_dict")
                ours = self.alg.optimizer.state_dict()["param_groups"]
                if not isinstance(opt, dict) or not isinstance(opt.get("param_groups"), list):
                    raise UserError(f"checkpoint '{path}' has no optimizer state to resume from")
                sizes = [len(g.get("params", [])) for g in opt["param_groups"]]
                if sizes != [len(g["params"]) for g in ours]:
                    raise UserError(f"checkpoint '{path}' is incompatible with this optimizer (parameter groups "
                                    f"of {sizes} vs {[len(g['params']) for g in ours]} tensors)")
            if cfg.get("iteration") and not isinstance(ckpt.get("iter"), int):
                raise UserError(f"checkpoint '{path}' has no iteration counter")
            try:
                load_iteration = self.alg.load(ckpt, cfg, strict)
            except (RuntimeError, ValueError, KeyError, TypeError) as e:
                raise UserError(f"checkpoint '{path}' does not fit this model ({str(e).splitlines()[0]})") from None
            if load_iteration:
                self.current_learning_iteration = ckpt["iter"]
                if hasattr(self.alg, "noise_iteration"):  # the noise ceiling continues where the run was
                    self.alg.noise_iteration = ckpt["iter"] + 1
            infos = ckpt.get("infos") if isinstance(ckpt.get("infos"), dict) else {}
            if load_iteration and isinstance(infos.get("wall_clock_s"), (int, float)):
                self.wall_clock_offset = float(infos["wall_clock_s"])  # a resumed run's clock goes on
            if cfg.get("curriculum") and isinstance(infos.get("curriculum"), dict):
                restore_curriculum(self.env, infos["curriculum"])
            return infos

        # --- training ----------------------------------------------------------------------------------
        def learn(self, num_learning_iterations: int, init_at_random_ep_len: bool = False) -> None:
            self._learn_t0 = time.time()
            self._interrupted = False
            try:
                with self._sigint_finishes_the_iteration():
                    super().learn(num_learning_iterations, init_at_random_ep_len=init_at_random_ep_len)
            except _StopAfterIteration as stop:
                where = (f"final checkpoint {stop.checkpoint}" if stop.checkpoint
                         else "no log folder, so no checkpoint was written")
                raise TrainingInterrupted(f"stopped after iteration {stop.iteration} (SIGINT); {where}",
                                          stop.checkpoint) from None
            except KeyboardInterrupt:
                if not self._interrupted:
                    raise
                self.alg.storage.clear()  # the abandoned rollout: a later learn() starts a new one
                raise TrainingInterrupted(f"second SIGINT: abandoned iteration "
                                          f"{self._iteration_in_progress()} without a final checkpoint "
                                          f"({self._last_checkpoint()})") from None
            except Exception as e:
                if is_out_of_memory(e):
                    raise TrainingError(self._oom_message()) from None
                if isinstance(e, RuntimeError) and "normal expects all elements of std" in str(e):
                    # torch.normal refuses a NaN std (mid-update or mid-rollout), before the iteration's check
                    what = self._non_finite() or "the policy's action std is non-finite (NaN)"
                    raise self._policy_error(self._iteration_in_progress(), what) from None
                raise

        @contextlib.contextmanager
        def _sigint_finishes_the_iteration(self):
            """While training: the first SIGINT only sets a flag (the iteration in progress goes on, and
            :meth:`_stop_if_interrupted` ends training after it), a second raises KeyboardInterrupt. Only in the
            main thread (elsewhere Python delivers no signals); the previous handler comes back afterwards."""
            if threading.current_thread() is not threading.main_thread():
                yield
                return

            def handler(signum, frame):
                if self._interrupted:
                    raise KeyboardInterrupt
                self._interrupted = True
                note = (f"interrupt: finishing iteration {self._iteration_in_progress()}, then writing a final "
                        f"checkpoint (Ctrl-C again to abandon it)\n")
                with contextlib.suppress(OSError):  # not print(): the main thread may be inside a print
                    os.write(sys.stdout.fileno(), note.encode())

            previous = signal.signal(signal.SIGINT, handler)
            try:
                yield
            finally:
                signal.signal(signal.SIGINT, previous)

        @staticmethod
        def _stop_if_interrupted(runner, it: int, loss_dict: dict, stats_dict: dict) -> None:
            """Iteration callback (the last one, after the finiteness check): after a SIGINT, write iteration
            ``it``'s checkpoint (atomically, as every other) and end training."""
            if not runner._interrupted:
                return
            path = None
            if runner.logger.writer is not None and runner.logger.log_dir:
                path = os.path.join(runner.logger.log_dir, f"model_{it}.pt")
                runner.save(path)
            raise _StopAfterIteration(it, path)

        def _iteration_in_progress(self) -> int:
            it = self.current_learning_iteration
            return 0 if it is None else it + 1

        def _last_checkpoint(self) -> str:
            log_dir = self.logger.log_dir
            ckpts = list_checkpoints(log_dir) if log_dir else []
            return f"last checkpoint {ckpts[0]}" if ckpts else "no checkpoint written yet"

        def _oom_message(self) -> str:
            n = self.env.num_envs
            mb = max(1, n * self.cfg["num_steps_per_env"] // max(1, self.alg.num_mini_batches))
            return (f"out of GPU memory in iteration {self._iteration_in_progress()} on {self.device} ({n} envs, "
                    f"PPO mini-batches of {mb} samples): lower --set train.ppo.mini_batch_size={max(1, mb // 2)} "
                    f"or --num_envs {max(1, n // 2)}, or leave Warp room with --set "
                    f"train.torch_memory_fraction=0.75; checkpoints are intact ({self._last_checkpoint()})")

        def _non_finite(self, loss_dict: dict | None = None) -> str | None:
            """What is non-finite in the policy, or None: the rollout's actions (the env silently zeroes
            non-finite ones), then every actor/critic parameter, then the losses. One host sync."""
            alg = self.alg
            params = list(dict.fromkeys(chain(alg._raw_actor.parameters(), alg._raw_critic.parameters())))
            flags = torch.stack([torch.isfinite(alg.storage.actions).all(),
                                 *(torch.isfinite(p).all() for p in params)]).tolist()
            losses = [k for k, v in (loss_dict or {}).items() if v is not None and not math.isfinite(v)]
            if not flags[0]:
                return "the policy emitted non-finite actions (NaN/Inf) in its rollout"
            if not all(flags[1:]):
                names = {id(p): n for m in (alg._raw_actor, alg._raw_critic) for n, p in m.named_parameters()}
                bad = [names.get(id(p), "?") for p, ok in zip(params, flags[1:], strict=True) if not ok]
                return (f"the PPO update made {len(bad)} parameter tensor(s) non-finite "
                        f"({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''})")
            if losses:
                return f"the PPO losses are non-finite ({', '.join(losses)})"
            return None

        def _policy_error(self, it: int, what: str) -> TrainingError:
            return TrainingError(f"training stopped in iteration {it}: {what}; nothing was saved over the last "
                                 f"good checkpoint ({self._last_checkpoint()}). Try a lower "
                                 f"train.ppo.learning_rate or train.ppo.max_grad_norm")

        @staticmethod
        def _log_rollout_health(runner, it: int, loss_dict: dict, stats_dict: dict) -> None:
            """Iteration callback: log ``Model/action_spread`` (:func:`action_spread`; warn once if the policy's
            mean action stopped depending on the state) and, for recurrent policies,
            ``Performance/padding_waste`` (:func:`padding_waste`). Two host syncs per iteration."""
            storage = runner.alg.storage
            if runner.alg.actor.is_recurrent and getattr(storage, "dones", None) is not None:
                stats_dict["Performance/padding_waste"] = padding_waste(storage.dones)
            spread = action_spread(storage)
            if spread is None:
                return
            stats_dict["Model/action_spread"] = spread
            if spread < BLIND_SPREAD and it > 0 and not runner._blind_warned:
                runner._blind_warned = True
                print(f"warning: iteration {it}: the mean action is the same in every env (spread {spread:.1e}): "
                      f"the policy no longer reads its observations (dead units?); try a lower "
                      f"train.ppo.max_learning_rate", flush=True)

        @staticmethod
        def _check_policy_finite(runner, it: int, loss_dict: dict, stats_dict: dict) -> None:
            """Iteration callback: after the update of iteration ``it``, before its checkpoint."""
            what = runner._non_finite(loss_dict)
            if what is not None:
                raise runner._policy_error(it, what)

    _LOCO_RUNNER = LocoRunner
    return LocoRunner


def save_run_config(log_dir: str, env, env_cfg, train_cfg, rsl_cfg, resumed_from: dict | None = None) -> None:
    """Write ``config.json``: the resolved configs, observation shapes and, for a resumed run, ``resumed_from``
    (``checkpoint`` path, parent ``run`` folder name, ``iteration``, training ``wall_clock_s`` up to it), which
    lets :func:`~loco_warp.evaluation.chain_runs` draw a run continued over several sessions as one curve."""
    obs = env.get_observations()
    data = {
        "task": env_cfg.task,
        "policy": train_cfg.policy,
        "obs_shapes": {k: list(v.shape[1:]) for k, v in obs.items()},
        "num_actions": env.num_actions,
        "env": to_dict(env_cfg),
        "train": to_dict(train_cfg),
        "rsl_rl": to_dict(rsl_cfg),
    }
    if resumed_from:
        data["resumed_from"] = resumed_from
    with open(os.path.join(log_dir, "config.json"), "w") as f:
        json.dump(data, f, indent=2)


def load_into_runner(runner, path: str, ckpt: dict, load_optimizer: bool) -> dict:
    """Load a checkpoint read by :func:`~loco_warp.cli.load_checkpoint` into ``runner``. ``load_optimizer=True``
    resumes training: optimizer state, iteration counter and the env's curriculum are restored too. Returns
    the checkpoint's ``infos``."""
    return runner.load_dict(path, ckpt, {"actor": True, "critic": True, "optimizer": load_optimizer,
                                         "iteration": True, "curriculum": load_optimizer})


def check_obs_compatible(path: str, run_cfg: dict | None, env) -> None:
    """Zero-shot evaluation needs the observation spaces of the training task."""
    if not run_cfg or "obs_shapes" not in run_cfg:
        return
    obs = env.get_observations()
    here = {k: list(v.shape[1:]) for k, v in obs.items()}
    if here != run_cfg["obs_shapes"] or run_cfg.get("num_actions", env.num_actions) != env.num_actions:
        raise UserError(
            f"checkpoint '{path}' was trained with observations {run_cfg['obs_shapes']} and "
            f"{run_cfg.get('num_actions')} actions; task '{env.cfg.task}' has {here} and {env.num_actions}"
        )


def saved_activation(run_cfg: dict | None) -> str | None:
    """MLP activation a saved run was trained with; runs from before it was configurable (their saved actor
    config names none) used ReLU. None without a saved actor config."""
    actor = ((run_cfg or {}).get("rsl_rl") or {}).get("actor")
    return None if actor is None else actor.get("activation", "relu")


def find_trained_policy(args, task_name: str, train_cfg):
    """Checkpoint of ``--checkpoint`` (file or run folder) or the newest run of the task; the policy settings
    saved beside it replace the task's defaults. Returns (path, checkpoint dict, saved run config or None)."""
    path, ckpt = find_checkpoint(args.checkpoint, args.log_root, task_name)
    run_cfg = run_config_of(path)
    if run_cfg:
        train_cfg.policy = run_cfg.get("policy", train_cfg.policy)
        train_cfg.policy_kwargs = dict(run_cfg.get("train", {}).get("policy_kwargs", {}) or {})
        if saved_activation(run_cfg) == "relu":
            train_cfg.policy_kwargs.setdefault("activation", "relu")
        # Runs from before the shared trunk existed had separate actor and critic backbones.
        train_cfg.shared_trunk = bool(run_cfg.get("train", {}).get("shared_trunk", False))
    return path, ckpt, run_cfg
