"""The env step without a host sync (``EnvCfg.sync_free_resets``): the reset path with no env done changes
nothing, a sync-free step asks the host nothing, and the logger averages only the steps that ended episodes."""

from __future__ import annotations

import contextlib

import pytest
import torch
from conftest import make_env

from loco_warp.episode_log import EPISODES_ENDED, drop_idle_steps
from loco_warp.runner import make_runner
from loco_warp.train_cfg import ModelCfg, TrainCfg


@pytest.fixture(scope="module")
def sync_free_env():
    """thin_obstacle (obstacle layout and physics randomization at every reset), 4 envs, short episodes."""
    return make_env("thin_obstacle", 4, episode_length=12, sync_free_resets=True)


def _state(env) -> dict[str, torch.Tensor]:
    """Copies of every tensor the env and its simulation hold (their own attributes, dict values, the model's
    and state's Warp arrays as torch views)."""
    import warp as wp

    out = {}
    for owner_name, owner in (("env", env), ("sim", env.sim), ("model", env.sim.model), ("state", env.sim.state_0)):
        for k, v in vars(owner).items():
            if isinstance(v, torch.Tensor):
                out[f"{owner_name}.{k}"] = v.detach().clone()
            elif isinstance(v, dict):
                out.update({f"{owner_name}.{k}[{kk}]": vv.detach().clone() for kk, vv in v.items()
                            if isinstance(vv, torch.Tensor)})
            elif isinstance(v, wp.array) and v.device.is_cpu and v.size > 0:
                a = v.numpy()
                if a.dtype.kind in "biuf":  # numbers, vectors, transforms (not structs)
                    out[f"{owner_name}.{k}"] = torch.from_numpy(a.copy())
    return out


@pytest.mark.parametrize("task", ["thin_obstacle", "thin_obstacle_rugged", "dynamic_obstacle", "thin_walls", "rugged"])
def test_the_reset_path_with_no_env_done_changes_nothing(task, sync_free_env):
    """Every registered task's reset path (its curricula and reset events included) with an empty mask."""
    env = sync_free_env if task == "thin_obstacle" else make_env(task, 4, episode_length=12, sync_free_resets=True)
    env.get_observations()
    for _ in range(3):
        env.step(torch.zeros(env.num_envs, env.num_actions))
    before = _state(env)
    none = torch.zeros(env.num_envs, dtype=torch.bool)
    env._log_episodes(none, none)
    env._reset_envs(none)
    after = _state(env)
    assert before.keys() == after.keys() and len(before) > 50
    changed = [k for k in before if not torch.equal(torch.nan_to_num(before[k].float(), 1e30),
                                                    torch.nan_to_num(after[k].float(), 1e30))]
    assert not changed, changed
    assert float(env.extras["log"][EPISODES_ENDED]) == 0.0


@contextlib.contextmanager
def _count_host_syncs():
    """Counts the calls that read a tensor's values on the host (on a GPU each waits for the device's queue):
    ``bool``/``int``/``float`` of a tensor, ``item``, ``tolist``, ``numpy``, ``nonzero`` and boolean-mask
    indexing."""
    calls = []
    T = torch.Tensor
    saved = {name: getattr(T, name) for name in ("__bool__", "__int__", "__float__", "item", "tolist", "numpy",
                                                   "nonzero", "__getitem__")}

    def counting(name):
        f = saved[name]

        def g(self, *a, **k):
            if name != "__getitem__" or any(isinstance(i, T) and i.dtype == torch.bool
                                            for i in (a[0] if isinstance(a[0], tuple) else (a[0],))):
                calls.append(name)
            return f(self, *a, **k)
        return g

    try:
        for name in saved:
            setattr(T, name, counting(name))
        yield calls
    finally:
        for name, f in saved.items():
            setattr(T, name, f)


def test_a_sync_free_step_reads_nothing_on_the_host(sync_free_env):
    env = sync_free_env
    env.get_observations()
    actions = torch.zeros(env.num_envs, env.num_actions)
    ended = 0
    with _count_host_syncs() as calls:
        for _ in range(15):  # past the 12-step time-out: every env resets once
            _, _, dones, _ = env.step(actions)
            ended += dones.sum()  # a tensor: no sync
    assert calls == []
    assert int(ended) >= env.num_envs
    # The CPU default asks once a step: the counter sees it.
    env.sync_free_resets = False
    try:
        with _count_host_syncs() as calls:
            for _ in range(3):
                env.step(actions)
        assert calls == ["__bool__"] * 3
    finally:
        env.sync_free_resets = True


def test_drop_idle_steps_keeps_the_steps_that_ended_episodes():
    steps = [{"distance": torch.tensor(2.0), EPISODES_ENDED: torch.tensor(3.0)},
             {"distance": torch.tensor(0.0), EPISODES_ENDED: torch.tensor(0.0)},
             {},  # a step that logged nothing (the CPU env's idle step)
             {"distance": torch.tensor(4.0), EPISODES_ENDED: torch.tensor(1.0)}]
    drop_idle_steps(steps)
    assert steps == [{"distance": torch.tensor(2.0)}, {}, {"distance": torch.tensor(4.0)}]
    drop_idle_steps(steps)  # nothing left to drop
    assert len(steps) == 3


def test_the_trainer_averages_only_the_steps_that_ended_episodes(sync_free_env, tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    env = sync_free_env
    steps = 8
    cfg = TrainCfg(policy="proprio_mlp", num_steps_per_env=steps, save_interval=1,
                   model=ModelCfg(proprio_hidden=(32,), head_hidden=(32,)))
    runner, _ = make_runner(env, cfg, log_dir=str(tmp_path))
    logged = []  # (ended, time-out share) of every step, as the env logged them
    step = env.step

    def recording_step(actions):
        out = step(actions)
        log = out[3]["log"]
        logged.append((float(log[EPISODES_ENDED]), float(log["term_time_out"])))
        return out

    env.step = recording_step
    try:
        runner.learn(3)
    finally:
        del env.step
    ea = EventAccumulator(str(tmp_path))
    ea.Reload()
    tags = ea.Tags()["scalars"]
    assert f"Episode/{EPISODES_ENDED}" not in tags
    shares = {e.step: e.value for e in ea.Scalars("Episode/term_time_out")}
    idle_steps = 0
    for it in range(3):
        rows = logged[it * steps:(it + 1) * steps]
        ended = [share for n, share in rows if n > 0]
        idle_steps += len(rows) - len(ended)
        if ended:
            assert shares[it] == pytest.approx(sum(ended) / len(ended), abs=1e-6), (it, rows)
        else:
            assert it not in shares
    assert idle_steps > 0 and len(shares) > 0  # the case it checks: idle steps beside steps that ended episodes


def test_training_leaves_the_choice_to_the_device_and_evaluation_asks():
    from types import SimpleNamespace

    from loco_warp.runner import build_configs

    args = SimpleNamespace(task="thin_obstacle", set=[])
    assert build_configs(args)[1].sync_free_resets is None  # off the CPU: sync-free
    assert build_configs(args, play=True)[1].sync_free_resets is False  # evaluate.py, play.py: they sync anyway
    args.set = ["env.sync_free_resets=True"]
    assert build_configs(args, play=True)[1].sync_free_resets is True  # --set still decides
