"""Batched fault injection (:class:`loco_warp.config.FaultCfg`): poison joint states, depth images and the
solver's overflow flag of random envs, to test that the env's NaN/overflow handling holds under load.

:class:`FaultInjector` is owned by :class:`loco_warp.env.LocoEnv`; ``step`` calls :meth:`FaultInjector.inject_state`
right after the physics step (before the termination checks see the state) and the depth observation term
(:func:`loco_warp.observations.depth_image`) calls :meth:`FaultInjector.poison_depth` on the freshly rendered
image. Everything is masked torch ops over all envs: no Python loop over envs and no host synchronisation; with
every fault off both calls return at once and draw no random numbers, so the env's random stream is the same as
without this module.
"""

from __future__ import annotations

import math

import torch

from .config import FaultCfg

KINDS = ("nan", "inf", "huge", "mixed")
"""Accepted values of :attr:`FaultCfg.kind`."""
NAN, INF, HUGE = 0, 1, 2
"""Codes of the poison drawn per env (``last_*_kind``)."""
OVERFLOW_FLAG = 1 << 17
"""Bit written into a forced env's overflow flag: ``SolverMuJoCo.OverflowBits.SOLVER_NCONMAX``, what a real
contact-capacity overflow sets (a literal, so that config validation can import this module without Newton)."""


class FaultInjector:
    """Injects the faults of ``cfg`` into ``num_envs`` envs, drawing from ``gen`` (the env's generator).

    Running totals (0-dim long tensors on the env device, so reading them is the only sync): ``state_total``
    (envs whose joint state was poisoned), ``depth_total`` (depth frames poisoned), ``overflow_total`` (envs
    whose overflow flag was forced). ``last_state`` / ``last_depth`` / ``last_overflow`` ``[N]`` bool are the
    envs hit by the latest call, ``last_state_kind`` / ``last_depth_kind`` ``[N]`` long the poison drawn
    (:data:`NAN`, :data:`INF`, :data:`HUGE`; meaningful where hit).
    """

    def __init__(self, cfg: FaultCfg, num_envs: int, device: str, gen: torch.Generator):
        if cfg.kind not in KINDS:
            raise ValueError(f"env.faults.kind must be one of {', '.join(KINDS)}, got {cfg.kind!r}")
        bad_ids = [i for i in cfg.overflow_envs if not 0 <= i < num_envs]
        if bad_ids:
            raise ValueError(f"env.faults.overflow_envs must be env ids in [0, {num_envs}), got {bad_ids[0]}")
        self.cfg, self.num_envs, self.device, self.gen = cfg, num_envs, device, gen
        n = num_envs
        self.forced_overflow = torch.zeros(n, dtype=torch.bool, device=device)
        self.forced_overflow[list(cfg.overflow_envs)] = True
        self.state_on = cfg.state_fraction > 0.0
        self.depth_on = cfg.depth_fraction > 0.0
        self.overflow_on = cfg.overflow_fraction > 0.0 or len(cfg.overflow_envs) > 0
        self.active = self.state_on or self.depth_on or self.overflow_on
        """Any fault enabled; when False the hooks do nothing."""

        def none() -> torch.Tensor:
            return torch.zeros(n, dtype=torch.bool, device=device)

        self.last_state, self.last_depth, self.last_overflow = none(), none(), none()
        self.last_state_kind = torch.zeros(n, dtype=torch.long, device=device)
        self.last_depth_kind = torch.zeros(n, dtype=torch.long, device=device)
        self.state_total = torch.zeros((), dtype=torch.long, device=device)
        self.depth_total = torch.zeros((), dtype=torch.long, device=device)
        self.overflow_total = torch.zeros((), dtype=torch.long, device=device)

    # ------------------------------------------------------------------------------------------
    def _hit(self, fraction: float) -> torch.Tensor:
        """``[N]`` bool, each env True with probability ``fraction``."""
        return torch.rand(self.num_envs, device=self.device, generator=self.gen) < fraction

    def _poison(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(kind ``[N]`` long, value ``[N]`` float32): NaN, +-Inf or +-huge_value per env."""
        n, dev, g = self.num_envs, self.device, self.gen
        kind = {"nan": NAN, "inf": INF, "huge": HUGE}.get(self.cfg.kind)
        if kind is None:  # "mixed"
            kinds = torch.randint(0, 3, (n,), device=dev, generator=g)
        else:
            kinds = torch.full((n,), kind, dtype=torch.long, device=dev)
        sign = torch.where(torch.rand(n, device=dev, generator=g) < 0.5, -1.0, 1.0)
        value = torch.where(kinds == NAN, math.nan, torch.where(kinds == INF, math.inf, self.cfg.huge_value) * sign)
        return kinds, value

    def inject_state(self, sim) -> None:
        """Poison the joint state and force the overflow flag of random envs of ``sim`` (a
        :class:`loco_warp.sim.Simulation`), in place. Call after the physics step, before termination checks."""
        if not (self.state_on or self.overflow_on):
            return
        cfg = self.cfg
        if self.state_on:
            hit = self._hit(cfg.state_fraction)
            kinds, value = self._poison()
            q, qd = sim.joint_q, sim.joint_qd  # [N, 19], [N, 18] views of the Newton state
            nq, nqd = q.shape[1], qd.shape[1]
            coord = torch.randint(0, nq + nqd, (self.num_envs,), device=self.device, generator=self.gen)
            sel = hit[:, None] & (torch.arange(nq + nqd, device=self.device)[None] == coord[:, None])  # [N, nq+nqd]
            q[:] = torch.where(sel[:, :nq], value[:, None], q)
            qd[:] = torch.where(sel[:, nq:], value[:, None], qd)
            self.last_state, self.last_state_kind = hit, kinds
            self.state_total += hit.sum()
        if self.overflow_on:
            hit = self.forced_overflow
            if cfg.overflow_fraction > 0.0:
                hit = hit | self._hit(cfg.overflow_fraction)
            sim.overflow[:] = torch.where(hit, sim.overflow | OVERFLOW_FLAG, sim.overflow)
            self.last_overflow = hit
            self.overflow_total += hit.sum()

    def poison_depth(self, depth: torch.Tensor) -> torch.Tensor:
        """``depth [N, H, W]`` [m] with ``depth_pixels`` random pixels of random envs poisoned. Returns a new
        tensor (``depth`` may be the sensor buffer and is left as it is); returns ``depth`` when depth faults
        are off."""
        if not self.depth_on:
            return depth
        n, dev, g = self.num_envs, self.device, self.gen
        hit = self._hit(self.cfg.depth_fraction)
        kinds, value = self._poison()
        hw = depth.shape[1] * depth.shape[2]
        pix = torch.randint(0, hw, (n, self.cfg.depth_pixels), device=dev, generator=g)
        out = depth.reshape(n, hw).clone()
        new = torch.where(hit[:, None], value[:, None].to(out.dtype), out.gather(1, pix))
        out.scatter_(1, pix, new)
        self.last_depth, self.last_depth_kind = hit, kinds
        self.depth_total += hit.sum()
        return out.view_as(depth)
