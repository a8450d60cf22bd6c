"""Shared command-line plumbing of the scripts: flags, Warp's console, config overrides, run folders and output
files that are never overwritten.

Every user error raises :class:`~loco_warp.errors.UserError`; :func:`run_main` prints it as one line and exits
with code 2 (3 for a :class:`~loco_warp.errors.TrainingError`).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import glob
import json
import math
import os
import re
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

from .errors import TrainingError, UserError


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


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got '{text}'") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text}")
    return value


class Parser(argparse.ArgumentParser):
    """argparse's parser with one-line errors (exit code 2), which configures Warp's console from
    ``--verbose`` as soon as the flags are parsed."""

    def error(self, message):  # one line, exit 2 (argparse's default prints usage first)
        print(f"error: {message}", file=sys.stderr)
        sys.exit(2)

    def parse_known_args(self, args=None, namespace=None):
        ns, rest = super().parse_known_args(args, namespace)
        if hasattr(ns, "verbose"):
            configure_warp_logging(ns.verbose)  # before anything initialises Warp
        return ns, rest


def make_parser(description: str, several_tasks: str | None = None) -> argparse.ArgumentParser:
    """The flags every env-building script shares. With ``several_tasks`` (its help text) ``--task`` takes one
    or more names and defaults to None (the script picks)."""
    p = Parser(description=description)
    if several_tasks:
        p.add_argument("--task", nargs="+", default=None, help=several_tasks)
    else:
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


def unique_paths(out_dir: str, stem: str, exts: Sequence[str]) -> list[str]:
    """``out_dir/stem.ext`` for every ext, or ``stem_1``, ``stem_2``, ... so that none of them exists yet."""
    i = 0
    while True:
        name = stem if i == 0 else f"{stem}_{i}"
        paths = [os.path.join(out_dir, name + e) for e in exts]
        if not any(os.path.exists(p) for p in paths):
            return paths
        i += 1


def write_json(path: str, data: dict) -> None:
    """``data`` as indented JSON in a new file ``path`` (never over an existing one); numpy scalars and arrays
    are written as numbers and lists."""
    import numpy as np

    def default(o):
        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
        raise TypeError(type(o).__name__)

    with open(path, "x") as f:  # "x": never overwrite
        json.dump(data, f, indent=1, default=default)
