"""Training on several GPUs: one process per GPU, started by ``torchrun``, through rsl-rl's distributed PPO.

    torchrun --nproc_per_node 2 scripts/train.py --task thin_obstacle --num_envs 4096 --distributed

Each process (rank ``r``) builds its own Newton model with ``--num_envs`` envs (per GPU) on ``cuda:LOCAL_RANK``,
seeded ``seed + r``; rsl-rl broadcasts rank 0's parameters at the start and averages the gradients of every
mini-batch over the ranks (and the KL that drives the adaptive learning rate), so all ranks hold the same policy
after every update (:func:`check_ranks_in_sync` verifies it). Only rank 0 prints, writes tensorboard, checkpoints
and ``config.json``; the episode metrics it logs are merged over all ranks (:class:`RankMergingLogger`).
The process group's backend follows the device: NCCL on CUDA, gloo on the CPU (``--device cpu``: the CPU tests).
Measurements: docs/benchmarking.md#several-gpus.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from .errors import TrainingError, UserError

TORCHRUN_VARS = ("WORLD_SIZE", "RANK", "LOCAL_RANK")
"""Environment variables ``torchrun`` sets in every process it starts (``MASTER_ADDR``/``MASTER_PORT`` too)."""


@dataclass(frozen=True)
class Ranks:
    """Where this process sits in a distributed run."""

    world_size: int
    """Number of processes (one per GPU)."""
    rank: int
    """Global rank of this process; rank 0 logs and checkpoints."""
    local_rank: int
    """Rank on this host: the GPU index (``cuda:LOCAL_RANK``)."""

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def ranks_from_env(distributed: bool, environ=os.environ) -> Ranks | None:
    """The torchrun ranks of this process for ``--distributed``, None for a single-process run. A one-line
    :class:`UserError` when the flag and the environment disagree (the flag without torchrun, torchrun without
    the flag) or the variables are not integers in range."""
    present = [v for v in TORCHRUN_VARS if v in environ]
    if not distributed:
        if int(environ.get("WORLD_SIZE", "1") or 1) > 1:
            raise UserError(f"started by torchrun with WORLD_SIZE={environ['WORLD_SIZE']}: add --distributed "
                            f"(one model per GPU), or start a single process without torchrun")
        return None
    if len(present) < len(TORCHRUN_VARS):
        missing = [v for v in TORCHRUN_VARS if v not in environ]
        raise UserError(f"--distributed needs torchrun's environment ({', '.join(missing)} not set): start it as "
                        f"'torchrun --nproc_per_node N scripts/train.py ... --distributed'")
    try:
        world, rank, local = (int(environ[v]) for v in TORCHRUN_VARS)
    except ValueError:
        raise UserError(f"--distributed: {', '.join(f'{v}={environ[v]!r}' for v in TORCHRUN_VARS)} are not "
                        f"integers") from None
    if world < 1 or not 0 <= rank < world or not 0 <= local < world:
        raise UserError(f"--distributed: inconsistent torchrun ranks WORLD_SIZE={world} RANK={rank} "
                        f"LOCAL_RANK={local}")
    return Ranks(world, rank, local)


def rank_device(ranks: Ranks, device: str | None) -> str:
    """The device of this rank: ``cuda:LOCAL_RANK`` (``device`` None, ``cuda`` or that very ``cuda:N``), or
    ``cpu`` for ``--device cpu`` (every rank on the CPU: tests). One-line errors for more ranks than GPUs and for
    a device that names another GPU."""
    if device == "cpu":
        return "cpu"
    import torch

    if device not in (None, "cuda", f"cuda:{ranks.local_rank}"):
        raise UserError(f"--distributed puts rank {ranks.rank} on cuda:{ranks.local_rank}; drop --device {device} "
                        f"(or use --device cpu for a CPU run)")
    count = torch.cuda.device_count()
    if count == 0:
        raise UserError("--distributed: no CUDA GPU is visible to this process (use --device cpu to run the "
                        "ranks on the CPU)")
    if ranks.local_rank >= count:
        raise UserError(f"--distributed: rank {ranks.rank} wants cuda:{ranks.local_rank} but this host shows "
                        f"{count} GPU(s): --nproc_per_node must be at most {count}")
    return f"cuda:{ranks.local_rank}"


def backend_for(device: str) -> str:
    """The process group's backend for ``device``: NCCL on CUDA, gloo on the CPU."""
    return "nccl" if str(device).startswith("cuda") else "gloo"


def init_process_group(ranks: Ranks, device: str) -> None:
    """Join torchrun's process group (``env://``: MASTER_ADDR/MASTER_PORT), once per process."""
    import torch
    import torch.distributed as dist

    if str(device).startswith("cuda"):
        torch.cuda.set_device(torch.device(device))
    if not dist.is_initialized():
        dist.init_process_group(backend=backend_for(device), rank=ranks.rank, world_size=ranks.world_size)


def shutdown_process_group() -> None:
    """Leave the process group (``destroy_process_group``) if this process joined one. Call it before the process
    exits: a gloo group left to the interpreter's teardown can abort a rank (``terminate called without an active
    exception``) after its work is done."""
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def setup_rank(ranks: Ranks, env_cfg, device: str | None) -> None:
    """What a script does first on each rank: put ``env_cfg`` on this rank's device with seed ``seed + rank``, join
    the process group, and silence stdout on every rank but 0 (errors still reach stderr)."""
    import sys

    env_cfg.device = rank_device(ranks, device)
    env_cfg.seed += ranks.rank
    init_process_group(ranks, env_cfg.device)
    if not ranks.is_main:
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 (for the life of the process)


def check_ranks_in_sync(runner, it: int, loss_dict: dict, stats_dict: dict) -> None:
    """Iteration callback of a distributed run (after the update): every rank must hold rank 0's parameters. Two
    float64 sums of all actor and critic parameters (plain and position-weighted) are gathered from every rank
    and compared exactly; a difference stops training with a one-line error before the checkpoint is written.
    One small all-gather per iteration."""
    import torch
    import torch.distributed as dist

    fp = parameter_fingerprint(runner.alg)
    every = [torch.zeros_like(fp) for _ in range(dist.get_world_size())]
    dist.all_gather(every, fp)
    bad = [r for r, other in enumerate(every) if not torch.equal(other, every[0])]
    if bad:
        raise TrainingError(f"training stopped in iteration {it}: the parameters of rank(s) "
                            f"{', '.join(map(str, bad))} differ from rank 0's after the update (the ranks ran "
                            f"different code or settings?); nothing was saved over the last checkpoint")


def parameter_fingerprint(alg):
    """``[2]`` float64: the sum of every actor and critic parameter, and the sum weighted by position (a
    permutation or a sign flip changes it)."""
    import torch

    seen, total, weighted = set(), 0.0, 0.0
    for model in (alg._raw_actor, alg._raw_critic):
        for p in model.parameters():
            if id(p) in seen:  # a shared trunk's parameters come once
                continue
            seen.add(id(p))
            flat = p.detach().double().reshape(-1)
            pos = torch.arange(1, flat.numel() + 1, dtype=torch.float64, device=flat.device)
            total = total + flat.sum()
            weighted = weighted + (flat * pos).sum() / flat.numel()
    return torch.stack([torch.as_tensor(total, dtype=torch.float64), torch.as_tensor(weighted, dtype=torch.float64)])


def rank_merging_logger_class():
    """:class:`RankMergingLogger`, built on first use (importing rsl-rl takes seconds)."""
    from rsl_rl.utils.logger import Logger

    class RankMergingLogger(Logger):
        """rsl-rl's Logger whose episode metrics on rank 0 cover every rank's episodes.

        rsl-rl collects and logs episode statistics on rank 0 only. Here every rank collects them, and at each
        :meth:`log` (called by every rank) one ``all_gather_object`` brings the other ranks' share to rank 0:
        the env's per-step episode means (``extras["log"]``, summed and counted over steps, as rsl-rl averages
        them) and the returns and lengths of the episodes completed since the last iteration."""

        def process_env_step(self, dones, extras, step_dict) -> None:
            if self.writer is None and self.disable_logs:  # another rank: collect, write nothing
                self.writer = _COLLECTING
                try:
                    super().process_env_step(dones, extras, step_dict)
                finally:
                    self.writer = None
            else:
                super().process_env_step(dones, extras, step_dict)

        def log(self, *args, **kwargs) -> None:
            self.merge_ranks()
            super().log(*args, **kwargs)

        def merge_ranks(self) -> None:
            import torch
            import torch.distributed as dist

            self._flush_pending_sums()
            local = {"extras": _sum_count(self.ep_extras),
                     "buffers": {k: list(b) for k, b in self.step_buffers.items()},
                     "length": list(self.length_buffer)}
            if not self.disable_logs:  # rank 0 keeps its own buffers; it sends only what is new
                local["buffers"], local["length"] = {}, []
            gathered = [None] * dist.get_world_size()
            dist.all_gather_object(gathered, local)
            if self.disable_logs:
                self.ep_extras.clear()
                for b in self.step_buffers.values():
                    b.clear()
                self.length_buffer.clear()
                return
            merged: dict[str, list[float]] = {}
            for part in gathered:
                for key, (s, n) in part["extras"].items():
                    acc = merged.setdefault(key, [0.0, 0])
                    acc[0] += s
                    acc[1] += n
            self.ep_extras.clear()
            if merged:
                self.ep_extras.append({k: torch.tensor(s / max(n, 1)) for k, (s, n) in merged.items()})
            for part in gathered[1:]:
                for key, values in part["buffers"].items():
                    if key in self.step_buffers:
                        self.step_buffers[key].extend(values)
                self.length_buffer.extend(part["length"])

    return RankMergingLogger


class _Collecting:
    """Stands in for the writer on ranks that log nothing, so rsl-rl's Logger collects their episodes."""


_COLLECTING = _Collecting()


def _sum_count(ep_extras: list[dict]) -> dict[str, tuple[float, int]]:
    """Per key of the env's per-step episode logs: (sum, count) over the steps, one host sync."""
    import torch

    keys = list(dict.fromkeys(k for info in ep_extras for k in info))
    sums, counts = [], []
    for key in keys:
        vals = [torch.as_tensor(info[key]).float().reshape(-1) for info in ep_extras if key in info]
        cat = torch.cat([v.to(vals[0].device) for v in vals])
        sums.append(cat.sum())
        counts.append(cat.numel())
    if not keys:
        return {}
    values = torch.stack([s.to(sums[0].device) for s in sums]).tolist()
    return {k: (v, n) for k, v, n in zip(keys, values, counts, strict=True)}
