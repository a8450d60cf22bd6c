"""Shared command-line plumbing of the scripts: flags, config overrides, run folders, checkpoints, errors.

Every user error raises :class:`UserError`; :func:`run_main` prints it as one line and exits with code 2.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import glob
import json
import os
import re
import sys
import time
from collections.abc import Callable
from typing import Any


class UserError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""


class TrainingError(Exception):
    """Training had to stop (non-finite policy, out of GPU memory): printed as one line, exit code 3. The
    checkpoints written so far are left as they were."""


def run_main(main: Callable[[], Any]) -> None:
    try:
        main()
    except UserError as e:
        print(f"error: {_one_line(e)}", file=sys.stderr)
        sys.exit(2)
    except TrainingError as e:
        print(f"error: {_one_line(e)}", file=sys.stderr)
        sys.exit(3)
    except KeyboardInterrupt:
        sys.exit(130)


def _one_line(e: Exception) -> str:
    return " ".join(str(e).split())


def _int_at_least(text: str, lo: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a {what} integer, got '{text}'") from None
    if value < lo:
        raise argparse.ArgumentTypeError(f"expected a {what} integer, got {value}")
    return value


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1."""
    return _int_at_least(text, 1, "positive")


def non_negative_int(text: str) -> int:
    """argparse type: an integer >= 0."""
    return _int_at_least(text, 0, "non-negative")


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's default prints usage first)
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)

    def parse_known_args(self, args=None, namespace=None):
        ns, rest = super().parse_known_args(args, namespace)
        if hasattr(ns, "verbose"):
            configure_warp_logging(ns.verbose)  # before anything initialises Warp
        return ns, rest


def make_parser(description: str) -> argparse.ArgumentParser:
    p = _Parser(description=description)
    p.add_argument("--task", default="thin_obstacle", help="registered task name")
    p.add_argument("--num_envs", type=positive_int, default=None, help="number of parallel envs")
    p.add_argument("--seed", type=int, default=None, help="random seed")
    p.add_argument("--device", default=None, help="cuda, cuda:N or cpu (default: cuda if available)")
    p.add_argument(
        "--set", nargs="*", action="extend", default=[], metavar="PATH=VALUE",
        help="override any config field, e.g. env.obstacles.num_obstacles=16 train.ppo.learning_rate=1e-4 "
             "(repeatable: every --set adds to the list)",
    )
    p.add_argument("--verbose", action="store_true",
                   help="print Warp's start-up banner and one line per kernel module it compiles or loads")
    p.add_argument("--headless", action="store_true",
                   help="accepted for Isaac Lab command lines and ignored: loco_warp never opens a window")
    return p


# ---------------------------------------------------------------------------------------------------------------
# Warp's console output
_MODULE_LOAD = re.compile(r"\s*Module .* load on device .* took ([0-9.]+) ms\s*\((compiled|cached)\)")


class WarpLog:
    """A Warp logger (``wp.set_logger``) that counts the kernel modules Warp compiles or loads from its cache and
    passes Warp's info/debug lines on only when ``verbose``; warnings and errors always pass.

    Counts come from the line Warp logs per module load (``Module <name> ... took <ms> ms (compiled|cached)``).
    ``compiled``, ``cached``: modules so far; ``compile_ms``: time spent loading the compiled ones [ms].
    """

    def __init__(self, inner, verbose: bool):
        self.inner, self.verbose = inner, verbose
        self.compiled = self.cached = 0
        self.compile_ms = 0.0
        self._announced = False

    def debug(self, message: str) -> None:
        if self.verbose:
            self.inner.debug(message)

    def info(self, message: str) -> None:
        m = _MODULE_LOAD.match(message)
        if m:
            if m.group(2) == "compiled":
                self.compiled += 1
                self.compile_ms += float(m.group(1))
                if not self._announced and not self.verbose:
                    self._announced = True
                    print("compiling Warp kernels (first use of this code on this machine; later runs load them "
                          "from the kernel cache)...", flush=True)
            else:
                self.cached += 1
        if self.verbose:
            self.inner.info(message)

    def warning(self, message: str, category=None, stacklevel: int = 1) -> None:
        self.inner.warning(message, category, stacklevel=stacklevel + 1)

    def error(self, message: str) -> None:
        self.inner.error(message)


_WARP_LOG: WarpLog | None = None


def configure_warp_logging(verbose: bool = False) -> WarpLog | None:
    """Quiet Warp's console (no banner, no per-module load lines) unless ``verbose``, and count the modules it
    compiles (:class:`WarpLog`). Call before Warp initialises; calling again only changes ``verbose``. Returns the
    logger, or None for a Warp without ``wp.set_logger`` (there only ``wp.config.quiet`` is set)."""
    global _WARP_LOG
    import warp as wp

    if _WARP_LOG is not None:
        _WARP_LOG.verbose = verbose
        return _WARP_LOG
    if not hasattr(wp, "set_logger"):  # older Warp: one switch, nothing to count
        wp.config.quiet = not verbose
        return None
    wp.config.log_level = min(wp.config.log_level, wp.LOG_INFO)  # module-load lines are info-level
    _WARP_LOG = WarpLog(wp.get_logger(), verbose)
    wp.set_logger(_WARP_LOG)
    return _WARP_LOG


def warp_compile_report(since: tuple[int, float] = (0, 0.0)) -> str | None:
    """"compiled N Warp modules in X s" for the modules compiled after ``since`` (a :func:`warp_compile_count`),
    or None when none was (all came from the cache) or Warp's logging is not configured."""
    if _WARP_LOG is None or _WARP_LOG.compiled <= since[0]:
        return None
    n, ms = _WARP_LOG.compiled - since[0], _WARP_LOG.compile_ms - since[1]
    return f"compiled {n} Warp module{'s' if n != 1 else ''} in {ms / 1000:.1f} s (cached for later runs)"


def warp_compile_count() -> tuple[int, float]:
    """(modules compiled so far, their load time [ms]), the ``since`` of :func:`warp_compile_report`."""
    return (0, 0.0) if _WARP_LOG is None else (_WARP_LOG.compiled, _WARP_LOG.compile_ms)


def get_task_or_fail(name: str):
    from loco_warp.registry import get_task

    try:
        return get_task(name)
    except KeyError as e:
        raise UserError(e.args[0]) from None


def apply_override(root: dict[str, Any], assignment: str) -> None:
    """Set ``env.a.b=value`` / ``train.a=value`` on the config objects in ``root`` (values parsed as Python)."""
    if "=" not in assignment:
        raise UserError(f"override '{assignment}' is not of the form path=value")
    path, text = assignment.split("=", 1)
    parts = path.split(".")
    if parts[0] not in root or len(parts) < 2:
        raise UserError(f"override path '{path}' must start with one of: {', '.join(root)}")
    obj = root[parts[0]]
    for name in parts[1:-1]:
        obj = obj.get(name) if isinstance(obj, dict) else getattr(obj, name, None)
        if obj is None:
            raise UserError(f"unknown config field '{path}'")
    leaf = parts[-1]
    if isinstance(obj, dict):
        current = obj.get(leaf)
    elif dataclasses.is_dataclass(obj) and leaf in {f.name for f in dataclasses.fields(obj)}:
        current = getattr(obj, leaf)
    else:
        raise UserError(f"unknown config field '{path}'")
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        value = text
    if isinstance(current, bool) and not isinstance(value, bool):
        raise UserError(f"'{path}' expects True or False, got '{text}'")
    if isinstance(current, (int, float)) and not isinstance(current, bool) and not isinstance(value, (int, float)):
        raise UserError(f"'{path}' expects a number, got '{text}'")
    if isinstance(current, tuple) and isinstance(value, list):
        value = tuple(value)
    if isinstance(obj, dict):
        obj[leaf] = value
    else:
        setattr(obj, leaf, value)


def new_run_dir(log_root: str | None, task: str, run_name: str | None, explicit: str | None) -> str:
    """A fresh run folder; never reuses one that already holds checkpoints."""
    if explicit:
        if os.path.isdir(explicit) and glob.glob(os.path.join(explicit, "model_*.pt")):
            raise UserError(f"log dir '{explicit}' already holds checkpoints; pick another --log_dir")
        os.makedirs(explicit, exist_ok=True)
        return explicit
    stamp = time.strftime("%Y-%m-%d_%H-%M-%S")
    name = stamp + (f"_{run_name}" if run_name else "")
    path = os.path.join(log_root or "logs", task, name)
    i = 1
    while os.path.exists(path):
        path = os.path.join(log_root or "logs", task, f"{name}_{i}")
        i += 1
    os.makedirs(path)
    return path


def _iteration(path: str) -> int:
    from .checkpoints import checkpoint_iteration

    return checkpoint_iteration(path)


def resolve_checkpoint(path: str) -> str:
    """A checkpoint file, or the newest checkpoint inside a run folder."""
    if os.path.isdir(path):
        ckpts = glob.glob(os.path.join(path, "model_*.pt"))
        if not ckpts:
            raise UserError(f"no model_*.pt checkpoint in '{path}'")
        return max(ckpts, key=_iteration)
    if not os.path.isfile(path):
        raise UserError(f"checkpoint '{path}' does not exist")
    return path


def load_checkpoint(path: str) -> dict:
    """Load a checkpoint dict with ``weights_only=True`` (pickled code never runs), with a one-line error when
    the file is truncated, corrupt, holds pickled objects or is not an rsl-rl checkpoint."""
    from .checkpoints import CheckpointError, read_checkpoint

    try:
        return read_checkpoint(path)
    except CheckpointError as e:
        raise UserError(str(e)) from None


def find_checkpoint(checkpoint: str | None, log_root: str, task: str) -> tuple[str, dict]:
    """(path, checkpoint dict) of ``--checkpoint`` (a file, or the newest checkpoint of a run folder that loads)
    or, without it, of the newest loadable checkpoint of the newest run of ``task`` under ``log_root``.
    Truncated/corrupt checkpoints inside a folder are skipped with a one-line warning on stderr; a file named
    explicitly, or one holding pickled objects, is an error."""
    from .checkpoints import CheckpointError, list_checkpoints, newest_loadable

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
        held = ", ".join(sorted(names, key=lambda f: -_iteration(f))[:5]) or "no .pt files"
        raise UserError(f"--checkpoint '{checkpoint}': no such checkpoint in run folder {run} (it holds {held})")
    return os.path.join(run, max(found, key=_iteration))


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


def check_state_dict(path: str, name: str, saved: dict, model) -> None:
    """Raise a UserError naming the first mismatching parameters between ``saved`` and ``model``."""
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
