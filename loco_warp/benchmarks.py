"""Same-device comparison of training levers: ``scripts/benchmark.py --compare`` (docs/benchmarking.md#levers).

A lever is a named list of ``--set``-style overrides (:data:`LEVERS`, or ad hoc with ``--lever``). Every lever
gets its own runner (and its own env where its env overrides differ) in one process on one device; after one
untimed warm-up iteration each, the timed PPO iterations run in rounds, one iteration of every lever per round,
so a drift of the machine (clocks, other load) spreads over all of them. Each iteration is cut into phases at
synchronised time stamps (:class:`PhaseClock`).
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .cli import UserError, apply_override
from .config import to_dict

LEVERS: dict[str, tuple[str, ...]] = {
    "default": (),
    "amp": ("train.mixed_precision=True",),
    "compile": ("bench.torch_compile_mode=default",),
    "fast_math": ("train.model.scan.experimental.fast_math=True",),
    "eager_act": ("train.ppo.cuda_graph_act=False",),
    "graph_act": ("train.ppo.cuda_graph_act=True",),
    "shuffle": ("train.model.scan.experimental.reduce=shuffle",),
    "split2": ("train.model.scan.experimental.state_split=2",),
    "split4": ("train.model.scan.experimental.state_split=4",),
    "sim_eager": ("env.sim.use_graph=False",),
    "synced_resets": ("env.sync_free_resets=False",),
    "graph_step": ("env.cuda_graph_step=True",),
    "eager_step": ("env.cuda_graph_step=False",),
    "compile_step": ("env.compile_step=True",),
    "solver5": ("env.sim.iterations=5", "env.sim.ls_iterations=5"),
    "dt10": ("env.sim.dt=0.01", "env.sim.substeps=4", "env.obstacles.contact_timeconst=0.02"),
    "tile": ("train.model.scan.experimental.reduce=tile",),
    "ep3": ("train.ppo.num_learning_epochs=3",),
    "tile_ep3": ("train.model.scan.experimental.reduce=tile", "train.ppo.num_learning_epochs=3"),
    "mb2": ("train.ppo.min_mini_batches=2",),
    "tok64": ("train.model.num_tokens=64",),
    "cudnn_bench": ("train.cudnn_benchmark=True",),
    "nhwc": ("train.model.channels_last=True",),
    "fused_adam": ("train.ppo.fused_optimizer=True",),
    "synced_update": ("train.ppo.sync_free_update=False",),
    "render_pixel": ("env.camera.render_order=pixel",),
    "render_view": ("env.camera.render_order=view",),
    "render_tiled": ("env.camera.render_order=tiled",),
    "rays_unbounded": ("env.camera.ray_range=1000.0",),
    "newton_render": ("env.camera.render_order=pixel", "env.camera.ray_range=1000.0"),
    "update_fast": ("train.cudnn_benchmark=True", "train.model.channels_last=True", "train.ppo.fused_optimizer=True"),
}
"""Preset levers of ``--compare``: name -> ``--set``-style overrides (``env.*``, ``train.*`` or ``bench.*``
(:class:`BenchCfg`)) on top of the task's configs and the command line's ``--set``. ``default``: none; ``amp``: bf16
autocast of the policy trunk; ``compile``: ``torch.compile`` of actor and critic; ``fast_math``, ``shuffle``,
``split2``/``split4``: the fused CUDA scan's experimental backward levers (``shuffle`` is the default; ``tile``: the
reverse lever, Warp's tile reduction); ``eager_act``: rsl-rl's eager act step in the rollout instead of its CUDA graph
(the reverse lever on CUDA); ``graph_act``: the act step through the graph's buffers on any device (on the CPU the same
step runs eagerly through them, with nothing to gain); ``sim_eager``: the physics substeps launched eagerly instead of
replayed as a captured graph (the reverse lever); ``synced_resets``: the env step's reset path only after a host sync
that asks whether an episode ended (the CPU's way; the reverse lever off the CPU); ``eager_step``: the env step
launched op by op instead of replayed from its CUDA graphs (``EnvCfg.cuda_graph_step``, the reverse lever on CUDA,
docs/benchmarking.md#the-env-step-as-cuda-graphs); ``graph_step``: the step through the graphs' buffers on any
device; ``compile_step``: the step's graphed phases under ``torch.compile`` (``EnvCfg.compile_step``,
docs/benchmarking.md#the-steps-torch-work-compiled); ``solver5``: MuJoCo's solver capped
at 5 Newton and 5 line-search iterations instead of 10 (on CUDA it stops early where every world has converged), for
where the physics substeps are latency-bound (docs/benchmarking.md#on-an-h100-the-targets-measured); it changes the
contacts' accuracy, so a faster row is a candidate for a learning curve, not a default; ``dt10``: ``thin_obstacle``'s 40
ms control step as 4 physics steps of 10 ms instead of 8 of 5 ms, the obstacle contacts at MuJoCo's default time
constant of 0.02 s (its floor is 2 dt); half the physics launches, other dynamics: a candidate likewise
(docs/benchmarking.md#fewer-physics-steps); ``ep3``: three PPO epochs, the paper's, instead of the default two (the
reverse lever); ``tile_ep3``: ``tile`` and ``ep3``, the defaults before
docs/benchmarking.md#two-epochs-and-the-shuffle-reduction; ``mb2``: at least two mini-batches instead of four (fewer
gradient steps change the learning, not only the speed: a learning curve before a default); ``tok64``: 64 depth tokens a
control step, the default before 16 (the reverse lever); ``cudnn_bench``: cuDNN's algorithm timing for the depth CNN;
``nhwc``: the depth CNN on channels-last images on CUDA too; ``fused_adam``: Adam's fused step;
``synced_update``: rsl-rl's own PPO update, which waits for the device three times a mini-batch, instead of the
default one without a host sync (the reverse lever, docs/benchmarking.md#an-update-without-host-syncs);
``update_fast``: ``cudnn_bench``, ``nhwc`` and ``fused_adam`` together; ``render_pixel``, ``render_view``,
``render_tiled``: the depth render's traversal order (``CameraCfg.render_order``, the same images in any; ``tiled``
is the default, ``render_pixel`` the reverse lever);
``rays_unbounded``: rays of Newton's 1000 m instead of the camera's range (``CameraCfg.ray_range``, the same
observation); ``newton_render``: Newton's render defaults, both (docs/benchmarking.md#the-depth-render)."""

CUDA_ONLY: dict[str, str] = {
    "train.model.scan.experimental.fast_math": "CUDA fast math of the Warp scan kernels",
    "train.model.scan.experimental.reduce": "a reduction of the fused CUDA scan's backward",
    "train.model.scan.experimental.state_split": "a setting of the fused CUDA scan's backward",
    "train.model.scan.experimental.max_registers": "a register cap of the fused CUDA scan's backward",
    "train.cudnn_benchmark": "cuDNN's algorithm timing",
}
"""Override paths that change nothing on the CPU (the fused scan runs only on CUDA) -> what they set."""

ROOTS = ("env", "train", "bench")
"""Config roots a lever's override path may start with."""


@dataclass(kw_only=True)
class BenchCfg:
    """Settings of a lever that are no field of the env or train configs (override paths ``bench.<field>``)."""

    torch_compile_mode: str | None = None
    """``torch.compile`` mode of the actor and critic (rsl-rl's ``torch_compile_mode``: "default" or
    "max-autotune-no-cudagraphs"; rsl-rl refuses the CUDA-graph modes); None: eager."""


@dataclass
class Lever:
    """One lever: its name and its overrides, in order."""

    name: str
    overrides: tuple[str, ...] = ()

    def cuda_only(self) -> str | None:
        """Why this lever needs CUDA (each of its overrides does nothing on the CPU: the first one's reason), or
        None. A lever that also sets something else (``tile_ep3``: the epochs) runs on the CPU too."""
        paths = [o.split("=", 1)[0] for o in self.overrides]
        if not paths or any(p not in CUDA_ONLY for p in paths):
            return None
        return f"{paths[0]} is {CUDA_ONLY[paths[0]]}, which does nothing on the CPU"


def parse_levers(compare: str | None, adhoc: list[str] | None) -> list[Lever]:
    """Levers of ``--compare NAME,NAME,...`` and ``--lever NAME=PATH=VALUE;PATH=VALUE`` (repeatable): the names
    of ``compare`` in order (presets of :data:`LEVERS` or ad-hoc names), then the ad-hoc levers it does not
    name; without ``compare``, ``default`` then the ad-hoc levers. :class:`UserError` (one line) for an unknown
    name, a repeated name, an ad-hoc lever without ``=`` or overrides, or an override path outside
    :data:`ROOTS`."""
    own: dict[str, Lever] = {}
    for text in adhoc or []:
        name, sep, rest = text.partition("=")
        name = name.strip()
        overrides = tuple(o.strip() for o in rest.split(";") if o.strip())
        if not sep or not name or not overrides:
            raise UserError(f"--lever expects NAME=PATH=VALUE[;PATH=VALUE...], got '{text}'")
        if name in LEVERS or name in own:
            raise UserError(f"--lever '{name}' is defined twice (presets: {', '.join(LEVERS)})")
        own[name] = Lever(name, overrides)
    names = [n.strip() for n in compare.split(",") if n.strip()] if compare is not None else ["default"]
    if not names:
        raise UserError(f"--compare expects lever names, e.g. default,amp; presets: {', '.join(LEVERS)}")
    names += [n for n in own if n not in names]
    unknown = [n for n in names if n not in LEVERS and n not in own]
    if unknown:
        raise UserError(f"unknown lever{'s' if len(unknown) > 1 else ''} {', '.join(unknown)}; presets: "
                        f"{', '.join(LEVERS)} (or define one with --lever NAME=PATH=VALUE;...)")
    if len(set(names)) != len(names):
        raise UserError(f"--compare names a lever twice: '{compare}'")
    levers = [own.get(n) or Lever(n, LEVERS[n]) for n in names]
    for lever in levers:
        for o in lever.overrides:
            path, sep, _ = o.partition("=")
            if not sep or path.split(".")[0] not in ROOTS or "." not in path:
                raise UserError(f"lever '{lever.name}': override '{o}' is not PATH=VALUE with PATH under "
                                f"{', '.join(ROOTS)}")
    return levers


def lever_configs(args, lever: Lever, build_configs: Callable) -> tuple[Any, Any, BenchCfg]:
    """(EnvCfg, TrainCfg, BenchCfg) of ``lever``: the task's configs with the command line's ``--set`` then the
    lever's overrides (``build_configs`` validates them: a bad one is a :class:`UserError`)."""
    bench = BenchCfg()
    own = [o for o in lever.overrides if o.startswith("bench.")]
    for o in own:
        apply_override({"bench": bench}, o)
    lever_args = copy.copy(args)
    lever_args.set = [*(args.set or []), *(o for o in lever.overrides if o not in own)]
    try:
        _, env_cfg, train_cfg = build_configs(lever_args)
    except UserError as e:
        raise UserError(f"lever '{lever.name}': {e}") from None
    return env_cfg, train_cfg, bench


def sync(device: str) -> None:
    """Wait for Warp's and torch's queued work on ``device``."""
    import torch
    import warp as wp

    wp.synchronize_device(device)
    if device.startswith("cuda"):
        torch.cuda.synchronize(torch.device(device))


class PhaseClock:
    """Time stamps of one PPO iteration of ``runner`` (rsl-rl's ``OnPolicyRunner.learn``), each taken after a
    device sync: the first ``alg.act`` of the iteration (collection starts), ``alg.compute_returns`` entered
    (collection ends) and left, ``alg.update`` left; the caller stamps the end of ``learn``. Four syncs per
    iteration, none per env step."""

    def __init__(self, runner, device: str):
        self.device, self.stamps = device, {}
        alg = runner.alg
        act, returns, update = alg.act, alg.compute_returns, alg.update

        def timed_act(*a, **k):
            if "collect" not in self.stamps:
                self.stamp("collect")
            return act(*a, **k)

        def timed_returns(*a, **k):
            self.stamp("returns")
            out = returns(*a, **k)
            self.stamp("update")
            return out

        def timed_update(*a, **k):
            out = update(*a, **k)
            self.stamp("bookkeeping")
            return out

        alg.act, alg.compute_returns, alg.update = timed_act, timed_returns, timed_update

    def stamp(self, name: str) -> None:
        sync(self.device)
        self.stamps[name] = time.perf_counter()

    def phases(self) -> dict[str, float]:
        """Seconds of the iteration just run: ``iteration`` (first act to the end of learn), ``collection`` (the
        rollout: policy steps and env steps), ``returns`` (GAE), ``update`` (all epochs and mini-batches),
        ``other`` (the iteration callbacks and rsl-rl's logging); then clears the stamps."""
        s, self.stamps = self.stamps, {}
        return {"iteration": s["end"] - s["collect"], "collection": s["returns"] - s["collect"],
                "returns": s["update"] - s["returns"], "update": s["bookkeeping"] - s["update"],
                "other": s["end"] - s["bookkeeping"]}


@dataclass
class Trial:
    """A lever being timed: its runner, clock and the phases of every timed iteration."""

    lever: Lever
    train_cfg: Any
    bench: BenchCfg
    runner: Any = None
    clock: PhaseClock | None = None
    times: list[dict[str, float]] = field(default_factory=list)


def _set_process_options(trial: Trial, device: str) -> None:
    """Process-wide settings of ``trial``'s lever, set again before each of its iterations: the scan kernels'
    fast math is one Warp module option for the whole process (reloaded here, outside the timed region), and so is
    cuDNN's algorithm timing (``torch.backends.cudnn.benchmark``; its timings are kept per shape)."""
    if not device.startswith("cuda"):
        return
    import torch
    import warp as wp

    from .models import scan

    torch.backends.cudnn.benchmark = bool(trial.train_cfg.cudnn_benchmark)
    enabled = trial.train_cfg.model.scan.experimental.fast_math
    if wp.get_module_options(scan.__name__).get("fast_math", False) != enabled:
        scan.set_fast_math(enabled)
        wp.load_module(scan.__name__, device=device)


def _one_iteration(trial: Trial, device: str, timed: bool) -> None:
    _set_process_options(trial, device)
    sync(device)
    with contextlib.redirect_stdout(io.StringIO()):  # rsl-rl's per-iteration console log
        trial.runner.learn(1)
    trial.clock.stamp("end")
    phases = trial.clock.phases()
    if timed:
        trial.times.append(phases)


def _drop(trial: Trial, trials: list[Trial], failed: dict, e: Exception, where: str, log) -> None:
    failed[trial.lever.name] = f"{where}: {type(e).__name__}: {' '.join(str(e).split())[:300]}"
    log(f"lever {trial.lever.name} failed {failed[trial.lever.name]}")
    trials.remove(trial)
    trial.runner = trial.clock = None  # its memory back for the others


def compare_levers(args, levers: list[Lever], build_configs: Callable, make_env: Callable, make_runner: Callable,
                   iterations: int, device: str, log: Callable[[str], None] = print) -> dict:
    """Time ``iterations`` PPO iterations of every lever (after one untimed warm-up each), interleaved in rounds,
    on ``device``. Levers that need CUDA are skipped on the CPU with a reason; a lever that fails to build or
    run is dropped with one line. Returns the result dict of :func:`summarise` plus ``skipped`` and ``failed``
    ({name: reason})."""
    configs = {lv.name: lever_configs(args, lv, build_configs) for lv in levers}  # every bad input first
    skipped, failed, trials = {}, {}, []
    for lv in levers:
        why = lv.cuda_only() if device == "cpu" else None
        if why:
            skipped[lv.name] = f"needs CUDA: {why}"
            log(f"skipping lever {lv.name}: {skipped[lv.name]}")
        else:
            trials.append(Trial(lv, configs[lv.name][1], configs[lv.name][2]))
    if not trials:
        raise UserError(f"every lever of --compare needs CUDA ({', '.join(skipped)}); run on a GPU or add default")
    envs: dict[str, Any] = {}
    for t in list(trials):
        env_cfg = configs[t.lever.name][0]
        key = json.dumps(to_dict(env_cfg), sort_keys=True, default=str)
        try:
            if key not in envs:  # levers with the same env settings share one env
                log(f"building the env of lever {t.lever.name}...")
                envs[key] = make_env(env_cfg)
            with contextlib.redirect_stdout(io.StringIO()):
                t.runner, _ = make_runner(envs[key], t.train_cfg, log_dir=None)
                if t.bench.torch_compile_mode is not None:
                    t.runner.alg.compile(t.bench.torch_compile_mode)
            t.clock = PhaseClock(t.runner, device)
            log(f"warm-up iteration of lever {t.lever.name}...")
            _one_iteration(t, device, timed=False)
        except UserError:
            raise
        except Exception as e:  # a lever that does not build or run (torch.compile, out of memory) is dropped
            _drop(t, trials, failed, e, "in its warm-up", log)
    for r in range(iterations):
        log(f"timed round {r + 1}/{iterations}: {', '.join(t.lever.name for t in trials)}")
        for t in list(trials):
            try:
                _one_iteration(t, device, timed=True)
            except Exception as e:
                _drop(t, trials, failed, e, f"in timed round {r + 1}", log)
    result = summarise(trials, device)
    result.update(skipped=skipped, failed=failed)
    return result


def summarise(trials: list[Trial], device: str) -> dict:
    """Per lever: mean seconds of each phase over its timed iterations, the phases' shares of the iteration,
    env-steps/s of training and the speed-up over the first lever (its iteration time / this one's)."""
    import torch

    name = torch.cuda.get_device_name(torch.device(device)) if device.startswith("cuda") else "cpu"
    rows = []
    for t in trials:
        env = t.runner.env
        mean = {k: statistics.fmean(x[k] for x in t.times) for k in t.times[0]}
        samples = env.num_envs * t.train_cfg.num_steps_per_env
        rows.append({
            "lever": t.lever.name, "overrides": list(t.lever.overrides), "iterations": len(t.times),
            **{f"{k}_s": round(v, 5) for k, v in mean.items()},
            **{f"{k}_share": round(mean[k] / mean["iteration"], 4) for k in ("collection", "returns", "update",
                                                                              "other")},
            "env_steps_per_s": round(samples / mean["iteration"], 1),
            "iteration_s_each": [round(x["iteration"], 5) for x in t.times],
        })
    for row in rows:
        row["speedup"] = round(rows[0]["iteration_s"] / row["iteration_s"], 4)
    num_envs = trials[0].runner.env.num_envs if trials else None
    policy = trials[0].train_cfg.policy if trials else None
    return {"device": name, "num_envs": num_envs, "policy": policy, "levers": rows}


def _rate(x: float) -> str:
    return f"{x:,.0f}" if x >= 100 else f"{x:.1f}"


def format_table(result: dict) -> str:
    """The markdown table of :func:`compare_levers`' result, then one line per skipped or failed lever."""
    head = ("| lever | iteration [s] | collection [s] | update [s] | collection | update | returns + other | "
            "env-steps/s | speed-up |")
    lines = [head, "|" + "---|" * head.count(" | ") + "---|"]
    for r in result["levers"]:
        lines.append(f"| {r['lever']} | {r['iteration_s']:.3f} | {r['collection_s']:.3f} | {r['update_s']:.3f} | "
                     f"{100 * r['collection_share']:.1f}% | {100 * r['update_share']:.1f}% | "
                     f"{100 * (r['returns_share'] + r['other_share']):.1f}% | {_rate(r['env_steps_per_s'])} | "
                     f"{r['speedup']:.3f}x |")
    for kind in ("skipped", "failed"):
        for n, why in result.get(kind, {}).items():
            lines.append(f"{kind}: {n} ({why})")
    return "\n".join(lines)
