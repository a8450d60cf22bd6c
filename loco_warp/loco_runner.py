"""rsl-rl's ``OnPolicyRunner`` made crash-safe: :class:`LocoRunner` (docs/reliability.md).

Imported on first use through :func:`loco_warp.runner.loco_runner_class` / :func:`loco_warp.runner.make_runner`
(importing rsl-rl takes seconds; the scripts check their inputs first).
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
import signal
import sys
import threading
import time
from itertools import chain

import torch
from rsl_rl.runners import OnPolicyRunner

from .checkpoints import (
    atomic_save,
    check_state_dict,
    curriculum_state,
    list_checkpoints,
    load_checkpoint,
    prune_checkpoints,
    restore_curriculum,
)
from .distributed import check_ranks_in_sync, init_process_group, rank_merging_logger_class, ranks_from_env
from .episode_log import drop_idle_steps
from .errors import TrainingError, UserError
from .rollout_stats import BLIND_SPREAD, action_spread, padding_waste
from .stops import StopAfterIteration, TimeBudgetReached, TrainingInterrupted, is_out_of_memory


class LocoRunner(OnPolicyRunner):
    """rsl-rl's ``OnPolicyRunner`` made crash-safe (docs/reliability.md): checkpoints are written atomically,
    the newest ``keep_checkpoints`` of the run are kept (0: all), and they carry the env's curriculum;
    loading never unpickles code; a non-finite policy, a GPU out-of-memory error or a checkpoint that cannot
    be written (disk full) stops training with one line (:class:`~loco_warp.errors.TrainingError`) and saves
    nothing over the last good checkpoint. Ctrl-C (SIGINT) or SIGTERM finishes the iteration in progress,
    writes a final checkpoint of it and stops (:class:`TrainingInterrupted`); a second one of either abandons
    the iteration and stops at once, without a final checkpoint. With ``max_minutes`` in its config
    (``train.max_minutes``) training ends, as a finished run, after the iteration that spends that budget."""

    def __init__(self, env, train_cfg: dict, log_dir: str | None = None, device: str = "cpu",
                 keep_checkpoints: int = 5):
        super().__init__(env, train_cfg, log_dir=log_dir, device=device)
        self.keep_checkpoints = keep_checkpoints
        if self.is_distributed:  # rank 0 logs every rank's episodes; every rank checks it holds rank 0's policy
            self.logger = rank_merging_logger_class()(
                log_dir=log_dir, cfg=self.cfg, env_cfg=self.env.cfg, num_envs=self.env.num_envs,
                is_distributed=True, gpu_world_size=self.gpu_world_size, gpu_global_rank=self.gpu_global_rank,
                device=self.device)
            self.iteration_callbacks.append(check_ranks_in_sync)
        self._guard_writer_start()
        self._log_episode_steps_only()
        self._stop_at_the_time_budget()
        self.iteration_callbacks.append(LocoRunner._check_policy_finite)
        self.iteration_callbacks.append(LocoRunner._log_rollout_health)
        self.iteration_callbacks.append(LocoRunner._stop_if_interrupted)
        self._interrupted = False  # set by the SIGINT/SIGTERM handler learn() installs
        self._stop_signal = signal.SIGINT  # the signal that set it (the latest one)
        self._blind_warned = False
        # Training wall-clock [s] of the runs this one resumed from (a checkpoint's infos["wall_clock_s"]);
        # checkpoints store it plus the time since this run's learn() started.
        self.wall_clock_offset = 0.0
        self._learn_t0 = time.time()

    def _configure_multi_gpu(self) -> None:
        """rsl-rl's set-up of a torchrun run (``WORLD_SIZE`` > 1), with the process group's backend chosen by the
        device: NCCL on CUDA (``cuda:LOCAL_RANK``), gloo on the CPU (rsl-rl hard-codes NCCL); see
        :mod:`loco_warp.distributed`."""
        if int(os.getenv("WORLD_SIZE", "1") or 1) <= 1:
            super()._configure_multi_gpu()
            return
        ranks = ranks_from_env(True)
        self.is_distributed = True
        self.gpu_world_size, self.gpu_global_rank, self.gpu_local_rank = ranks.world_size, ranks.rank, ranks.local_rank
        self.cfg["multi_gpu"] = {"global_rank": ranks.rank, "local_rank": ranks.local_rank,
                                 "world_size": ranks.world_size}
        if str(self.device).startswith("cuda") and str(self.device) != f"cuda:{ranks.local_rank}":
            raise UserError(f"rank {ranks.rank} runs on {self.device}, expected cuda:{ranks.local_rank} (LOCAL_RANK)")
        init_process_group(ranks, str(self.device))

    def _guard_writer_start(self) -> None:
        """A W&B or Neptune writer that fails to start (rsl-rl starts it at the top of ``learn``: not logged in,
        no network, a refused project) stops training with one line (:class:`~loco_warp.errors.UserError`)
        instead of a traceback."""
        logger_cfg = self.cfg.get("logger", "tensorboard")
        if logger_cfg == "tensorboard":
            return
        name = logger_cfg if isinstance(logger_cfg, str) else logger_cfg.get("class_name")
        start = self.logger.init_logging_writer

        def init_logging_writer() -> None:
            try:
                start()
            except Exception as e:
                raise UserError(f"the {name} log writer did not start: {type(e).__name__}: {e}") from None

        self.logger.init_logging_writer = init_logging_writer

    def _log_episode_steps_only(self) -> None:
        """Before each iteration's log the logger drops the env's per-step logs of the steps that ended no episode
        (:func:`~loco_warp.episode_log.drop_idle_steps`): its episode means average the steps that ended one, on
        the CPU and on a GPU alike."""
        log = self.logger.log

        def log_ended_steps(*args, **kwargs):
            drop_idle_steps(self.logger.ep_extras)
            return log(*args, **kwargs)

        self.logger.log = log_ended_steps

    def _stop_at_the_time_budget(self) -> None:
        """With ``max_minutes`` in the config (read at every iteration): after each iteration's log, if that many
        minutes have passed since :meth:`learn` began (on every rank of a distributed run, the longest rank's clock
        decides, one all-reduce an iteration), write the iteration's checkpoint and raise :class:`TimeBudgetReached`,
        with rsl-rl's abort of the log writer turned into its normal stop (the run finished, it did not fail)."""
        log = self.logger.log

        def log_then_check_the_budget(*args, **kwargs):
            out = log(*args, **kwargs)
            budget = self.cfg.get("max_minutes")
            if not budget:
                return out
            minutes = (time.time() - self._learn_t0) / 60.0
            spent = minutes >= budget
            if self.is_distributed:
                flag = torch.tensor([float(spent)], device=self.device)
                torch.distributed.all_reduce(flag, op=torch.distributed.ReduceOp.MAX)
                spent = bool(flag.item())
            if not spent:
                return out
            it = self.current_learning_iteration
            path = None
            if self.logger.writer is not None and self.logger.log_dir:
                path = os.path.join(self.logger.log_dir, f"model_{it}.pt")
                self.save(path)
            self.logger.abort_logging_writer = self.logger.stop_logging_writer  # a finished run, not an aborted one
            raise TimeBudgetReached(it, path, minutes)

        self.logger.log = log_then_check_the_budget

    # --- checkpoints -------------------------------------------------------------------------------
    def save(self, path: str, infos: dict | None = None) -> None:
        it = self.current_learning_iteration
        saved = self.alg.save()
        saved["iter"] = it
        saved["infos"] = {**(infos or {}), "curriculum": curriculum_state(self.env),
                          "wall_clock_s": self.wall_clock_offset + time.time() - self._learn_t0,
                          "world_size": self.gpu_world_size}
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
            if hasattr(self.alg, "noise_iteration"):  # the noise ceiling continues where the run was ...
                self.alg.noise_iteration = ckpt["iter"] + 1
            if hasattr(self.alg, "restart_noise") and self.alg.restart_noise():  # ... unless it is restarted
                print(f"action noise restarted at std {self.alg.noise_std_restart:g} (train.ppo.noise_std_restart)")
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
        except TimeBudgetReached as stop:
            self.logger.__dict__.pop("abort_logging_writer", None)
            where = f"final checkpoint {stop.checkpoint}" if stop.checkpoint else "no log folder, no checkpoint"
            print(f"time budget of {self.cfg['max_minutes']:g} min spent after iteration {stop.iteration} "
                  f"({stop.minutes:.2f} min of training); {where}", flush=True)
        except StopAfterIteration as stop:
            where = (f"final checkpoint {stop.checkpoint}" if stop.checkpoint
                     else "no log folder, so no checkpoint was written")
            sig = self._stop_signal
            raise TrainingInterrupted(f"stopped after iteration {stop.iteration} ({sig.name}); {where}",
                                      stop.checkpoint, sig) from None
        except KeyboardInterrupt:
            if not self._interrupted:
                raise
            self.alg.storage.clear()  # the abandoned rollout: a later learn() starts a new one
            sig = self._stop_signal
            raise TrainingInterrupted(f"second {sig.name}: abandoned iteration "
                                      f"{self._iteration_in_progress()} without a final checkpoint "
                                      f"({self._last_checkpoint()})", None, sig) from None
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
        """While training: the first SIGINT or SIGTERM only sets a flag (the iteration in progress goes on, and
        :meth:`_stop_if_interrupted` ends training after it), a second of either raises KeyboardInterrupt. Only
        in the main thread (elsewhere Python delivers no signals); the previous handlers come back afterwards."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def handler(signum, frame):
            self._stop_signal = signal.Signals(signum)
            if self._interrupted:
                raise KeyboardInterrupt
            self._interrupted = True
            it = self._iteration_in_progress()
            if signum == signal.SIGINT:
                note = (f"interrupt: finishing iteration {it}, then writing a final checkpoint (Ctrl-C again to "
                        f"abandon it)\n")
            else:
                note = (f"terminate ({self._stop_signal.name}): finishing iteration {it}, then writing a final "
                        f"checkpoint (a second signal abandons it)\n")
            with contextlib.suppress(OSError):  # not print(): the main thread may be inside a print
                os.write(sys.stdout.fileno(), note.encode())

        previous = {sig: signal.signal(sig, handler) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, old in previous.items():
                signal.signal(sig, old)

    @staticmethod
    def _stop_if_interrupted(runner, it: int, loss_dict: dict, stats_dict: dict) -> None:
        """Iteration callback (the last one, after the finiteness check): after a SIGINT or SIGTERM, write
        iteration ``it``'s checkpoint (atomically, as every other) and end training."""
        if not runner._interrupted:
            return
        path = None
        if runner.logger.writer is not None and runner.logger.log_dir:
            path = os.path.join(runner.logger.log_dir, f"model_{it}.pt")
            runner.save(path)
        raise StopAfterIteration(it, path)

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
