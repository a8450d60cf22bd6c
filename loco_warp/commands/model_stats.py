"""Efficiency report of a policy, the paper's Table 4 (scripts/model_stats.py): parameters, FLOPs per control
step, latency and peak memory of a rollout step and of a training mini-batch, the stored hidden states, the
scan alone, and optionally a full rsl-rl PPO update; on the current device."""

from __future__ import annotations

import copy
import json
import time

import torch
from rsl_rl.utils import resolve_class
from tensordict import TensorDict

from ..errors import UserError
from ..models import POLICIES, SharedValueHead, model_cfgs
from ..runner import configure_torch
from ..train_cfg import ExperimentalScanCfg, ModelCfg, ScanCfg, TrainCfg, to_rsl_rl


def run(args) -> None:
    """scripts/model_stats.py: measure the ``--policy`` model as the flags say, print one line per figure and
    the whole report as one JSON line."""
    configure_torch()
    if args.policy not in POLICIES:
        raise UserError(f"unknown policy '{args.policy}'; available: {', '.join(POLICIES)}")
    dev = args.device
    on_gpu = dev.startswith("cuda")
    n = args.num_envs or (4096 if on_gpu else 64)
    args.num_envs = n
    args.train_trajectories = args.train_trajectories or (512 if on_gpu else 16)
    shared = not args.separate
    print(f"model_stats: {args.policy}, {'shared trunk' if shared else 'separate critic'}, {n} envs on {dev}",
          flush=True)
    model = _model_cfg(args)
    actor, critic = _build(args.policy, model, n, dev, shared, args.amp)
    name = torch.cuda.get_device_name(dev) if dev.startswith("cuda") else "cpu"
    report = {"policy": args.policy, "shared_trunk": shared, "mixed_precision": args.amp, "tokens": args.tokens,
              "scan_impl": args.scan_impl, "scan_block": args.scan_block, "scan_chunk": args.scan_chunk,
              "scan_fast_math": args.scan_fast_math, "scan_reduce": args.scan_reduce,
              "scan_state_split": args.scan_state_split, "scan_max_registers": args.scan_max_registers,
              "layer_checkpointing": args.layer_checkpointing, "device": name, "num_envs": n}
    report["params_actor"] = sum(x.numel() for x in actor.parameters())
    report["params_critic"] = sum(x.numel() for x in critic.parameters())
    report["params_total"] = report["params_actor"] + report["params_critic"]
    report["flops_per_step_actor"] = _flops_per_step(actor)
    report["flops_per_step_critic"] = _flops_per_step(critic)

    report.update(_step_timings(actor, critic, n, dev, args))
    if actor.is_recurrent:
        t, b = args.steps, args.train_trajectories
        report.update(_scan_bench(actor, n, b, t, dev))
        per_env_step = sum(h.numel() for h in actor.backbone.zero_state(1, "cpu")) * 4  # bytes, [L, 1, D] each
        copies = 1 if shared else 2
        # rsl-rl's storage keeps the state of every step; the packed storage (the default) only the first
        report["stored_hidden_gib_actor_critic"] = copies * per_env_step * n * t / 2**30
        report["stored_hidden_gib_packed"] = copies * per_env_step * n / 2**30

    if args.ppo_update:
        report.update(_ppo_update(actor, critic, n, args.steps, dev, args))

    width = max(len(k) for k in report)
    for k, v in report.items():
        print(f"{k:<{width}}  {v:,.3f}" if isinstance(v, float) else f"{k:<{width}}  {v:,}" if isinstance(v, int)
              else f"{k:<{width}}  {v}")
    print(json.dumps(report))


def _step_timings(actor, critic, n, dev, args) -> dict:
    """Latency and peak memory of an actor+critic rollout step for ``n`` envs with carried state, and of a
    training mini-batch (fwd+bwd of actor and critic over ``--train_trajectories`` trajectories of ``--steps``
    steps); with ``--profile`` the top kernels of both."""
    report = {}
    obs = _obs(n, dev)

    def rollout():
        with torch.inference_mode():
            actor(obs, stochastic_output=True)
            critic(obs)

    print("timing the rollout step...", flush=True)
    report["rollout_ms"] = _timed(rollout, dev, args.repeats)
    report["rollout_peak_gib"] = _peak(rollout, dev)

    t, b = args.steps, args.train_trajectories
    tobs = _obs(b, dev, t)
    masks = torch.ones(t, b, dtype=torch.bool, device=dev)
    hs_a = actor.backbone.zero_state(b, dev) if actor.is_recurrent else None
    hs_c = critic.backbone.zero_state(b, dev) if critic.is_recurrent else None  # the shared head keeps none

    def train_step():
        if actor.is_recurrent:
            actor(tobs, masks=masks, hidden_state=hs_a, stochastic_output=True)
            v = critic(tobs, masks=masks, hidden_state=hs_c)
        else:
            flat = tobs.flatten(0, 1)
            actor(flat, stochastic_output=True)
            v = critic(flat)
        loss = actor.output_mean.sum() + v.sum()
        loss.backward()

    report["train_minibatch"] = f"{b} trajectories x {t} steps"
    print(f"timing a training mini-batch ({b} trajectories x {t} steps)...", flush=True)
    report["train_minibatch_ms"] = _timed(train_step, dev, max(1, args.repeats // 2))
    report["train_minibatch_peak_gib"] = _peak(train_step, dev)
    if args.profile:
        _profile("rollout step", rollout, dev)
        _profile("training mini-batch", train_step, dev)
    return report


def _obs(n, device, t=None):
    lead = (n,) if t is None else (t, n)
    return TensorDict({"proprio": torch.randn(*lead, 93, device=device),
                       "depth": torch.rand(*lead, 4, 64, 64, device=device)}, batch_size=list(lead), device=device)


def _model_cfg(args) -> ModelCfg:
    """The ``train.model`` config of the flags (``--scan_*``: ``train.model.scan`` and its experimental levers)."""
    lever = ExperimentalScanCfg(fast_math=args.scan_fast_math, reduce=args.scan_reduce,
                                state_split=args.scan_state_split, max_registers=args.scan_max_registers or None)
    return ModelCfg(num_tokens=args.tokens, checkpoint_layers=args.layer_checkpointing,
                    scan=ScanCfg(impl=args.scan_impl, block=args.scan_block, chunk=args.scan_chunk, experimental=lever))


def _build(policy, model: ModelCfg, n, device, shared=True, amp=False):
    actor_cfg, critic_cfg, _ = model_cfgs(policy, shared_trunk=shared, mixed_precision=amp, **model.kwargs())
    groups = {"actor": ["proprio", "depth"], "critic": ["proprio", "depth"]}
    obs = _obs(n, device)
    cls, cfg = resolve_class(actor_cfg)
    actor = cls(obs, groups, "actor", 12, **cfg).to(device)
    cls, cfg = resolve_class(critic_cfg)
    critic = cls(obs, groups, "critic", 1, **cfg).to(device)
    if shared:
        critic.attach(actor)
    return actor, critic


def _sync(device):
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _timed(fn, device, repeats):
    fn()
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(repeats):
        fn()
    _sync(device)
    return (time.perf_counter() - t0) / repeats * 1e3


def _peak(fn, device):
    if not device.startswith("cuda"):
        fn()
        return float("nan")
    torch.cuda.empty_cache()
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    fn()
    _sync(device)
    return (torch.cuda.max_memory_allocated() - base) / 2**30


def _flops_per_step(model):
    from torch.utils.flop_counter import FlopCounterMode

    obs = _obs(1, "cpu")
    if isinstance(model, SharedValueHead):  # the head alone: its trunk is the actor's, counted there
        head = copy.deepcopy(model.head).cpu()
        with torch.no_grad(), FlopCounterMode(display=False) as fc:
            head(torch.zeros(1, model.in_dim))
        return fc.get_total_flops()
    m = model.clone_for_export() if hasattr(model, "clone_for_export") else model
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        m(obs)
    flops = fc.get_total_flops()
    if m.is_recurrent:  # the scan is a custom kernel: ~7 flops per (channel, state) per token per layer
        layer = m.backbone.layers[0]
        flops += 7 * layer.d_inner * layer.d_state * m.seq_len * len(m.backbone.layers)
    return flops


def _profile(name, fn, device):
    """torch.profiler's top operators of one call of ``fn``: by CUDA time on a GPU, by CPU time on the CPU."""
    from torch.profiler import ProfilerActivity, profile

    cuda = device.startswith("cuda")
    fn()
    with profile(activities=[ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if cuda else [])) as prof:
        fn()
        _sync(device)
    key = "self_cuda_time_total" if cuda else "self_cpu_time_total"
    print(f"--- {name}: top {'kernels by CUDA' if cuda else 'operators by CPU'} time")
    print(prof.key_averages().table(sort_by=key, row_limit=15, max_name_column_width=60))


def _scan_bench(model, n, b, t, dev):
    """Time of the selective scan alone (one layer, the model's ``scan_impl``) at the rollout and training shapes."""
    from ..models.scan import auto_impl, selective_scan

    layer = model.backbone.layers[0]
    e, n_state = layer.d_inner, layer.d_state
    impl = layer.scan_impl
    name = impl if impl != "auto" else auto_impl(dev.startswith("cuda"), n_state)
    out = {}
    for label, bt, length in (("rollout", n, model.seq_len), ("train", b, t * model.seq_len)):
        xs = [torch.randn(bt, length, e, device=dev), torch.randn(bt, length, e, device=dev),
              layer.dt_bias.detach(), -torch.exp(layer.A_log.detach()),
              torch.randn(bt, length, n_state, device=dev), torch.randn(bt, length, n_state, device=dev),
              layer.D.detach(), torch.zeros(bt, e, n_state, device=dev)]
        with torch.no_grad():
            out[f"scan_fwd_ms_{label}"] = _timed(lambda xs=xs: selective_scan(*xs, impl=impl), dev, 3)
        if label == "train":
            req = [x.clone().requires_grad_() for x in xs]

            def fwd_bwd(req=req):
                y, h = selective_scan(*req, impl=impl, block=layer.scan_block, chunk=layer.scan_chunk,
                                      reduce=layer.scan_reduce, split=layer.scan_state_split,
                                      max_registers=layer.scan_max_registers)
                torch.autograd.backward((y, h), (torch.ones_like(y), torch.ones_like(h)))

            out[f"scan_fwd_bwd_ms_train_{name}"] = _timed(fwd_bwd, dev, 3)
    return out


def _ppo_update(actor, critic, n, t, dev, args):
    cfg = TrainCfg(policy=args.policy, model=_model_cfg(args), shared_trunk=not args.separate,
                   mixed_precision=args.amp)
    if args.mini_batch_size:
        cfg.ppo.mini_batch_size = args.mini_batch_size
    alg_cfg = dict(to_rsl_rl(cfg, n)["algorithm"])
    alg_class = resolve_class({"class_name": alg_cfg.pop("class_name")})[0]
    obs = _obs(n, dev)
    storage_class = alg_class.storage_class(actor, alg_cfg.get("packed_trajectories", True))
    storage = storage_class("rl", n, t, obs, [12], dev)
    alg = alg_class(actor, critic, storage, device=dev, **alg_cfg)
    alg.train_mode()
    g = torch.Generator(device=dev).manual_seed(0)
    with torch.inference_mode():
        for _ in range(t):
            alg.act(obs)
            rewards = torch.randn(n, device=dev)
            dones = torch.rand(n, device=dev, generator=g) < 0.02
            alg.process_env_step(obs, rewards, dones, {"time_outs": torch.zeros(n, dtype=torch.bool, device=dev)})
        alg.compute_returns(obs)
    _sync(dev)
    t0 = time.perf_counter()
    alg.update()
    _sync(dev)
    return {"ppo_update_s": time.perf_counter() - t0, "ppo_num_mini_batches": alg_cfg["num_mini_batches"],
            "ppo_epochs": alg_cfg["num_learning_epochs"]}
