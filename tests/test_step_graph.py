"""The env step through the step graph (``EnvCfg.cuda_graph_step``, loco_warp/step_graph.py), on the CPU, where
its graphed phases run eagerly through the same state buffers and write-backs as on CUDA: the same outputs and
state as the eager step bit for bit, copies for outputs, host-state changes in a graphed phase refused, external
rebinding carried into the buffers, and a training run equal to the eager one."""

from __future__ import annotations

import pytest
import torch
from conftest import make_env

from loco_warp.runner import make_runner
from loco_warp.step_graph import StateTree, StepGraphError, apply_copies
from loco_warp.train_cfg import ModelCfg, TrainCfg


def _pair(task: str, **overrides):
    kw = {"episode_length": 6, "sync_free_resets": True, **overrides}
    return make_env(task, 4, **kw), make_env(task, 4, cuda_graph_step=True, **kw)


def _actions(n: int, steps: int, num_actions: int, seed: int = 0) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return [torch.rand(n, num_actions, generator=g) * 2 - 1 for _ in range(steps)]


def _equal_outputs(a, b) -> list[str]:
    (oa, ra, da, ea), (ob, rb, db, eb) = a, b
    bad = [f"obs.{k}" for k in oa.keys() if not torch.equal(oa[k], ob[k])]  # noqa: SIM118 (a TensorDict)
    bad += [k for k, x, y in (("rewards", ra, rb), ("dones", da, db), ("time_outs", ea["time_outs"],
                                                                         eb["time_outs"])) if not torch.equal(x, y)]
    bad += [f"log.{k}" for k in ea["log"] if not torch.equal(torch.as_tensor(ea["log"][k]),
                                                            torch.as_tensor(eb["log"][k]))]
    bad += [f"episodes.{k}" for k in ea["episodes"] if not torch.equal(ea["episodes"][k], eb["episodes"][k])]
    return bad


def _tensors(env) -> dict[str, torch.Tensor]:
    """Every tensor of the env's state tree, by path."""
    out = {}

    def walk(obj, path, seen):
        if id(obj) in seen:
            return
        seen.add(id(obj))
        tree = StateTree(obj)
        for key, leaf in tree.root.children.items():
            if isinstance(leaf, torch.Tensor):
                out[f"{path}.{key}"] = leaf
            elif hasattr(leaf, "obj"):
                walk(leaf.obj, f"{path}.{key}", seen)
    walk(env, "env", set())
    return out


@pytest.mark.parametrize("task", ["thin_obstacle", "dynamic_obstacle", "rugged"])
def test_the_graph_step_is_the_eager_step(task):
    """Random actions, 6-step episodes (resets with real masks), 20 steps: every output and every state tensor
    equal bit for bit (dynamic_obstacle: an interval event; rugged: terrain and its curriculum)."""
    eager, graph = _pair(task)
    for i, act in enumerate(_actions(4, 20, eager.num_actions)):
        bad = _equal_outputs(eager.step(act), graph.step(act.clone()))
        assert not bad, (i, bad)
    assert graph.step_graph.calls == 20 and graph.step_graph.tree.private
    assert len(graph.step_graph.tree.rebound) > 20  # the slots the step rebinds got buffers of their own
    a, b = _tensors(eager), _tensors(graph)
    assert a.keys() == b.keys() and len(a) > 80
    assert [k for k in a if not torch.equal(a[k], b[k])] == []


def test_outputs_are_copies():
    _, env = _pair("thin_obstacle")
    outs = [env.step(act) for act in _actions(4, 4, env.num_actions)]
    obs, rew, dones, extras = outs[2]
    kept = obs.clone(), rew.clone(), dones.clone(), {k: v.clone() for k, v in extras["log"].items()}
    env.step(torch.ones(4, env.num_actions))
    assert torch.equal(obs["proprio"], kept[0]["proprio"]) and torch.equal(obs["depth"], kept[0]["depth"])
    assert torch.equal(rew, kept[1]) and torch.equal(dones, kept[2])
    assert all(torch.equal(extras["log"][k], v) for k, v in kept[3].items())
    assert obs["depth"].data_ptr() != env._obs["depth"].data_ptr()


def test_rebinding_from_outside_reaches_the_buffers():
    """rsl-rl's random episode lengths rebind ``episode_length_buf`` between steps (``init_at_random_ep_len``)."""
    eager, graph = _pair("thin_obstacle", episode_length=40)
    acts = _actions(4, 8, eager.num_actions)
    for act in acts[:4]:
        eager.step(act)
        graph.step(act)
    buffer = graph.episode_length_buf
    for env in (eager, graph):
        env.episode_length_buf = torch.tensor([39, 38, 1, 0])
    for i, act in enumerate(acts[4:]):
        bad = _equal_outputs(eager.step(act), graph.step(act))
        assert not bad, (i, bad)
    assert graph.episode_length_buf is buffer


def _more_density(env):
    env.obstacle_density += 0.5  # a replay would not do this


def _new_state(env):
    env.extra_state = torch.zeros(4)


@pytest.mark.parametrize(("phase", "breach", "message"), [
    ("outcome", _more_density, "obstacle_density changed on the host"),
    ("finish", _new_state, "extra_state is new"),
])
def test_a_graphed_phase_that_breaks_the_contract_after_the_warm_up_is_refused(phase, breach, message):
    _, env = _pair("thin_obstacle")
    for act in _actions(4, 3, env.num_actions):
        env.step(act)
    run = getattr(env, f"_phase_{phase}")

    def breaking():
        run()
        breach(env)

    setattr(env, f"_phase_{phase}", breaking)
    with pytest.raises(StepGraphError, match=message):
        env.step(torch.zeros(4, env.num_actions))


def test_the_graph_step_needs_the_sync_free_step():
    with pytest.raises(ValueError, match="sync-free"):
        make_env("thin_walls", 2, sync_free_resets=False, cuda_graph_step=True)


def test_copies_are_one_parallel_assignment():
    a, b = torch.tensor([1.0, 2.0]), torch.tensor([3.0, 4.0])
    apply_copies([(a, b), (b, a)])  # a swap
    assert a.tolist() == [3.0, 4.0] and b.tolist() == [1.0, 2.0]
    c = torch.arange(4.0)
    d = torch.zeros(2)
    apply_copies([(c[:2], c[2:]), (d, c[:2])])  # a source that is a view of a destination
    assert c.tolist() == [2.0, 3.0, 2.0, 3.0] and d.tolist() == [0.0, 1.0]


def test_training_through_the_graph_step_is_the_eager_training():
    """Two iterations of the trainer from the same seed: the same losses and the same weights."""
    cfg = lambda: TrainCfg(policy="proprio_mlp", num_steps_per_env=6,
                           model=ModelCfg(proprio_hidden=(32,), head_hidden=(32,)))
    results = []
    for graph in (False, True):
        env = make_env("thin_obstacle", 4, episode_length=10, sync_free_resets=True, cuda_graph_step=graph)
        torch.manual_seed(0)
        runner, _ = make_runner(env, cfg(), log_dir=None)
        runner.learn(2, init_at_random_ep_len=True)
        results.append({k: v.clone() for k, v in runner.alg.get_policy().state_dict().items()})
    assert results[0].keys() == results[1].keys()
    assert all(torch.equal(results[0][k], results[1][k]) for k in results[0])


def test_the_default_is_on_for_a_sync_free_cuda_step_only():
    from types import SimpleNamespace

    from loco_warp.runner import build_configs

    assert make_env("thin_walls", 2).step_graph is None  # the CPU: off
    args = SimpleNamespace(task="thin_obstacle", set=[])
    assert build_configs(args)[1].cuda_graph_step is None  # training: the device decides
    assert build_configs(args, play=True)[1].cuda_graph_step is False  # evaluate.py, play.py step synced
    env = make_env("thin_walls", 2, cuda_graph_step=True)  # asked for on the CPU: the sync-free step, eagerly
    assert env.sync_free_resets and env.step_graph is not None and not env.step_graph.cuda


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_the_graph_step_on_cuda_matches_the_eager_step():
    """On CUDA the four phases are captured, and the graph env stays within what two eager envs differ by (the GPU's
    physics is not bit-reproducible run to run): the same dones, rewards and proprioception within 1e-3."""
    envs = [make_env("thin_obstacle", 16, episode_length=6, device="cuda", cuda_graph_step=graph)
            for graph in (False, True)]
    with torch.inference_mode():
        for act in _actions(16, 20, envs[0].num_actions):
            (oa, ra, da, _), (ob, rb, db, _) = (env.step(act.cuda()) for env in envs)
            assert torch.equal(da, db)
            assert torch.allclose(ra, rb, atol=1e-3) and torch.allclose(oa["proprio"], ob["proprio"], atol=1e-3)
    sg = envs[1].step_graph
    assert sg.failed is None and sorted(sg.graphs) == sorted(name for name, g in envs[1].STEP_PHASES if g)


def test_a_constant_shared_with_a_rebound_slot_stays_constant():
    """A slot rebound in the warm-up gets a buffer of its own, also where it held (or was bound to) a tensor another
    slot keeps, such as the env's all-False mask: copies into it never reach that tensor."""
    const = torch.zeros(3)
    state = {"const": const, "x": const, "y": torch.ones(3)}
    tree = StateTree(state)
    state["x"], state["y"] = torch.ones(3), const  # the warm-up: x leaves the constant, y takes it
    apply_copies(tree.sync(allow_host=False, where="warm-up"))
    assert tree.privatize() == 2
    assert state["const"] is const and state["x"] is not const and state["y"] is not const
    state["x"], state["y"] = torch.full((3,), 2.0), torch.full((3,), 3.0)
    apply_copies(tree.sync(allow_host=False, where="step"))
    assert const.tolist() == [0.0, 0.0, 0.0]
    assert state["x"].tolist() == [2.0] * 3 and state["y"].tolist() == [3.0] * 3
