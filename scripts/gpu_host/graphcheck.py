"""The act step's CUDA graph (``train.ppo.cuda_graph_act``) against the eager act step, without pytest (the GPU
host has none), then both timed.

    python scripts/gpu_host/graphcheck.py [--num_envs 1024] [--steps 48] [--time_steps 50] [--device cuda]

Run from the repository root with it on PYTHONPATH (scripts/gpu_host/env.sh sets it). For each case of
:data:`CASES` (the default mamba with its shared trunk; the mamba with a separate recurrent critic and proprio
normalization; the transformer; the mamba under bf16 autocast) it builds two algorithms with the same weights
through the trainer's own config path (``TrainCfg`` -> ``to_rsl_rl`` -> ``construct_algorithm``), one eager and
one with ``cuda_graph_act``, on
synthetic observations of the ``thin_obstacle`` task's shapes (proprio ``[N, 93]``, depth ``[N, 4, 64, 64]``),
and runs ``--steps`` rollout steps through ``act`` and ``process_env_step`` from the same state, the same
observations and the same episode ends (5% of the envs a step); halfway every parameter is changed in place (as
an optimizer step), the learned std is set (as the noise ceiling's clamp) and the proprio normalization's running
statistics are updated (as after an update), the same in both, and on CUDA the scan's Warp module is rebuilt (as
a second model or a lever in the same process does), which must not unload the kernels the graph replays.

The graph samples its noise from torch's graph-safe generator, so its sampled actions are not the eager ones;
what is compared is what does not depend on the noise, and the noise itself is checked:

* values, the distribution's parameters (pre-tanh mean and std), the state that went into each step (what the
  storage keeps) and the state carried out of it, the rollout storage's start states;
* ``logp(eager actions)``: the eager actions' log-prob under the graph's distribution against the eager one;
* ``logp(own actions)``: the graph's log-prob output against its actions' log-prob computed eagerly;
* ``actions (same noise)``: the graph's noise ``z = (atanh(a) - mean) / std`` put on the eager mean and std,
  against the graph's actions;
* the noise: mean ~0, std ~1, and new at every replay (the correlation of two steps' noise ~0).

Prints the largest difference of each and PASS/FAIL per case, then the act step's time both ways (ms per step,
``torch.cuda.synchronize`` around ``--time_steps`` calls, eager and graph alternating over three rounds; the
median round). Exit status 1 when a check fails.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import statistics
import sys
import time
from types import SimpleNamespace

import torch
from rsl_rl.utils import resolve_callable
from tensordict import TensorDict

from loco_warp.train_cfg import ModelCfg, TrainCfg, to_rsl_rl

NUM_ACTIONS = 12
PROPRIO, DEPTH = (93,), (4, 64, 64)
CASES = {
    "mamba": {"policy": "mamba", "shared_trunk": True, "model": {}},
    "mamba_separate_norm": {"policy": "mamba", "shared_trunk": False, "model": {"proprio_normalization": True}},
    "transformer": {"policy": "transformer", "shared_trunk": True, "model": {}},
    "mamba_amp": {"policy": "mamba", "shared_trunk": True, "model": {}, "mixed_precision": True},
}
"""Checked configurations: TrainCfg fields and ModelCfg overrides."""
TOLERANCE = {"atol": 1e-5, "rtol": 1e-4}
"""Graph against eager (the same kernels in the same order; a capture may still pick other algorithms)."""


def synthetic_obs(n: int, device: str, step: int) -> TensorDict:
    g = torch.Generator(device="cpu").manual_seed(1000 + step)
    return TensorDict({"proprio": torch.randn(n, *PROPRIO, generator=g),
                       "depth": torch.rand(n, *DEPTH, generator=g)}, batch_size=[n]).to(device)


def build(case: dict, n: int, device: str, graph: bool, num_steps: int, seed: int = 0):
    """An algorithm built the way the trainer builds it (``construct_algorithm`` of the configured class)."""
    cfg = TrainCfg(policy=case["policy"], shared_trunk=case["shared_trunk"], num_steps_per_env=num_steps,
                   mixed_precision=case.get("mixed_precision", False), model=ModelCfg(**case["model"]))
    cfg.ppo.cuda_graph_act = graph
    rsl = {**to_rsl_rl(cfg, n), "multi_gpu": None}
    env = SimpleNamespace(num_envs=n, num_actions=NUM_ACTIONS)
    torch.manual_seed(seed)
    with contextlib.redirect_stdout(io.StringIO()):  # construct_algorithm prints the models
        alg = resolve_callable(rsl["algorithm"]["class_name"]).construct_algorithm(
            synthetic_obs(n, device, -1), env, rsl, device)
    alg.train_mode()
    return alg


def _same_weights(dst, src) -> None:
    dst._raw_actor.load_state_dict(src._raw_actor.state_dict())
    dst._raw_critic.load_state_dict(src._raw_critic.state_dict())


class Diffs:
    """Largest absolute difference and whether it is within tolerance, per quantity."""

    def __init__(self):
        self.max: dict[str, float] = {}
        self.ok: dict[str, bool] = {}

    def add(self, name: str, a: torch.Tensor, b: torch.Tensor, atol: float | None = None) -> None:
        a, b = a.float(), b.float()
        d = float((a - b).abs().max()) if a.numel() else 0.0
        tol = (TOLERANCE["atol"] if atol is None else atol) + TOLERANCE["rtol"] * float(b.abs().max() if b.numel()
                                                                                       else 0.0)
        self.max[name] = max(self.max.get(name, 0.0), d)
        self.ok[name] = self.ok.get(name, True) and d <= tol and math.isfinite(d)

    def flag(self, name: str, value: float, ok: bool) -> None:
        self.max[name] = value
        self.ok[name] = ok


def _states(state) -> tuple[torch.Tensor, ...]:
    return tuple(s.clone() for s in state) if state is not None else ()


def _zero_like(state) -> tuple[torch.Tensor, ...]:
    return tuple(torch.zeros_like(s) for s in state)


@torch.no_grad()
def _perturb(algs, step: int) -> None:
    """The same in-place changes to both algorithms: every parameter moved (an optimizer step), the learned std set
    (the noise ceiling's clamp), the running normalization updated from an observation batch (after an update)."""
    for alg in algs:
        params = list(dict.fromkeys([*alg._raw_actor.parameters(), *alg._raw_critic.parameters()]))
        g = torch.Generator(device="cpu").manual_seed(7)
        for p in params:
            p.add_((1e-2 * torch.randn(p.shape, generator=g)).to(p.device, p.dtype))
        dist = alg._raw_actor.distribution
        dist.log_std_param.fill_(math.log(0.3))
        obs = synthetic_obs(alg.storage.num_envs, alg.device, 10_000 + step)
        alg._raw_actor.update_normalization(obs)
        alg._raw_critic.update_normalization(obs)


def _reload_warp_modules(device: str) -> None:
    """Rebuild the scan's Warp module twice (fast math on, then back off), as a second model or a lever does in the
    same process: the module the graph was captured with must stay loaded for it (scan.WarpCapture)."""
    import warp as wp

    from loco_warp.models import scan

    fast = bool(wp.get_module_options(scan.__name__).get("fast_math", False))
    for value in (not fast, fast):
        scan.set_fast_math(value)
        wp.load_module(scan.__name__, device=device)


def check(case: dict, n: int, steps: int, device: str, num_steps: int = 24, done_rate: float = 0.05) -> Diffs:
    """Run ``steps`` rollout steps eager and graphed from the same state; see the module docstring."""
    eager = build(case, n, device, graph=False, num_steps=num_steps)
    graph = build(case, n, device, graph=True, num_steps=num_steps)
    _same_weights(graph, eager)
    d = Diffs()
    g = torch.Generator(device="cpu").manual_seed(3)
    z_prev, z_all, corr, corr_tol = None, [], 0.0, 1.0
    with torch.inference_mode():
        for step in range(steps):
            if step == steps // 2:
                _perturb((eager, graph), step)
                if device.startswith("cuda"):
                    _reload_warp_modules(device)
            obs = synthetic_obs(n, device, step)
            out = {}
            for name, alg in (("eager", eager), ("graph", graph)):
                a_in = alg.actor.get_hidden_state() if name == "eager" else None
                actions = alg.act(obs)
                t = alg.transition
                hs = t.hidden_states[0]
                if name == "eager":  # rsl-rl's act stores the actor's state (None before the first step)
                    hs = a_in
                out[name] = SimpleNamespace(
                    actions=actions.clone(), values=t.values.clone(), logp=t.actions_log_prob.clone(),
                    params=tuple(p.clone() for p in t.distribution_params), state_in=_states(hs),
                    state_out=_states(alg.actor.get_hidden_state()),
                    logp_of_eager=None if name == "eager" else alg.actor.get_output_log_prob(out["eager"].actions),
                    logp_own=None if name == "eager" else alg.actor.get_output_log_prob(actions))
            e, gr = out["eager"], out["graph"]
            d.add("values", gr.values, e.values)
            d.add("mean", gr.params[0], e.params[0])
            d.add("std", gr.params[1], e.params[1])
            if gr.state_out:
                d.add("state in", torch.cat([s.flatten() for s in gr.state_in]),
                      torch.cat([s.flatten() for s in (e.state_in or _zero_like(gr.state_in))]))
                d.add("state out", torch.cat([s.flatten() for s in gr.state_out]),
                      torch.cat([s.flatten() for s in e.state_out]))
            d.add("logp(eager actions)", gr.logp_of_eager, e.logp, atol=1e-3)
            d.add("logp(own actions)", gr.logp, gr.logp_own, atol=1e-3)
            z = (torch.atanh(gr.actions.clamp(-1 + 1e-6, 1 - 1e-6)) - gr.params[0]) / gr.params[1]
            same_noise = torch.tanh((e.params[0] + e.params[1] * z).clamp(-6.5, 6.5))
            d.add("actions (same noise)", same_noise, gr.actions, atol=1e-3)
            d.add("actions (sampled; not checked)", gr.actions, e.actions)
            d.ok["actions (sampled; not checked)"] = True
            keep = gr.actions.abs() < 0.999  # atanh is exact enough there
            z_all.append(z[keep])
            if z_prev is not None:
                both = keep & z_prev[1]
                corr = max(corr, abs(float(torch.corrcoef(torch.stack([z[both], z_prev[0][both]]))[0, 1])))
                corr_tol = min(corr_tol, 5 / math.sqrt(int(both.sum())))  # 5 sigma of independent noise
            z_prev = (z, keep)
            dones = (torch.rand(n, generator=g) < done_rate).to(device)
            rewards = torch.zeros(n, device=device)
            for alg in (eager, graph):
                alg.process_env_step(obs, rewards, dones, {})
            d.add("state after reset", torch.cat([s.flatten() for s in _states(graph.actor.get_hidden_state())])
                  if graph.actor.is_recurrent else torch.zeros(1),
                  torch.cat([s.flatten() for s in _states(eager.actor.get_hidden_state())])
                  if eager.actor.is_recurrent else torch.zeros(1))
            if eager.storage.step == eager.storage.num_transitions_per_env:
                for name in ("saved_hidden_state_a", "saved_hidden_state_c"):
                    se, sg = getattr(eager.storage, name, None), getattr(graph.storage, name, None)
                    if se is not None or sg is not None:
                        se = se if se is not None else [torch.zeros_like(s) for s in sg]
                        d.add(f"storage {name[-7:]}", torch.cat([s.flatten() for s in sg]),
                              torch.cat([s.flatten() for s in se]))
                for alg in (eager, graph):
                    alg.storage.clear()
    z = torch.cat(z_all)
    m = z.numel()  # 5 sigma of standard normal noise: its mean, its std, two steps' correlation
    d.flag("noise correlation of two steps", corr, corr < max(0.02, corr_tol))
    d.flag("noise mean", float(z.mean()), abs(float(z.mean())) < 5 / math.sqrt(m) + 1e-3)
    d.flag("noise std", float(z.std()), abs(float(z.std()) - 1.0) < 5 / math.sqrt(2 * m) + 1e-3)
    d.flag("captures", float(graph.act_graph.captures), graph.act_graph.captures == 1)
    return d


def time_act(case: dict, n: int, device: str, steps: int, rounds: int = 3) -> dict[str, float]:
    """ms per act step, eager and graphed (median over ``rounds`` alternating rounds of ``steps`` calls)."""
    algs = {"eager": build(case, n, device, graph=False, num_steps=1),  # no rollout is stored: a 1-step storage
            "graph": build(case, n, device, graph=True, num_steps=1)}
    obs = synthetic_obs(n, device, 0)
    times: dict[str, list[float]] = {k: [] for k in algs}
    with torch.inference_mode():
        for alg in algs.values():
            for _ in range(5):  # warm-up (and the capture)
                alg.act(obs)
        for _ in range(rounds):
            for name, alg in algs.items():
                torch.cuda.synchronize()
                t0 = time.perf_counter()
                for _ in range(steps):
                    alg.act(obs)
                torch.cuda.synchronize()
                times[name].append((time.perf_counter() - t0) / steps * 1e3)
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num_envs", type=int, default=1024)
    p.add_argument("--steps", type=int, default=48, help="rollout steps compared per case (two rollouts of 24)")
    p.add_argument("--time_steps", type=int, default=50, help="act calls per timed round")
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--device", default="cuda")
    args = p.parse_args()
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("graphcheck: no CUDA device", file=sys.stderr)
        return 2
    name = torch.cuda.get_device_name(torch.device(args.device)) if args.device.startswith("cuda") else "cpu"
    print(f"graphcheck on {name}, {args.num_envs} envs, {args.steps} steps", flush=True)
    failed = 0
    for case_name in args.cases:
        d = check(CASES[case_name], args.num_envs, args.steps, args.device)
        bad = [k for k, ok in d.ok.items() if not ok]
        failed += bool(bad)
        for k, v in d.max.items():
            print(f"graphcheck {case_name}: {k}: {v:.3e}{'' if d.ok[k] else '  FAIL'}")
        print(f"graphcheck {case_name}: {'PASS' if not bad else 'FAIL ' + ', '.join(bad)}", flush=True)
    if args.device.startswith("cuda"):
        for case_name in args.cases:
            ms = time_act(CASES[case_name], args.num_envs, args.device, args.time_steps)
            print(f"graphcheck time {case_name} ({args.num_envs} envs): eager {ms['eager']:.3f} ms/step, graph "
                  f"{ms['graph']:.3f} ms/step, {ms['eager'] / ms['graph']:.2f}x", flush=True)
    print(f"graphcheck: {failed} failed")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
