"""Torch ops of one env step and of one rollout step, by part: ``scripts/benchmark.py --count_ops``
(docs/benchmarking.md#where-does-the-collection-go).

On a GPU at a thousand envs most torch ops of the env step are tiny kernels whose cost is their launch, so the
number of ops is what the step's torch work costs, whatever the device; it is exact and the same on the CPU, where
it can be counted without a GPU. Counted with torch's profiler: the top-level ``aten::`` ops (not the ones an op
calls inside), each credited to the innermost env method or event it ran in (:data:`PARTS`, the reset events by
function name; the rest of :meth:`LocoEnv.step` is ``step (own)``). Warp kernels (physics, rendering, the solver's
notifications) are not torch ops and are not counted. ``host_copies`` counts tensors made from Python data other
than a scalar (``torch.tensor(list)``, a list index): on a GPU each is a host-to-device copy that waits for the
device's queue.
"""

from __future__ import annotations

import contextlib
from collections import Counter

import torch

PARTS = ("_check_state", "_update_contacts", "_check_terminations", "_compute_rewards", "_log_episodes",
         "_reset_envs", "_compute_observations", "action_map")
"""The env methods counted apart (the reset events are counted apart too, as ``event:<function>``)."""

OWN = "step (own)"


def _ranged(f, label: str):
    """``f`` called inside the profiler range ``PART::<label>`` (what :func:`_count` credits its ops to)."""
    from torch.profiler import record_function

    def g(*a, **k):
        with record_function("PART::" + label):
            return f(*a, **k)
    return g


@contextlib.contextmanager
def labelled_parts(env, wrap=_ranged):
    """Wrap the :data:`PARTS` of ``env`` and its reset events with ``wrap(f, label)`` (default: profiler ranges
    ``PART::<label>``; the reset events' labels are ``event:<function>``); undone after."""
    saved = {name: getattr(env, name) for name in PARTS}
    own = {name: env.__dict__[name] for name in PARTS if name in env.__dict__}  # instance attributes (action_map)
    funcs = [(ev, ev.func) for ev in env._reset_events]
    try:
        for name, f in saved.items():
            setattr(env, name, wrap(f, name))
        for ev, f in funcs:
            ev.func = wrap(f, f"event:{getattr(f, '__name__', 'event')}")
        yield
    finally:
        for name in saved:
            if name in own:
                setattr(env, name, own[name])
            else:
                delattr(env, name)  # back to the class's method
        for ev, f in funcs:
            ev.func = f


def _count(fn) -> tuple[Counter, int]:
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        fn()
    parts, copies = Counter(), 0
    for e in prof.events():
        if not e.name.startswith("aten::"):
            continue
        label, nested, p = OWN, False, e.cpu_parent
        while p is not None:
            if p.name.startswith("aten::"):
                nested = True
                break
            if p.name.startswith("PART::") and label == OWN:
                label = p.name[len("PART::"):]
            p = p.cpu_parent
        if nested:
            continue
        parts[label] += 1
        if e.name == "aten::lift_fresh" and e.input_shapes and e.input_shapes[0] != []:
            copies += 1
    return parts, copies


def step_op_counts(env, warmup: int = 3) -> dict:
    """Top-level torch ops of one ``env.step`` with zero actions in which no episode ends, and of one in which env
    0 reaches its time-out (the reset of one env), after ``warmup`` steps; ``{"no_reset" | "reset": {"total",
    "parts": {part: ops}, "host_copies"}}``. Steps ``env`` by ``warmup + 2`` control steps. With
    ``env.sync_free_resets`` (the default off the CPU) the reset path runs at every step, so there the step that
    ends no episode counts its ops too."""
    actions = torch.zeros(env.num_envs, env.num_actions, device=env.device)
    for _ in range(warmup):
        env.step(actions)
    if bool((env.episode_length_buf >= env.max_episode_length - 2).any()):
        env.restart_all_episodes()  # the first counted step must end no episode

    def reset_step():
        env.episode_length_buf[0] = env.max_episode_length - 1
        env.step(actions)

    out = {}
    with labelled_parts(env):
        for key, fn in (("no_reset", lambda: env.step(actions)), ("reset", reset_step)):
            parts, copies = _count(fn)
            out[key] = {"total": sum(parts.values()), "parts": dict(parts.most_common()), "host_copies": copies}
    return out


def graph_step_op_counts(env, warmup: int = 3) -> dict:
    """Top-level torch ops of one step through the step graph (``EnvCfg.cuda_graph_step``; made for ``env`` here
    if it has none), counted on the CPU, where its graphed phases run eagerly: per phase of ``env.STEP_PHASES``
    (``graphed`` or ``eager``), and the step graph's own (the write-backs after the eager phases, the outputs'
    copies). ``{"phases": {name: ops}, "graphed": ops, "eager": ops, "own": ops, "graph_copies": copies,
    "launched": ops}``: on CUDA a step launches ``launched`` torch ops (eager, own) and one replay per graphed
    phase; ``graph_copies`` are the write-backs inside the graphs (``own`` counts them here, eager)."""
    from . import step_graph as sg

    if env.step_graph is None:
        env.step_graph = sg.StepGraph(env)
    with torch.inference_mode():  # as the rollout steps (the env's state may hold inference tensors)
        return _graph_step_op_counts(env, warmup)


def _graph_step_op_counts(env, warmup: int) -> dict:
    from . import step_graph as sg

    actions = torch.zeros(env.num_envs, env.num_actions, device=env.device)
    for _ in range(max(warmup, env.step_graph.num_warmup + 1)):
        env.step(actions)
    graphed = {name for name, g in env.STEP_PHASES if g}
    saved = {name: getattr(env, f"_phase_{name}") for name, _ in env.STEP_PHASES}
    copies = []
    sync = sg.StateTree.sync

    def counting_sync(self, *, allow_host, where):
        out = sync(self, allow_host=allow_host, where=where)
        if not allow_host:
            copies.append(len(out))
        return out

    try:
        for name, f in saved.items():
            setattr(env, f"_phase_{name}", _ranged(f, f"phase:{name}"))
        sg.StateTree.sync = counting_sync
        parts, _ = _count(lambda: env.step(actions))
    finally:
        sg.StateTree.sync = sync
        for name in saved:
            delattr(env, f"_phase_{name}")
    phases = {name: parts.get(f"phase:{name}", 0) for name in saved}
    n_graphed = sum(v for k, v in phases.items() if k in graphed)
    n_eager = sum(v for k, v in phases.items() if k not in graphed)
    own = sum(parts.values()) - n_graphed - n_eager
    return {"phases": phases, "graphed": n_graphed, "eager": n_eager, "own": own, "graph_copies": sum(copies),
            "launched": n_eager + own - sum(copies)}


ROLLOUT_PARTS = ("act: actor", "act: critic", "act (own)", "env.step", "process_env_step", "logger")
"""The parts of a rollout step of rsl-rl's runner that :func:`rollout_op_counts` counts apart."""


@contextlib.contextmanager
def _labelled_rollout(runner):
    """Profiler ranges ``PART::act: actor`` / ``PART::act: critic`` around the policy's forward passes; undone
    after."""
    modules = [(runner.alg.actor, "act: actor"), (runner.alg.critic, "act: critic")]
    try:
        for m, label in modules:
            m.forward = _ranged(m.forward, label)  # an instance attribute: nn.Module.__call__ calls it
        yield
    finally:
        for m, _ in modules:
            del m.forward


def rollout_op_counts(runner, warmup: int = 3) -> dict:
    """Top-level torch ops of one rollout step as rsl-rl's ``OnPolicyRunner.learn`` runs it (``alg.act``, the env
    step, ``alg.process_env_step``, ``logger.process_env_step``) in which no episode ends, after ``warmup`` steps:
    ``{"total", "parts": {part: ops}, "host_copies", "episode_ended"}`` with the parts of :data:`ROLLOUT_PARTS`
    (``episode_ended``: every one of three tries ended an episode, so the count holds a reset). The Mamba scan is a
    Warp kernel on CUDA and a C function on the CPU, no torch op either way; the ops around it may differ by
    device. ``logger`` counts nothing for a runner without a log folder (rsl-rl's logger then keeps no sums).
    Empties the runner's rollout storage after every step."""
    from torch.profiler import record_function

    alg, env = runner.alg, runner.env

    state = {}

    def step():
        obs = state["obs"]
        with record_function("PART::act (own)"):
            actions = alg.act(obs).to(env.device)
        with record_function("PART::env.step"):
            obs, rewards, dones, extras = env.step(actions)
        with record_function("PART::process_env_step"):
            step_dict = alg.process_env_step(obs, rewards, dones, extras)
        with record_function("PART::logger"):
            runner.logger.process_env_step(dones, extras, step_dict)
        alg.storage.clear()
        state.update(obs=obs, dones=dones)

    with torch.inference_mode():
        env.restart_all_episodes()
        state["obs"] = env.get_observations()
        for _ in range(warmup):
            step()
        with _labelled_rollout(runner):
            for _ in range(3):  # a step in which an episode ends (a fall) is counted again
                parts, copies = _count(step)
                if not bool(state["dones"].any()):
                    break
    return {"total": sum(parts.values()), "parts": dict(parts.most_common()), "host_copies": copies,
            "episode_ended": bool(state["dones"].any())}


def format_op_counts(counts: dict) -> str:
    """The table ``--count_ops`` prints: one row per part, ops without and with a reset."""
    a, b = counts["no_reset"], counts["reset"]
    names = sorted(set(a["parts"]) | set(b["parts"]), key=lambda k: (-b["parts"].get(k, 0), k))
    lines = [f"{'part':<28} {'no reset':>9} {'1 reset':>9}"]
    lines += [f"{k:<28} {a['parts'].get(k, 0):>9} {b['parts'].get(k, 0):>9}" for k in names]
    lines.append(f"{'total':<28} {a['total']:>9} {b['total']:>9}")
    lines.append(f"{'host-to-device copies':<28} {a['host_copies']:>9} {b['host_copies']:>9}")
    return "\n".join(lines)
