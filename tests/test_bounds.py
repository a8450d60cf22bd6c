"""Every bounded number of the train config at the ends of its allowed range: the value passes validation and a
1-iteration CPU training at 4 envs runs with it (or stops with the runner's one-line error where the value itself
makes the loss overflow); just outside the range it is refused with a one-line UserError before anything is
built. The ranges are read from loco_warp.validation.CONSTRAINTS, so a new bound is covered (or must be listed
here) without editing the cases by hand."""

from __future__ import annotations

import dataclasses
import inspect
import math
import sys
import typing
from argparse import Namespace

import pytest
import torch
from conftest import make_env

from loco_warp.errors import TrainingError, UserError
from loco_warp.runner import build_configs, make_runner
from loco_warp.train_cfg import ModelCfg, PPOCfg, TrainCfg
from loco_warp.validation import CONSTRAINTS, FLOAT32_MAX, NOISE_STD, Bound

TINY = sys.float_info.min
"""Lowest allowed value of a float bounded by '> 0': the smallest positive normal double (a denormal reads as 0
in a process whose CPU flushes denormals, as training's does)."""
BIG_INT = 10**30
"""Highest tried value of an integer without an upper bound whose size costs nothing (counts and sizes that are
only compared with others)."""
UNAFFORDABLE = {"train.num_steps_per_env", "train.max_iterations", "train.ppo.num_learning_epochs"}
"""Integers without an upper bound whose large values cost time or memory in proportion: only the lowest runs."""
HIGHEST = {"train.ppo.learning_rate": 1.0, "train.ppo.min_learning_rate": 1.0}
"""Where a cross-field rule sets the highest allowed value: min_learning_rate <= learning_rate <=
max_learning_rate <= 1."""
OVERFLOWS = {("train.ppo.entropy_coef", FLOAT32_MAX)}
"""Allowed values whose loss term overflows float32 (entropy_coef x entropy > FLOAT32_MAX): the run stops with
the runner's one-line non-finite error, checkpoints untouched."""
TINY_MODEL = {"d_model": 32, "proprio_hidden": (32,), "head_hidden": (32,), "num_tokens": 32}
FAST = {"train.num_steps_per_env": 2, "train.ppo.num_learning_epochs": 1, "train.ppo.min_mini_batches": 2}
"""Settings of every run unless it tests that field (a cheap update)."""


def _bounded_fields() -> list[tuple[str, type, Bound]]:
    out = []
    for cls, prefix in ((TrainCfg, "train"), (PPOCfg, "train.ppo")):
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            c = CONSTRAINTS[cls].get(f.name)
            if isinstance(c, Bound):
                out.append((f"{prefix}.{f.name}", hints[f.name], c))
    return out


def _ends(path: str, kind: type, b: Bound) -> list[tuple[str, float]]:
    """(which end, value) of the allowed range that a 1-iteration run can afford."""
    if b.lo is None:
        lo = None
    elif b.lo_open:
        lo = b.lo + 1 if kind is int else (TINY if b.lo == 0 else math.nextafter(b.lo, math.inf))
    else:
        lo = b.lo
    if path in HIGHEST:
        hi = HIGHEST[path]
    elif b.hi is not None:
        hi = b.hi if not b.hi_open else (b.hi - 1 if kind is int else math.nextafter(b.hi, -math.inf))
    elif kind is int:
        hi = None if path in UNAFFORDABLE else BIG_INT
    else:
        hi = FLOAT32_MAX
    return [(end, v) for end, v in (("lowest", lo), ("highest", hi)) if v is not None]


def _outside(kind: type, b: Bound, path: str) -> list[float]:
    """Values just outside the allowed range."""
    vals = []
    if b.lo is not None:
        vals.append(b.lo if b.lo_open else (b.lo - 1 if kind is int else b.lo - max(1e-9, abs(b.lo) * 1e-6)))
    hi = HIGHEST.get(path, b.hi)
    if hi is not None:
        vals.append(hi + 1 if kind is int else hi + max(1e-9, abs(hi) * 1e-6))
    elif kind is float:
        vals.append(1e39)  # beyond float32
    return vals


def _coupled(path: str, value) -> list[str]:
    """Assignments that keep the learning-rate rule (min <= rate <= max) true around ``path=value``."""
    lr = ("train.ppo.learning_rate", "train.ppo.min_learning_rate", "train.ppo.max_learning_rate")
    if path in lr:
        return [f"{p}={value!r}" for p in lr]
    return [f"{path}={value!r}"]


CASES = [pytest.param(path, value, id=f"{path.removeprefix('train.')}-{end}")
         for path, kind, b in _bounded_fields() for end, value in _ends(path, kind, b)]
REFUSED = [pytest.param(path, value, id=f"{path.removeprefix('train.')}={value!r}")
           for path, kind, b in _bounded_fields() for value in _outside(kind, b, path)]


@pytest.fixture(scope="module")
def bare_env():
    """4 envs, camera off (the depth group is still there, unrendered), short episodes."""
    return make_env("thin_walls", 4, episode_length=30, camera__enabled=False)


def _configs(policy: str, assignments: list[str]):
    return build_configs(Namespace(task="thin_walls", num_envs=4, device="cpu", policy=policy, max_iterations=1,
                                   set=[*assignments, "env.camera.enabled=False"]))


def _train_one_iteration(env, policy: str, assignments: list[str], log_dir=None, **train_fields):
    _, env_cfg, train_cfg = _configs(policy, assignments)
    train_cfg.model = ModelCfg(**TINY_MODEL)
    for k, v in train_fields.items():
        obj = train_cfg
        *parents, name = k.split(".")
        for p in parents:
            obj = getattr(obj, p)
        setattr(obj, name, v)
    env.cfg.steps_per_iteration = env_cfg.steps_per_iteration  # as make_env(env_cfg) would have it
    runner, _ = make_runner(env, train_cfg, log_dir=log_dir)
    runner.learn(1)
    assert runner.current_learning_iteration == 0
    for m in (runner.alg.actor, runner.alg.critic):
        assert all(bool(torch.isfinite(p).all()) for p in m.parameters())
    return runner


def test_every_bounded_train_field_has_a_case():
    paths = {p for p, _, _ in _bounded_fields()}
    assert {c.values[0] for c in CASES} == paths
    assert "train.num_steps_per_env" in paths and "train.ppo.gamma" in paths
    assert UNAFFORDABLE | set(HIGHEST) <= paths and {p for p, _ in OVERFLOWS} <= paths
    from loco_warp.models import TanhGaussianDistribution

    std_range = inspect.signature(TanhGaussianDistribution.__init__).parameters["std_range"].default
    assert (NOISE_STD.lo, NOISE_STD.hi) == tuple(std_range)  # init_noise_std's bound is the std the actor keeps


@pytest.mark.parametrize("path,value", CASES)
def test_train_field_at_the_end_of_its_range_trains_one_iteration(bare_env, path, value, tmp_path):
    assignments = [f"{p}={v!r}" for p, v in FAST.items() if p != path] + _coupled(path, value)
    log_dir = str(tmp_path) if path == "train.save_interval" else None  # it only acts when checkpoints are written
    # The rollout length is what the recurrent storage depends on: Mamba (shared trunk, packed rows)
    policy = "mamba" if path == "train.num_steps_per_env" else "proprio_mlp"
    if (path, value) in OVERFLOWS:
        with pytest.raises(TrainingError, match="non-finite") as e:
            _train_one_iteration(bare_env, policy, assignments)
        assert "\n" not in str(e.value)
        return
    _train_one_iteration(bare_env, policy, assignments, log_dir=log_dir)
    if log_dir:
        assert (tmp_path / "model_0.pt").exists()  # the last iteration is always saved


@pytest.mark.parametrize("shared_trunk,packed", [(False, True), (False, False), (True, False)])
def test_one_step_rollouts_train_a_recurrent_policy(bare_env, shared_trunk, packed):
    """num_steps_per_env=1: the first rollout runs before the model has a state, so none was stored; the update
    starts from zeros (separate recurrent critic, rsl-rl's padded trajectories too), and a second iteration from
    the stored state."""
    fast = [f"{p}={v!r}" for p, v in FAST.items() if p != "train.num_steps_per_env"]
    runner = _train_one_iteration(bare_env, "mamba", [*fast, "train.num_steps_per_env=1"], shared_trunk=shared_trunk,
                                  **{"ppo.packed_trajectories": packed})
    runner.learn(1)
    assert runner.current_learning_iteration == 1


@pytest.mark.parametrize("path,value", REFUSED)
def test_train_field_outside_its_range_is_refused_in_one_line(path, value):
    """Below the lowest or above the highest allowed value (beyond float32 where there is no upper bound). A
    learning rate above 1 is refused through max_learning_rate's bound (min <= rate <= max <= 1)."""
    with pytest.raises(UserError) as e:
        _configs("proprio_mlp", _coupled(path, value) if path in HIGHEST else [f"{path}={value!r}"])
    msg = str(e.value)
    assert "\n" not in msg and (path in msg if path not in HIGHEST else "learning_rate" in msg), msg
