"""Task registry. A task is registered by its own package under ``tasks/``; the library never imports one.

    register_task("thin_obstacle", make_env_cfg=make_env_cfg)  # make_train_cfg: TrainCfg by default

``make_env_cfg(play: bool) -> EnvCfg`` and ``make_train_cfg() -> TrainCfg`` are factories, so every call
returns fresh, independently editable configs. ``play=True`` is what play, snapshot, evaluate and export build;
training builds ``play=False``.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class TaskSpec:
    name: str
    """Registry name (the ``--task`` flag)."""
    make_env_cfg: Callable[..., object]
    """``make_env_cfg(play: bool = False) -> EnvCfg``."""
    make_train_cfg: Callable[[], object]
    """``make_train_cfg() -> TrainCfg`` (``TrainCfg`` itself unless the task gave one)."""
    description: str = ""
    """One line, listed with the registered tasks in the unknown-task error."""


_TASKS: dict[str, TaskSpec] = {}


def register_task(name: str, *, make_env_cfg, make_train_cfg=None, description: str = "") -> None:
    """Register a task; a name can only be registered once. Without ``make_train_cfg`` the task trains with the
    default ``TrainCfg()``."""
    if name in _TASKS:
        raise ValueError(f"task '{name}' is already registered")
    if make_train_cfg is None:
        from .train_cfg import TrainCfg

        make_train_cfg = TrainCfg
    _TASKS[name] = TaskSpec(name, make_env_cfg, make_train_cfg, description)


def _discover() -> None:
    # Importing the top-level ``tasks`` package imports every task folder, which registers itself.
    package = importlib.import_module("tasks")
    getattr(package, "discover", lambda: None)()


def list_tasks() -> list[str]:
    """Sorted names of all registered tasks."""
    _discover()
    return sorted(_TASKS)


def get_task(name: str) -> TaskSpec:
    """Spec of task ``name``; ``KeyError`` with the list of registered tasks otherwise."""
    _discover()
    if name not in _TASKS:
        listed = ", ".join(f"{n} ({t.description})" if t.description else n for n, t in sorted(_TASKS.items()))
        raise KeyError(f"unknown task '{name}'; registered tasks: {listed}")
    return _TASKS[name]
