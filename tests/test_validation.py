"""Bad config input: every --set path, type and value is checked by loco_warp.validation before the env is
built, with a one-line UserError naming the field and the value (exit code 2 from the scripts)."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import time
from argparse import Namespace

import pytest

from loco_warp.config import EnvCfg
from loco_warp.errors import UserError
from loco_warp.registry import list_tasks
from loco_warp.runner import build_configs
from loco_warp.train_cfg import TrainCfg
from loco_warp.validation import CONSTRAINTS, _hints, validate_configs

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def configs(*assignments, task="thin_walls", **flags):
    """build_configs with an argparse-like namespace (the attributes the scripts set)."""
    return build_configs(Namespace(task=task, set=list(assignments), **flags))


def fails(*assignments, **flags) -> str:
    with pytest.raises(UserError) as e:
        configs(*assignments, **flags)
    msg = str(e.value)
    assert "\n" not in msg, msg
    return msg


@pytest.mark.parametrize("task", list_tasks())
def test_default_configs_of_every_task_validate(task):
    for play in (False, True):
        build_configs(Namespace(task=task, set=[]), play=play)


def test_valid_edge_values_pass():
    configs("train.ppo.gamma=1.0", "train.ppo.lam=1", "env.obstacles.num_obstacles=0", "env.obstacles.density=(0, 1)",
            "env.sim.dt=1", "env.camera.salt_min=0", "env.camera.salt_max=0", "env.domain_rand.latency=(0.0, 0.0)",
            "env.faults.state_fraction=1.0", "env.faults.overflow_envs=(0, 63)", "train.model.d_model=64",
            "train.model.scan.experimental.max_registers=32", "train.model.scan.experimental.state_split=4",
            "train.model.proprio_hidden=[64]", "train.model.num_tokens=256", "train.model.scan.block=1024")


@pytest.mark.parametrize("assignment,needles", [
    ("env.no_such_field=3", ["env.no_such_field"]),                     # caught by cli.apply_override
    ("env.rewards.bogus=3", ["env.rewards.bogus", "RewardTerm", "3"]),  # a new dict entry of the wrong kind
    ("train.model.bogus=3", ["unknown config field 'train.model.bogus'"]),
    ("train.model.scan.experimental.bogus=3", ["unknown config field 'train.model.scan.experimental.bogus'"]),
    ("train.policy_kwargs.d_model=64", ["unknown config field 'train.policy_kwargs.d_model'"]),  # gone: train.model
    ("env.rewards.nosuch.weight=2", ["unknown config field 'env.rewards.nosuch.weight'"]),  # missing dict key
])
def test_unknown_fields(assignment, needles):
    msg = fails(assignment)
    assert all(n in msg for n in needles), msg


@pytest.mark.parametrize("assignment,needles", [
    ("env.camera.width=2.5", ["env.camera.width", "int", "2.5"]),
    ("env.num_envs=2.5", ["env.num_envs", "int", "2.5"]),
    ("env.task=3", ["env.task", "str", "3"]),
    ("env.sim=3", ["env.sim", "SimCfg", "3"]),
    ("env.obstacles.x_range=1.5", ["env.obstacles.x_range", "tuple[float, float]", "1.5"]),
    ("env.obstacles.x_range=(1, 2, 3)", ["env.obstacles.x_range", "(1, 2, 3)"]),
    ("env.domain_rand.kp=('a', 2.0)", ["env.domain_rand.kp", "'a'"]),
    ("env.terrain.generator=rugged", ["env.terrain.generator", "Callable", "'rugged'"]),
    ("env.camera.enabled=1", ["env.camera.enabled", "True or False"]),  # caught by cli.apply_override
    ("train.ppo.learning_rate=1e999", ["train.ppo.learning_rate", "finite", "inf"]),
    ("train.model.d_model=64.5", ["train.model.d_model", "int", "64.5"]),
    ("train.model.proprio_hidden=(32, 'a')", ["train.model.proprio_hidden", "tuple[int, ...]", "'a'"]),
    ("train.model.scan.experimental.max_registers='many'", ["train.model.scan.experimental.max_registers", "'many'"]),
    ("train.model.scan.experimental.fast_math=1", ["train.model.scan.experimental.fast_math", "True or False"]),
])
def test_wrong_types(assignment, needles):
    msg = fails(assignment)
    assert all(n in msg for n in needles), msg


@pytest.mark.parametrize("assignment,needles", [
    ("env.num_envs=0", ["env.num_envs", ">= 1", "0"]),
    ("env.sim.dt=-0.005", ["env.sim.dt", "> 0", "-0.005"]),
    ("env.sim.dt=0", ["env.sim.dt", "> 0"]),
    ("env.sim.substeps=0", ["env.sim.substeps", ">= 1"]),
    ("env.episode_length=0", ["env.episode_length", ">= 1"]),
    ("env.camera.width=0", ["env.camera.width", ">= 1", "0"]),
    ("env.camera.height=0", ["env.camera.height", ">= 1"]),
    ("env.obstacles.num_obstacles=-1", ["env.obstacles.num_obstacles", ">= 0", "-1"]),
    ("env.obstacles.density=(0.5, 1.5)", ["env.obstacles.density", "in [0, 1]", "1.5"]),
    ("env.obstacles.density=(0.9, 0.1)", ["env.obstacles.density", "lo <= hi", "(0.9, 0.1)"]),
    ("env.obstacles.thickness=(-0.03, 0.08)", ["env.obstacles.thickness", "> 0"]),
    ("env.domain_rand.kp=(90.0, 40.0)", ["env.domain_rand.kp", "lo <= hi"]),
    ("env.domain_rand.mass_scale=(0.0, 1.2)", ["env.domain_rand.mass_scale", "> 0"]),
    ("env.domain_rand.latency=(-0.01, 0.04)", ["env.domain_rand.latency", ">= 0"]),
    ("env.camera.salt_min=40", ["env.camera.salt_min", "salt_max", "40"]),
    ("env.camera.salt_min=-1", ["env.camera.salt_min", ">= 0", "-1"]),
    ("env.terrain.seed=-1", ["env.terrain.seed", ">= 0"]),
    ("train.ppo.learning_rate=0", ["train.ppo.learning_rate", "> 0"]),
    ("train.ppo.learning_rate=-1e-4", ["train.ppo.learning_rate", "> 0", "-0.0001"]),
    ("train.ppo.mini_batch_size=0", ["train.ppo.mini_batch_size", ">= 1"]),
    ("train.ppo.gamma=1.5", ["train.ppo.gamma", "in (0, 1]", "1.5"]),
    ("train.ppo.gamma=0", ["train.ppo.gamma", "in (0, 1]"]),
    ("train.ppo.lam=-0.1", ["train.ppo.lam", "in (0, 1]"]),
    ("train.ppo.clip_param=0", ["train.ppo.clip_param", "> 0"]),
    ("train.ppo.num_learning_epochs=0", ["train.ppo.num_learning_epochs", ">= 1"]),
    ("train.num_steps_per_env=0", ["train.num_steps_per_env", ">= 1"]),
    ("train.ppo.schedule='linear'", ["train.ppo.schedule", "fixed", "adaptive", "'linear'"]),
    ("train.policy='mamba2'", ["train.policy", "mamba", "'mamba2'"]),
    ("env.faults.state_fraction=1.5", ["env.faults.state_fraction", "in [0, 1]"]),
    ("env.faults.kind='zero'", ["env.faults.kind", "nan", "'zero'"]),
    ("env.actions.space=trot", ["env.actions.space", "joint, mirrored", "'trot'"]),
    ("env.actions.half_range=(0.05, -0.5, 0.5)", ["env.actions.half_range", ">= 0"]),
    ("env.faults.overflow_envs=(64,)", ["env.faults.overflow_envs", "num_envs (64)", "64"]),
    ("train.model.d_model=0", ["train.model.d_model", ">= 1", "0"]),
    ("train.model.num_tokens=48", ["train.model.num_tokens", "16, 32, 64, 256", "48"]),
    ("train.model.head_hidden=(0,)", ["train.model.head_hidden", ">= 1", "(0,)"]),
    ("train.model.proprio_hidden=()", ["train.model.proprio_hidden", "at least one", "()"]),
    ("train.model.activation=tanh", ["train.model.activation", "elu, relu", "'tanh'"]),
    ("train.model.scan.impl=fast", ["train.model.scan.impl", "auto", "fused", "'fast'"]),
    ("train.model.scan.block=2048", ["train.model.scan.block", "in [1, 1024]", "2048"]),
    ("train.model.scan.chunk=0", ["train.model.scan.chunk", ">= 1", "0"]),
    ("train.model.scan.experimental.reduce=warp", ["train.model.scan.experimental.reduce", "tile, shuffle", "'warp'"]),
    ("train.model.scan.experimental.state_split=3", ["train.model.scan.experimental.state_split", "1, 2, 4", "3"]),
    ("train.model.scan.experimental.max_registers=300",
     ["train.model.scan.experimental.max_registers", "in [32, 255]", "300"]),
])
def test_out_of_range_values(assignment, needles):
    msg = fails(assignment)
    assert all(n in msg for n in needles), msg


def test_the_graph_step_needs_the_sync_free_step():
    msg = fails("env.cuda_graph_step=True", "env.sync_free_resets=False")
    assert "env.cuda_graph_step" in msg and "sync_free_resets" in msg, msg
    configs("env.cuda_graph_step=True")  # sync_free_resets None: sync-free off the CPU, where the graph runs


def test_checks_run_after_every_flag_and_override():
    configs("env.faults.overflow_envs=(3,)", num_envs=4)
    msg = fails("env.faults.overflow_envs=(3,)", num_envs=2)  # --num_envs 2 makes env 3 unknown
    assert "num_envs (2)" in msg
    configs("env.camera.salt_min=40", "env.camera.salt_max=50")  # order of --set does not matter
    # Choices that import the model code are checked last, after every cheap check.
    assert "env.camera.width" in fails("train.policy='nope'", "env.camera.width=0")


def test_constraint_table_names_existing_fields():
    for cls, table in CONSTRAINTS.items():
        names = {f.name for f in dataclasses.fields(cls)}
        assert set(table) <= names, (cls.__name__, set(table) - names)


def _config_objects(obj, path):
    yield obj, path
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            yield from _config_objects(v, f"{path}.{f.name}")


def test_every_typed_field_is_checked():
    """The walk reaches every field of every nested config (also those added later): a value of no config type
    in any typed field is rejected, naming that field."""
    checked = 0
    for root in ("env", "train"):
        env_cfg, train_cfg = EnvCfg(), TrainCfg()
        for obj, path in list(_config_objects(env_cfg if root == "env" else train_cfg, root)):
            hints = _hints(type(obj))
            for f in dataclasses.fields(obj):
                if str(hints.get(f.name, "Any")).endswith("Any"):
                    continue
                old = getattr(obj, f.name)
                setattr(obj, f.name, object())
                with pytest.raises(UserError, match=f"^{path}.{f.name} "):
                    validate_configs(env_cfg, train_cfg)
                setattr(obj, f.name, old)
                checked += 1
    assert checked > 80


def run_train(*args, tmp_path):
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "train.py"), "--log_root", str(tmp_path),
                        "--device", "cpu", *args], capture_output=True, text=True, timeout=120, cwd=ROOT)
    return r, time.perf_counter() - t0


@pytest.mark.parametrize("assignment,needle", [
    ("env.sim.dt=-0.01", "env.sim.dt must be > 0, got -0.01"),
    ("env.obstacles.density=(0.9,0.1)", "env.obstacles.density is a (lo, hi) range"),
])
def test_train_script_fails_fast_with_one_line(assignment, needle, tmp_path):
    r, seconds = run_train("--set", assignment, tmp_path=tmp_path)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and needle in lines[0], r.stderr[-2000:]
    assert not os.listdir(tmp_path)  # failed before the run folder (made just before the env) existed
    assert seconds < 30, seconds  # imports only (~5-12 s on a loaded 2-core CPU); building the env takes longer


def test_repeated_set_flags_accumulate():
    from loco_warp.cli import make_parser

    args = make_parser("x").parse_args(["--set", "train.save_interval=5", "env.camera.enabled=False",
                                        "--set", "train.ppo.max_learning_rate=5e-4"])
    _, env_cfg, train_cfg = build_configs(args)
    assert train_cfg.save_interval == 5 and env_cfg.camera.enabled is False
    assert train_cfg.ppo.max_learning_rate == 5e-4


def test_warp_log_counts_compiled_modules_and_is_quiet_unless_verbose(capsys):
    from loco_warp.cli import WarpLog

    class Inner:
        def __init__(self):
            self.lines = []

        def debug(self, m):
            self.lines.append(m)

        info = error = debug

        def warning(self, m, category=None, stacklevel=1):
            self.lines.append(m)

    inner = Inner()
    log = WarpLog(inner, verbose=False)
    log.info("Warp 1.20.1 initialized:")
    log.info("Module a 1234567 load on device 'cpu' took 1500.00 ms  (compiled)")
    log.info("Module b load on device 'cuda:0' took 2.50 ms  (cached)")
    log.info("Module c 7654321 load on device 'cpu' took 500.00 ms  (compiled)")
    log.warning("careful")
    assert (log.compiled, log.cached, log.compile_ms) == (2, 1, 2000.0)
    assert inner.lines == ["careful"]  # info lines are swallowed, warnings pass
    assert capsys.readouterr().out.count("compiling Warp kernels") == 1  # one notice, at the first compile
    log.verbose = True
    log.info("Module d load on device 'cpu' took 1.00 ms (cached)")
    assert inner.lines[-1].startswith("Module d") and log.cached == 2


def test_learning_rate_must_lie_within_its_bounds():
    assert "train.ppo.learning_rate" in fails("train.ppo.learning_rate=5e-3")  # above the 1e-3 ceiling
    configs("train.ppo.learning_rate=5e-3", "train.ppo.max_learning_rate=1e-2")
