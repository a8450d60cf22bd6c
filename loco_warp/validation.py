"""Validation of the resolved configs, before anything is built: types, finite numbers, ranges, choices.

:func:`validate_configs` runs at the end of :func:`loco_warp.runner.build_configs`, after the task factories and
every ``--set`` override, so a bad value fails at once with a one-line
:class:`loco_warp.errors.UserError` that names the field as ``--set`` spells it and the value.

The dataclass tree is walked generically: every field's value must match its annotation
(``typing.get_type_hints``: ``int``, ``float``, ``bool``, ``str``, ``X | None``, ``tuple[...]``, ``dict[...]``,
callables, nested configs), every float (also inside tuples) must be finite, and every ``tuple[float, float]``
is a ``(lo, hi)`` range with ``lo <= hi``. Field-specific limits that no annotation can express live in the small
table :data:`CONSTRAINTS` (applied to scalars and to each element of tuples), cross-field rules in
:func:`_check_cross` (env) and :func:`_check_model` (``train.model``). New fields are type-checked with no edit
here.
"""

from __future__ import annotations

import collections.abc
import dataclasses
import functools
import math
import re
import types
import typing
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from .config import (
    ActionCfg,
    CameraCfg,
    DomainRandCfg,
    EnvCfg,
    FaultCfg,
    ObservationGroup,
    ObstacleCfg,
    SimCfg,
    TerminationCfg,
    TerrainCfg,
)
from .errors import UserError
from .train_cfg import LOGGERS, SCAN_IMPLS, ExperimentalScanCfg, ModelCfg, PPOCfg, ScanCfg, TrainCfg


@dataclass(frozen=True)
class Bound:
    """Closed or open interval a number must lie in; None = unbounded on that side."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def holds(self, v: float) -> bool:
        if self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo):
            return False
        return not (self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi))

    def __str__(self) -> str:
        if self.hi is None:
            return f"{'>' if self.lo_open else '>='} {self.lo:g}"
        if self.lo is None:
            return f"{'<' if self.hi_open else '<='} {self.hi:g}"
        return f"in {'(' if self.lo_open else '['}{self.lo:g}, {self.hi:g}{')' if self.hi_open else ']'}"


@dataclass(frozen=True)
class OneOf:
    """The value must be one of the names returned by ``names()`` (called lazily; None = not checked)."""

    names: Callable[[], Iterable[str] | None]


POSITIVE = Bound(0.0, lo_open=True)
NON_NEGATIVE = Bound(0.0)
AT_LEAST_ONE = Bound(1)
FIELD_OF_VIEW = Bound(0.0, 180.0, lo_open=True, hi_open=True)
UNIT = Bound(0.0, 1.0)
UNIT_OPEN_LO = Bound(0.0, 1.0, lo_open=True)
FLOAT32_MAX = 3.4028234663852886e38
"""Largest float32: every float of the configs ends up in float32 tensors (simulation, PPO), so a larger one is
refused (``--set train.ppo.clip_param=1e300`` crashed the first update with an overflow error)."""
NOISE_STD = Bound(1e-3, 10.0)
"""The actor's action std range (``TanhGaussianDistribution(std_range=(1e-3, 10))`` clamps to it): an initial std
outside it is clamped anyway, and one that underflows float32 made the noise ceiling divide by zero."""


def _policies():
    from .models import POLICIES

    return POLICIES


def _reward_presets():
    from . import mdp

    return getattr(mdp, "REWARD_PRESETS", None)


def _proprio_sets():
    from . import observations

    return getattr(observations, "PROPRIO_SETS", None)


def _action_spaces():
    from .actions import SPACES

    return SPACES


def _fault_kinds():
    from .faults import KINDS

    return KINDS


def _token_counts():
    from .models import DepthTokenizer

    return tuple(sorted(DepthTokenizer.GRIDS))


def _activations():
    from .models.actor_critic import ACTIVATIONS

    return tuple(ACTIVATIONS)


def _reductions():
    from .models.scan import REDUCTIONS

    return REDUCTIONS


def _state_splits():
    from .models.scan import STATE_SPLITS

    return STATE_SPLITS


CONSTRAINTS: dict[type, dict[str, Bound | OneOf]] = {
    SimCfg: {"dt": POSITIVE, "substeps": AT_LEAST_ONE, "iterations": AT_LEAST_ONE, "ls_iterations": AT_LEAST_ONE,
             "nconmax": AT_LEAST_ONE, "njmax": AT_LEAST_ONE},
    CameraCfg: {"width": AT_LEAST_ONE, "height": AT_LEAST_ONE, "max_range": POSITIVE, "stack": AT_LEAST_ONE,
                "salt_min": NON_NEGATIVE, "salt_max": NON_NEGATIVE, "min_range": NON_NEGATIVE,
                "encoding": OneOf(lambda: ("linear", "log_sqrt")), "vfov_deg": FIELD_OF_VIEW,
                "hfov_deg": FIELD_OF_VIEW, "render_order": OneOf(lambda: ("pixel", "view", "tiled")),
                "ray_range": POSITIVE},
    DomainRandCfg: {"kp": NON_NEGATIVE, "kd": NON_NEGATIVE, "inertia_scale": POSITIVE, "friction": NON_NEGATIVE,
                    "mass_scale": POSITIVE, "motor_friction": NON_NEGATIVE, "motor_strength": POSITIVE,
                    "latency": NON_NEGATIVE, "inertial_interval": AT_LEAST_ONE},
    ObstacleCfg: {"num_obstacles": NON_NEGATIVE, "thickness": POSITIVE, "wall_length": POSITIVE, "height": POSITIVE,
                  "pole_fraction": UNIT, "yaw_range": NON_NEGATIVE, "density": UNIT,
                  "density_ramp_iterations": NON_NEGATIVE, "speed": NON_NEGATIVE, "clear_radius": NON_NEGATIVE,
                  "contact_timeconst": POSITIVE, "contact_dampratio": POSITIVE, "friction": POSITIVE},
    TerrainCfg: {"num_rows": AT_LEAST_ONE, "num_cols": AT_LEAST_ONE, "tile_length": POSITIVE, "tile_width": POSITIVE,
                 "cell_size": POSITIVE, "max_height": NON_NEGATIVE, "seed": NON_NEGATIVE, "init_max_row": NON_NEGATIVE},
    TerminationCfg: {"max_tilt": POSITIVE, "trunk_contact_force": NON_NEGATIVE, "stuck_steps": AT_LEAST_ONE,
                     "stuck_distance": NON_NEGATIVE, "collision_force": NON_NEGATIVE},
    ObservationGroup: {"history_length": AT_LEAST_ONE},
    FaultCfg: {"state_fraction": UNIT, "depth_fraction": UNIT, "overflow_fraction": UNIT,
               "overflow_envs": NON_NEGATIVE, "kind": OneOf(_fault_kinds), "huge_value": POSITIVE,
               "depth_pixels": AT_LEAST_ONE},
    ActionCfg: {"space": OneOf(_action_spaces), "half_range": NON_NEGATIVE},
    EnvCfg: {"num_envs": AT_LEAST_ONE, "episode_length": AT_LEAST_ONE, "steps_per_iteration": AT_LEAST_ONE,
             "spawn_yaw_range": NON_NEGATIVE, "init_joint_noise": NON_NEGATIVE, "spawn_xy_range": NON_NEGATIVE,
             "spawn_footprint": NON_NEGATIVE,
             "reward_preset": OneOf(_reward_presets), "proprio": OneOf(_proprio_sets)},
    PPOCfg: {"gamma": UNIT_OPEN_LO, "lam": UNIT_OPEN_LO, "clip_param": POSITIVE, "entropy_coef": NON_NEGATIVE,
             "learning_rate": POSITIVE, "num_learning_epochs": AT_LEAST_ONE, "mini_batch_size": AT_LEAST_ONE,
             "min_mini_batches": AT_LEAST_ONE, "value_loss_coef": NON_NEGATIVE, "max_grad_norm": POSITIVE,
             "schedule": OneOf(lambda: ("fixed", "adaptive")), "desired_kl": POSITIVE,
             "max_learning_rate": UNIT_OPEN_LO, "min_learning_rate": POSITIVE, "noise_std_final": NON_NEGATIVE,
             "noise_std_iterations": AT_LEAST_ONE},
    ModelCfg: {"d_model": AT_LEAST_ONE, "num_tokens": OneOf(_token_counts), "proprio_hidden": AT_LEAST_ONE,
               "head_hidden": AT_LEAST_ONE, "num_layers": AT_LEAST_ONE, "d_state": AT_LEAST_ONE,
               "d_conv": AT_LEAST_ONE, "expand": AT_LEAST_ONE, "num_heads": AT_LEAST_ONE,
               "activation": OneOf(_activations)},
    ScanCfg: {"impl": OneOf(lambda: SCAN_IMPLS), "block": Bound(1, 1024), "chunk": AT_LEAST_ONE},
    ExperimentalScanCfg: {"reduce": OneOf(_reductions), "state_split": OneOf(_state_splits),
                          "max_registers": Bound(32, 255)},
    TrainCfg: {"policy": OneOf(_policies), "logger": OneOf(lambda: LOGGERS), "num_steps_per_env": AT_LEAST_ONE,
               "max_iterations": AT_LEAST_ONE, "max_minutes": POSITIVE, "save_interval": AT_LEAST_ONE,
               "torch_memory_fraction": UNIT_OPEN_LO, "init_noise_std": NOISE_STD},
}
"""Per-class, per-field limits beyond the type: a :class:`Bound` for numbers (each element of a tuple) or a
:class:`OneOf` for names. Entries for fields a class does not have are ignored (tests keep the table current)."""


def validate_configs(env_cfg: EnvCfg, train_cfg: TrainCfg) -> None:
    """Raise :class:`UserError` (one line: field path and value) for the first invalid field of either config."""
    deferred: list[tuple[str, Any, OneOf]] = []
    _walk(train_cfg, "train", deferred)  # first: env.steps_per_iteration is copied from train.num_steps_per_env
    _walk(env_cfg, "env", deferred)
    _check_cross(env_cfg)
    ppo = train_cfg.ppo
    if not ppo.min_learning_rate <= ppo.learning_rate <= ppo.max_learning_rate:
        raise UserError(f"train.ppo.learning_rate must lie in [min_learning_rate, max_learning_rate] = "
                        f"[{ppo.min_learning_rate}, {ppo.max_learning_rate}], got {ppo.learning_rate}")
    # Last, as they may import the model code (seconds): every cheaper error is reported before.
    _check_choices(deferred)
    _check_model(train_cfg)


def validate_model(train_cfg: TrainCfg) -> None:
    """:func:`validate_configs` for ``train.model`` alone (with ``train.policy``): a model config read from a saved
    run. Raises :class:`UserError` (one line) for the first invalid field."""
    deferred: list[tuple[str, Any, OneOf]] = []
    _walk(train_cfg.model, "train.model", deferred)
    _check_choices(deferred)
    _check_model(train_cfg)


# ----------------------------------------------------------------------------------------------
def _show(value: Any) -> str:
    text = repr(value).replace("\n", " ")
    return text if len(text) <= 80 else text[:77] + "..."


def _type_name(hint: Any) -> str:
    if isinstance(hint, type):
        return hint.__name__
    return re.sub(r"\b(?:[A-Za-z_][A-Za-z0-9_]*\.)+(?=[A-Za-z_])", "", str(hint))  # drop module prefixes


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # an annotation that does not resolve is not checked (never blocks a run)
        return {}


def _conforms(value: Any, hint: Any) -> bool:
    """Whether ``value`` matches the annotation ``hint`` (annotations it does not know are accepted)."""
    if hint is Any:
        return True
    if hint is type(None):
        return value is None
    if hint is bool:
        return isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_conforms(value, a) for a in args)
    if origin is typing.Literal:
        return value in args
    if origin is tuple:
        if not isinstance(value, tuple):
            return False
        if len(args) == 2 and args[1] is Ellipsis:
            return all(_conforms(v, args[0]) for v in value)
        return not args or (len(value) == len(args) and all(_conforms(v, a) for v, a in zip(value, args, strict=True)))
    if origin in (list, collections.abc.Sequence):
        kinds = (list, tuple) if origin is collections.abc.Sequence else list
        return isinstance(value, kinds) and (not args or all(_conforms(v, args[0]) for v in value))
    if origin in (dict, collections.abc.Mapping):
        return isinstance(value, dict) and (not args or all(
            _conforms(k, args[0]) and _conforms(v, args[1]) for k, v in value.items()))
    if origin is collections.abc.Callable or hint is collections.abc.Callable:
        return callable(value)
    if isinstance(hint, type):
        return isinstance(value, hint)
    return True


def _numbers(value: Any) -> list[float]:
    """The numbers of a scalar or of a (nested) tuple/list, bools excluded."""
    if isinstance(value, bool):
        return []
    if isinstance(value, (int, float)):
        return [value]
    if isinstance(value, (tuple, list)):
        return [x for v in value for x in _numbers(v)]
    return []


def _is_range(hint: Any) -> bool:
    return typing.get_origin(hint) is tuple and typing.get_args(hint) == (float, float)


def _constraint(cls: type, name: str) -> Bound | OneOf | None:
    for base in cls.__mro__:
        c = CONSTRAINTS.get(base, {}).get(name)
        if c is not None:
            return c
    return None


def _check_items(value: Any, hint: Any, where: str) -> None:
    """For a dict that does not match ``dict[K, V]``: raise naming the first entry that does not."""
    if typing.get_origin(hint) in (dict, collections.abc.Mapping) and isinstance(value, dict):
        args = typing.get_args(hint)
        for k, v in value.items():
            if args and not _conforms(v, args[1]):
                raise UserError(f"{where}.{k} expects {_type_name(args[1])}, got {_show(v)} ({type(v).__name__})")


def _walk(obj: Any, path: str, deferred: list) -> None:
    hints = _hints(type(obj))
    for f in dataclasses.fields(obj):
        value, where, hint = getattr(obj, f.name), f"{path}.{f.name}", hints.get(f.name, Any)
        if not _conforms(value, hint):
            _check_items(value, hint, where)  # names the offending entry of a dict where it can
            raise UserError(f"{where} expects {_type_name(hint)}, got {_show(value)} ({type(value).__name__})")
        for x in _numbers(value):
            if isinstance(x, float) and not math.isfinite(x):
                raise UserError(f"{where} must be a finite number, got {_show(value)}")
            if isinstance(x, float) and abs(x) > FLOAT32_MAX:
                raise UserError(f"{where} must fit float32 (magnitude <= {FLOAT32_MAX:.4g}), got {_show(value)}")
        if _is_range(hint) and value[0] > value[1]:
            raise UserError(f"{where} is a (lo, hi) range and needs lo <= hi, got {_show(value)}")
        c = _constraint(type(obj), f.name)
        if isinstance(c, Bound):
            if not all(c.holds(x) for x in _numbers(value)):
                raise UserError(f"{where} must be {c}, got {_show(value)}")
        elif isinstance(c, OneOf):
            deferred.append((where, value, c))
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            _walk(value, where, deferred)
        elif isinstance(value, dict):
            for k, v in value.items():
                if dataclasses.is_dataclass(v) and not isinstance(v, type):
                    _walk(v, f"{where}.{k}", deferred)


def _check_cross(env: EnvCfg) -> None:
    """Rules that relate several fields."""
    cc = env.camera
    if cc.salt_min > cc.salt_max:
        raise UserError(f"env.camera.salt_min must be <= env.camera.salt_max ({cc.salt_max}), got {cc.salt_min}")
    if cc.min_range >= cc.max_range:
        raise UserError(f"env.camera.min_range must be < env.camera.max_range ({cc.max_range}), got {cc.min_range}")
    if cc.salt_max > cc.width * cc.height:
        raise UserError(f"env.camera.salt_max must be <= width * height ({cc.width * cc.height}), got {cc.salt_max}")
    if getattr(env, "cuda_graph_step", False) and env.sync_free_resets is False:
        raise UserError("env.cuda_graph_step needs the sync-free step: env.sync_free_resets must not be False "
                        "(evaluate.py and play.py step synced, without the graph)")
    faults = getattr(env, "faults", None)
    if faults is not None:
        bad = [i for i in faults.overflow_envs if i >= env.num_envs]
        if bad:
            raise UserError(f"env.faults.overflow_envs must be env ids < num_envs ({env.num_envs}), got {bad[0]}")


def _check_choices(deferred: list[tuple[str, Any, OneOf]]) -> None:
    for where, value, choice in deferred:
        names = choice.names()
        if names is not None and value not in names:
            raise UserError(f"{where} must be one of {', '.join(map(str, names))}; got {_show(value)}")


def _check_model(train: TrainCfg) -> None:
    """Rules of ``train.model`` that relate several fields or the policy (after the walk: the types hold)."""
    from .models import POLICIES
    from .models.scan import N_STATE

    m = train.model
    for name in ("proprio_hidden", "head_hidden"):
        if not getattr(m, name):
            raise UserError(f"train.model.{name} needs at least one hidden width, got ()")
    backbone = POLICIES.get(train.policy, {}).get("backbone")
    if backbone == "transformer" and m.d_model % m.num_heads:
        raise UserError(f"train.model.d_model must be a multiple of train.model.num_heads ({m.num_heads}) for "
                        f"--policy {train.policy}, got {m.d_model}")
    if m.state_reset_every < 0 or m.state_reset_every % train.num_steps_per_env:
        raise UserError(f"train.model.state_reset_every must be 0 or a multiple of train.num_steps_per_env "
                        f"({train.num_steps_per_env}): the state is dropped at the start of a rollout, got "
                        f"{m.state_reset_every}")
    if backbone == "mamba" and m.scan.impl == "fused" and m.d_state != N_STATE:
        raise UserError(f"train.model.scan.impl 'fused' needs train.model.d_state={N_STATE} (the width its kernels "
                        f"are compiled for), got {m.d_state}")
