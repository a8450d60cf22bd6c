"""Where a training iteration's time goes, part by part: ``scripts/benchmark.py --time_parts``
(docs/benchmarking.md#where-does-a-training-iterations-time-go).

The parts are the env's methods (:data:`loco_warp.op_count.PARTS`), its reset events (``event:<function>``), the
simulation's physics step, depth render, world reset and solver notification, and the runner's policy act, storage
step, logger, returns and update (inside the update: the actor's and critic's forward passes and the optimizer
step). Each is wrapped so that the device is synchronised before and after it; a part's time is its own, without
the parts nested in it (the rest of ``env.step`` is ``env.step (own)``, of the update ``update (own)``: losses,
backward, gradient clipping). A synchronised part costs what it costs when nothing overlaps it: its GPU time or the
host's launches, whichever is longer. Unsynchronised, the host queues the next part while the GPU runs this one, so
the parts' sum is more than the iteration's plain time, which :func:`time_parts` measures beside it.
"""

from __future__ import annotations

import contextlib
import time
from collections import Counter

import torch

from .op_count import labelled_parts

SIM_PARTS = ("step", "render_depth", "reset_worlds", "_notify")
"""The :class:`~loco_warp.sim.Simulation` methods timed apart (``sim.<name>``)."""


class PartTimer:
    """Self times of wrapped callables, each synchronised with the device before and after."""

    def __init__(self, device: str):
        self.device = device
        self.seconds: Counter = Counter()
        """Per part, its own wall-clock time so far [s] (nested parts' times subtracted)."""
        self.calls: Counter = Counter()
        """Per part, how many times it ran."""
        self._stack: list[list] = []  # [label, seconds of the parts nested in it]

    def sync(self) -> None:
        if self.device.startswith("cuda"):  # CPU work (torch's and Warp's) is done when the call returns
            torch.cuda.synchronize(torch.device(self.device))  # every stream of the device, Warp's too

    @property
    def current(self) -> str | None:
        """The innermost running part's label, None outside every part."""
        return self._stack[-1][0] if self._stack else None

    def wrap(self, f, label):
        """``f`` timed as ``label`` (a string, or a function of the enclosing part's label giving one)."""
        def timed(*a, **k):
            name = label(self.current) if callable(label) else label
            self.sync()
            t0 = time.perf_counter()
            self._stack.append([name, 0.0])
            try:
                return f(*a, **k)
            finally:
                self.sync()
                dt = time.perf_counter() - t0
                _, nested = self._stack.pop()
                self.seconds[name] += dt - nested
                self.calls[name] += 1
                if self._stack:
                    self._stack[-1][1] += dt
        return timed


@contextlib.contextmanager
def timed_parts(runner, timer: PartTimer):
    """Wrap the parts of ``runner`` and its env (the module docstring) in ``timer``; undone after."""
    env, alg = runner.env, runner.alg
    undo = []

    def patch(obj, name, label):
        had = name in obj.__dict__
        old = obj.__dict__.get(name)
        setattr(obj, name, timer.wrap(getattr(obj, name), label))
        undo.append((obj, name, had, old))

    def in_update(name):
        return lambda parent: f"update: {name}" if parent and parent.startswith("update") else f"act: {name}"

    patch(env, "step", "env.step (own)")
    for name in SIM_PARTS:
        patch(env.sim, name, f"sim.{name}")
    patch(alg, "act", "act (own)")
    patch(alg, "process_env_step", "process_env_step")
    patch(alg, "compute_returns", "compute_returns")
    patch(alg, "update", "update (own)")
    patch(alg.optimizer, "step", "update: optimizer step")
    patch(runner.logger, "process_env_step", "logger")
    patch(runner.logger, "log", "logger.log")
    for m in {id(alg.actor): alg.actor, id(alg.critic): alg.critic}.values():  # a shared module once
        patch(m, "forward", in_update(f"{type(m).__name__}.forward"))
    try:
        with labelled_parts(env, timer.wrap):  # the env's methods and reset events, as --count_ops labels them
            yield
    finally:
        for obj, name, had, old in reversed(undo):
            if had:
                setattr(obj, name, old)
            else:
                delattr(obj, name)


def time_parts(runner, iterations: int = 1, warmup: int = 1) -> dict:
    """Train ``warmup`` iterations, then ``iterations`` plain ones (their phases timed as ``--compare`` times them,
    :class:`~loco_warp.benchmarks.PhaseClock`), then ``iterations`` with every part synchronised and timed.
    Returns ``{"plain": {"iteration_s", "collection_s", "returns_s", "update_s", "other_s"}, "parts": {label:
    {"s_per_iteration", "calls_per_iteration", "ms_per_call"}}, "parts_sum_s", "reset_steps"}``
    (``reset_steps``: the share of the timed rollout steps that reset some env). The runner keeps the phase
    clock's wrappers afterwards (four device synchronisations per iteration)."""
    from .benchmarks import PhaseClock

    env = runner.env
    timer = PartTimer(str(env.device))
    clock = PhaseClock(runner, str(env.device))
    for _ in range(warmup):
        runner.learn(1)
        clock.stamp("end")
        clock.phases()
    plain = Counter()
    for _ in range(iterations):
        runner.learn(1)
        clock.stamp("end")
        plain.update(clock.phases())
    plain = {f"{k}_s": v / iterations for k, v in plain.items()}

    resets = Counter()
    with timed_parts(runner, timer):
        reset_envs = env._reset_envs

        def counted(mask):
            resets["steps"] += bool(mask.any())  # a sync, among the timer's: a sync-free step calls it at every step
            return reset_envs(mask)

        env._reset_envs = counted  # inside the timed wrap: counts the steps that reset some env
        runner.learn(iterations)
    steps = iterations * runner.cfg["num_steps_per_env"]
    parts = {k: {"s_per_iteration": s / iterations, "calls_per_iteration": timer.calls[k] / iterations,
                 "ms_per_call": 1e3 * s / max(1, timer.calls[k])}
             for k, s in timer.seconds.most_common()}
    return {"plain": plain, "parts": parts, "parts_sum_s": sum(timer.seconds.values()) / iterations,
            "reset_steps": resets["steps"] / steps}


def format_parts(result: dict) -> str:
    """The table ``--time_parts`` prints: one row per part, largest first."""
    total = result["parts_sum_s"]
    lines = [f"{'part':<36} {'s / iteration':>14} {'share':>7} {'calls':>7} {'ms / call':>10}"]
    for k, p in result["parts"].items():
        lines.append(f"{k:<36} {p['s_per_iteration']:>14.4f} {100 * p['s_per_iteration'] / total:>6.1f}% "
                     f"{p['calls_per_iteration']:>7.0f} {p['ms_per_call']:>10.3f}")
    lines.append(f"{'sum of the parts (synchronised)':<36} {total:>14.4f}")
    pl = result["plain"]
    lines.append(f"plain iteration (not synchronised): {pl['iteration_s']:.4f} s (collection {pl['collection_s']:.4f}, "
                 f"returns {pl['returns_s']:.4f}, update {pl['update_s']:.4f}, other {pl['other_s']:.4f})")
    lines.append(f"rollout steps that reset some env: {100 * result['reset_steps']:.0f}%")
    return "\n".join(lines)
