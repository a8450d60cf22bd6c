"""Fault injection (env.faults.*): poisoned joint states, depth images and forced solver overflows are detected,
reset and counted, never reach an observation or a reward, and PPO keeps training through them."""

from __future__ import annotations

import time
from types import SimpleNamespace

import pytest
import torch
from conftest import make_env

from loco_warp.config import FaultCfg
from loco_warp.faults import HUGE, INF, NAN, OVERFLOW_FLAG, FaultInjector

N = 16


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """[16, ...] tensors gain nothing from intra-op threads; on a shared CPU, waiting for a descheduled pool thread
    makes every op ~10x slower (measured: 150 ms vs 50 ms per env step with 2 threads vs 1 on a loaded 2-core box)."""
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def fenv():
    """16 thin_walls envs, depth on, 1% of envs per step get a poisoned joint state, 1% a poisoned image."""
    return make_env("thin_walls", N, faults__state_fraction=0.01, faults__depth_fraction=0.01,
                    faults__kind="mixed")


def _fake_sim(n=N):
    return SimpleNamespace(joint_q=torch.zeros(n, 19), joint_qd=torch.zeros(n, 18),
                           overflow=torch.zeros(n, dtype=torch.int32))


def test_injector_writes_one_coordinate_of_the_drawn_kind():
    g = torch.Generator().manual_seed(0)
    sim = _fake_sim(1000)
    inj = FaultInjector(FaultCfg(state_fraction=0.3, kind="mixed", huge_value=1e8), 1000, "cpu", g)
    inj.inject_state(sim)
    state = torch.cat([sim.joint_q, sim.joint_qd], dim=1)
    changed = state != 0  # NaN != 0 too
    hit, kind = inj.last_state, inj.last_state_kind
    assert 200 < int(hit.sum()) < 400  # Bernoulli(0.3) of 1000
    assert (changed.sum(1) == hit.long()).all()  # exactly one coordinate per poisoned env, none elsewhere
    v = state[changed]
    k = kind[hit]
    assert v[k == NAN].isnan().all() and v[k == INF].isinf().all() and (v[k == HUGE].abs() == 1e8).all()
    assert {NAN, INF, HUGE} == set(k.tolist())
    assert int(inj.state_total) == int(hit.sum())
    assert not sim.overflow.any()


def test_injector_forces_overflow_and_leaves_depth_buffer_alone():
    g = torch.Generator().manual_seed(0)
    sim = _fake_sim(8)
    inj = FaultInjector(FaultCfg(overflow_envs=(2, 5)), 8, "cpu", g)
    inj.inject_state(sim)
    assert sim.overflow.tolist() == [0, 0, OVERFLOW_FLAG, 0, 0, OVERFLOW_FLAG, 0, 0]
    assert torch.isfinite(sim.joint_q).all() and torch.isfinite(sim.joint_qd).all()
    inj = FaultInjector(FaultCfg(depth_fraction=1.0, kind="nan", depth_pixels=10), 8, "cpu", g)
    buf = torch.full((8, 4, 5), 3.0)
    out = inj.poison_depth(buf)
    assert (buf == 3.0).all()  # the sensor buffer is never written
    assert (out.isnan().flatten(1).sum(1) >= 1).all() and (out.isnan().flatten(1).sum(1) <= 10).all()


def test_overflow_flag_is_the_solvers():
    from newton.solvers import SolverMuJoCo

    assert int(SolverMuJoCo.OverflowBits.SOLVER_NCONMAX) == OVERFLOW_FLAG


def test_faults_off_draw_no_random_numbers():
    g = torch.Generator().manual_seed(0)
    inj = FaultInjector(FaultCfg(), N, "cpu", g)
    sim, depth = _fake_sim(), torch.ones(N, 4, 4)
    before = g.get_state()
    inj.inject_state(sim)
    assert inj.poison_depth(depth) is depth
    assert not inj.active and torch.equal(g.get_state(), before)
    assert (sim.joint_q == 0).all() and (sim.overflow == 0).all()


def test_bad_fault_config_is_rejected():
    g = torch.Generator()
    with pytest.raises(ValueError, match="kind"):
        FaultInjector(FaultCfg(kind="zero"), 4, "cpu", g)
    with pytest.raises(ValueError, match="overflow_envs"):
        FaultInjector(FaultCfg(overflow_envs=(4,)), 4, "cpu", g)


def test_1000_poisoned_steps_reset_and_count_every_fault(fenv):
    env, inj = fenv, fenv.faults
    g = torch.Generator().manual_seed(1)
    nan0, depth0 = int(env.nan_resets_total), int(env.depth_faults_total)
    state_hits = depth_invalid = depth_hits = logged = 0
    t0 = time.perf_counter()
    steps = 1000
    for _ in range(steps):
        obs, rew, dones, extras = env.step(torch.rand(N, 12, generator=g) * 2 - 1)
        hit = inj.last_state
        assert dones[hit].all() and not extras["time_outs"][hit].any()
        assert (env.episode_length_buf[hit] == 0).all()  # reset in this very step
        state_hits += int(hit.sum())
        depth_hits += int(inj.last_depth.sum())
        depth_invalid += int((inj.last_depth & (inj.last_depth_kind != HUGE)).sum())
        logged += int(extras["log"].get("nan_resets", 0))
        assert torch.isfinite(rew).all() and (rew[hit] == 0).all()
        assert torch.isfinite(obs["proprio"]).all() and obs["proprio"].abs().max() < 1e3
        d = obs["depth"]
        assert torch.isfinite(d).all() and d.min() >= 0.0 and d.max() <= 1.0
    elapsed = time.perf_counter() - t0
    print(f"\nfaults: {steps} steps x {N} envs in {elapsed:.1f} s; joint-state injections {state_hits}, "
          f"nan_resets counted {int(env.nan_resets_total) - nan0} (logged {logged}); depth injections "
          f"{depth_hits} ({depth_invalid} NaN/Inf), depth faults counted {int(env.depth_faults_total) - depth0}")
    assert state_hits > 0.004 * steps * N and depth_invalid > 0  # ~160 and ~107 expected
    assert int(inj.state_total) == state_hits
    assert int(env.nan_resets_total) - nan0 == state_hits == logged  # every poisoned env, nothing else
    assert int(env.depth_faults_total) - depth0 == depth_invalid
    assert torch.isfinite(env.sim.joint_q).all() and torch.isfinite(env.sim.joint_qd).all()


def test_forced_overflow_resets_those_envs(fenv):
    env = fenv
    saved = env.faults
    try:
        env.faults = FaultInjector(FaultCfg(overflow_envs=(3, 11)), N, env.device, env.gen)
        forced = torch.zeros(N, dtype=torch.bool)
        forced[[3, 11]] = True
        for _ in range(3):
            nan0 = int(env.nan_resets_total)
            _, rew, dones, extras = env.step(torch.zeros(N, 12))
            assert dones[forced].all() and (rew[forced] == 0).all() and (env.episode_length_buf[forced] == 0).all()
            assert int(env.nan_resets_total) - nan0 == 2 and int(extras["log"]["nan_resets"]) == 2
        env.faults = FaultInjector(FaultCfg(overflow_fraction=1.0), N, env.device, env.gen)
        nan0 = int(env.nan_resets_total)
        _, _, dones, _ = env.step(torch.zeros(N, 12))
        assert dones.all() and int(env.nan_resets_total) - nan0 == N
        # The flag is transient: the solver rewrites it every step, so without the fault nothing is bad.
        env.faults = FaultInjector(FaultCfg(), N, env.device, env.gen)
        nan0 = int(env.nan_resets_total)
        env.step(torch.zeros(N, 12))
        assert int(env.nan_resets_total) == nan0 and not env.sim.overflow.any()
    finally:
        env.faults = saved


def test_solver_iteration_limit_is_not_a_fault(fenv):
    """mujoco_warp also sets bits when its Newton iterations or line search hit their limit (a walking policy
    met that in ~5% of its episodes, with a finite, calm state): logged, but no reset."""
    from loco_warp.sim import SOLVER_LIMIT_BITS

    class LimitHit(FaultInjector):
        def inject_state(self, sim):
            super().inject_state(sim)
            sim.overflow[[3, 11]] |= SOLVER_LIMIT_BITS

    env = fenv
    saved = env.faults
    try:
        env.faults = LimitHit(FaultCfg(), N, env.device, env.gen)
        env.restart_all_episodes()
        nan0 = int(env.nan_resets_total)
        for t in range(1, 4):
            _, rew, dones, extras = env.step(torch.zeros(N, 12))
            assert not dones.any() and (env.episode_length_buf == t).all()
            assert int(env.nan_resets_total) == nan0 and (rew[[3, 11]] != 0).all()
        assert env.solver_limit_steps[[3, 11]].tolist() == [3.0, 3.0]
        env.episode_length_buf[:] = env.max_episode_length - 1  # time-out now: the episodes are logged
        _, _, dones, extras = env.step(torch.zeros(N, 12))
        assert dones.all() and int(extras["log"]["nan_resets"]) == 0
        # 2 of N episodes hit the limit in 4 of their max_episode_length steps
        assert float(extras["log"]["solver_iteration_limit"]) == pytest.approx(2 / N * 4 / env.max_episode_length)
    finally:
        env.faults = saved


def test_ppo_keeps_updating_with_faults_on(fenv):
    from loco_warp.runner import make_runner
    from loco_warp.train_cfg import TrainCfg

    env = fenv
    saved = env.faults
    env.faults = FaultInjector(FaultCfg(state_fraction=0.05, depth_fraction=0.05, overflow_fraction=0.01),
                               N, env.device, env.gen)
    try:
        runner, _ = make_runner(env, TrainCfg(policy="proprio_mlp", num_steps_per_env=8), log_dir=None)
        params = {k: v.detach().clone() for k, v in runner.alg.get_policy().state_dict().items()}
        runner.learn(3)
        after = runner.alg.get_policy().state_dict()
        assert int(env.faults.state_total) > 0
        assert all(torch.isfinite(v).all() for v in after.values())
        changed = [k for k in params if params[k].is_floating_point() and not torch.equal(params[k], after[k])]
        unchanged = [k for k in params if params[k].is_floating_point() and k not in changed]
        assert not unchanged, unchanged
    finally:
        env.faults = saved
