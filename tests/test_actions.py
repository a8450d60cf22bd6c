"""Action spaces: the joint offsets and the reference code's mirrored 6-D trot."""

from __future__ import annotations

import pytest
import torch
from conftest import make_env

import robots
from loco_warp.actions import ActionMap
from loco_warp.config import ActionCfg
from loco_warp.observations import PROPRIO_LAYOUTS


def test_joint_space_is_the_offset_from_the_stance():
    robot = robots.get_robot("a1")
    amap = ActionMap(ActionCfg(), robot, "cpu")
    a = torch.rand(5, 12) * 2 - 1
    joint, target = amap(a)
    assert amap.num_actions == 12 and torch.equal(joint, a)
    assert torch.allclose(target, torch.tensor(robot.default_joint_pos) + robot.action_scale * a)


def test_mirrored_space_copies_the_front_legs_to_the_diagonal_rear_legs():
    """FR_* = RL_*, FL_* = RR_* (the joints are named FR, FL, RR, RL); 0 -> the center, +-1 -> center +- half range."""
    robot = robots.get_robot("a1")
    cfg = ActionCfg(space="mirrored")
    amap = ActionMap(cfg, robot, "cpu")
    assert amap.num_actions == 6
    a = torch.rand(5, 6) * 2 - 1
    joint, target = amap(a)
    leg = {n.split("_")[0]: i for i, n in reversed(list(enumerate(robot.joint_names)))}  # first joint of each leg
    for src, dst in (("FR", "RL"), ("FL", "RR")):
        torch.testing.assert_close(joint[:, leg[src]:leg[src] + 3], joint[:, leg[dst]:leg[dst] + 3])
    torch.testing.assert_close(joint[:, leg["FR"]:leg["FR"] + 3], a[:, :3])
    torch.testing.assert_close(joint[:, leg["FL"]:leg["FL"] + 3], a[:, 3:])
    _, zero = amap(torch.zeros(1, 6))
    _, top = amap(torch.ones(1, 6))
    center, half = torch.tensor(cfg.center).repeat(4), torch.tensor(cfg.half_range).repeat(4)
    torch.testing.assert_close(zero[0], center)
    torch.testing.assert_close(top[0], center + half)


def test_mirrored_space_needs_the_four_legs():
    robot = robots.get_robot("a1")
    robot.joint_names = tuple(n.replace("RL_", "XX_") for n in robot.joint_names)
    with pytest.raises(ValueError, match="needs 12 joints named FR/FL/RR/RL"):
        ActionMap(ActionCfg(space="mirrored"), robot, "cpu")


def test_env_takes_six_outputs_and_observes_the_twelve_joint_actions():
    """With ``env.actions.space='mirrored'`` the env steps on [N, 6], drives the joints to the mirrored targets and
    the 93-D proprioception's last action is the 12-D joint action."""
    env = make_env("thin_obstacle", 2, camera__enabled=False, actions=ActionCfg(space="mirrored"))
    assert env.num_actions == 6
    a = torch.tensor([[0.5, -0.5, 1.0, -1.0, 0.2, 0.0]] * 2)
    obs, *_ = env.step(a)
    joint, target = env.action_map(a)
    assert torch.equal(env.actions, joint)
    torch.testing.assert_close(env.sim.target_q[:, 7:], target)
    assert obs["proprio"].shape == (2, 93)
    torch.testing.assert_close(obs["proprio"][:, PROPRIO_LAYOUTS["paper"]["action"]], joint)
    with pytest.raises(ValueError, match="actions must have shape"):
        env.step(torch.zeros(2, 12))


def test_restore_actions_takes_the_checkpoints_space(capsys):
    """A run saved before action spaces existed drove the joint offsets; a saved space replaces the task's;
    what the command line sets stays; no saved env: nothing changes."""
    from types import SimpleNamespace

    from loco_warp.config import to_dict
    from loco_warp.runner import restore_actions, section_overrides

    cfg = SimpleNamespace(actions=ActionCfg(space="mirrored"))
    restore_actions(cfg, {"env": {"camera": {}}}, "old/model_1.pt")
    assert cfg.actions == ActionCfg() and "space 'joint' (task: 'mirrored')" in capsys.readouterr().out
    cfg = SimpleNamespace(actions=ActionCfg())
    restore_actions(cfg, {"env": {"actions": to_dict(ActionCfg(space="mirrored"))}}, "new/model_1.pt")
    assert cfg.actions.space == "mirrored"
    cfg = SimpleNamespace(actions=ActionCfg())
    restore_actions(cfg, None, "bare.pt")
    assert cfg.actions == ActionCfg()
    keep = section_overrides(SimpleNamespace(set=["env.actions.space=joint", "env.camera.stack=2"]), "actions")
    assert keep == {"space"}
    restore_actions(cfg, {"env": {"actions": to_dict(ActionCfg(space="mirrored"))}}, "new/model_1.pt", keep=keep)
    assert cfg.actions.space == "joint"


def test_a_run_trains_and_evaluates_with_its_space(tmp_path):
    """train.py with ``env.actions.space=joint`` on thin_obstacle (whose default is the mirrored space), then
    evaluate.py on the task's default space: the checkpoint's 12-output space is restored (a note says so) and the
    episodes run."""
    from conftest import run_script

    run = tmp_path / "run"
    tiny = ["--task", "thin_obstacle", "--policy", "proprio_mlp", "--device", "cpu", "--num_envs", "4"]
    r = run_script("train.py", *tiny, "--max_iterations", "1", "--log_dir", str(run), "--set",
                   "env.camera.enabled=False", "env.actions.space=joint", "train.num_steps_per_env=8",
                   "train.model.proprio_hidden=(32,)", "train.model.head_hidden=(32,)")
    assert r.returncode == 0, r.stderr[-2000:]
    r = run_script("evaluate.py", "--checkpoint", str(run), "--task", "thin_obstacle", "--device", "cpu",
                   "--num_envs", "4", "--episodes", "4", "--out", str(tmp_path / "ev"), "--set",
                   "env.camera.enabled=False", "env.episode_length=20")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "the action space of the run beside" in r.stdout and "space 'joint'" in r.stdout
    assert (tmp_path / "ev" / "eval.json").exists()
