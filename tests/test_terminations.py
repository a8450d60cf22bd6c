"""Termination terms and reset events: the defaults keep the old rules; tasks add, replace and remove terms
through their config (no library edit); every episode end is credited to one term."""

from __future__ import annotations

import json
import math

import pytest
import torch
from conftest import make_env

from loco_warp import mdp, registry
from loco_warp.config import EventTerm, RewardTerm, TerminationCfg, TerminationTerm, to_dict
from loco_warp.registry import get_task, register_task
from loco_warp.train_cfg import TrainCfg


def test_default_terms_take_the_termination_cfg_thresholds():
    tc = TerminationCfg(min_base_height=0.2, max_tilt=0.7, trunk_contact_force=3.0, stuck_steps=7,
                        stuck_distance=0.3)
    terms = mdp.termination_terms(tc)
    assert list(terms) == ["fall", "stuck", "time_out"]
    assert terms["fall"].func is mdp.base_fallen and not terms["fall"].time_out
    assert terms["fall"].params == {"min_base_height": 0.2, "max_tilt": 0.7, "trunk_contact_force": 3.0}
    assert terms["stuck"].params == {"steps": 7, "distance": 0.3} and not terms["stuck"].time_out
    assert terms["time_out"].func is mdp.episode_time_out and terms["time_out"].time_out
    # Added after the defaults, replaced in place, removed by None.
    new = TerminationTerm(func=mdp.episode_time_out)
    tc.terms = {"extra": new, "fall": new, "stuck": None}
    terms = mdp.termination_terms(tc)
    assert list(terms) == ["fall", "time_out", "extra"] and terms["fall"] is new
    with pytest.raises(ValueError, match="taken by an episode metric"):
        mdp.termination_terms(TerminationCfg(terms={"nan": new}))


def test_default_events_and_overrides():
    assert list(mdp.event_terms({})) == ["obstacles", "domain_rand", "moving_obstacles"]
    ev = EventTerm(func=lambda env, env_mask: None)
    assert list(mdp.event_terms({"push": ev, "obstacles": None})) == ["domain_rand", "moving_obstacles", "push"]
    assert mdp.event_terms({"domain_rand": ev})["domain_rand"] is ev


def test_register_task_without_train_cfg_gets_the_default():
    register_task("_no_train_cfg", make_env_cfg=lambda play=False: None)
    try:
        assert get_task("_no_train_cfg").make_train_cfg() == TrainCfg()
    finally:
        registry._TASKS.pop("_no_train_cfg")


@pytest.fixture(scope="module")
def plain_env():
    """thin_walls, 4 envs, no camera, no domain randomization, default terms."""
    return make_env("thin_walls", 4, camera__enabled=False, domain_rand__enabled=False)


def _old_check(env, tc):
    """The rules of the former ``LocoEnv._check_terminations`` (contact tracker already updated):
    ``(terminated, truncated, fall, stuck)``."""
    from loco_warp.math_utils import quat_rotate

    q, qd = env.sim.joint_q, env.sim.joint_qd
    bad = ~(torch.isfinite(q).all(dim=1) & torch.isfinite(qd).all(dim=1))
    bad |= (q.abs() > 1e4).any(dim=1) | (qd.abs() > 1e3).any(dim=1)
    up = quat_rotate(torch.nan_to_num(env.base_quat), torch.tensor([[0.0, 0.0, 1.0]]).expand(env.num_envs, 3))
    tilt = torch.acos(up[:, 2].clamp(-1.0, 1.0))
    height = env.base_pos[:, 2] - env.terrain.height_at(env.base_pos[:, :2])
    _, ground_f = env.sim.contact_forces()
    stuck = (env.contact_steps >= tc.stuck_steps) & (env.base_pos[:, 0] - env.contact_start_x < tc.stuck_distance)
    fall = (height < tc.min_base_height) | (tilt > tc.max_tilt) | (ground_f > tc.trunk_contact_force)
    terminated = fall | stuck | bad
    truncated = (env.episode_length_buf >= env.max_episode_length) & ~terminated
    return terminated, truncated, fall & ~bad, stuck & ~bad & ~fall


def test_default_terms_reproduce_the_old_rules(plain_env):
    """Hand-set states: fine, too low, tilted, NaN; stuck and time-out on top; the terms decide as the old code."""
    env, tc = plain_env, plain_env.cfg.terminations
    env.restart_all_episodes()
    env.step(torch.zeros(4, 12))
    saved = env.sim.joint_q.clone(), env.sim.joint_qd.clone()
    try:
        env.sim.joint_q[1, 2] = env.origin[1, 2] + 0.5 * tc.min_base_height  # base too low
        angle = 1.2 * tc.max_tilt  # tilted about x beyond max_tilt
        env.sim.joint_q[2, 3:7] = torch.tensor([math.sin(angle / 2), 0.0, 0.0, math.cos(angle / 2)])
        env.sim.joint_qd[3, 7] = float("nan")
        for case in range(4):  # plain; env 0 stuck; everybody at the time-out; both
            env.contact_steps[:] = tc.stuck_steps if case in (1, 3) else 0
            env.contact_start_x[:] = env.base_pos[:, 0]
            env.episode_length_buf[:] = env.max_episode_length if case >= 2 else 5
            bad = env._check_state()
            terminated, truncated = env._check_terminations(bad)
            ref_term, ref_trunc, ref_fall, ref_stuck = _old_check(env, tc)
            assert torch.equal(terminated, ref_term) and torch.equal(truncated, ref_trunc), case
            assert torch.equal(env.term_fall, ref_fall) and torch.equal(env.term_stuck, ref_stuck), case
            assert bad.tolist() == [False, False, False, True]
            assert env.term_fall.tolist() == [False, True, True, False]
            assert env.term_stuck[0] == (case in (1, 3))
            assert truncated.tolist() == [case == 2, False, False, False]
            assert torch.equal(env.term_dones["time_out"], truncated)
    finally:
        env.sim.joint_q[:], env.sim.joint_qd[:] = saved
        env.restart_all_episodes()


def test_a_fall_terminates_and_a_time_out_truncates(plain_env):
    env = plain_env
    env.restart_all_episodes()
    env.step(torch.zeros(4, 12))
    env.sim.joint_q[0, 3:7] = torch.tensor([1.0, 0.0, 0.0, 0.0])  # upside down
    env.episode_length_buf[1] = env.max_episode_length - 1
    _, _, dones, extras = env.step(torch.zeros(4, 12))
    assert dones.tolist() == [True, True, False, False]
    assert extras["time_outs"].tolist() == [False, True, False, False]
    ep = extras["episodes"]
    assert ep["fall"].tolist() == [True, False, False, False] and not ep["stuck"].any()
    assert ep["time_out"].tolist() == [False, True, False, False]
    assert extras["log"]["term_fall"] == 0.5 and extras["log"]["term_time_out"] == 0.5
    assert (env.episode_length_buf[:2] == 0).all()



def test_the_episode_heading_is_the_mean_absolute_yaw_of_its_steps():
    from loco_warp.math_utils import yaw_quat

    env = make_env("thin_walls", 4, camera__enabled=False, domain_rand__enabled=False, episode_length=4)
    yaw = torch.tensor([0.0, math.pi / 2, -math.pi / 4, 3.0])
    env.sim.joint_q[:, 3:7] = yaw_quat(yaw)  # standing, turned; nothing turns them in 4 steps
    for _ in range(3):
        env.step(torch.zeros(4, 12))
    _, _, dones, extras = env.step(torch.zeros(4, 12))  # the time-out
    assert dones.all()
    heading = extras["episodes"]["heading"]
    assert heading.tolist() == pytest.approx([0.0, 90.0, 45.0, math.degrees(3.0)], abs=2.0)
    assert float(extras["log"]["heading"]) == pytest.approx(float(heading.mean()), abs=1e-4)
    assert (env.heading_sum == 0).all() and (env.episode_length_buf == 0).all()  # the new episodes start empty

def out_of_bounds(env, max_lateral: float) -> torch.Tensor:
    return (env.base_pos[:, 1] - env.origin[:, 1]).abs() > max_lateral


def short_time_out(env, steps: int) -> torch.Tensor:
    return env.episode_length_buf >= steps


def _record_resets(env, env_mask, log):
    log.append(env_mask.clone())


def test_a_task_adds_replaces_and_removes_terms_without_library_edits():
    resets: list[torch.Tensor] = []

    def make_env_cfg(play: bool = False):
        cfg = get_task("thin_walls").make_env_cfg(play=play)
        cfg.task = "_custom_terms"
        cfg.terminations.terms = {
            "out_of_bounds": TerminationTerm(func=out_of_bounds, params={"max_lateral": 1.0}),  # added
            "time_out": TerminationTerm(func=short_time_out, params={"steps": 4}, time_out=True),  # replaced
            "stuck": None,  # removed
        }
        cfg.events = {"domain_rand": None, "record": EventTerm(func=_record_resets, params={"log": resets})}
        cfg.reward_preset = "none"
        cfg.rewards = {"oob": RewardTerm(func=mdp.terminated_by, weight=-5.0, params={"terms": ("out_of_bounds",)})}
        return cfg

    saved = json.loads(json.dumps(to_dict(make_env_cfg())))  # the run's saved config.json
    assert saved["terminations"]["terms"]["stuck"] is None
    assert saved["terminations"]["terms"]["out_of_bounds"]["params"] == {"max_lateral": 1.0}
    register_task("_custom_terms", make_env_cfg=make_env_cfg)
    try:
        env = make_env("_custom_terms", 3, camera__enabled=False)
    finally:
        registry._TASKS.pop("_custom_terms")
    assert list(env.termination_terms) == ["fall", "time_out", "out_of_bounds"]
    assert list(env.event_terms) == ["obstacles", "moving_obstacles", "record"]
    assert len(resets) == 1 and resets[0].all()  # the initial reset ran the task's event
    assert (env.kp == env.robot.stiffness).all()  # domain_rand removed although domain_rand.enabled
    assert not env.shapes_changed  # the obstacles' change was notified

    _, rew, dones, _ = env.step(torch.zeros(3, 12))
    assert not dones.any() and torch.equal(rew, torch.zeros(3))
    env.sim.joint_q[1, 1] = env.origin[1, 1] + 1.5  # env 1 out of bounds
    _, rew, dones, extras = env.step(torch.zeros(3, 12))
    assert dones.tolist() == [False, True, False] and not extras["time_outs"].any()
    assert extras["episodes"]["out_of_bounds"].tolist() == [False, True, False]
    assert not extras["episodes"]["stuck"].any() and "stuck" not in env.term_dones
    assert rew.tolist() == [0.0, -5.0, 0.0]
    assert len(resets) == 2 and resets[1].tolist() == [False, True, False]
    _, _, dones, extras = env.step(torch.zeros(3, 12))
    assert not dones.any()
    _, _, dones, extras = env.step(torch.zeros(3, 12))  # step 4 of envs 0 and 2: the task's time limit
    assert dones.tolist() == [True, False, True] and extras["time_outs"].tolist() == [True, False, True]
    assert extras["episodes"]["time_out"].tolist() == [True, False, True]


def test_a_term_must_return_a_bool_per_env(plain_env, monkeypatch):
    bad_term = TerminationTerm(func=lambda env: env.base_pos[:, 2])
    monkeypatch.setattr(plain_env, "_failure_terms", [("height", bad_term)])
    with pytest.raises(ValueError, match="termination term 'height' returned torch.float32"):
        plain_env.step(torch.zeros(4, 12))
