"""train.py / play.py / export.py end to end, and every bad input gives a one-line error with exit code 2."""

from __future__ import annotations

import glob
import json
import os

import pytest
import torch
from conftest import assert_one_line_error as _one_line_error
from conftest import run_script as run

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FAST = ["--set", "env.episode_length=40"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("logs")
    r = run("train.py", "--task", "thin_walls", "--num_envs", "4", "--max_iterations", "2", "--device", "cpu",
            "--log_root", str(root), *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    return root


def test_train_writes_checkpoint_and_config(trained):
    runs = glob.glob(str(trained / "thin_walls" / "*"))
    assert len(runs) == 1
    ckpts = sorted(glob.glob(os.path.join(runs[0], "model_*.pt")))
    assert ckpts, "no checkpoint written"
    ckpt = torch.load(ckpts[-1], weights_only=False)
    assert {"actor_state_dict", "critic_state_dict", "optimizer_state_dict"} <= set(ckpt)
    with open(os.path.join(runs[0], "config.json")) as f:
        cfg = json.load(f)
    assert cfg["policy"] == "mamba" and cfg["env"]["num_envs"] == 4
    assert cfg["obs_shapes"] == {"proprio": [93], "depth": [4, 64, 64]}
    assert cfg["rsl_rl"]["algorithm"]["gamma"] == 0.99 and cfg["rsl_rl"]["num_steps_per_env"] == 24
    assert glob.glob(os.path.join(runs[0], "events.out.tfevents*")), "no tensorboard log"


def test_play_loads_latest_checkpoint(trained):
    r = run("play.py", "--task", "thin_walls", "--num_envs", "4", "--episodes", "4", "--device", "cpu",
            "--log_root", str(trained), *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "return:" in r.stdout and "distance:" in r.stdout and "collisions:" in r.stdout and "heading:" in r.stdout


def test_export_writes_onnx_and_torchscript(trained, tmp_path):
    r = run("export.py", "--task", "thin_walls", "--device", "cpu", "--log_root", str(trained),
            "--out", str(tmp_path / "exp"))
    assert r.returncode == 0, r.stderr[-3000:]
    assert (tmp_path / "exp" / "policy.onnx").exists() and (tmp_path / "exp" / "policy.pt").exists()


def test_unknown_task_lists_registered_tasks():
    _one_line_error(run("train.py", "--task", "moon_walk"), "moon_walk", "thin_walls")


@pytest.mark.parametrize("value", ["0", "-3", "abc", "2.5"])
def test_bad_num_envs(value):
    _one_line_error(run("train.py", "--num_envs", value), "positive integer")


def test_missing_checkpoint(tmp_path):
    _one_line_error(run("play.py", "--checkpoint", str(tmp_path / "nope.pt")), "nope.pt", "does not exist")


def test_no_run_to_play(tmp_path):
    _one_line_error(run("play.py", "--log_root", str(tmp_path)), "no checkpoint")


def test_corrupt_checkpoint(tmp_path):
    bad = tmp_path / "model_3.pt"
    bad.write_bytes(b"this is not a checkpoint")
    _one_line_error(run("play.py", "--checkpoint", str(bad), "--device", "cpu"), "model_3.pt", "corrupt")


def test_incompatible_checkpoint(trained, tmp_path):
    ckpt = sorted(glob.glob(str(trained / "thin_walls" / "*" / "model_*.pt")))[-1]
    d = torch.load(ckpt, weights_only=False)
    d["actor_state_dict"] = {k + "_x": v for k, v in d["actor_state_dict"].items()}
    foreign = tmp_path / "model_0.pt"
    torch.save(d, foreign)
    r = run("play.py", "--checkpoint", str(foreign), "--device", "cpu", "--num_envs", "2", *FAST)
    _one_line_error(r, "model_0.pt", "incompatible", "actor")


def test_bad_override_and_device():
    _one_line_error(run("train.py", "--set", "env.no_such_field=3"), "no_such_field")
    _one_line_error(run("train.py", "--device", "tpu7", "--num_envs", "1"), "tpu7")
    _one_line_error(run("train.py", "--set", "train.torch_memory_fraction=1.5"), "torch_memory_fraction", "1.5")


def test_log_dir_with_checkpoints_is_not_overwritten(trained):
    run_dir = glob.glob(str(trained / "thin_walls" / "*"))[0]
    _one_line_error(run("train.py", "--log_dir", run_dir, "--num_envs", "1"), "already holds checkpoints")


def test_zero_shot_play_on_other_tasks(trained):
    ckpt_dir = glob.glob(str(trained / "thin_walls" / "*"))[0]
    r = run("play.py", "--task", "rugged", "--checkpoint", ckpt_dir, "--num_envs", "2", "--episodes", "2",
            "--device", "cpu", *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "on task rugged" in r.stdout and "return:" in r.stdout
    # the paper's tasks give the paper's proprioception: same shape, other meaning, refused
    r = run("play.py", "--task", "dynamic_obstacle", "--checkpoint", ckpt_dir, "--num_envs", "2", "--device", "cpu")
    _one_line_error(r, "'base' proprioceptive set", "dynamic_obstacle")


def test_zero_shot_with_other_observation_spaces_is_refused(trained):
    ckpt_dir = glob.glob(str(trained / "thin_walls" / "*"))[0]
    r = run("play.py", "--task", "rugged", "--checkpoint", ckpt_dir, "--num_envs", "2", "--device", "cpu",
            "--set", "env.camera.stack=2")
    _one_line_error(r, "trained with observations", "rugged")


def test_snapshot_writes_pictures(tmp_path):
    r = run("snapshot.py", "--task", "thin_obstacle_rugged", "--num_envs", "4", "--device", "cpu", "--steps", "2",
            "--out", str(tmp_path))
    assert r.returncode == 0, r.stderr[-3000:]
    from PIL import Image

    for name in ("depth.png", "third_person.png", "top_down.png"):
        im = Image.open(tmp_path / name)
        assert im.size[0] > 64 and len(set(im.getdata())) > 10, name  # not blank
    assert "obstacle_" in (tmp_path / "scene.usda").read_text()


def test_resume_from_checkpoint_continues_in_a_new_run(trained):
    run_dir = glob.glob(str(trained / "thin_walls" / "*"))[0]
    r = run("train.py", "--task", "thin_walls", "--num_envs", "4", "--max_iterations", "1", "--device", "cpu",
            "--log_root", str(trained), "--checkpoint", run_dir, "--run_name", "resumed", *FAST)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "resumed from" in r.stdout
    resumed = glob.glob(str(trained / "thin_walls" / "*_resumed"))
    assert len(resumed) == 1 and glob.glob(os.path.join(resumed[0], "model_*.pt"))
    assert sorted(glob.glob(os.path.join(run_dir, "model_*.pt")))  # the source run is left as it was


def test_resume_refuses_a_set_that_contradicts_the_runs_mlp_activations(tmp_path):
    """A run trained with ReLU MLPs (its train.model says so) resumed with ``--set train.model.activation=elu`` is
    refused in one line, instead of loading ReLU weights into ELU layers (the shapes agree)."""
    run_dir = tmp_path / "thin_walls" / "relu_run"
    run_dir.mkdir(parents=True)
    torch.save({"actor_state_dict": {}, "critic_state_dict": {}, "iter": 3}, run_dir / "model_3.pt")
    (run_dir / "config.json").write_text(json.dumps({"policy": "mamba", "train": {"model": {"activation": "relu"}}}))
    r = run("train.py", "--num_envs", "4", "--max_iterations", "1", "--device", "cpu", "--log_root", str(tmp_path),
            "--checkpoint", str(run_dir), "--set", "train.model.activation=elu")
    _one_line_error(r, "trained with relu MLPs", "activation")
    assert sorted(os.listdir(tmp_path / "thin_walls")) == ["relu_run"]  # no new run folder left behind
