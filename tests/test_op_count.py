"""``benchmark.py --count_ops``: torch ops of an env step by part, and host-to-device copies among them."""

from __future__ import annotations

import torch
from conftest import make_env

from loco_warp.config import EventTerm
from loco_warp.op_count import ROLLOUT_PARTS, format_op_counts, graph_step_op_counts, rollout_op_counts, step_op_counts
from loco_warp.runner import make_runner
from loco_warp.train_cfg import TrainCfg


def _list_index(env, env_mask):
    """A reset event that writes through a Python list index: a host-to-device copy on a GPU."""
    env.kp[[0, 1]] = torch.where(env_mask[[0, 1]], env.kp[[0, 1]], env.kp[[0, 1]])


def test_the_reset_parts_count_only_in_the_step_that_resets_and_no_step_copies_from_the_host():
    env = make_env("thin_walls", 4, camera__enabled=False)
    counts = step_op_counts(env)
    quiet, reset = counts["no_reset"], counts["reset"]
    assert "_reset_envs" not in quiet["parts"] and "event:randomize_physics" not in quiet["parts"]
    assert reset["parts"]["_reset_envs"] > 0 and reset["parts"]["event:randomize_physics"] > 0
    assert reset["parts"]["_compute_observations"] == quiet["parts"]["_compute_observations"]  # same work
    assert reset["total"] == sum(reset["parts"].values()) > quiet["total"]
    assert quiet["host_copies"] == 0 and reset["host_copies"] == 0  # the library writes through slices
    assert env._log_episodes.__func__ is type(env)._log_episodes  # the counting wrappers are gone
    assert "action_map" not in type(env).__dict__ and callable(env.action_map)  # an instance attribute, kept
    table = format_op_counts(counts)
    assert "event:randomize_physics" in table and table.splitlines()[-1].split()[-2:] == ["0", "0"]


def test_a_list_index_in_a_reset_event_is_counted_as_host_copies_of_that_event():
    env = make_env("thin_walls", 4, camera__enabled=False, events={"list_index": EventTerm(func=_list_index)})
    counts = step_op_counts(env)
    assert counts["no_reset"]["host_copies"] == 0
    assert counts["reset"]["host_copies"] >= 1 and counts["reset"]["parts"]["event:_list_index"] > 0


def test_a_rollout_step_counts_the_policy_apart_from_the_env_and_leaves_the_runner_as_it_was():
    """The policy's act (actor, critic), the env step and the storage are counted apart; the env step's share is
    the env's own count of a quiet step (same code), and the runner trains on afterwards."""
    env = make_env("thin_walls", 4, camera__enabled=False)
    cfg = TrainCfg(policy="proprio_mlp", num_steps_per_env=4)
    runner, _ = make_runner(env, cfg, log_dir=None)
    quiet = step_op_counts(env)["no_reset"]["total"]
    counts = rollout_op_counts(runner)
    assert set(counts["parts"]) <= set(ROLLOUT_PARTS)
    assert counts["parts"]["act: actor"] > 0 and counts["parts"]["process_env_step"] > 0
    assert counts["parts"]["env.step"] == quiet and counts["host_copies"] == 0
    assert counts["total"] == sum(counts["parts"].values())
    assert "forward" not in runner.alg.actor.__dict__  # the counting wrappers are gone
    runner.learn(1)


def test_the_step_graph_launches_the_eager_phases_ops_only():
    """Through the step graph a step launches its eager phases' ops and its own (write-backs, output copies); the
    graphed phases' ops are the rest of the eager step's."""
    env = make_env("thin_obstacle", 4, sync_free_resets=True)
    eager = step_op_counts(env)["no_reset"]["total"]
    counts = graph_step_op_counts(env)
    assert set(counts["phases"]) == {name for name, _ in env.STEP_PHASES}
    graphed = {name for name, g in env.STEP_PHASES if g}
    assert counts["graphed"] == sum(v for k, v in counts["phases"].items() if k in graphed)
    assert abs(counts["graphed"] + counts["eager"] - eager) <= 2  # the same step, phase by phase
    assert counts["phases"]["reset_events"] > 0 and counts["graph_copies"] > 0
    assert counts["launched"] == counts["eager"] + counts["own"] - counts["graph_copies"] < eager / 2
