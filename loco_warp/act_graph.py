"""The policy's act step of the rollout as one CUDA graph (``train.ppo.cuda_graph_act``).

rsl-rl's ``PPO.act`` runs, every control step, the actor's forward with sampling, the critic's value, the
log-prob of the sampled actions and the distribution parameters: a couple of hundred small torch ops, each a
kernel launch on a GPU, at a thousand envs mostly launch cost. :class:`ActGraph` computes the same things
(:meth:`ActGraph._step`) and, on CUDA, captures them once into a ``torch.cuda.CUDAGraph`` that it replays every
step (docs/benchmarking.md#the-act-step-as-one-cuda-graph). The env step is not in it.

Contract of a call ``graph(obs)`` (:class:`ActStep`):

* **Inputs by copy.** The graph reads static buffers: one per observation group the actor and critic read, and,
  per recurrent model (a :class:`~loco_warp.models.actor_critic.TokenModel` whose state is ``(ssm, conv)``), the
  state that goes into the step. Each call copies ``obs`` into them and the model's carried ``hidden_state`` into
  the state buffer (zeros where the model has none, or one of another batch size, as the model itself would
  start), then replays.
* **Outputs are static.** Actions, values, log-probs, distribution parameters and the new states are the graph's
  output tensors, overwritten by the next call: read or copy them before it (rsl-rl's storage copies them in
  ``process_env_step``). Each recurrent model's ``hidden_state`` is set to its new state, so ``reset(dones)``
  (which makes new tensors, never in place) and the next step work as in the eager step.
  ``ActStep.hidden_states`` are the state buffers that went *into* the step, valid until the next call.
* **Live parameters.** The graph reads parameters and buffers where they are, so in-place changes between
  calls are seen on replay: optimizer steps, the learned std's clamp, ``load_state_dict``, rsl-rl's
  ``EmpiricalNormalization.update`` (it updates its mean and std in place). A new batch size, observation
  shape, dtype or device, a parameter or buffer that moved (``.to()``, ``.double()``, ``param.data = ...``), or
  a change of train/eval mode or of ``mixed_precision`` rebuilds the buffers and captures again
  (:attr:`ActGraph.captures` counts the builds); anything else that changes what the step computes needs
  :meth:`ActGraph.reset`.
* **CPU.** No capture: the same buffers are filled and the same step function runs eagerly each call, its
  outputs copied into the static output buffers, so the buffer and state logic runs the same way as on CUDA.
* **Modes.** The step runs under ``torch.inference_mode()`` whatever the caller's mode (rsl-rl's rollout runs
  in it); the buffers are normal tensors, so calls outside inference mode work too. ``torch.compile``'d models
  are refused (ValueError): the graph captures the eager modules.

On CUDA the first call (and every rebuild) warms the step up on a side stream (``num_warmup`` eager runs:
lazy initialisations, Warp module loads) before capturing it there, as ``torch.cuda.graphs`` documents; the
sampling noise comes from torch's graph-safe generator, new at every replay. The Mamba layers' Warp kernels run on
torch's stream and are captured with the rest; the capture is registered with Warp
(:class:`~loco_warp.models.scan.WarpCapture`), which keeps their modules loaded while the graph lives.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import chain

import torch
from tensordict import TensorDict

from .models.scan import WarpCapture
from .models.shared import SharedValueHead


@dataclass
class ActStep:
    """What one act step computed (the graph's static output buffers; see the module docstring)."""

    actions: torch.Tensor
    """Sampled actions ``[N, A]``."""
    values: torch.Tensor
    """Critic values ``[N, 1]``."""
    actions_log_prob: torch.Tensor
    """Log-prob of ``actions`` under the actor's distribution ``[N]``."""
    distribution_params: tuple[torch.Tensor, ...]
    """The actor distribution's parameters (rsl-rl's ``output_distribution_params``)."""
    hidden_states: tuple
    """(actor, critic) state that went into the step: the static input buffers of a recurrent model, None for a
    non-recurrent one (as rsl-rl's ``get_hidden_state``)."""


def _compiled(model) -> bool:
    return hasattr(model, "_orig_mod")  # torch.compile's OptimizedModule wraps the module as _orig_mod


class ActGraph:
    """rsl-rl's act step (actor sample, critic value, log-prob, distribution parameters, new recurrent states)
    for ``actor`` and ``critic``, replayed from one CUDA graph on CUDA, run eagerly through the same static
    buffers on the CPU. Contract: the module docstring."""

    def __init__(self, actor, critic, num_warmup: int = 3) -> None:
        for name, model in (("actor", actor), ("critic", critic)):
            if _compiled(model):
                raise ValueError(f"cuda_graph_act captures the eager act step; the {name} is torch.compile'd "
                                 f"(use one of train.ppo.cuda_graph_act and torch_compile_mode, not both)")
            if getattr(model, "is_recurrent", False) and not hasattr(getattr(model, "backbone", None),
                                                                     "zero_state"):
                raise ValueError(f"cuda_graph_act needs a recurrent {name} whose state is a TokenModel's "
                                 f"(hidden_state and backbone.zero_state), got {type(model).__name__}")
        self.actor, self.critic = actor, critic
        self.num_warmup = int(num_warmup)
        self.models = (actor, critic)
        self.recurrent = tuple(m for m in self.models if getattr(m, "is_recurrent", False))
        self._groups = self._read_groups()
        self.graph: torch.cuda.CUDAGraph | None = None
        """The captured graph (None on the CPU and before the first call)."""
        self._warp_graph = None  # Warp's record of the capture: keeps the Warp modules the graph launches loaded
        self.captures = 0
        """Builds of the buffers (and captures, on CUDA) so far."""
        self._key = None
        self._obs: TensorDict | None = None
        self._state_in: list[tuple[torch.Tensor, ...]] = []
        self._out = None
        self._tensors: list[torch.Tensor] = []

    def _read_groups(self) -> list[str] | None:
        """Observation groups the models read (a shared value head reads the actor's features); None: every
        group of the observations (a model that does not say)."""
        groups: list[str] = []
        for model in self.models:
            if isinstance(model, SharedValueHead) and any(a is self.actor for a in model._trunk):
                continue
            names = getattr(model, "obs_groups", None)
            if names is None:
                return None
            groups += [g for g in [*names, *getattr(model, "obs_groups_2d", [])] if g not in groups]
        return groups

    def reset(self) -> None:
        """Drop the buffers and the graph: the next call builds and captures again."""
        if isinstance(self.graph, torch.cuda.CUDAGraph):  # a replay may still run, on kernels only it keeps loaded
            torch.cuda.synchronize()
        self.graph, self._warp_graph, self._out, self._key, self._obs, self._state_in = (None,) * 5 + ([],)

    # --- one step ----------------------------------------------------------------------------------
    def __call__(self, obs: TensorDict) -> ActStep:
        with torch.no_grad():
            key = self._signature(obs)
            if key != self._key:
                self._build(obs)
            self._load(obs)
            if self.graph is not None:
                self.graph.replay()
            else:
                with torch.inference_mode():
                    out = self._step()
                self._store(out)
            actions, values, log_prob, params, states = self._out
            for model, state in zip(self.recurrent, states, strict=True):
                model.hidden_state = state
        state_in = dict(zip((id(m) for m in self.recurrent), self._state_in, strict=True))
        return ActStep(actions, values, log_prob, params, tuple(state_in.get(id(m)) for m in self.models))

    def _step(self):
        """What the graph captures: rsl-rl's ``PPO.act`` on the static buffers."""
        for model, state in zip(self.recurrent, self._state_in, strict=True):
            model.hidden_state = state
        actions = self.actor(self._obs, stochastic_output=True)
        values = self.critic(self._obs)
        log_prob = self.actor.get_output_log_prob(actions)
        params = tuple(self.actor.output_distribution_params)
        return actions, values, log_prob, params, tuple(model.hidden_state for model in self.recurrent)

    def _load(self, obs: TensorDict) -> None:
        """Copy the observations and the carried states into the static input buffers."""
        for name, buf in self._obs.items():
            buf.copy_(obs[name])
        for model, bufs in zip(self.recurrent, self._state_in, strict=True):
            state = model.hidden_state
            fits = state is not None and len(state) == len(bufs) and all(
                s.shape == b.shape for s, b in zip(state, bufs, strict=True))
            if not fits:  # no state yet, or one of another batch: the model would start from zeros
                for b in bufs:
                    b.zero_()
            else:
                for s, b in zip(state, bufs, strict=True):
                    if s is not b:
                        b.copy_(s)

    def _store(self, out) -> None:
        """Eager path: copy a step's outputs into the static output buffers (made at the first step)."""
        if self._out is None:
            with torch.inference_mode(False):
                self._out = _tree(out, lambda t: t.clone(memory_format=torch.contiguous_format))
            return
        _tree2(self._out, out, lambda dst, src: dst.copy_(src))

    # --- build and capture -------------------------------------------------------------------------
    def _signature(self, obs: TensorDict):
        groups = self._groups if self._groups is not None else sorted(obs.keys())
        return (tuple((g, tuple(obs[g].shape), obs[g].dtype, obs[g].device) for g in groups),
                tuple(m.training for m in self.models), tuple(getattr(m, "mixed_precision", None) for m in self.models),
                tuple(t.data_ptr() for t in self._tensors))

    def _build(self, obs: TensorDict) -> None:
        self.reset()
        groups = self._groups if self._groups is not None else sorted(obs.keys())
        device = obs[groups[0]].device
        n = obs[groups[0]].shape[0]
        with torch.inference_mode(False):
            self._obs = TensorDict({g: torch.zeros(obs[g].shape, dtype=obs[g].dtype, device=device) for g in groups},
                                   batch_size=[n], device=device)
            self._state_in = [tuple(t.clone() for t in m.backbone.zero_state(n, device)) for m in self.recurrent]
        self._tensors = list(dict.fromkeys(chain.from_iterable(chain(m.parameters(), m.buffers())
                                                                 for m in self.models)))
        self._key = self._signature(obs)
        self.captures += 1
        if not self._capturable(device):
            return
        # The warm-up runs and the capture leave each recurrent model carrying the capture's output state, whose
        # values no kernel has written yet: the state carried into this step is put back before it is loaded.
        carried = [m.hidden_state for m in self.recurrent]
        try:
            self._capture(obs, device)
        except Exception as e:
            self.reset()
            raise RuntimeError(f"cuda_graph_act: capturing the act step failed ({type(e).__name__}: {e}); "
                               f"train with train.ppo.cuda_graph_act=False") from e
        finally:
            for model, state in zip(self.recurrent, carried, strict=True):
                model.hidden_state = state

    @staticmethod
    def _capturable(device: torch.device) -> bool:
        return device.type == "cuda"

    def _capture(self, obs: TensorDict, device: torch.device) -> None:
        """Warm the step up on a side stream, then capture it there (torch.cuda.graphs' recipe)."""
        self._load(obs)
        with torch.cuda.device(device):
            stream = torch.cuda.Stream(device)
            current = torch.cuda.current_stream(device)
            stream.wait_stream(current)
            with torch.cuda.stream(stream), torch.inference_mode():
                for _ in range(self.num_warmup):
                    self._step()
            current.wait_stream(stream)
            graph = torch.cuda.CUDAGraph()
            # The Mamba layers' Warp kernels are captured with torch's (WarpCapture: registered with Warp, their
            # modules kept loaded). The generator's graph-safe state is made at the first capture: outside
            # inference mode, so that a later capture in or out of it may update it (pytorch/pytorch#166792).
            warp = WarpCapture(stream)
            with torch.inference_mode(False), torch.cuda.graph(graph, stream=stream), warp, torch.inference_mode():
                out = self._step()
        self.graph, self._warp_graph, self._out = graph, warp.graph, out


def _tree(out, fn):
    actions, values, log_prob, params, states = out
    return (fn(actions), fn(values), fn(log_prob), tuple(fn(p) for p in params),
            tuple(tuple(fn(s) for s in state) for state in states))


def _tree2(dst, src, fn) -> None:
    for d, s in zip(dst[:3], src[:3], strict=True):
        fn(d, s)
    for d, s in zip(dst[3], src[3], strict=True):
        fn(d, s)
    for dstate, sstate in zip(dst[4], src[4], strict=True):
        for d, s in zip(dstate, sstate, strict=True):
            fn(d, s)
