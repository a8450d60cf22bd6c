"""Observation terms and groups: the defaults reproduce the recorded observations bit for bit; latency, history,
restarts, clip and scale of the group machinery; one-line errors for bad groups and terms."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from conftest import make_env
from helpers import obs_fixture

from loco_warp import ObservationGroup, ObservationTerm
from loco_warp.cli import UserError
from loco_warp.observations import PROPRIO_LAYOUTS, PROPRIO_SETS, observation_groups
from loco_warp.runner import check_obs_compatible
from tasks.thin_walls.config import make_env_cfg


@pytest.fixture(scope="module")
def rollouts():
    """Each task of the reference rollout, run again: ``{task: (arrays, env)}``."""
    return {task: obs_fixture.rollout(task) for task in obs_fixture.TASKS}


@pytest.mark.parametrize("task", obs_fixture.TASKS)
def test_default_terms_reproduce_the_recorded_observations(rollouts, task):
    ref = np.load(obs_fixture.PATH)
    got, _ = rollouts[task]
    delay = ref[f"{task}/delay"]
    assert (delay > 0).any() and (delay == 0).any(), "the reference exercises latency and its absence"
    assert torch.equal(torch.from_numpy(got["delay"]), torch.from_numpy(delay))
    assert torch.equal(torch.from_numpy(got["proprio"]), torch.from_numpy(ref[f"{task}/proprio"]))
    assert torch.equal(torch.from_numpy(got["depth"]), torch.from_numpy(ref[f"{task}/depth"]))
    assert list(got["depth_sha256"]) == list(ref[f"{task}/depth_sha256"])


def test_proprio_layouts_are_the_term_slices_and_checkpoints_check_the_terms(rollouts):
    for task, (_, env) in rollouts.items():
        assert env.observation_manager.layout("proprio") == PROPRIO_LAYOUTS[env.cfg.proprio], task
    assert {env.cfg.proprio for _, env in rollouts.values()} == set(PROPRIO_SETS)
    env = rollouts["thin_walls"][1]
    terms = env.observation_manager.term_names()
    assert terms == {"proprio": ["quat", "ang_vel", "joint_pos", "action"], "depth": ["depth"]}
    check_obs_compatible("ckpt.pt", {"env": {"proprio": "base"}, "obs_terms": terms}, env)
    other = {**terms, "proprio": ["quat", "ang_vel", "joint_vel", "action"]}
    with pytest.raises(UserError, match="observation terms"):
        check_obs_compatible("ckpt.pt", {"env": {"proprio": "base"}, "obs_terms": other}, env)
    with pytest.raises(UserError, match="'paper' proprioceptive set"):
        check_obs_compatible("ckpt.pt", {"env": {"proprio": "paper"}, "obs_terms": terms}, env)


def episode_step(env) -> torch.Tensor:
    """Probe term: the control steps of the episode so far ``[N, 1]``."""
    return env.episode_length_buf[:, None].float()


def test_latency_history_restart_clip_and_scale():
    probe = ObservationGroup(terms={
        "sensed": ObservationTerm(func=episode_step),
        "known": ObservationTerm(func=episode_step, latency=False, clip=(0.0, 2.0), scale=0.5),
    }, history_length=2)
    env = make_env("thin_walls", 3, camera__enabled=False,
                   observations={"proprio": None, "depth": None, "probe": probe})
    assert env.max_delay == 2 and list(env.get_observations().keys()) == ["probe"]
    assert env.observation_manager.layout("probe") == {"sensed": slice(0, 1), "known": slice(1, 2)}
    env.delay = torch.tensor([0, 1, 2])
    for k in range(1, 5):
        obs = env.step(torch.zeros(3, 12))[0]["probe"]  # [sensed, known] x 2 frames, newest first
        assert obs.shape == (3, 4)
        for i, d in enumerate((0, 1, 2)):
            sensed = [max(k - d, 0), max(k - d - 1, 0)]  # the first observation (step 0) filled the history
            known = [min(k, 2) * 0.5, min(k - 1, 2) * 0.5]
            assert obs[i].tolist() == [sensed[0], known[0], sensed[1], known[1]], (k, i)
    env._reset_envs(torch.tensor([True, False, False]))
    env.delay = torch.tensor([0, 1, 2])
    obs = env.step(torch.zeros(3, 12))[0]["probe"]
    assert obs[0].tolist() == [1.0, 0.5, 1.0, 0.5], "a new episode's first observation fills its history"
    assert obs[1].tolist() == [4.0, 1.0, 3.0, 1.0] and obs[2].tolist() == [3.0, 1.0, 2.0, 1.0]


def test_bad_groups_and_terms_are_one_line_errors():
    cfg = make_env_cfg()
    cfg.observation_terms = {"critic": {"x": ObservationTerm(func=episode_step)}}
    with pytest.raises(ValueError, match="observation_terms: no observation group 'critic' "
                                         r"\(groups: proprio, depth\)"):
        observation_groups(cfg)
    cfg.observation_terms = {"depth": {"depth": None}}
    with pytest.raises(ValueError, match="observation group 'depth' has no terms"):
        observation_groups(cfg)
    cfg.observation_terms, cfg.observations = {}, {"x": ObservationGroup(terms={"a": ObservationTerm(
        func=episode_step)}, history_length=0)}
    with pytest.raises(ValueError, match="'x': history_length must be an integer >= 1, got 0"):
        observation_groups(cfg)
    cfg.observations, cfg.proprio = {}, "nope"
    with pytest.raises(ValueError, match="unknown proprio set 'nope'; available: base, paper"):
        observation_groups(cfg)
    with pytest.raises(ValueError, match=r"observation term 'proprio/flat' returned torch.float32 \(3,\)"):
        make_env("thin_walls", 3, camera__enabled=False,
                 observation_terms={"proprio": {"flat": ObservationTerm(func=lambda env: env.progress)}})


def test_the_euler_memo_lives_for_one_observation_only():
    from loco_warp.math_utils import yaw_quat
    from loco_warp.observations import base_euler, base_roll_pitch

    env = make_env("thin_walls", 2, camera__enabled=False, domain_rand__enabled=False)
    env.step(torch.zeros(2, 12))
    assert env.observation_manager.memo is None  # cleared after the step's observation
    before = base_euler(env)[2].clone()
    env.sim.joint_q[:, 3:7] = yaw_quat(torch.tensor([0.5, -1.0]))
    assert torch.allclose(base_euler(env)[2], torch.tensor([0.5, -1.0]), atol=1e-6)  # not the earlier yaw
    assert not torch.allclose(before, base_euler(env)[2])
    assert base_roll_pitch(env).shape == (2, 2)
