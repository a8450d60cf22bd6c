"""``train.model.state_reset_every``: a recurrent policy's carried state dropped on a schedule, in training at the
start of a rollout (so the update replays the memory the rollout acted with), and in evaluation on the same one."""

from __future__ import annotations

import argparse

import pytest
import torch
from rsl_rl.utils import resolve_class
from test_shared_trunk import GROUPS, SMALL, _obs

from loco_warp.errors import UserError
from loco_warp.models import model_cfgs
from loco_warp.runner import restore_model
from loco_warp.train_cfg import TrainCfg, model_cfg_from_dict, to_rsl_rl
from loco_warp.validation import validate_model


def _ppo(n, t, state_reset_every=0, **kw):
    """A small mamba with the shared trunk, its storage of ``t`` steps and its PPO."""
    actor_cfg, critic_cfg, alg = model_cfgs("mamba", state_reset_every=state_reset_every, **SMALL)
    actor = resolve_class(actor_cfg)[0](_obs(n), GROUPS, "actor", 12, **resolve_class(actor_cfg)[1])
    critic = resolve_class(critic_cfg)[0](_obs(n), GROUPS, "critic", 1, **resolve_class(critic_cfg)[1])
    alg_cls = resolve_class({"class_name": alg})[0]
    storage = alg_cls.storage_class(actor)("rl", n, t, _obs(n), [12])
    return alg_cls(actor, critic, storage, num_mini_batches=2, num_learning_epochs=1, **kw)


def _steps(ppo, n, t, seed):
    """One rollout of ``t`` steps through PPO's act / process_env_step without episode ends, then the storage's
    clear and the update count an update makes (the schedule's clock), without training."""
    with torch.inference_mode():
        for step in range(t):
            ppo.act(_obs(n, seed + step))
            ppo.process_env_step(_obs(n, seed + step), torch.zeros(n), torch.zeros(n, dtype=torch.bool), {})
    starts = [buf[0].clone() for buf in ppo.storage.saved_hidden_state_a]
    ppo.storage.clear()
    ppo.noise_iteration += 1
    return starts


@pytest.mark.parametrize("graph", [False, True])
def test_state_is_dropped_at_the_start_of_every_kth_rollout(graph):
    """Rollouts of 4 steps, K = 8: the state carried into rollouts 1 and 3 is the previous rollout's, the one into
    rollouts 2 and 4 is zeros (the stored start states the update replays), and the first step of a dropped rollout
    acts as a fresh policy does; the same through the act graph's buffers (CPU: run eagerly)."""
    n, t = 5, 4
    torch.manual_seed(0)
    ppo = _ppo(n, t, state_reset_every=8, cuda_graph_act=graph)
    starts = [_steps(ppo, n, t, seed=10 * r) for r in range(5)]
    for r, rollout in enumerate(starts):
        zero = all(bool((s == 0).all()) for s in rollout)
        assert zero == (r % 2 == 0), r  # rollout 0 starts from zeros anyway (no state yet)
    # a dropped rollout's first step acts as the same weights without a state do
    fresh = _ppo(n, t, cuda_graph_act=graph)
    fresh.actor.load_state_dict(ppo.actor.state_dict())
    fresh.critic.load_state_dict(ppo.critic.state_dict())
    assert ppo.noise_iteration == 5
    ppo.noise_iteration = 6  # 24 steps in: a multiple of 8
    with torch.inference_mode():
        obs = _obs(n, 99)
        torch.manual_seed(3)
        ppo.act(obs)
        torch.manual_seed(3)
        fresh.act(obs)
    assert torch.allclose(ppo.transition.actions, fresh.transition.actions, atol=1e-6)
    assert torch.allclose(ppo.transition.values, fresh.transition.values, atol=1e-6)


def test_no_schedule_carries_the_state():
    n, t = 5, 4
    torch.manual_seed(0)
    ppo = _ppo(n, t)
    assert ppo.state_reset_every == 0
    starts = [_steps(ppo, n, t, seed=10 * r) for r in range(4)]
    assert all(not bool((s == 0).all()) for rollout in starts[1:] for s in rollout)


def test_the_schedule_must_fit_the_rollout():
    with pytest.raises(ValueError, match="multiple of the rollout length"):
        _ppo(5, 4, state_reset_every=6)
    cfg = TrainCfg()
    cfg.model.state_reset_every = 30
    with pytest.raises(UserError, match="multiple of train.num_steps_per_env"):
        validate_model(cfg)
    cfg.model.state_reset_every = 48
    validate_model(cfg)
    assert to_rsl_rl(cfg, num_envs=8)["actor"]["state_reset_every"] == 48


def test_a_saved_model_without_the_field_carried_its_state():
    """A run saved before the field existed is evaluated and resumed as it was trained: state carried (0), whatever
    the default; a saved schedule is restored on resume unless the command line sets one."""
    assert model_cfg_from_dict({"d_model": 128}).state_reset_every == 0
    assert model_cfg_from_dict({"state_reset_every": 96}).state_reset_every == 96
    cfg = TrainCfg()
    cfg.model.state_reset_every = 48
    restore_model(cfg, {"train": {"model": {"d_model": 128}}}, "x.pt")
    assert cfg.model.state_reset_every == 0
    restore_model(cfg, {"train": {"model": {"state_reset_every": 96}}}, "x.pt")
    assert cfg.model.state_reset_every == 96
    cfg.model.state_reset_every = 24
    restore_model(cfg, {"train": {"model": {"state_reset_every": 96}}}, "x.pt", keep={"state_reset_every"})
    assert cfg.model.state_reset_every == 24


def test_evaluation_report_names_the_schedule_the_runs_used():
    from loco_warp.commands.evaluate import _state_resets

    args = argparse.Namespace(state_reset_every=None)
    assert _state_resets(args, [{"state_reset_every": 96}, {"state_reset_every": 96}]) == 96
    assert _state_resets(args, [{"state_reset_every": 96}, {"state_reset_every": 0}]) is None
    assert _state_resets(argparse.Namespace(state_reset_every=0), [{"state_reset_every": 96}]) == 0


def test_a_rollout_outside_training_keeps_the_models_schedule():
    """evaluate.py and play.py wrap the policy in the schedule its model was trained with; the flag's value (0:
    carried) replaces it; a model without a state is left alone."""
    from types import SimpleNamespace

    from loco_warp.evaluation import StateResets, with_state_resets

    def policy(obs):
        return obs

    mamba = SimpleNamespace(is_recurrent=True, state_reset_every=96)
    wrapped = with_state_resets(policy, mamba, 4, "cpu")
    assert isinstance(wrapped, StateResets) and wrapped.every == 96 and wrapped.policy is policy
    assert with_state_resets(policy, mamba, 4, "cpu", every=24).every == 24
    assert with_state_resets(policy, mamba, 4, "cpu", every=0) is policy
    assert with_state_resets(policy, SimpleNamespace(is_recurrent=True, state_reset_every=0), 4, "cpu") is policy
    assert with_state_resets(policy, SimpleNamespace(is_recurrent=False, state_reset_every=96), 4, "cpu") is policy
    ppo = _ppo(3, 4, state_reset_every=48)
    assert ppo.actor.state_reset_every == 48 and ppo.state_reset_every == 48
