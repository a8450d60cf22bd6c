"""The typed model config (``train.model``), the run configs that carry it, and the rsl-rl construction hooks the
algorithms use (storage class, learning-rate bounds, module-level runner)."""

from __future__ import annotations

import glob
import inspect
import json
import os
import shutil
from argparse import Namespace
from types import SimpleNamespace

import pytest
import torch
from conftest import ROOT, run_script
from rsl_rl.algorithms import PPO
from rsl_rl.storage import RolloutStorage
from rsl_rl.utils import resolve_callable
from tensordict import TensorDict

from loco_warp.algorithms import LocoPPO
from loco_warp.config import to_dict
from loco_warp.errors import UserError
from loco_warp.models import TokenModel
from loco_warp.models.storage import PackedRolloutStorage
from loco_warp.runner import build_configs, find_trained_policy, restore_model, saved_model
from loco_warp.train_cfg import (
    MODEL_ARGS,
    ExperimentalScanCfg,
    ModelCfg,
    ScanCfg,
    TrainCfg,
    model_cfg_from_dict,
    to_rsl_rl,
)

PRETRAINED = os.path.join(ROOT, "pretrained", "thin_walls", "mamba")
SMALL = ModelCfg(d_model=32, num_tokens=32, proprio_hidden=(32,), head_hidden=(32,))
NOT_MODEL_CFG = {"self", "obs", "obs_groups", "obs_set", "output_dim", "distribution_cfg", "mixed_precision",
                 "backbone", "use_proprio", "use_depth"}
"""TokenModel arguments that are not ``train.model`` fields: rsl-rl's, the distribution (``init_noise_std``),
``train.mixed_precision``, and what ``train.policy`` picks."""


def _configs(*assignments, **flags):
    return build_configs(Namespace(task="thin_walls", set=list(assignments), **flags))[2]


def _leaves(d: dict, prefix: str = ""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from _leaves(v, f"{prefix}{k}.")
        else:
            yield f"{prefix}{k}", v


def test_model_cfg_mirrors_the_model_constructor():
    """Every TokenModel argument is a train.model field (or named in NOT_MODEL_CFG) with the same default."""
    params = inspect.signature(TokenModel.__init__).parameters
    assert set(MODEL_ARGS) == set(params) - NOT_MODEL_CFG
    for arg, value in ModelCfg().kwargs().items():
        assert value == params[arg].default, arg
    paths = {p for p, _ in _leaves(to_dict(ModelCfg()))}
    assert paths == set(MODEL_ARGS.values())  # each field is one constructor argument


def test_every_model_field_is_settable_saved_and_read_back():
    m = ModelCfg()
    for path, value in _leaves(to_dict(m)):
        value = tuple(value) if isinstance(value, list) else value
        train = _configs(f"train.model.{path}={value!r}")
        assert to_dict(train.model) == to_dict(m), path
    train = _configs("train.model.d_model=64", "train.model.proprio_hidden=[64, 32]", "train.model.activation=relu",
                     "train.model.scan.impl=chunked", "train.model.scan.experimental.reduce=tile",
                     "train.model.scan.experimental.max_registers=128")
    saved = json.loads(json.dumps(to_dict(train)))  # as config.json holds it
    back = model_cfg_from_dict(saved["model"])
    assert back == train.model and back.proprio_hidden == (64, 32)
    actor = to_rsl_rl(train, 8)["actor"]
    assert actor["d_model"] == 64 and actor["scan_reduce"] == "tile" and actor["scan_max_registers"] == 128
    assert actor["scan_impl"] == "chunked" and actor["activation"] == "relu"
    assert to_rsl_rl(TrainCfg(), 8)["actor"]["scan_max_registers"] == 0  # None: the compiler's choice


def test_model_rules_across_fields_and_policy():
    with pytest.raises(UserError, match="^train.model.d_model must be a multiple of train.model.num_heads"):
        _configs("train.model.d_model=30", policy="transformer")
    _configs("train.model.d_model=30", policy="mamba")
    with pytest.raises(UserError, match="^train.model.scan.impl 'fused' needs train.model.d_state=16"):
        _configs("train.model.d_state=8", "train.model.scan.impl=fused")


def _run(tmp_path, config: dict):
    run = tmp_path / "run"
    run.mkdir(exist_ok=True)
    torch.save({"actor_state_dict": {}, "critic_state_dict": {}, "iter": 1}, run / "model_1.pt")
    (run / "config.json").write_text(json.dumps(config))
    cfg = TrainCfg()
    cfg.model.d_model = 7  # a task/--set value: replaced by the run's
    find_trained_policy(SimpleNamespace(checkpoint=str(run), log_root=str(tmp_path)), "thin_walls", cfg)
    return cfg


def test_saved_run_config_sets_the_model(tmp_path):
    """The train.model of the config.json beside a checkpoint replaces the task's and --set's; a config without
    one leaves them; a bad one is a one-line error naming the field."""
    new = {"policy": "mamba", "train": to_dict(TrainCfg(model=ModelCfg(d_model=48, activation="relu")))}
    cfg = _run(tmp_path, json.loads(json.dumps(new)))
    assert cfg.model == ModelCfg(d_model=48, activation="relu") and cfg.shared_trunk is True
    assert _run(tmp_path, {"policy": "mamba", "train": {"shared_trunk": True}}).model.d_model == 7
    for bad, needle in (({"bogus": 1}, "train.model: unknown config field 'bogus'"),
                        ({"d_model": 0}, "train.model.d_model")):
        with pytest.raises(UserError) as e:
            _run(tmp_path, {"policy": "mamba", "train": {"model": bad}})
        assert "\n" not in str(e.value) and "config beside checkpoint" in str(e.value) and needle in str(e.value)


def test_banked_run_configs_hold_train_model_and_play(tmp_path):
    """Every config.json under pretrained/ carries its model as train.model; the first banked segment of
    pretrained/thin_walls/mamba (migrated from the untyped model settings) resolves to the default model of its time
    (64 depth tokens), the
    banked checkpoint beside that config plays (play.py only reads the run folder), and the bank plays one whole
    episode."""
    configs = glob.glob(os.path.join(ROOT, "pretrained", "**", "config.json"), recursive=True)
    assert len(configs) > 10
    for path in configs:
        with open(path) as f:
            train = json.load(f)["train"]
        assert isinstance(train.get("model"), dict) and "policy_kwargs" not in train, path
    first_cfg = os.path.join(PRETRAINED, "runs", "thin_obstacle_mamba_cpu64_seed3", "config.json")
    with open(first_cfg) as f:
        # the scan's reduction then was the tile sum (saved; the default since is the shuffle)
        tile = ScanCfg(experimental=ExperimentalScanCfg(reduce="tile"))
        assert saved_model(json.load(f)) == ModelCfg(num_tokens=64, scan=tile)
    ckpt = sorted(n for n in os.listdir(PRETRAINED) if n.startswith("model_"))[-1]
    shutil.copy(os.path.join(PRETRAINED, ckpt), tmp_path / ckpt)
    shutil.copy(first_cfg, tmp_path / "config.json")
    before = sorted(os.listdir(PRETRAINED))
    r = run_script("play.py", "--checkpoint", str(tmp_path), "--episodes", "1", "--max_steps", "30", "--num_envs",
                   "2", "--device", "cpu")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "playing" in r.stdout and "model_" in r.stdout, r.stdout[-2000:]
    assert "stopped at --max_steps 30" in r.stdout or "episodes: 1" in r.stdout, r.stdout[-2000:]
    # The bank itself plays one whole episode (up to 999 control steps) on the CPU.
    r = run_script("play.py", "--checkpoint", os.path.relpath(PRETRAINED, ROOT), "--episodes", "1", "--num_envs",
                   "1", "--device", "cpu")
    assert r.returncode == 0, r.stderr[-3000:]
    assert f"playing {os.path.relpath(PRETRAINED, ROOT)}/{ckpt}" in r.stdout, r.stdout[-2000:]
    assert "episodes: 1 (" in r.stdout and "distance:" in r.stdout, r.stdout[-2000:]
    assert sorted(os.listdir(PRETRAINED)) == before


def test_gpu_trained_bank_plays_on_the_cpu():
    """The bank trained on a GPU (pretrained/thin_walls/mamba_h100_e1024, saved from cuda tensors) loads and
    plays on a CPU-only machine, and playing leaves the bank as it was."""
    bank = os.path.join(ROOT, "pretrained", "thin_walls", "mamba_h100_e1024")
    with open(os.path.join(bank, "config.json")) as f:
        assert json.load(f)["env"]["num_envs"] == 1024  # the GPU run's config, not a CPU one
    before = {n: os.path.getmtime(os.path.join(bank, n)) for n in os.listdir(bank)}
    r = run_script("play.py", "--checkpoint", os.path.relpath(bank, ROOT), "--episodes", "1", "--max_steps", "30",
                   "--num_envs", "2", "--device", "cpu")
    assert r.returncode == 0, r.stderr[-3000:]
    assert "playing" in r.stdout and "model_471.pt" in r.stdout, r.stdout[-2000:]
    assert "stopped at --max_steps 30" in r.stdout or "episodes: 1" in r.stdout, r.stdout[-2000:]
    assert {n: os.path.getmtime(os.path.join(bank, n)) for n in os.listdir(bank)} == before


# --- rsl-rl's construction hooks ---------------------------------------------------------------------------------
def _construct(alg_class, policy="mamba", packed=True, n=4, t=3, seed=0):
    train = TrainCfg(policy=policy, model=SMALL)
    train.ppo.packed_trajectories = packed
    cfg = {**to_rsl_rl(train, n), "multi_gpu": None}
    obs = TensorDict({"proprio": torch.randn(n, 93), "depth": torch.rand(n, 4, 64, 64)}, batch_size=[n])
    env = SimpleNamespace(num_envs=n, num_actions=12)
    torch.manual_seed(seed)
    return alg_class.construct_algorithm(obs, env, cfg, "cpu")


@pytest.mark.parametrize("policy,packed,storage", [("mamba", True, PackedRolloutStorage),
                                                   ("mamba", False, RolloutStorage),
                                                   ("proprio_mlp", True, RolloutStorage)])
def test_algorithm_builds_its_storage_through_construct_algorithm(policy, packed, storage):
    """The runner's hook (the configured class's construct_algorithm) builds the storage class the algorithm
    wants; nothing is re-classed afterwards."""
    alg_class = resolve_callable(to_rsl_rl(TrainCfg(policy=policy), 4)["algorithm"]["class_name"])
    alg = _construct(alg_class, policy, packed)
    assert type(alg.storage) is storage
    if policy == "mamba":  # a storage that does not fit is refused, not re-classed
        other = RolloutStorage if storage is PackedRolloutStorage else PackedRolloutStorage
        with pytest.raises(TypeError, match="storage_class"):
            alg_class(alg.actor, alg.critic, other("rl", 4, 3, alg.storage.observations[0], [12]),
                      packed_trajectories=packed)


def test_construct_algorithm_builds_what_rsl_rl_builds():
    """Same seed: LocoPPO.construct_algorithm makes the same models (same construction order) as rsl-rl's own."""
    ours = _construct(resolve_callable("loco_warp.algorithms:SharedTrunkPPO"), packed=False)
    theirs = _construct(type("Plain", (resolve_callable("loco_warp.algorithms:SharedTrunkPPO"),),
                             {"construct_algorithm": staticmethod(PPO.construct_algorithm)}), packed=False)
    for a, b in ((ours._raw_actor, theirs._raw_actor), (ours._raw_critic, theirs._raw_critic)):
        sa, sb = a.state_dict(), b.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_learning_rate_bounds_are_an_optimizer_hook_not_a_property():
    assert "learning_rate" not in vars(LocoPPO)  # a plain attribute, as rsl-rl's PPO has it
    alg = _construct(resolve_callable("loco_warp.algorithms:SharedTrunkPPO"))
    alg.learning_rate = 5.0  # what rsl-rl's schedule might write
    for g in alg.optimizer.param_groups:
        g["lr"] = 5.0
    alg.optimizer.step()  # no gradients: only the pre-hook acts
    assert alg.learning_rate == alg.max_learning_rate and alg.optimizer.param_groups[0]["lr"] == alg.max_learning_rate


def test_runner_class_is_defined_at_module_level():
    from loco_warp import loco_runner, runner

    assert runner.loco_runner_class() is loco_runner.LocoRunner is runner.LocoRunner
    assert loco_runner.LocoRunner.__qualname__ == "LocoRunner"


def test_resuming_takes_the_saved_architecture_and_refuses_a_contradicting_set(capsys):
    """Training resumed from a run builds that run's architecture (a 64-token bank under the 16-token default
    loads as 64 tokens, with a note), keeps the fields that only change how the weights run (the scan), and refuses
    a ``--set`` of an architecture field that contradicts the saved one."""
    saved = {"train": {"model": to_dict(ModelCfg(num_tokens=64, head_hidden=(64,), scan={"chunk": 32}))}}
    train_cfg = TrainCfg()
    assert train_cfg.model.num_tokens != 64
    restore_model(train_cfg, saved, "bank/model_9.pt")
    assert train_cfg.model.num_tokens == 64 and train_cfg.model.head_hidden == (64,)
    assert train_cfg.model.scan.chunk == ModelCfg().scan.chunk  # not an architecture field: the run's own
    assert "num_tokens 64" in capsys.readouterr().out
    train_cfg = TrainCfg(model=ModelCfg(head_hidden=(64,)))
    restore_model(train_cfg, saved, "bank/model_9.pt", keep={"head_hidden"})  # set to the saved value: fine
    assert train_cfg.model.num_tokens == 64
    with pytest.raises(UserError, match=r"train.model.num_tokens=64.*do not fit"):
        restore_model(TrainCfg(), saved, "bank/model_9.pt", keep={"num_tokens"})
    restore_model(train_cfg := TrainCfg(), {"policy": "mamba"}, "old/model_1.pt")  # nothing saved: the defaults
    assert train_cfg.model == ModelCfg()
