"""The env step through CUDA graphs (``env.cuda_graph_step``) against the eager step, without pytest, then both
timed.

    python scripts/gpu_host/stepcheck.py [--task thin_obstacle] [--check_envs 256] [--steps 40] [--num_envs 1024]
                                         [--compile]

Run from the repository root with it on PYTHONPATH (scripts/gpu_host/env.sh sets it). The check builds three
envs of ``--check_envs`` with the same config and seed, episodes of ``--episode_length`` steps (every env resets
every few steps, so the reset phases run with real masks): two eager (sync-free) ones, whose difference is the
device's own run-to-run spread, and one through the step graph. All three take the same actions (uniform in
[-1, 1], one CPU generator) for ``--steps`` steps; each step compares the observations (every group), rewards,
dones, time-outs and the episode log's means of the graph env and of the second eager env with the first's.
PASS when the graph env matches the first eager env bit for bit, or, where the two eager envs already differ,
when its largest difference is no larger than theirs (times 10, at least 1e-5) and its dones are theirs at
every step where theirs agree. ``--compile``: the graph env's graphed phases also under ``torch.compile``
(``env.compile_step``), in the check and in the timing.

Then the timing: one eager and one graph env of ``--num_envs``, zero actions, ``--time_steps`` steps each way,
alternating over three rounds, ``torch.cuda.synchronize`` around each round; the median round's ms per step.
Prints one JSON line at the end; exit status 1 when the check fails.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import torch


def build(task: str, n: int, device: str, graph: bool, episode_length: int | None, seed: int = 0,
          compile_step: bool = False):
    import robots
    from loco_warp.env import LocoEnv
    from loco_warp.registry import get_task

    cfg = get_task(task).make_env_cfg()
    cfg.num_envs, cfg.device, cfg.seed = n, device, seed
    cfg.sync_free_resets, cfg.cuda_graph_step, cfg.compile_step = True, graph, compile_step
    if episode_length is not None:
        cfg.episode_length = episode_length
    return LocoEnv(cfg, robots.get_robot(cfg.robot))


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def _flat(obs, rew, done, extras) -> dict[str, torch.Tensor]:
    out = {f"obs.{k}": obs[k].float() for k in obs.keys()}  # noqa: SIM118 (a TensorDict)
    out.update(rewards=rew.float(), dones=done.float(), time_outs=extras["time_outs"].float())
    out.update({f"log.{k}": torch.as_tensor(v).float().to(rew.device) for k, v in extras["log"].items()})
    return out


def _diff(a: dict, b: dict) -> dict[str, float]:
    return {k: float((a[k] - b[k]).abs().max()) if a[k].numel() else 0.0 for k in a}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--task", default="thin_obstacle")
    ap.add_argument("--check_envs", type=int, default=256)
    ap.add_argument("--episode_length", type=int, default=7)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--num_envs", type=int, default=1024, help="envs of the timing (0: no timing)")
    ap.add_argument("--time_steps", type=int, default=48)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--compile", action="store_true", help="the graph env's phases under torch.compile too")
    args = ap.parse_args(argv)

    envs = {name: build(args.task, args.check_envs, args.device, name == "graph", args.episode_length,
                        compile_step=args.compile and name == "graph")
            for name in ("eager", "eager2", "graph")}
    gen = torch.Generator().manual_seed(0)
    worst = {"eager2": {}, "graph": {}}
    done_mismatch = 0
    bitwise = True
    with torch.inference_mode():
        for _ in range(args.steps):
            actions = (torch.rand(args.check_envs, envs["eager"].num_actions, generator=gen) * 2 - 1).to(args.device)
            out = {name: _flat(*env.step(actions.clone())) for name, env in envs.items()}
            for name in ("eager2", "graph"):
                d = _diff(out[name], out["eager"])
                for k, v in d.items():
                    worst[name][k] = max(worst[name].get(k, 0.0), v)
            if any(v != 0.0 for v in _diff(out["graph"], out["eager"]).values()):
                bitwise = False
            if torch.equal(out["eager2"]["dones"], out["eager"]["dones"]) and not torch.equal(
                    out["graph"]["dones"], out["eager"]["dones"]):
                done_mismatch += 1
    g_max = max(worst["graph"].values())
    e_max = max(worst["eager2"].values())
    sg = envs["graph"].step_graph
    graphed = sorted(name for name, g in envs["graph"].STEP_PHASES if g)
    captured = not args.device.startswith("cuda") or (sg.failed is None and sorted(sg.graphs) == graphed)
    ok = captured and (bitwise or (g_max <= max(10 * e_max, 1e-5) and done_mismatch == 0))
    if not captured:
        print(f"FAIL: not captured ({sg.failed or sorted(sg.graphs)})")
    print(f"check: {args.task}, {args.check_envs} envs, {args.steps} steps, episodes of {args.episode_length}; "
          f"graph captures {envs['graph'].step_graph.captures}, graphs {sorted(envs['graph'].step_graph.graphs)}")
    for k in worst["graph"]:
        print(f"  {k:32s} graph {worst['graph'][k]:.3g}   eager run-to-run {worst['eager2'][k]:.3g}")
    verdict = "PASS (bit for bit)" if bitwise else ("PASS (within the eager spread)" if ok else "FAIL")
    print(f"{verdict}: largest difference graph {g_max:.3g}, eager run-to-run {e_max:.3g}, "
          f"dones differing where the eager ones agree: {done_mismatch} steps")
    result = {"task": args.task, "compile": args.compile, "check_envs": args.check_envs, "steps": args.steps,
              "bitwise": bitwise, "ok": ok,
              "graph_max": g_max, "eager_max": e_max, "done_mismatch_steps": done_mismatch,
              "captures": envs["graph"].step_graph.captures,
              "failed": envs["graph"].step_graph.failed}
    del envs
    if args.device.startswith("cuda"):
        torch.cuda.empty_cache()

    if args.num_envs > 0:
        pair = {name: build(args.task, args.num_envs, args.device, name == "graph", None,
                            compile_step=args.compile and name == "graph")
                for name in ("eager", "graph")}
        zero = torch.zeros(args.num_envs, pair["eager"].num_actions, device=args.device)
        times: dict[str, list[float]] = {name: [] for name in pair}
        with torch.inference_mode():
            for env in pair.values():  # warm-up: the graph env's warm-up steps and capture
                for _ in range(5):
                    env.step(zero)
            for _ in range(3):
                for name, env in pair.items():
                    _sync(args.device)
                    t0 = time.perf_counter()
                    for _ in range(args.time_steps):
                        env.step(zero)
                    _sync(args.device)
                    times[name].append((time.perf_counter() - t0) / args.time_steps * 1e3)
        med = {name: statistics.median(t) for name, t in times.items()}
        print(f"timing: {args.num_envs} envs, {args.time_steps} steps x 3 rounds: eager {med['eager']:.2f} ms/step, "
              f"graph {med['graph']:.2f} ms/step ({med['eager'] / med['graph']:.2f}x); rounds {times}")
        result.update(num_envs=args.num_envs, ms_eager=med["eager"], ms_graph=med["graph"], rounds=times)
    print(json.dumps(result))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
