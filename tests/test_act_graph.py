"""train.ppo.cuda_graph_act: the act step through ActGraph's static buffers gives what rsl-rl's eager act gives.

On the CPU the graph's step runs eagerly through the same buffers, so with the same seeds everything is equal bit
for bit: actions, values, log-probs, distribution parameters, the stored hidden states (the state that went into
each step, and into step 0 for the packed storage), the actor's state after the resets, and the update after it.
On CUDA the captured graph samples other noise; scripts/gpu_host/graphcheck.py compares what does not depend on it
(run here too when CUDA is there)."""

from __future__ import annotations

import os
import runpy

import pytest
import torch
from rsl_rl.utils import resolve_class
from tensordict import TensorDict

from loco_warp.act_graph import ActGraph
from loco_warp.models import model_cfgs
from loco_warp.models.storage import PackedRolloutStorage
from loco_warp.train_cfg import ModelCfg, TrainCfg, to_rsl_rl

SMALL = {"d_model": 32, "num_tokens": 32, "proprio_hidden": (32,), "head_hidden": (32,)}
GROUPS = {"actor": ["proprio", "depth"], "critic": ["proprio", "depth"]}
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _obs(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"proprio": torch.randn(n, 93, generator=g), "depth": torch.rand(n, 4, 64, 64, generator=g),
                       "unread": torch.randn(n, 3, generator=g)}, batch_size=[n])


def _ppo(policy="mamba", shared=True, packed=True, n=6, t=5, graph=False, **model):
    torch.manual_seed(0)
    actor_cfg, critic_cfg, alg = model_cfgs(policy, shared_trunk=shared, **SMALL, **model)
    a_cls, a_cfg = resolve_class(actor_cfg)
    c_cls, c_cfg = resolve_class(critic_cfg)
    actor = a_cls(_obs(n), GROUPS, "actor", 12, **a_cfg)
    critic = c_cls(_obs(n), GROUPS, "critic", 1, **c_cfg)
    alg_cls = resolve_class({"class_name": alg})[0]
    storage = alg_cls.storage_class(actor, packed)("rl", n, t, _obs(n), [12])
    return alg_cls(actor, critic, storage, num_mini_batches=2, num_learning_epochs=1, packed_trajectories=packed,
                   cuda_graph_act=graph)


def _state(state, like=None):
    """A copy of a (ssm, conv) state; zeros shaped like ``like`` where there is none (the zero state)."""
    if state is None:
        return None if like is None else tuple(torch.zeros_like(s) for s in like)
    return tuple(s.clone() for s in state)


def _equal(a, b, none_is_zero: bool = False) -> bool:
    """Equal tensors (nested in tuples); with ``none_is_zero`` a missing state equals an all-zero one (rsl-rl
    stores None for a model's state before its first step, the graph the zeros it started from)."""
    if a is None or b is None:
        other = b if a is None else a
        return other is None or (none_is_zero and all(not s.any() for s in other))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k], none_is_zero) for k in a)
    if isinstance(a, tuple | list):
        return len(a) == len(b) and all(_equal(x, y, none_is_zero) for x, y in zip(a, b, strict=True))
    return torch.equal(a, b)


def _run(ppo, n, t, rollouts=2, seed=1) -> list[dict]:
    """``rollouts`` rollouts of ``t`` steps through act / process_env_step (episode ends and time-outs inside),
    each followed by the returns and an update; a record of every step and of the storage before each update."""
    g = torch.Generator().manual_seed(seed)
    recs = []
    for r in range(rollouts):
        start_a, start_c = _state(ppo.actor.get_hidden_state()), _state(ppo.critic.get_hidden_state())
        with torch.inference_mode():
            for step in range(t):
                k = r * t + step
                obs = _obs(n, 100 + k)
                before = (_state(ppo.actor.get_hidden_state()), _state(ppo.critic.get_hidden_state()))
                torch.manual_seed(1000 + k)
                actions = ppo.act(obs)
                tr = ppo.transition
                stored = tuple(_state(h) for h in tr.hidden_states)
                # the transition holds the state that went into the step (zeros when the model had none) ...
                for b, s in zip(before, stored, strict=True):
                    assert _equal(_state(b, like=s), s)
                # ... not the state the actor carries out of it
                if ppo.actor.is_recurrent:
                    assert not _equal(stored[0], _state(ppo.actor.get_hidden_state()))
                rec = {"actions": actions.clone(), "values": tr.values.clone(), "logp": tr.actions_log_prob.clone(),
                       "params": tuple(p.clone() for p in tr.distribution_params), "state_in": stored}
                dones = torch.rand(n, generator=g) < 0.3
                time_outs = dones & (torch.rand(n, generator=g) < 0.5)
                ppo.process_env_step(obs, torch.randn(n, generator=g), dones, {"time_outs": time_outs})
                rec["state_after_reset"] = (_state(ppo.actor.get_hidden_state()),
                                            _state(ppo.critic.get_hidden_state()))
                recs.append(rec)
            ppo.compute_returns(_obs(n, 999 + r))
        st = ppo.storage
        saved = {name: [s.clone() for s in getattr(st, name)] if getattr(st, name) is not None else None
                 for name in ("saved_hidden_state_a", "saved_hidden_state_c")}
        if isinstance(st, PackedRolloutStorage) and r > 0:  # the state that went into step 0, carried from before
            for name, start in (("saved_hidden_state_a", start_a), ("saved_hidden_state_c", start_c)):
                if start is not None:
                    assert _equal(tuple(s[0] for s in saved[name]), start)
        recs.append({"storage": (st.actions.clone(), st.values.clone(), st.actions_log_prob.clone(),
                                 st.returns.clone(), saved)})
        torch.manual_seed(5000 + r)
        ppo.update()
        recs.append({"weights": {k: v.clone() for k, v in {**ppo.actor.state_dict(),
                                                          **ppo.critic.state_dict()}.items()}})
    return recs


@pytest.mark.parametrize("policy,shared,packed,model", [
    ("mamba", True, True, {}),
    ("mamba", True, False, {}),
    ("mamba", False, True, {"proprio_normalization": True}),
    ("transformer", True, True, {}),
    ("proprio_mlp", False, True, {"proprio_normalization": True}),
])
def test_graph_act_equals_eager_act(policy, shared, packed, model):
    """Same seeds, two rollouts with episode ends and an update after each: the lever changes nothing, for the
    recurrent mamba (shared trunk; a separate recurrent critic; rsl-rl's padded storage) and non-recurrent
    backbones; the running normalization updated in between is read on the next rollout."""
    n, t = 6, 5
    eager = _ppo(policy, shared, packed, n, t, graph=False, **model)
    graph = _ppo(policy, shared, packed, n, t, graph=True, **model)
    assert eager.act_graph is None and isinstance(graph.act_graph, ActGraph)
    a, b = _run(eager, n, t), _run(graph, n, t)
    assert len(a) == len(b)
    for i, (ra, rb) in enumerate(zip(a, b, strict=True)):
        assert ra.keys() == rb.keys()
        for k in ra:
            same = _storage_equal(ra[k], rb[k]) if k == "storage" else _equal(ra[k], rb[k], k == "state_in")
            assert same, (i, k)
    assert graph.act_graph.captures == 1  # updates and resets change nothing the graph is keyed on
    assert graph.act_graph.graph is None  # the CPU runs the step eagerly
    read = {"proprio"} if policy == "proprio_mlp" else {"proprio", "depth"}
    assert set(graph.act_graph._obs.keys()) == read  # the groups the models read, not every group


def _storage_equal(a, b) -> bool:
    """Storage records: equal, where rsl-rl keeps no start state for an eager model whose state was still None
    (zeros, i.e. what the graph stores)."""
    *tensors, sa = a
    *tensors_b, sb = b
    if not _equal(tuple(tensors), tuple(tensors_b)):
        return False
    return all(_equal(sa[name], sb[name], none_is_zero=True) for name in sa)


class _FakeGraph:
    """A captured graph's stand-in on the CPU: ``replay`` recomputes the step and puts it into the very output
    tensors the capture returned (a replay rewrites the graph's output memory)."""

    def __init__(self, act_graph: ActGraph, out):
        self.act_graph, self.out = act_graph, out

    def replay(self):
        with torch.inference_mode():
            _set(self.out, self.act_graph._step())


def _set(dst, src):
    if isinstance(dst, tuple):
        for d, s_ in zip(dst, src, strict=True):
            _set(d, s_)
    else:
        dst.set_(src)


def _fake_capture(self, obs, device):
    """ActGraph._capture on the CPU: the warm-ups and the capture run the step (the RNG put back, as the noise of a
    real capture is no draw of the eager generator), and the capture's outputs hold nothing yet (NaN), as no
    kernel runs while a graph is captured."""
    rng = torch.get_rng_state()
    self._load(obs)
    with torch.inference_mode():
        for _ in range(self.num_warmup):
            self._step()
        out = self._step()
        _set(out, _tree_map(out, lambda t: torch.full_like(t, float("nan"))))
    torch.set_rng_state(rng)
    self.graph, self._out = _FakeGraph(self, out), out


def _tree_map(x, fn):
    return tuple(_tree_map(y, fn) for y in x) if isinstance(x, tuple) else fn(x)


@pytest.fixture
def fake_capture(monkeypatch):
    """Run ActGraph's capture path on the CPU with :func:`_fake_capture` in place of torch.cuda.graph."""
    monkeypatch.setattr(ActGraph, "_capturable", staticmethod(lambda device: True))
    monkeypatch.setattr(ActGraph, "_capture", _fake_capture)


@pytest.mark.parametrize("policy,shared", [("mamba", True), ("mamba", False), ("transformer", True)])
def test_captured_path_equals_eager_act(fake_capture, policy, shared):
    """The capture path's bookkeeping (outputs that a replay rewrites in place, the state carried into the first
    step put back after the capture left the capture's unwritten output state on the models) gives the eager
    act's transitions, states and updates."""
    n, t = 6, 5
    eager = _ppo(policy, shared, True, n, t, graph=False)
    graph = _ppo(policy, shared, True, n, t, graph=True)
    a, b = _run(eager, n, t), _run(graph, n, t)
    assert isinstance(graph.act_graph.graph, _FakeGraph) and graph.act_graph.captures == 1
    for i, (ra, rb) in enumerate(zip(a, b, strict=True)):
        for k in ra:
            same = _storage_equal(ra[k], rb[k]) if k == "storage" else _equal(ra[k], rb[k], k == "state_in")
            assert same, (i, k)


@pytest.mark.parametrize("capture", [False, True], ids=["eager", "fake_capture"])
def test_graph_act_rebuilds_when_its_inputs_change(request, capture):
    """A new batch size, a parameter that moved and a mode change rebuild the buffers (a capture on CUDA); the
    step after each is still the eager one (a carried state of another batch size counts as none)."""
    if capture:
        request.getfixturevalue("fake_capture")
    eager, graph = _ppo(graph=False), _ppo(graph=True)

    def both(obs, seed):
        out = []
        for ppo in (eager, graph):
            torch.manual_seed(seed)
            with torch.inference_mode():
                out.append((ppo.act(obs).clone(), ppo.transition.values.clone(), _state(ppo.actor.hidden_state)))
        assert _equal(out[0], out[1])
        return out[1]

    both(_obs(6, 1), 1)
    both(_obs(6, 2), 2)
    assert graph.act_graph.captures == 1
    actions, _, state = both(_obs(4, 3), 3)
    assert graph.act_graph.captures == 2 and actions.shape == (4, 12) and state[0].shape[1] == 4
    for ppo in (eager, graph):  # the same tensor replaced in both, e.g. by .to() or param.data = ...
        w = ppo.actor.head[-1].weight
        w.data = w.data.clone() * 1.5
    both(_obs(4, 4), 4)
    assert graph.act_graph.captures == 3
    for ppo in (eager, graph):
        ppo.eval_mode()
    both(_obs(4, 5), 5)
    assert graph.act_graph.captures == 4


def test_graph_act_outside_inference_mode():
    """The buffers are normal tensors: an act under no_grad (not the rollout's inference mode) works too, and
    gives no tensor that tracks gradients."""
    eager, graph = _ppo("mamba", graph=False), _ppo("mamba", graph=True)
    for obs_seed in (1, 2):
        out = []
        for ppo in (eager, graph):
            torch.manual_seed(obs_seed)
            with torch.no_grad():
                out.append((ppo.act(_obs(6, obs_seed)).clone(), ppo.transition.actions_log_prob.clone()))
        assert _equal(out[0], out[1])
    with torch.inference_mode():
        graph.act(_obs(6, 3))
    graph.act(_obs(6, 4))  # grad mode, after an inference-mode step
    assert not graph.transition.values.requires_grad and not graph.actor.hidden_state[0].requires_grad


def test_torch_compile_and_the_lever_are_a_clear_error():
    graph = _ppo(graph=True)
    with pytest.raises(ValueError, match="cuda_graph_act and torch_compile_mode='default' do not combine"):
        graph.compile("default")
    graph.compile(None)  # no compile: fine
    _ppo(graph=False).compile(None)
    with pytest.raises(ValueError, match="torch.compile'd"):
        ActGraph(torch.compile(graph.actor), graph.critic)
    graph.actor = torch.compile(graph._raw_actor)  # replaced behind the algorithm's back
    with pytest.raises(ValueError, match="replaced"), torch.inference_mode():
        graph.act(_obs(6))


def test_the_lever_reaches_the_algorithm_through_the_train_config():
    """train.ppo.cuda_graph_act (None by default: on a CUDA device only) -> to_rsl_rl -> construct_algorithm ->
    LocoPPO(cuda_graph_act)."""
    from types import SimpleNamespace

    from rsl_rl.utils import resolve_callable

    assert TrainCfg().ppo.cuda_graph_act is None
    assert to_rsl_rl(TrainCfg(), 4)["algorithm"]["cuda_graph_act"] is None
    cfg = TrainCfg(policy="mamba", model=ModelCfg(**SMALL))
    rsl = {**to_rsl_rl(cfg, 4), "multi_gpu": None}
    env = SimpleNamespace(num_envs=4, num_actions=12)
    alg = resolve_callable(rsl["algorithm"]["class_name"]).construct_algorithm(_obs(4), env, rsl, "cpu")
    assert alg.act_graph is None and alg.cuda_graph_act_auto  # left to the device: the CPU acts eagerly
    for shared in (True, False):
        cfg = TrainCfg(policy="mamba", shared_trunk=shared, model=ModelCfg(**SMALL))
        cfg.ppo.cuda_graph_act = True
        rsl = {**to_rsl_rl(cfg, 4), "multi_gpu": None}
        obs = _obs(4)
        alg = resolve_callable(rsl["algorithm"]["class_name"]).construct_algorithm(
            obs, SimpleNamespace(num_envs=4, num_actions=12), rsl, "cpu")
        assert isinstance(alg.act_graph, ActGraph) and alg.act_graph.actor is alg.actor
        with torch.inference_mode():
            assert alg.act(obs).shape == (4, 12)
        rsl["torch_compile_mode"] = "default"
        with pytest.raises(ValueError, match="do not combine"):
            resolve_callable(rsl["algorithm"]["class_name"]).construct_algorithm(
                obs, SimpleNamespace(num_envs=4, num_actions=12), rsl, "cpu")

    # Left to the device where it is on (a CUDA device; here put on by hand): torch.compile drops the graph.
    alg = resolve_callable(rsl["algorithm"]["class_name"]).construct_algorithm(
        obs, SimpleNamespace(num_envs=4, num_actions=12), {**rsl, "torch_compile_mode": None,
        "algorithm": {**rsl["algorithm"], "cuda_graph_act": None}}, "cpu")
    alg.act_graph = ActGraph(alg.actor, alg.critic)
    alg.compile("default")
    assert alg.act_graph is None and alg.actor is not alg._raw_actor


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graph_matches_the_eager_act_on_cuda():
    """The captured graph against the eager act on CUDA (graphcheck.py's check, smaller): values, distribution
    parameters, states in and out, the storage's start states, log-probs of given actions, the same noise on both
    means, and noise that is new at every replay."""
    check = runpy.run_path(os.path.join(ROOT, "scripts", "gpu_host", "graphcheck.py"), run_name="graphcheck")
    for name, case in check["CASES"].items():
        d = check["check"](case, 64, 30, "cuda")
        bad = {k: d.max[k] for k, ok in d.ok.items() if not ok}
        assert not bad, (name, bad)
