"""Checkpoint files that survive crashes and never run code: atomic writes, keep-last-K, weights-only loading,
and finding the checkpoint a command names (a file, a run folder, Isaac Lab's ``--load_run``) with the run config
saved beside it.

A checkpoint ``model_<it>.pt`` is the dict of rsl-rl's ``PPO.save()`` plus ``iter`` and ``infos``; loco_warp stores
the env's curriculum state in ``infos["curriculum"]`` (ints and tensors only, so ``torch.load(weights_only=True)``
reads it). See docs/reliability.md.
"""

from __future__ import annotations

import contextlib
import glob
import io
import json
import os
import pickle
import re
import sys
import time

from .errors import UserError

CHECKPOINT_PATTERN = "model_*.pt"
SLOW_SAVE_ENV = "LOCO_WARP_TEST_SLOW_SAVE"
"""Test hook: ``<iteration>:<seconds>`` pauses the write of that iteration's checkpoint halfway, after the first
half of the bytes reached the temporary file (so a test can kill the process mid-write)."""


class CheckpointError(Exception):
    """A checkpoint file that cannot be used. ``kind``: "corrupt" (truncated / not a torch file: skippable when
    an older checkpoint exists), "unsafe" (pickled code or objects) or "format" (not an rsl-rl checkpoint)."""

    def __init__(self, path: str, kind: str, reason: str):
        super().__init__(f"checkpoint '{path}' {reason}")
        self.path, self.kind, self.reason = path, kind, reason


def checkpoint_iteration(path: str) -> int:
    """``model_<it>.pt`` -> it (-1 for other names)."""
    m = re.search(r"model_(\d+)\.pt$", os.path.basename(path))
    return int(m.group(1)) if m else -1


def list_checkpoints(run_dir: str) -> list[str]:
    """The ``model_<it>.pt`` files of a run folder, newest (highest iteration) first."""
    paths = [p for p in glob.glob(os.path.join(run_dir, CHECKPOINT_PATTERN)) if checkpoint_iteration(p) >= 0]
    return sorted(paths, key=checkpoint_iteration, reverse=True)


def _slow_save_pause(iteration: int | None) -> float:
    spec = os.environ.get(SLOW_SAVE_ENV)
    if not spec or iteration is None:
        return 0.0
    try:
        it, seconds = spec.split(":")
        return float(seconds) if int(it) == iteration else 0.0
    except ValueError:
        return 0.0


def atomic_save(obj, path: str, iteration: int | None = None) -> None:
    """``torch.save(obj, path)`` that never leaves a partial ``path``: the bytes go to a hidden temporary file in
    the same folder, are fsync'ed, then renamed over ``path`` (atomic on POSIX and Windows), and the folder entry
    is fsync'ed. A crash mid-write leaves at most a stray ``.model_<it>.pt.<pid>.tmp``, never a broken checkpoint."""
    import torch

    folder = os.path.dirname(os.path.abspath(path))
    buf = io.BytesIO()
    torch.save(obj, buf)
    data = buf.getbuffer()
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}.tmp")
    pause = _slow_save_pause(iteration)
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o666)  # umask applies, like a plain open()
        with os.fdopen(fd, "wb") as f:
            if pause > 0.0:
                f.write(data[: len(data) // 2])
                f.flush()
                os.fsync(f.fileno())
                time.sleep(pause)
                f.write(data[len(data) // 2:])
            else:
                f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    try:  # make the rename itself durable
        dfd = os.open(folder, os.O_RDONLY)
    except OSError:  # e.g. Windows: folders cannot be opened
        return
    try:
        os.fsync(dfd)
    except OSError:
        pass
    finally:
        os.close(dfd)


def prune_checkpoints(run_dir: str, keep: int) -> list[str]:
    """Delete all but the ``keep`` newest checkpoints of ``run_dir`` (``keep <= 0``: keep all). Returns the
    deleted paths."""
    if keep <= 0:
        return []
    old = list_checkpoints(run_dir)[keep:]
    for p in old:
        os.remove(p)
    return old


def read_checkpoint(path: str) -> dict:
    """Load a checkpoint with ``weights_only=True`` (no pickled code can run) onto the CPU and check that it is an
    rsl-rl checkpoint. Raises :class:`CheckpointError`."""
    import torch

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        text = str(e)
        if "Weights only load failed" not in text:
            raise CheckpointError(path, "corrupt", "is corrupt or truncated (UnpicklingError)") from None
        m = re.search(r"GLOBAL (\S+)", text)
        what = f"'{m.group(1)}'" if m else "objects other than tensors and plain data"
        raise CheckpointError(
            path, "unsafe", f"was refused: it holds pickled code or objects ({what}); only tensors, numbers, "
            "strings, lists and dicts are loaded (weights_only)") from None
    except Exception as e:  # truncated zip, empty file, not a torch file at all
        raise CheckpointError(path, "corrupt", f"is corrupt or truncated ({type(e).__name__})") from None
    if not isinstance(ckpt, dict):
        raise CheckpointError(path, "format", f"holds a {type(ckpt).__name__}, not a checkpoint dict")
    for key in ("actor_state_dict", "critic_state_dict"):
        if not isinstance(ckpt.get(key), dict):
            raise CheckpointError(path, "format",
                                  "has no actor_state_dict/critic_state_dict (not an rsl-rl checkpoint)")
    it = ckpt.get("iter")
    if it is not None and not isinstance(it, int):
        raise CheckpointError(path, "format", f"has a non-integer iteration counter ({type(it).__name__})")
    return ckpt


def newest_loadable(paths: list[str]) -> tuple[str, dict] | None:
    """The first of ``paths`` (newest first) that loads; corrupt/truncated ones are skipped with a one-line warning
    on stderr, unsafe or foreign ones raise :class:`CheckpointError`. None when every file was skipped."""
    for p in paths:
        try:
            return p, read_checkpoint(p)
        except CheckpointError as e:
            if e.kind != "corrupt":
                raise
            print(f"warning: skipping {e}", file=sys.stderr)
    return None


def load_checkpoint(path: str) -> dict:
    """:func:`read_checkpoint` for a command: a file that cannot be used is a one-line :class:`UserError`."""
    try:
        return read_checkpoint(path)
    except CheckpointError as e:
        raise UserError(str(e)) from None


def check_state_dict(path: str, name: str, saved: dict, model) -> None:
    """Raise a :class:`UserError` naming the first mismatching parameters between ``saved`` (the ``name``
    state dict of checkpoint ``path``) and ``model``."""
    own = model.state_dict()
    missing = [k for k in own if k not in saved]
    extra = [k for k in saved if k not in own]
    shape = [f"{k}: {tuple(getattr(saved[k], 'shape', ()))} vs {tuple(v.shape)}" for k, v in own.items()
             if k in saved and tuple(getattr(saved[k], "shape", (-1,))) != tuple(v.shape)]
    if missing or extra or shape:
        what = []
        if missing:
            what.append(f"missing {', '.join(missing[:3])}{'...' if len(missing) > 3 else ''}")
        if extra:
            what.append(f"unexpected {', '.join(extra[:3])}{'...' if len(extra) > 3 else ''}")
        if shape:
            what.append(f"shape {'; '.join(shape[:2])}")
        raise UserError(f"checkpoint '{path}' is incompatible with this {name} ({' | '.join(what)})")


# ---------------------------------------------------------------------------------------------------------------
# The checkpoint a command names
def resolve_checkpoint(path: str) -> str:
    """A checkpoint file, or the newest checkpoint inside a run folder."""
    if os.path.isdir(path):
        ckpts = glob.glob(os.path.join(path, CHECKPOINT_PATTERN))
        if not ckpts:
            raise UserError(f"no model_*.pt checkpoint in '{path}'")
        return max(ckpts, key=checkpoint_iteration)
    if not os.path.isfile(path):
        raise UserError(f"checkpoint '{path}' does not exist")
    return path


def find_checkpoint(checkpoint: str | None, log_root: str, task: str) -> tuple[str, dict]:
    """(path, checkpoint dict) of ``--checkpoint`` (a file, or the newest checkpoint of a run folder that loads)
    or, without it, of the newest loadable checkpoint of the newest run of ``task`` under ``log_root``.
    Truncated/corrupt checkpoints inside a folder are skipped with a one-line warning on stderr; a file named
    explicitly, or one holding pickled objects, is an error."""
    if checkpoint and not os.path.isdir(checkpoint):
        return resolve_checkpoint(checkpoint), load_checkpoint(checkpoint)
    if checkpoint:
        runs, where = [checkpoint], f"'{checkpoint}'"
    else:
        runs = sorted((d for d in glob.glob(os.path.join(log_root, task, "*")) if os.path.isdir(d)), reverse=True)
        where = os.path.join(log_root, task)
    seen = 0
    for run in runs:
        paths = list_checkpoints(run)
        seen += len(paths)
        try:
            found = newest_loadable(paths)
        except CheckpointError as e:
            raise UserError(str(e)) from None
        if found is not None:
            return found
    if seen:
        raise UserError(f"no loadable checkpoint under {where}: all {seen} model_*.pt files are corrupt or truncated")
    if checkpoint:
        raise UserError(f"no model_*.pt checkpoint in '{checkpoint}'")
    raise UserError(f"no checkpoint found under {where}; train first or pass --checkpoint")


def run_checkpoint(load_run: str | None, checkpoint: str | None, log_root: str, task: str) -> str | None:
    """Isaac Lab's ``--load_run RUN [--checkpoint NAME]`` as the ``--checkpoint`` path :func:`find_checkpoint`
    takes; without ``load_run``, ``checkpoint`` unchanged (today's file-or-folder path, or None).

    RUN names a run folder under ``<log_root>/<task>/``: that folder if it exists, else, as Isaac Lab reads it,
    a regular expression matched at the start of the folder names, the last of the matches in sorted order (the
    newest, the names starting with their timestamp). NAME is a checkpoint file name in that run: the file if it
    exists, else a regular expression matched at the start of the run's ``*.pt`` names, the highest iteration
    of the matches. Without NAME the run folder itself (its newest loadable checkpoint). A RUN or NAME that is a
    path, or that matches nothing, is a :class:`UserError`."""
    if load_run is None:
        return checkpoint
    root = os.path.join(log_root, task)
    if not load_run or "/" in load_run or os.sep in load_run or load_run in (".", ".."):
        raise UserError(f"--load_run '{load_run}' must be the name of a run folder under {root}, not a path "
                        f"(pass a path with --checkpoint instead)")
    run = os.path.join(root, load_run)
    if not os.path.isdir(run):
        runs = sorted(d for d in (os.listdir(root) if os.path.isdir(root) else [])
                      if os.path.isdir(os.path.join(root, d)) and _matches(load_run, d))
        if not runs:
            raise UserError(f"--load_run '{load_run}': no run folder of that name under {root}")
        run = os.path.join(root, runs[-1])
    if checkpoint is None:
        return run
    if "/" in checkpoint or os.sep in checkpoint:
        raise UserError(f"with --load_run, --checkpoint is a checkpoint file name in the run folder (such as "
                        f"model_10.pt), got the path '{checkpoint}'")
    path = os.path.join(run, checkpoint)
    if os.path.isfile(path):
        return path
    names = [f for f in os.listdir(run) if f.endswith(".pt") and os.path.isfile(os.path.join(run, f))]
    found = [f for f in names if _matches(checkpoint, f)]
    if not found:
        held = ", ".join(sorted(names, key=lambda f: -checkpoint_iteration(f))[:5]) or "no .pt files"
        raise UserError(f"--checkpoint '{checkpoint}': no such checkpoint in run folder {run} (it holds {held})")
    return os.path.join(run, max(found, key=checkpoint_iteration))


def _matches(pattern: str, name: str) -> bool:
    """``re.match(pattern, name)``; a pattern that is no regular expression matches nothing."""
    try:
        return re.match(pattern, name) is not None
    except re.error:
        return False


def run_config_of(checkpoint: str) -> dict | None:
    """The ``config.json`` saved beside a checkpoint, if any."""
    cfg_path = os.path.join(os.path.dirname(os.path.abspath(checkpoint)), "config.json")
    if os.path.isfile(cfg_path):
        with open(cfg_path) as f:
            return json.load(f)
    return None


# ---------------------------------------------------------------------------------------------------------------
# The env's curriculum in a checkpoint
def curriculum_state(env) -> dict:
    """The env's curriculum in weights-only-loadable form: the global step counter (drives the obstacle-density
    ramp through ``env.learning_iteration``), the env steps per learning iteration it is counted in, and each
    env's terrain row ``[N]`` (int64, CPU)."""
    return {
        "common_step_counter": int(env.common_step_counter),
        "steps_per_iteration": int(env.cfg.steps_per_iteration),
        "tile_row": env.tile_row.detach().to("cpu", copy=True),
    }


def restore_curriculum(env, state: dict) -> None:
    """Put a saved curriculum back into ``env`` and restart every episode so it takes effect at once (spawn rows,
    obstacle density). The step counter is rescaled when the steps per iteration changed (the ramp is defined in
    learning iterations); a different number of envs takes the saved rows cyclically; rows are clamped to this
    terrain."""
    import torch

    counter = int(state["common_step_counter"])
    saved_steps = int(state.get("steps_per_iteration", env.cfg.steps_per_iteration))
    env.common_step_counter = counter * max(1, env.cfg.steps_per_iteration) // max(1, saved_steps)
    rows = state.get("tile_row")
    if rows is not None and rows.numel() > 0 and not env.terrain.flat:
        rows = rows.to(env.device, torch.long).reshape(-1)
        idx = torch.arange(env.num_envs, device=env.device) % rows.numel()
        env.tile_row = rows[idx].clamp(0, env.terrain.num_rows - 1)
    # Episode lengths are 0 here, so the terrain curriculum does not promote or demote anyone on this restart;
    # the obstacle density follows the restored ramp.
    env.restart_all_episodes()
