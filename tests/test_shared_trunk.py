"""The paper's shared trunk: one backbone, a policy head and a value head, trained through rsl-rl's PPO."""

from __future__ import annotations

import math

import pytest
import torch
from rsl_rl.storage import RolloutStorage
from rsl_rl.utils import resolve_class
from tensordict import TensorDict

from loco_warp.algorithms import SharedTrunkPPO
from loco_warp.models import SharedValueHead, TokenModel, model_cfgs
from loco_warp.models.storage import PackedRolloutStorage

SMALL = {"d_model": 32, "num_tokens": 32, "proprio_hidden": (32,), "head_hidden": (32,)}
GROUPS = {"actor": ["proprio", "depth"], "critic": ["proprio", "depth"]}


def _obs(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"proprio": torch.randn(n, 93, generator=g),
                       "depth": torch.rand(n, 4, 64, 64, generator=g)}, batch_size=[n])


def _ppo(policy="mamba", n=6, t=10, shared=True, **kw):
    actor_cfg, critic_cfg, alg = model_cfgs(policy, shared_trunk=shared, **SMALL)
    a_cls, a_cfg = resolve_class(actor_cfg)
    c_cls, c_cfg = resolve_class(critic_cfg)
    actor = a_cls(_obs(n), GROUPS, "actor", 12, **a_cfg)
    critic = c_cls(_obs(n), GROUPS, "critic", 1, **c_cfg)
    alg_cls = resolve_class({"class_name": alg})[0]
    storage = alg_cls.storage_class(actor, kw.get("packed_trajectories", True))("rl", n, t, _obs(n), [12])
    return alg_cls(actor, critic, storage, num_mini_batches=2, num_learning_epochs=1, **kw)


def _rollout(ppo, n, t, seed=1):
    """t steps through PPO's own act/process_env_step, with random episode ends inside the rollout."""
    g = torch.Generator().manual_seed(seed)
    with torch.inference_mode():
        for step in range(t):
            obs = _obs(n, 100 + step)
            ppo.act(obs)
            dones = torch.rand(n, generator=g) < 0.25
            ppo.process_env_step(obs, torch.zeros(n), dones, {})
    ppo.storage.returns = torch.zeros_like(ppo.storage.values)
    ppo.storage.advantages = torch.zeros_like(ppo.storage.values)


def test_shared_model_is_one_trunk_with_two_heads():
    ppo = _ppo()
    assert isinstance(ppo.critic, SharedValueHead) and isinstance(ppo.actor, TokenModel)
    critic_keys = set(ppo.critic.state_dict())
    assert critic_keys and all(k.startswith("head.") for k in critic_keys)  # no trunk copy in the critic
    params = [p for group in ppo.optimizer.param_groups for p in group["params"]]
    assert len(params) == len({id(p) for p in params})  # no parameter twice in the optimizer
    expected = {id(p) for p in ppo.actor.parameters()} | {id(p) for p in ppo.critic.parameters()}
    assert {id(p) for p in params} == expected
    separate = _ppo(shared=False)
    n_shared = sum(p.numel() for p in params)
    n_separate = sum(p.numel() for g in separate.optimizer.param_groups for p in g["params"])
    assert n_shared < 0.6 * n_separate


@pytest.mark.parametrize("policy,shared,packed", [("mamba", True, True), ("mamba", True, False),
                                                   ("mamba", False, True), ("transformer", True, True),
                                                   ("proprio_mlp", True, True)])
def test_update_equals_step_by_step_rollout(policy, shared, packed):
    """Log-probs and values recomputed on the stored mini-batches equal the rollout's (resets included), with
    packed env rows (the default) and with rsl-rl's padded trajectories, shared trunk or separate critic."""
    torch.manual_seed(0)
    n, t = 6, 10
    ppo = _ppo(policy, n, t, shared=shared, packed_trajectories=packed)
    assert isinstance(ppo.storage, PackedRolloutStorage) == (packed and policy == "mamba")
    _rollout(ppo, n, t)
    st = ppo.storage
    gen = st.recurrent_mini_batch_generator(2, 1) if ppo.actor.is_recurrent else st.mini_batch_generator(2, 1)
    checked = 0
    for batch in gen:
        ppo.actor(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[0], stochastic_output=True)
        lp = ppo.actor.get_output_log_prob(batch.actions)
        v = ppo.critic(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[1])
        assert (lp - batch.old_actions_log_prob.squeeze(-1)).abs().max() < 1e-5
        assert (v - batch.values).abs().max() < 1e-5
        checked += lp.numel()
    assert checked == n * t


def test_packed_storage_keeps_only_the_first_hidden_state():
    """Packed mini-batches read the state that went into the rollout's first step: only that one is stored
    (zeros when the model had none, e.g. after a full reset), not one per step."""
    torch.manual_seed(0)
    n, t = 6, 10
    ppo = _ppo("mamba", n, t)
    _rollout(ppo, n, t)
    assert all(s.shape[0] == 1 for s in ppo.storage.saved_hidden_state_a)
    assert all(s.abs().max() == 0 for s in ppo.storage.saved_hidden_state_a)  # first rollout: zero state
    ppo.storage.clear()
    state = ppo.actor.get_hidden_state()
    _rollout(ppo, n, t, seed=2)
    assert all(torch.equal(s[0], h) for s, h in zip(ppo.storage.saved_hidden_state_a, state, strict=True))
    ppo.storage.clear()
    ppo.actor.reset()  # full reset: no carried state
    _rollout(ppo, n, t, seed=3)
    assert all(s.abs().max() == 0 for s in ppo.storage.saved_hidden_state_a)


def test_bootstrap_value_does_not_advance_the_carried_state():
    ppo = _ppo("mamba")
    _rollout(ppo, 6, 10)
    before = tuple(h.clone() for h in ppo.actor.get_hidden_state())
    with torch.inference_mode():
        v1 = ppo.critic(_obs(6, 7))
        v2 = ppo.critic(_obs(6, 7))
    assert torch.equal(v1, v2)
    assert all(torch.equal(a, b) for a, b in zip(before, ppo.actor.get_hidden_state(), strict=True))


def test_both_losses_reach_the_trunk():
    ppo = _ppo("mamba", n=4, t=4)
    _rollout(ppo, 4, 4)
    batch = next(ppo.storage.recurrent_mini_batch_generator(1, 1))
    trunk = [p for name, p in ppo.actor.named_parameters() if not name.startswith("head.")]
    for which in ("policy", "value"):
        ppo.optimizer.zero_grad()
        ppo.actor(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[0], stochastic_output=True)
        lp = ppo.actor.get_output_log_prob(batch.actions)
        v = ppo.critic(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[1])
        (lp.sum() if which == "policy" else v.square().sum()).backward()
        reached = sum(int(p.grad is not None and p.grad.abs().sum() > 0) for p in trunk)
        assert reached > 0.8 * len(trunk), f"{which} loss reached only {reached}/{len(trunk)} trunk tensors"
        if which == "value":
            assert all(p.grad is None or p.grad.abs().sum() == 0 for p in ppo.actor.head.parameters())


def test_critic_refuses_a_batch_the_actor_did_not_see():
    ppo = _ppo("mamba", n=4, t=4)
    _rollout(ppo, 4, 4)
    batch = next(ppo.storage.recurrent_mini_batch_generator(1, 1))
    with pytest.raises(RuntimeError, match="has not just processed"):
        ppo.critic(batch.observations, masks=batch.masks, hidden_state=None)


def test_shared_ppo_update_runs_and_moves_both_heads():
    ppo = _ppo("mamba", n=4, t=6, learning_rate=1e-3)
    _rollout(ppo, 4, 6)
    ppo.storage.returns = torch.randn_like(ppo.storage.values)
    ppo.storage.advantages = torch.randn_like(ppo.storage.values)
    before = {k: v.clone() for k, v in {**ppo.actor.state_dict(), **{f"c.{k}": v for k, v in
                                                                         ppo.critic.state_dict().items()}}.items()}
    ppo.update()
    after = {**ppo.actor.state_dict(), **{f"c.{k}": v for k, v in ppo.critic.state_dict().items()}}
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert any(k.startswith("c.head") for k in moved) and any(k.startswith("head.") for k in moved)
    assert any(k.startswith("backbone.") for k in moved)


def test_shared_actor_exports_like_a_separate_one(tmp_path):
    import onnxruntime as ort

    from loco_warp.models.export import export_onnx

    ppo = _ppo("mamba", n=1, t=2)
    _rollout(ppo, 1, 2)  # leaves a feature cache and a carried state behind
    actor = ppo.actor.eval()
    export_onnx(actor, str(tmp_path / "p.onnx"))
    sess = ort.InferenceSession(str(tmp_path / "p.onnx"))
    actor.reset()
    state = tuple(s.numpy() for s in actor.backbone.zero_state(1, "cpu"))
    with torch.no_grad():
        for step in range(5):
            obs = _obs(1, step)
            eager = actor(obs)
            out = sess.run(None, {"proprio": obs["proprio"].numpy(), "depth": obs["depth"].numpy(),
                                  "ssm_in": state[0], "conv_in": state[1]})
            state = (out[1], out[2])
            assert abs(out[0] - eager.numpy()).max() < 1e-4


def test_value_head_needs_a_matching_trunk():
    actor_cfg, critic_cfg, _ = model_cfgs("mamba", **SMALL)
    a_cls, a_cfg = resolve_class(actor_cfg)
    actor = a_cls(_obs(2), GROUPS, "actor", 12, **a_cfg)
    c_cls, c_cfg = resolve_class({**critic_cfg, "d_model": 16})
    critic = c_cls(_obs(2), GROUPS, "critic", 1, **c_cfg)
    with pytest.raises(ValueError, match="expects 32-D features"):
        SharedTrunkPPO(actor, critic, RolloutStorage("rl", 2, 2, _obs(2), [12]))


def test_mixed_precision_trunk_tracks_fp32_and_keeps_fp32_state():
    """bf16 autocast (train.mixed_precision): same weights give features within bf16 error of fp32, the carried
    state and the heads' outputs stay fp32, and the update still reproduces the rollout's values closely."""
    torch.manual_seed(0)
    n, t = 6, 10
    ppo = _ppo("mamba", n, t)
    ref = ppo.actor.clone_for_export()  # fp32 copy with the same weights
    ppo.actor.mixed_precision = True
    obs = _obs(n)
    with torch.no_grad():
        f_amp = ppo.actor.trunk(obs, advance=False)
        f_ref = ref.trunk(obs, advance=False)
    assert f_amp.dtype == torch.float32
    assert (f_amp - f_ref).abs().max() < 0.1 * f_ref.abs().max()
    assert (f_amp - f_ref).abs().max() > 0  # autocast really ran
    _rollout(ppo, n, t)
    assert all(h.dtype == torch.float32 for h in ppo.actor.hidden_state)
    batch = next(iter(ppo.storage.recurrent_mini_batch_generator(1, 1)))
    ppo.actor(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[0], stochastic_output=True)
    v = ppo.critic(batch.observations, masks=batch.masks, hidden_state=batch.hidden_states[1])
    assert v.dtype == torch.float32
    assert (v - batch.values).abs().max() < 0.05 * batch.values.abs().max() + 1e-3


def test_adaptive_learning_rate_stays_under_its_ceiling():
    """rsl-rl's KL schedule raises the rate x1.5 per mini-batch up to its own 1e-2; LocoPPO bounds it (the
    default 1e-3). Zero advantages keep the KL ~0, so the schedule raises the rate at every mini-batch."""
    ppo = _ppo("proprio_mlp", 6, 10, learning_rate=2e-4, schedule="adaptive", desired_kl=0.01,
               max_learning_rate=1e-3)
    _rollout(ppo, 6, 10)
    for _ in range(4):
        ppo.update()
    assert ppo.learning_rate == 1e-3
    assert all(g["lr"] == 1e-3 for g in ppo.optimizer.param_groups)
    # The floor: a rate below it (here set by hand, under the fixed schedule) is raised before the next step.
    ppo.schedule = "fixed"
    ppo.learning_rate = 1e-9
    for g in ppo.optimizer.param_groups:
        g["lr"] = 1e-9
    _rollout(ppo, 6, 10)
    ppo.update()
    assert ppo.learning_rate == 1e-5 and all(g["lr"] == 1e-5 for g in ppo.optimizer.param_groups)


def test_mlps_are_elu_and_a_relu_run_loads_as_relu(tmp_path):
    import json
    from types import SimpleNamespace

    from loco_warp.config import to_dict
    from loco_warp.runner import find_trained_policy
    from loco_warp.train_cfg import ModelCfg, TrainCfg

    ppo = _ppo("mamba")
    assert any(isinstance(m, torch.nn.ELU) for m in ppo.actor.head.modules())
    assert any(isinstance(m, torch.nn.ELU) for m in ppo.critic.head.modules())
    assert not any(isinstance(m, torch.nn.ReLU) for m in ppo.actor.head.modules())
    # A run saved with ReLU MLPs (its train.model says so) plays as ReLU.
    run = tmp_path / "relu_run"
    run.mkdir()
    torch.save({"actor_state_dict": {}, "critic_state_dict": {}, "iter": 1}, run / "model_1.pt")
    saved = {"policy": "mamba", "train": {"model": to_dict(ModelCfg(activation="relu"))}}
    (run / "config.json").write_text(json.dumps(saved))
    cfg = TrainCfg()
    find_trained_policy(SimpleNamespace(checkpoint=str(run), log_root=str(tmp_path)), "thin_walls", cfg)
    assert cfg.model.activation == "relu"


def test_init_noise_std_sets_the_initial_action_std():
    from loco_warp.train_cfg import ModelCfg, TrainCfg, to_rsl_rl

    actor_cfg = to_rsl_rl(TrainCfg(policy="proprio_mlp", init_noise_std=0.3, model=ModelCfg(**SMALL)), 6)["actor"]
    cls, cfg = resolve_class(actor_cfg)
    actor = cls(_obs(6), GROUPS, "actor", 12, **cfg)
    actor(_obs(6), stochastic_output=True)
    assert torch.allclose(actor.output_std, torch.full_like(actor.output_std, 0.3))


def test_noise_ceiling_falls_log_linearly_and_holds_the_learned_std():
    """train.ppo.noise_std_final: after k of N updates the std is at most init * (final / init)^(k / N), then
    final; a std the policy learned below the ceiling stays; off (0) leaves the std to the learning alone."""
    ppo = _ppo("proprio_mlp", 6, 10, learning_rate=1e-3, noise_std_final=0.15, noise_std_iterations=2)
    init = float(ppo.actor.distribution.log_std_param.exp().mean())
    assert ppo.noise_std_ceiling(0) == pytest.approx(init)
    assert ppo.noise_std_ceiling(1) == pytest.approx((init * 0.15) ** 0.5)
    assert ppo.noise_std_ceiling(2) == ppo.noise_std_ceiling(7) == pytest.approx(0.15)
    _rollout(ppo, 6, 10)
    ppo.storage.returns = torch.randn_like(ppo.storage.values)
    ppo.storage.advantages = torch.randn_like(ppo.storage.values)
    std = lambda: ppo.actor.distribution.log_std_param.exp()
    ppo.update()
    assert ppo.noise_iteration == 1 and (std() <= ppo.noise_std_ceiling(1) * (1 + 1e-6)).all()
    with torch.no_grad():
        ppo.actor.distribution.log_std_param[0] = math.log(0.05)  # learned below every ceiling
    ppo.update()
    assert (std() <= 0.15 * (1 + 1e-6)).all() and std()[0] < 0.06
    off = _ppo("proprio_mlp", 6, 10, learning_rate=1e-3)
    assert off.noise_std_ceiling(10) is None
