"""Padding-free recurrent mini-batches: whole env rows with the episode starts marked, instead of split trajectories.

rsl-rl's ``recurrent_mini_batch_generator`` cuts every env's rollout at its episode ends and pads each piece to
the rollout length T, so a mini-batch of B envs holds B + (episode ends) trajectories of T steps, and it gathers
the stored hidden states at every piece's start: with episodes not much longer than T, much of what it scans
is padding (docs/benchmarking.md#padding-in-recurrent-mini-batches).
:class:`PackedRolloutStorage` yields the B env rows as they are, ``[T, B]``,
with ``observations["episode_start"] [T, B]`` (True at a step whose episode began after the previous step of
this rollout) and the hidden states at the rollout's first step; a model that takes it
(:class:`~loco_warp.models.actor_critic.TokenModel`) drops its carried state at those steps inside the scan.
Same samples, same log-probs and values (tests/test_shared_trunk.py), no padding and no host synchronization.
Only the rollout's first hidden state is read, so only that one is stored (rsl-rl keeps one per step: the
memory figures are in docs/benchmarking.md#where-does-the-updates-time-go).

:meth:`loco_warp.algorithms.LocoPPO.construct_algorithm` builds it in place of rsl-rl's storage (same constructor
arguments) for recurrent TokenModel actors with ``train.ppo.packed_trajectories``.
"""

from __future__ import annotations

from collections.abc import Generator

import torch
from rsl_rl.storage import RolloutStorage

EPISODE_START = "episode_start"
"""Observation key of the episode-start flags ``[T, B]`` in packed mini-batches."""


class PackedRolloutStorage(RolloutStorage):
    """rsl-rl's RolloutStorage whose recurrent mini-batches are packed env rows (see the module docstring)."""

    def _save_hidden_states(self, hidden_states) -> None:
        """Keep the hidden states that went into the rollout's first step only (``[1, layers, N, D]`` each). A
        model's state is None before its first step (zero state): the buffer, zeros, is made when one appears."""
        for which, hs in enumerate(hidden_states):
            attr = "saved_hidden_state_a" if which == 0 else "saved_hidden_state_c"
            if hs is None:  # no state yet (or dropped by a full reset): the rollout starts from zeros
                if self.step == 0 and getattr(self, attr) is not None:
                    for buf in getattr(self, attr):
                        buf.zero_()
                continue
            hs = hs if isinstance(hs, tuple) else (hs,)
            if getattr(self, attr) is None:
                setattr(self, attr, [torch.zeros(1, *h.shape, device=self.device) for h in hs])
            if self.step == 0:
                for buf, h in zip(getattr(self, attr), hs, strict=True):
                    buf[0].copy_(h)

    def recurrent_mini_batch_generator(self, num_mini_batches: int, num_epochs: int = 8
                                       ) -> Generator[RolloutStorage.Batch, None, None]:
        if self.training_type != "rl":
            raise ValueError("This function is only available for reinforcement learning training.")
        if not 1 <= num_mini_batches <= self.num_envs:
            raise ValueError("num_mini_batches must be between 1 and the number of environments.")
        dones = self.dones.squeeze(-1).bool()
        # The env step that ended an episode already reset the policy's state for the next step: the state
        # stored at step 0 is the right start; inside the rollout a step after a done starts afresh.
        starts = torch.zeros_like(dones)
        starts[1:] = dones[:-1]
        masks = torch.ones_like(dones)

        def first_states(saved, lo, hi):
            if saved is None:
                return None
            states = [s[0, :, lo:hi].clone() for s in saved]  # [layers, B, D] each; a copy, not an inference view
            return states[0] if len(states) == 1 else tuple(states)

        for _ in range(num_epochs):
            for i in range(num_mini_batches):
                lo = i * self.num_envs // num_mini_batches
                hi = (i + 1) * self.num_envs // num_mini_batches
                obs = self.observations[:, lo:hi]
                obs.set(EPISODE_START, starts[:, lo:hi])
                yield RolloutStorage.Batch(
                    observations=obs,  # type: ignore[arg-type]
                    actions=self.actions[:, lo:hi],
                    values=self.values[:, lo:hi],
                    advantages=self.advantages[:, lo:hi],
                    returns=self.returns[:, lo:hi],
                    old_actions_log_prob=self.actions_log_prob[:, lo:hi],
                    old_distribution_params=tuple(p[:, lo:hi] for p in self.distribution_params),  # type: ignore
                    hidden_states=(first_states(self.saved_hidden_state_a, lo, hi),
                                   first_states(self.saved_hidden_state_c, lo, hi)),  # type: ignore[arg-type]
                    masks=masks[:, lo:hi],
                )
