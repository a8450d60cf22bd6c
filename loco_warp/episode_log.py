"""The env's per-step episode log (``extras["log"]``) and what the runner's logger drops from it.

rsl-rl's logger keeps every step's ``extras["log"]`` and, at each iteration's log, averages every key over the
steps that carry it. The env logs the means over the episodes that ended at a step. On a GPU it fills the log at
every step, without asking the host whether an episode ended (that question would stall the device queue once a
step, docs/benchmarking.md#a-step-without-a-host-sync), so a step that ended none carries its count,
:data:`EPISODES_ENDED` = 0, and :func:`drop_idle_steps` removes such steps before the average, as if they had logged
nothing (the CPU env logs nothing at such steps). The averages are then the same either way.
"""

from __future__ import annotations

import torch

EPISODES_ENDED = "episodes_ended"
"""Key of ``extras["log"]``: the number of episodes that ended at the step (0-dim tensor); read and removed by
:func:`drop_idle_steps`, never logged."""


def drop_idle_steps(ep_extras: list[dict]) -> None:
    """Remove, in place, the steps of ``ep_extras`` (rsl-rl's list of per-step ``extras["log"]`` dicts) whose
    :data:`EPISODES_ENDED` is 0, and the key from the others; steps without the key are kept as they are. One host
    sync (all counts at once)."""
    counted = [i for i, info in enumerate(ep_extras) if EPISODES_ENDED in info]
    if not counted:
        return
    counts = torch.stack([torch.as_tensor(ep_extras[i].pop(EPISODES_ENDED)).reshape(()) for i in counted]).tolist()
    idle = {i for i, n in zip(counted, counts, strict=True) if n == 0}
    ep_extras[:] = [info for i, info in enumerate(ep_extras) if i not in idle]
