"""The env step's device work replayed from CUDA graphs (``EnvCfg.cuda_graph_step``).

A control step of :class:`~loco_warp.env.LocoEnv` launches a few hundred small torch ops and the Warp physics and
render; at a thousand envs on a GPU their launches cost more host time than their kernels take
(docs/benchmarking.md#the-env-step-as-cuda-graphs). :class:`StepGraph` runs the step as
:attr:`LocoEnv.STEP_PHASES <loco_warp.env.LocoEnv.STEP_PHASES>`: the *graphed* phases (actions and physics; state
check, terminations, rewards and episode log; the reset of the done envs' state; the reset's bookkeeping and the
observations) are each captured once into a ``torch.cuda.CUDAGraph`` and replayed; the *eager* phases in between
(interval events and fault injection, curricula, reset events and the solver's notification) run as Python every
step, since their terms may decide things on the host (a layout pool's refill, a curriculum's density).

The contract that makes a replay do what the eager step does:

* **State lives at fixed addresses.** The env's code rebinds attributes to new tensors (``x = torch.where(...)``).
  The state of the env is every tensor reachable from it through its attributes, dicts, lists, tuples, tensordicts
  and the project's own objects (:class:`StateTree`; opaque objects such as Newton's are not entered: their arrays
  are written in place). After the warm-up steps every tensor slot that was rebound gets a private buffer of its
  own; from then on each phase ends by copying what its code rebound into those buffers and binding them again
  (inside the graph for a graphed phase), so every phase reads the state where the graphs captured it.
* **A graphed phase changes no host state.** Its Python code runs once, at the capture; an int, float, bool,
  string or shape it changed would not change on a replay. The capture compares the host values of the tree
  before and after and refuses such a phase (:class:`StepGraphError`). The graphs are captured anew whenever a
  host value of the env itself (a density set by a curriculum, say) differs from the one they were captured with,
  except :data:`STEP_COUNTERS`, which no graphed phase reads.
* **Outputs are copies.** The step returns clones of the observations, rewards, dones and time-outs, and of the
  episode log (stacked into one tensor, then unbound); ``extras["episodes"]`` holds the env's buffers, valid until
  the next step.
* **Random numbers** come from the env's generator, registered with every graph: each replay draws new ones.
* **Warp inside a capture.** The graphed phases' Warp launches (physics, contact sensor, reset kernels, the
  render) go onto the capture's stream and are captured with the torch ops (the capture is registered with Warp,
  so mujoco_warp's solver loop becomes a conditional node); the physics substeps are launched one by one there,
  since a Warp graph cannot be launched into a capture (:meth:`loco_warp.sim.Simulation.step`).
* **CPU.** No capture: the phases run eagerly with the same state buffers and write-backs, and every graphed phase
  is checked for host-state changes at each call, so the CPU tests hold the same contract.
"""

from __future__ import annotations

import dataclasses
import math
import sys

import torch
import warp as wp
from tensordict import TensorDict

from .models.scan import WarpCapture

STEP_COUNTERS = ("common_step_counter", "last_inertial_step")
"""Host values of the env that change from step to step without recapturing: only eager phases read them."""
RECAPTURE_WARNING = 3
"""Captures after which every further one prints the host values that caused it."""
HOST_TYPES = (bool, int, float, str, type(None), torch.Size)
"""Types of the host values a :class:`StateTree` compares (and tuples of them)."""
_OWN_PACKAGES = ("loco_warp", "tasks", "robots")


class StepGraphError(RuntimeError):
    """A phase broke the step graph's contract (module docstring); the message names the state involved."""


def _is_host(value) -> bool:
    if isinstance(value, tuple) and not isinstance(value, torch.Size):
        return all(_is_host(v) for v in value)
    return isinstance(value, HOST_TYPES)


def _own_object(value) -> bool:
    """An object of this project whose attributes are state (configs, i.e. dataclasses, are not; nor an object
    whose class says ``state_opaque``)."""
    return (type(value).__module__.split(".")[0] in _OWN_PACKAGES and hasattr(value, "__dict__")
            and not dataclasses.is_dataclass(value) and not isinstance(value, type)
            and not getattr(type(value), "state_opaque", False))


def _is_container(value) -> bool:
    return isinstance(value, (dict, list, TensorDict)) or _own_object(value)


def _children(obj) -> dict:
    if isinstance(obj, TensorDict):
        return {k: obj.get(k) for k in obj.keys()}  # noqa: SIM118 (a TensorDict iterates its keys this way)
    if isinstance(obj, dict):
        return dict(obj)
    if isinstance(obj, list):
        return dict(enumerate(obj))
    return dict(vars(obj))


def _get(obj, key):
    if isinstance(obj, TensorDict):
        return obj.get(key)
    if isinstance(obj, (dict, list)):
        return obj[key]
    return getattr(obj, key)


def _set(obj, key, value) -> None:
    if isinstance(obj, (dict, list, TensorDict)):
        obj[key] = value
    else:
        setattr(obj, key, value)


def _delete(obj, key) -> None:
    if isinstance(obj, (dict, TensorDict)):
        del obj[key]
    elif not isinstance(obj, list):
        delattr(obj, key)


def _same_host(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def _same_items(a, b) -> bool:
    """Tuples ``a`` and ``b`` hold the same objects (host values equal), compared without any tensor op."""
    return (isinstance(a, tuple) and len(a) == len(b)
            and all(x is y or _is_host(x) and _same_host(x, y) for x, y in zip(a, b, strict=True)))


@dataclasses.dataclass(eq=False)
class _Node:
    """A container of the state tree: the object and its children by key (tensors, host values, nodes, tuples)."""

    obj: object
    children: dict


@dataclasses.dataclass(eq=False)
class _Tuple:
    """A tuple slot of the state tree (tuples are immutable: the slot holds a new tuple of the tree's values)."""

    items: list


@dataclasses.dataclass(eq=False)
class _Opaque:
    """An item of a tuple slot that is no state (a name, a term, a function): kept as it is."""

    value: object


_UNTRACKED = object()


class StateTree:
    """The env's state as a tree of its containers (module docstring). :meth:`sync` binds the live env back to
    the tree; :meth:`privatize` gives the rebound tensors buffers of their own."""

    state_opaque = True

    def __init__(self, root) -> None:
        self.root = self._leaf(root, {})
        self.private = False
        """Whether :meth:`privatize` ran: a rebound tensor slot is then copied into the tree's tensor; before, the
        tree takes the new tensor (and marks it rebound)."""
        self.rebound: dict[int, torch.Tensor] = {}
        """After :meth:`privatize`: the private buffers, by ``id``."""
        self._rebound_slots: set[tuple[int, object]] = set()  # (id(node), key) of the slots rebound in the warm-up

    def _leaf(self, value, seen: dict):
        """What the tree keeps of ``value``: a tensor or host value as it is, a container as a node, a tuple as a
        :class:`_Tuple`, anything else (Newton's, Warp's, functions, configs) ``_UNTRACKED``."""
        if isinstance(value, torch.Tensor) or _is_host(value):
            return value
        if isinstance(value, tuple):
            items = [self._leaf(v, seen) for v in value]
            if all(item is _UNTRACKED or _is_host(item) for item in items):
                return _UNTRACKED  # no state in it (e.g. (name, term) pairs)
            return _Tuple([_Opaque(v) if item is _UNTRACKED else item for item, v in zip(items, value, strict=True)])
        if not _is_container(value):
            return _UNTRACKED
        if id(value) in seen:
            return seen[id(value)]
        node = seen[id(value)] = _Node(value, {})
        for key, child in _children(value).items():
            leaf = self._leaf(child, seen)
            if leaf is not _UNTRACKED:
                node.children[key] = leaf
        return node

    @staticmethod
    def _bound(leaf):
        """The live value a tree leaf stands for."""
        if isinstance(leaf, _Node):
            return leaf.obj
        if isinstance(leaf, _Tuple):
            return tuple(StateTree._bound(item) for item in leaf.items)
        if isinstance(leaf, _Opaque):
            return leaf.value
        return leaf

    # --- sync ------------------------------------------------------------------------------------
    def sync(self, *, allow_host: bool, where: str) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Bind every slot of the live env back to the tree; returns the copies ``(tree tensor, live tensor)`` that
        carry the live values into the tree's tensors (run them with :func:`apply_copies`). A host value that
        changed, or a slot that appeared or went, is taken into the tree where ``allow_host`` (an eager phase),
        else :class:`StepGraphError` (``where`` names the phase)."""
        copies: list = []
        self._sync_node(self.root, self.root.obj, copies, allow_host, where, "env", set())
        return copies

    def _sync_node(self, node: _Node, live, copies, allow_host, where, path, done: set) -> None:
        """Sync the container ``live`` (``node.obj`` itself, or what replaced it) into ``node.obj``."""
        if id(node) in done:
            return
        done.add(id(node))
        items = _children(live)
        allow_new = allow_host or not self.private  # the warm-up finds the slots
        for key in [k for k in node.children if k not in items]:
            if not allow_new:
                raise StepGraphError(f"{where}: {path}.{key} is gone")
            del node.children[key]
            if live is not node.obj:
                _delete(node.obj, key)
        for key, value in items.items():
            sub = f"{path}.{key}"
            if key in node.children:
                old = node.children[key]
                leaf = self._sync_leaf(old, value, copies, allow_host, where, sub, done)
                if not self.private and (isinstance(leaf, torch.Tensor) and leaf is not old
                                         or isinstance(leaf, _Tuple) and not _same_items(value, self._bound(old))):
                    self._rebound_slots.add((id(node), key))
            else:
                leaf = self._leaf(value, {})
                if leaf is _UNTRACKED:
                    if live is not node.obj:
                        _set(node.obj, key, value)
                    continue
                if not allow_new:
                    raise StepGraphError(f"{where}: {sub} is new")
            node.children[key] = leaf
            bound = self._bound(leaf)
            if live is not node.obj or _get(node.obj, key) is not bound:
                _set(node.obj, key, bound)

    def _sync_leaf(self, leaf, value, copies, allow_host, where, path, done):
        """Sync one slot; returns the tree's leaf for it."""
        if isinstance(leaf, torch.Tensor):
            if value is leaf:
                return leaf
            if not isinstance(value, torch.Tensor):
                if allow_host:
                    return self._leaf(value, {})
                raise StepGraphError(f"{where}: {path} is no longer a tensor ({type(value).__name__})")
            if not self.private:  # the warm-up: the tree follows the code (the caller marks the slot rebound)
                return value
            if value.shape != leaf.shape or value.dtype != leaf.dtype or value.device != leaf.device:
                raise StepGraphError(f"{where}: {path} changed from {leaf.dtype} {tuple(leaf.shape)} to "
                                     f"{value.dtype} {tuple(value.shape)}; its graphs read the old buffer")
            copies.append((leaf, value))
            return leaf
        if isinstance(leaf, _Node):
            if type(value) is not type(leaf.obj):
                if allow_host:
                    return self._leaf(value, {})
                raise StepGraphError(f"{where}: {path} was replaced by a {type(value).__name__}")
            self._sync_node(leaf, value, copies, allow_host, where, path, done)
            return leaf
        if isinstance(leaf, _Opaque):
            return _Opaque(value)
        if isinstance(leaf, _Tuple):
            if not isinstance(value, tuple) or len(value) != len(leaf.items):
                if allow_host:
                    return self._leaf(value, {})
                raise StepGraphError(f"{where}: {path} changed its length")
            leaf.items = [self._sync_leaf(item, v, copies, allow_host, where, f"{path}[{i}]", done)
                          for i, (item, v) in enumerate(zip(leaf.items, value, strict=True))]
            return leaf
        if not _same_host(leaf, value):  # a host value
            if not allow_host:
                raise StepGraphError(f"{where}: {path} changed on the host ({leaf!r} -> {value!r}); a replay would "
                                     f"not change it")
            return self._leaf(value, {})
        return leaf

    def quick_sync(self, *, allow_host: bool, where: str) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """:meth:`sync` for the eager phases between replays: the same copies and bindings, found by comparing
        every slot the tree knows with what the live container holds (a container that differs anywhere is
        synced in full); a slot that an eager phase adds to a container is not looked at here (no graphed phase
        captured before it could read it)."""
        copies: list = []
        done: set = set()
        for node in self.nodes():
            if id(node) in done:
                continue
            obj = node.obj
            live = obj if isinstance(obj, dict) else (
                _children(obj) if isinstance(obj, (list, TensorDict)) else vars(obj))
            for key, leaf in node.children.items():
                value = live.get(key, _UNTRACKED)
                bound = leaf.obj if isinstance(leaf, _Node) else leaf
                if value is not bound and not (type(leaf) in (_Tuple, _Opaque) or _is_host(leaf) and
                                               _same_host(leaf, value)):
                    self._sync_node(node, obj, copies, allow_host, where, "env", done)
                    break
                if type(leaf) is _Tuple and not _same_items(value, self._bound(leaf)):
                    self._sync_node(node, obj, copies, allow_host, where, "env", done)
                    break
        return copies

    # --- private buffers ---------------------------------------------------------------------------
    def privatize(self) -> int:
        """Give the tensor of every slot that was rebound in the warm-up a buffer of its own and bind it (rebound
        slots that held the same tensor share one; a slot never rebound keeps its tensor, even where a rebound one
        held it too, e.g. a constant); from then on :meth:`sync` copies into them. Returns how many were made."""
        made: dict[int, torch.Tensor] = {}

        def private(leaf):
            if isinstance(leaf, torch.Tensor):
                if id(leaf) not in made:
                    with torch.inference_mode(False):
                        made[id(leaf)] = leaf.detach().clone(memory_format=torch.contiguous_format)
                return made[id(leaf)]
            if isinstance(leaf, _Tuple):
                leaf.items = [private(item) for item in leaf.items]
            return leaf

        for node in self.nodes():
            for key, leaf in node.children.items():
                if (id(node), key) in self._rebound_slots and not isinstance(leaf, _Node):
                    node.children[key] = private(leaf)
                    _set(node.obj, key, self._bound(node.children[key]))
        self.private = True
        self.rebound = {id(t): t for t in made.values()}
        self._rebound_slots = set()
        return len(made)

    def nodes(self) -> list[_Node]:
        """Every container node, each once."""
        out, stack, seen = [], [self.root], set()
        while stack:
            node = stack.pop()
            if id(node) in seen:
                continue
            seen.add(id(node))
            out.append(node)
            for leaf in node.children.values():
                items = leaf.items if isinstance(leaf, _Tuple) else [leaf]
                stack += [item for item in items if isinstance(item, _Node)]
        return out

    def host_values(self) -> dict:
        """The env's own host values (the root's), by attribute name."""
        return {k: v for k, v in self.root.children.items() if _is_host(v)}


def apply_copies(copies: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
    """``dst.copy_(src)`` for each pair, as one parallel assignment: a source that shares memory with a
    destination (a swap, a view of another slot) is cloned first."""
    if not copies:
        return
    dst_storages = {d.untyped_storage().data_ptr() for d, _ in copies}
    staged = [(d, s.clone() if s.untyped_storage().data_ptr() in dst_storages else s) for d, s in copies]
    for d, s in staged:
        d.copy_(s)


class StepGraph:
    """``env.step`` through the phases of ``env.STEP_PHASES``: the graphed ones captured and replayed on CUDA, run
    eagerly through the same buffers on the CPU. Contract: the module docstring."""

    state_opaque = True  # not part of the env's state (StateTree does not enter it)

    def __init__(self, env, num_warmup: int = 2) -> None:
        if not env.sync_free_resets:
            raise ValueError("env.cuda_graph_step needs the sync-free step (env.sync_free_resets): a graph cannot "
                             "ask the host whether an episode ended")
        if num_warmup < 1:
            raise ValueError(f"the step graph needs at least one warm-up step, got {num_warmup}")
        self.env = env
        self.num_warmup = int(num_warmup)
        """Eager steps (through the write-backs) before the capture: they find the slots that the step rebinds."""
        self.calls = 0
        """Steps taken through this object."""
        self.cuda = torch.device(env.device).type == "cuda"
        self.graphs: dict[str, torch.cuda.CUDAGraph] = {}
        """The captured graph of every graphed phase (empty on the CPU, before the capture and after a drop)."""
        self.captures = 0
        """Captures of the graphed phases so far (a capture of all of them after a new host key counts once)."""
        self.tree: StateTree | None = None
        self._warp_graphs: list = []  # Warp's records of the captures: keep the modules they launch loaded
        self._key = None
        self.failed: str | None = None
        """Why a capture failed (then the step runs eagerly through the same buffers), or None."""
        self._last_obs = None
        self._pool = None
        self._stream = None
        with torch.inference_mode(False):
            env._actions_in = torch.zeros(env.num_envs, env.num_actions, device=env.device)

    # --- the step -----------------------------------------------------------------------------------
    def __call__(self, actions: torch.Tensor):
        env = self.env
        with torch.no_grad():
            if self.tree is None:
                self.tree = StateTree(env)
            self._sync_eager("before the step")  # e.g. rsl-rl's random episode lengths, a restored curriculum
            env._actions_in.copy_(actions)
            warm = self.calls < self.num_warmup
            if self.cuda and not warm:
                key = self._host_key()
                if key != self._key:
                    self._recapture(key)
            for name, graphed in env.STEP_PHASES:
                fn = getattr(env, f"_phase_{name}")
                if not graphed:
                    if fn() is not False:
                        self._sync_eager(f"phase '{name}'")
                elif warm or not self.cuda or self.failed:
                    fn()
                    apply_copies(self.tree.sync(allow_host=False, where=f"phase '{name}'"))
                elif name in self.graphs or self._capture(name, fn):
                    self.graphs[name].replay()
                else:  # the capture failed: this phase and every later step eagerly, through the same buffers
                    fn()
                    apply_copies(self.tree.sync(allow_host=False, where=f"phase '{name}'"))
            self.calls += 1
            if self.calls == self.num_warmup:
                self.tree.privatize()
            return self._outputs()

    def _recapture(self, key: tuple) -> None:
        """New host values: drop the graphs (the next phases capture anew). Past a few recaptures it names the
        values that changed (a host value that changes at every step recaptures at every step: add it to
        :data:`STEP_COUNTERS` if no graphed phase reads it)."""
        if self.captures >= RECAPTURE_WARNING and self._key is not None:
            changed = sorted(k for k, v in set(key) ^ set(self._key))
            print(f"warning: env.cuda_graph_step: capture {self.captures + 1}: the env's host values "
                  f"{', '.join(dict.fromkeys(changed))} changed since the last one", file=sys.stderr)
        self._drop_graphs()
        self._key = key
        self.captures += 1

    def _sync_eager(self, where: str) -> None:
        tree = self.tree
        sync = tree.quick_sync if tree.private else tree.sync
        apply_copies(sync(allow_host=True, where=where))

    def _host_key(self) -> tuple:
        """The env's host values that the graphs were captured with (all but :data:`STEP_COUNTERS`)."""
        values = self.tree.host_values()
        return tuple(sorted((k, v) for k, v in values.items() if k not in STEP_COUNTERS))

    def _outputs(self):
        """What ``env.step`` returns: copies of the env's buffers (module docstring)."""
        env = self.env
        extras = dict(env.extras)
        extras["time_outs"] = extras["time_outs"].clone()
        log = dict(extras.get("log", {}))
        stack = [k for k, v in log.items() if isinstance(v, torch.Tensor) and v.dim() == 0
                 and v.device == env.rew_buf.device and v.dtype == torch.float32]
        if stack:
            log.update(zip(stack, torch.stack([log[k] for k in stack]).unbind(), strict=True))
        for k, v in log.items():
            if k not in stack and isinstance(v, torch.Tensor):
                log[k] = v.clone()
        extras["log"] = log
        self._last_obs = env._obs.clone()
        return self._last_obs, env.rew_buf.clone(), env.reset_buf.clone(), extras

    def new_observations(self) -> None:
        """The env computed observations outside a step (a restart): :meth:`observations` copies them anew."""
        self._last_obs = None

    def observations(self):
        """The observations the last step returned (a copy of the env's buffer; before the first step, a copy of
        the buffer then)."""
        if self._last_obs is None:
            self._last_obs = self.env._obs.clone()
        return self._last_obs

    # --- capture --------------------------------------------------------------------------------------
    def _drop_graphs(self) -> None:
        if self.graphs:
            torch.cuda.synchronize()  # a replay may still run
        self.graphs, self._warp_graphs = {}, []

    def _capture(self, name: str, fn) -> bool:
        """Capture phase ``name`` (``fn``) with its write-backs on a side stream (torch.cuda.graphs' recipe; the
        warm-up steps ran it eagerly), its Warp launches on the same stream. A capture that fails for another
        reason than :class:`StepGraphError` (e.g. an op that reads the device back) prints a one-line warning,
        binds the state back (nothing ran) and sets :attr:`failed`: False, and the step runs eagerly from then on."""
        env = self.env
        device = torch.device(env.device)
        with torch.cuda.device(device):
            if self._stream is None:
                self._stream = torch.cuda.Stream(device)
                self._pool = torch.cuda.graph_pool_handle()
            stream = self._stream
            stream.wait_stream(torch.cuda.current_stream(device))
            graph = torch.cuda.CUDAGraph()
            graph.register_generator_state(env.gen)
            warp = WarpCapture(stream, mode="thread_local")
            try:
                with (torch.cuda.graph(graph, pool=self._pool, stream=stream, capture_error_mode="thread_local"),
                      warp, wp.ScopedStream(warp.stream, sync_enter=False)):
                    fn()
                    apply_copies(self.tree.sync(allow_host=False, where=f"phase '{name}'"))
            except StepGraphError:
                raise
            except Exception as e:
                first = str(e).splitlines()[0] if str(e) else ""
                self.failed = f"capturing phase '{name}': {type(e).__name__}: {first}"
                print(f"warning: env.cuda_graph_step: {self.failed}; the step runs eagerly (through the same "
                      f"buffers) from now on", file=sys.stderr)
                self.tree.sync(allow_host=True, where=f"phase '{name}' (failed capture)")  # bind back, no copies
                self._drop_graphs()
                return False
            torch.cuda.current_stream(device).wait_stream(stream)
        self.graphs[name] = graph
        self._warp_graphs.append(warp.graph)
        return True
