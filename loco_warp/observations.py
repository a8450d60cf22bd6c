"""Observations as named terms in groups (mjlab's observation manager): the term and noise functions, the
default groups and :class:`ObservationManager`, which turns the groups into the env's ``TensorDict``.

* an observation term ``term(env, **params) -> [N, D]`` (an image: ``[N, H, W]``) float, with its own noise
  ``noise(env, x, **noise_params)``, clip and scale (:class:`~loco_warp.config.ObservationTerm`);
* a group (:class:`~loco_warp.config.ObservationGroup`) concatenates its terms into one frame per control step
  and keeps the last ``history_length`` frames, newest first, with the env's per-env sensor latency
  (``env.delay [N]`` control steps) on its sensed terms; each group is one key of the observation ``TensorDict``.

The defaults (:func:`default_observations`) are ``proprio [N, 93]``, the proprioceptive set ``EnvCfg.proprio``
(:data:`PROPRIO_SETS`, layouts :data:`PROPRIO_LAYOUTS`), and ``depth [N, 4, 64, 64]`` from ``EnvCfg.camera``. A task
adds, replaces or removes groups (``EnvCfg.observations``) and the terms of a group (``EnvCfg.observation_terms``)
by name (:func:`observation_groups`). Everything is batched over envs (torch) and never synchronises the host.
"""

from __future__ import annotations

import dataclasses
import math

import torch
from tensordict import TensorDict

from .config import CameraCfg, EnvCfg, ObservationGroup, ObservationTerm
from .math_utils import roll_pitch_yaw, rotate_yaw_inverse

PROPRIO_FRAME = 31
"""Values per proprioceptive frame of both default sets (e.g. "base": quat 4 + angular velocity 3 + joints 12 +
action 12)."""
PROPRIO_HISTORY = 3
"""Frames in the default proprioceptive group (93 = 3 x 31)."""
PROPRIO_LAYOUTS = {
    "base": {"quat": slice(0, 4), "ang_vel": slice(4, 7), "joint_pos": slice(7, 19), "action": slice(19, 31)},
    "paper": {"roll_pitch": slice(0, 2), "roll_pitch_rate": slice(2, 4), "joint_pos": slice(4, 16),
              "action": slice(16, 28), "displacement": slice(28, 31)},
}
"""Slices of one 31-value frame per proprioceptive set (``EnvCfg.proprio``), one per term of the set's group, named
as the terms (:meth:`ObservationManager.layout` gives them for any group); frame ``i`` (0 = newest) starts at
``31 * i``."""
PROPRIO_LAYOUT = PROPRIO_LAYOUTS["base"]
"""The "base" set's slices."""


# ---------------------------------------------------------------------------------------------------------------
# Observation terms: ``term(env, **params) -> [N, D]``
def base_quat(env) -> torch.Tensor:
    """Base orientation, quaternion xyzw ``[N, 4]`` (carries the absolute yaw)."""
    return env.base_quat


def base_ang_vel(env) -> torch.Tensor:
    """Base angular velocity in the base frame ``[N, 3]`` [rad/s]."""
    return env.base_ang_vel


def base_euler(env) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The base's Z-Y-X Euler angles ``(roll, pitch, yaw)``, ``[N]`` each [rad], for observation terms: computed
    once per observation (kept in :attr:`ObservationManager.memo` while the groups are computed), where two terms
    would compute them twice; outside a computation, every call computes them."""
    memo = getattr(getattr(env, "observation_manager", None), "memo", None)
    if memo is None:
        return roll_pitch_yaw(torch.nan_to_num(env.base_quat))
    if "euler" not in memo:
        memo["euler"] = roll_pitch_yaw(torch.nan_to_num(env.base_quat))
    return memo["euler"]


def base_roll_pitch(env) -> torch.Tensor:
    """Base roll and pitch ``[N, 2]`` [rad] (Z-Y-X Euler angles; independent of the yaw)."""
    roll, pitch, _ = base_euler(env)
    return torch.stack([roll, pitch], dim=-1)


def base_roll_pitch_rate(env) -> torch.Tensor:
    """Roll and pitch rates ``[N, 2]``: the base-frame x and y angular velocity [rad/s]."""
    return env.base_ang_vel[:, :2]


def joint_pos_rel(env) -> torch.Tensor:
    """Joint angles minus the default pose ``[N, 12]`` [rad]."""
    return env.joint_pos - env.default_joint_pos


def last_action(env) -> torch.Tensor:
    """The action of the last control step ``[N, 12]`` in [-1, 1] (0 in the first observation of an episode)."""
    return env.actions


def base_displacement_rate(env) -> torch.Tensor:
    """Base displacement since the last observation divided by the control period, in the heading frame
    ``[N, 3]`` [m/s] (0 in the first observation of an episode). Keeps the base position of the last call in
    ``env.prev_base_pos``, so one group of an env holds at most one such term."""
    pos = env.base_pos
    prev = torch.where(env.observation_manager.restarted[:, None], pos, env.prev_base_pos)
    env.prev_base_pos = pos.clone()
    _, _, yaw = base_euler(env)
    return rotate_yaw_inverse(yaw, pos - prev) / env.control_dt


def encode_depth(depth: torch.Tensor, max_range: float, min_range: float = 0.0,
                 encoding: str = "linear") -> torch.Tensor:
    """Depth [m] clipped to ``[min_range, max_range]``, then into [0, 1]: "linear" ``d / max_range``; "log_sqrt"
    the reference code's ``sqrt(log(d + 1))``, rescaled so that ``min_range`` reads 0 and ``max_range`` 1 (its
    own affine ``(f - 1.25) / 0.425`` is left to the network's first layer)."""
    d = depth.clamp(min_range, max_range)
    if encoding == "linear":
        return d / max_range
    if encoding == "log_sqrt":
        lo, hi = math.sqrt(math.log1p(min_range)), math.sqrt(math.log1p(max_range))
        return ((torch.log1p(d).sqrt() - lo) / (hi - lo)).clamp(0.0, 1.0)  # float32 rounding at the ends
    raise ValueError(f"unknown depth encoding '{encoding}'; available: linear, log_sqrt")


def depth_image(env, max_range: float, min_range: float = 0.0, encoding: str = "linear") -> torch.Tensor:
    """Forward depth of the egocentric camera, ``[N, H, W]`` in [0, 1] (:func:`encode_depth`): rendered when
    ``EnvCfg.camera.enabled``, else the sensor buffer as it is (max range). Injected depth faults
    (:meth:`~loco_warp.faults.FaultInjector.poison_depth`) apply here; invalid pixels (NaN, +-Inf) read max range,
    like pixels whose ray hit nothing, and frames holding any are counted in ``env.depth_faults_total``."""
    depth = env.sim.render_depth() if env.cfg.camera.enabled else env.sim.depth
    depth = env.faults.poison_depth(depth)
    # A frame's sum is non-finite iff it holds an invalid pixel (depths are bounded): one reduction, cheaper than
    # isfinite per pixel.
    env.depth_faults_total += (~torch.isfinite(depth.sum(dim=(1, 2)))).sum()
    return encode_depth(torch.nan_to_num(depth, max_range, max_range, max_range), max_range, min_range, encoding)


# ---------------------------------------------------------------------------------------------------------------
# Noise: ``noise(env, x, **params) -> x'`` (a new tensor, drawn from the env's generator)
def uniform_noise(env, x: torch.Tensor, low: float, high: float) -> torch.Tensor:
    """``x`` plus independent noise ~ U[low, high) per value (in ``x``'s units)."""
    return x + (low + (high - low) * torch.rand(x.shape, device=x.device, generator=env.gen))


def salt_noise(env, x: torch.Tensor, min_pixels: int, max_pixels: int) -> torch.Tensor:
    """Images ``x [N, H, W]`` in [0, 1] with K ~ U{min_pixels..max_pixels} random pixels per image reading 1 (max
    range), the paper's depth perturbation; pixels may repeat."""
    n, hw = x.shape[0], x[0].numel()
    k = torch.randint(min_pixels, max_pixels + 1, (n, 1), device=x.device, generator=env.gen)
    pix = torch.randint(0, hw, (n, max_pixels), device=x.device, generator=env.gen)
    hit = (torch.arange(max_pixels, device=x.device)[None] < k).to(x.dtype)
    # amax, not a plain scatter: pixel indices may repeat, and a plain scatter picks the winner of duplicate
    # writes in no fixed order on CUDA.
    return x.reshape(n, hw).scatter_reduce(1, pix, hit, reduce="amax").view_as(x)


# ---------------------------------------------------------------------------------------------------------------
# Default groups
def base_proprio() -> ObservationGroup:
    """The "base" proprioceptive set: ``[quat (4) | angular velocity (3) | joints (12) | action (12)] x 3``."""
    return ObservationGroup(terms={
        "quat": ObservationTerm(func=base_quat),
        "ang_vel": ObservationTerm(func=base_ang_vel),
        "joint_pos": ObservationTerm(func=joint_pos_rel),
        "action": ObservationTerm(func=last_action, latency=False),
    }, history_length=PROPRIO_HISTORY)


def paper_proprio() -> ObservationGroup:
    """The paper's 93-D from the reference code's sensors (IMU, motor angles, last action, displacement), with
    nothing that depends on the base's yaw: ``[roll, pitch (2) | their rates (2) | joints (12) | action (12) |
    displacement rate (3)] x 3``."""
    return ObservationGroup(terms={
        "roll_pitch": ObservationTerm(func=base_roll_pitch),
        "roll_pitch_rate": ObservationTerm(func=base_roll_pitch_rate),
        "joint_pos": ObservationTerm(func=joint_pos_rel),
        "action": ObservationTerm(func=last_action, latency=False),
        "displacement": ObservationTerm(func=base_displacement_rate),
    }, history_length=PROPRIO_HISTORY)


PROPRIO_SETS = {"base": base_proprio, "paper": paper_proprio}
"""Factories of the ``proprio`` group by set name (``EnvCfg.proprio``)."""


def depth_group(cc: CameraCfg) -> ObservationGroup:
    """The ``stack`` most recent depth images ``[N, stack, H, W]``, each with the salt noise of ``cc``."""
    term = ObservationTerm(func=depth_image, noise=salt_noise,
                           params={"max_range": cc.max_range, "min_range": cc.min_range, "encoding": cc.encoding},
                           noise_params={"min_pixels": cc.salt_min, "max_pixels": cc.salt_max}, nan_to_zero=False)
    return ObservationGroup(terms={"depth": term}, history_length=cc.stack, flatten_history=False)


def default_observations(cfg: EnvCfg) -> dict[str, ObservationGroup]:
    """The default groups: ``proprio`` (the set ``cfg.proprio``, :data:`PROPRIO_SETS`) and ``depth``
    (:func:`depth_group` of ``cfg.camera``). ValueError for an unknown set."""
    if cfg.proprio not in PROPRIO_SETS:
        raise ValueError(f"unknown proprio set '{cfg.proprio}'; available: {', '.join(PROPRIO_SETS)}")
    return {"proprio": PROPRIO_SETS[cfg.proprio](), "depth": depth_group(cfg.camera)}


def observation_groups(cfg: EnvCfg) -> dict[str, ObservationGroup]:
    """The default groups with the task's ``cfg.observations`` applied by name (a new name is added after the
    defaults, a known one replaced in its place, None removes it), then ``cfg.observation_terms`` to the terms of
    the groups they name (same rules). ValueError (one line) for terms of an unknown group, a group without
    terms or a history below 1."""
    groups = default_observations(cfg)
    for name, group in cfg.observations.items():
        if group is None:
            groups.pop(name, None)
        else:
            groups[name] = group
    for name, edits in cfg.observation_terms.items():
        if name not in groups:
            raise ValueError(f"observation_terms: no observation group '{name}' (groups: {', '.join(groups)})")
        terms = dict(groups[name].terms)
        for term_name, term in edits.items():
            if term is None:
                terms.pop(term_name, None)
            else:
                terms[term_name] = term
        groups[name] = dataclasses.replace(groups[name], terms=terms)
    for name, group in groups.items():
        if not group.terms:
            raise ValueError(f"observation group '{name}' has no terms")
        if not isinstance(group.history_length, int) or group.history_length < 1:
            raise ValueError(f"observation group '{name}': history_length must be an integer >= 1, "
                             f"got {group.history_length!r}")
    return groups


# ---------------------------------------------------------------------------------------------------------------
GROUP_HISTORY = "<history>"
"""Prefix of the history-buffer keys of a group (``<history>1``: its terms with latency, ``<history>0``: without)."""


class ObservationManager:
    """Computes the observation groups of ``env`` (``env.observation_groups``) at every control step and keeps
    their histories: one buffer per group for its terms with latency and one for those without,
    ``[N, history_length + env.max_delay, ...]`` (the latency's extra frames only for terms with latency), newest
    first. Envs whose episode began since the
    last observation (:meth:`reset`) get every frame of their history filled with the current one."""

    def __init__(self, env, groups: dict[str, ObservationGroup]):
        self.env, self.groups = env, groups
        n, dev = env.num_envs, env.device
        self._pending = torch.ones(n, dtype=torch.bool, device=dev)  # the first observation starts every history
        self.memo: dict | None = None
        """While :meth:`compute` runs, values of the current state that several terms use (:func:`base_euler`);
        None otherwise, so a term called on its own never reads a stale one."""
        self.restarted = torch.zeros(n, dtype=torch.bool, device=dev)
        """``[N]`` bool, during :meth:`compute`: the envs whose episode began since the previous observation (a
        term with state of its own restarts it there)."""
        self._buffers: dict[tuple[str, str], torch.Tensor] = {}
        self._shapes: dict[tuple[str, str], torch.Size] = {}  # per (group, term): the shape of its last value
        self._rows = torch.arange(n, device=dev)[:, None]
        self._frames = {g.history_length: torch.arange(g.history_length, device=dev)[None] for g in groups.values()}

    def reset(self, env_mask: torch.Tensor) -> None:
        """The envs in ``env_mask [N]`` (bool) begin an episode: their next observation restarts their histories."""
        self._pending = self._pending | env_mask

    def compute(self) -> TensorDict:
        """The observation ``TensorDict`` (batch ``[N]``), one entry per group, in the groups' order."""
        env = self.env
        self.restarted, self._pending = self._pending, torch.zeros_like(self._pending)
        self.memo = {}
        try:
            out = {name: self._group(name, group) for name, group in self.groups.items()}
        finally:
            self.memo = None
        return TensorDict(out, batch_size=[env.num_envs], device=env.device)

    def layout(self, group: str) -> dict[str, slice]:
        """Slices of the terms of ``group`` in one flattened frame (frame ``i``, 0 = newest, starts at ``i`` times
        the frame's width), from the shapes of the last :meth:`compute`."""
        out, start = {}, 0
        for name in self.groups[group].terms:
            width = int(torch.Size(self._shapes[(group, name)][1:]).numel())
            out[name] = slice(start, start + width)
            start += width
        return out

    def term_names(self) -> dict[str, list[str]]:
        """The terms of every group, in order (saved next to a run: which observations a checkpoint reads)."""
        return {name: list(group.terms) for name, group in self.groups.items()}

    # ------------------------------------------------------------------------------------------
    def _group(self, name: str, group: ObservationGroup) -> torch.Tensor:
        env, n = self.env, self.env.num_envs
        values, delayed = [], []
        for term_name, term in group.terms.items():
            x = term.func(env, **term.params)
            if not isinstance(x, torch.Tensor) or x.dim() < 2 or x.shape[0] != n or not x.is_floating_point():
                got = f"{x.dtype} {tuple(x.shape)}" if isinstance(x, torch.Tensor) else type(x).__name__
                raise ValueError(f"observation term '{name}/{term_name}' returned {got}, expected a float tensor "
                                 f"[{n}, ...]")
            if term.nan_to_zero:
                x = torch.nan_to_num(x, 0.0, 0.0, 0.0)
            if term.noise is not None:
                x = term.noise(env, x, **term.noise_params)
            if term.clip is not None:
                x = x.clamp(term.clip[0], term.clip[1])
            if term.scale is not None:
                x = x * term.scale
            self._shapes[(name, term_name)] = x.shape
            values.append(x)
            delayed.append(group.latency and term.latency)
        if len({x.shape[:-1] for x in values}) > 1:
            shapes = ", ".join(f"{t} {tuple(x.shape[1:])}" for t, x in zip(group.terms, values, strict=True))
            raise ValueError(f"observation group '{name}': its terms do not concatenate along the last axis ({shapes})")
        # One history for the terms with latency and one for those without: the frames of concatenated terms are the
        # concatenated frames of the terms' histories, in a fraction of the ops of a history per term.
        hists = {}
        for d in dict.fromkeys(delayed):
            xs = [x for x, dx in zip(values, delayed, strict=True) if dx == d]
            frame = xs[0] if len(xs) == 1 else torch.cat(xs, dim=-1)
            hists[d] = self._history(name, f"{GROUP_HISTORY}{int(d)}", frame, group.history_length, d)
        if len(hists) == 1:
            obs = hists[delayed[0]]
        else:  # back into the terms' order
            start, parts = dict.fromkeys(hists, 0), []
            for x, d in zip(values, delayed, strict=True):
                parts.append(hists[d][..., start[d]:start[d] + x.shape[-1]])
                start[d] += x.shape[-1]
            obs = torch.cat(parts, dim=-1)
        # [N, history, ...], never a view of the env's state (_history returns none)
        return obs.reshape(n, -1) if group.flatten_history else obs

    def _history(self, group: str, term: str, x: torch.Tensor, length: int, delayed: bool) -> torch.Tensor:
        """``[N, length, ...]``: the term's last ``length`` values, newest first, ``env.delay`` steps late if
        ``delayed``; moves the term's buffer on by ``x`` (``[N, ...]``). Never a view of ``x`` (which may be one of
        the env's state); the buffers are replaced, never written in place, so views of them stay valid."""
        env = self.env
        extra = env.max_delay if delayed else 0
        if length + extra == 1:
            return x[:, None].clone()
        key = (group, term)
        buf = self._buffers.get(key)
        if buf is None:  # the first observation: every env restarts, so the zeros are overwritten
            buf = x.new_zeros(x.shape[0], length + extra, *x.shape[1:])
        hist = torch.cat([x[:, None], buf[:, :-1]], dim=1)
        restart = self.restarted.view(-1, *([1] * (hist.dim() - 1)))
        buf = torch.where(restart, x[:, None].expand_as(hist), hist)
        self._buffers[key] = buf
        if extra:
            return buf[self._rows, env.delay[:, None] + self._frames[length]]
        return buf[:, :length]
