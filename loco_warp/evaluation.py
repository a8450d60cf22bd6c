"""Evaluation of trained policies (scripts/evaluate.py): episode accounting, metrics, the paper's protocol, reports.

Episode accounting (:class:`EpisodeRecorder`): ``E`` episodes over ``n`` envs are split into fixed per-env quotas
(``E // n``, plus one for the first ``E % n`` envs). Each env counts its first ``quota`` consecutive episodes,
starting with the fresh episode it begins with at construction; later episodes of an env that reached its quota
are ignored, and the rollout stops once every env has. So exactly ``E`` episodes are reported, each ran to its end
(a termination or the time-out), none is counted twice, and which episodes count does not depend on how they end
(stopping at the first ``E`` finished episodes would favour short ones).

Standard deviations are population ones (ddof=0): over episodes for one run, over the runs' means for several.

The paper's protocol (:func:`protocol_summary`, ``evaluate.py --protocol paper``): a checkpoint is scored as ``R``
runs of :data:`EPISODES_PER_RUN` = 3 episodes each, every metric a run's mean over its 3 episodes, reported as mean
+- std over the ``R`` runs; several checkpoints of one policy (its seeds) as mean +- std over the seeds, each seed's
value the mean of its runs (:func:`protocol_over_seeds`). The ``3 R`` episodes are the first ``3 R`` of the
per-episode arrays in their stored order (:meth:`EpisodeRecorder.result`: env-major, env 0's episodes in order, then
env 1's, ...), run ``j`` = entries ``3 j, 3 j + 1, 3 j + 2``; the per-env quotas are fixed before the rollout, so
which episodes count does not depend on how they end either.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence

import numpy as np
import torch

METRICS = {
    "return": "episode return (sum of rewards)",
    "distance": "progress along +x at the episode end [m]",
    "collisions": "the env's collision count per episode [control steps], over episodes that met an obstacle (the "
                  "paper's count: steps with any robot-obstacle contact or a non-foot link on the ground; envs "
                  "before it, and eval.json files written by them, counted obstacle contact force > 1 N here)",
    "collisions_force": "control steps with robot-obstacle contact force > 1 N per episode, over episodes that met "
                        "an obstacle (optional: only where the env reports it)",
    "heading": "mean |yaw| from the task's +x direction over the episode's control steps [deg] (how far off the "
               "course the robot walked; optional: only where the env reports it)",
    "fall": "fall rate (episodes ended by a fall)",
    "speed": "mean forward speed, distance / (length * control_dt) [m/s]",
    "length": "episode length [control steps]",
    "met_obstacle": "fraction of episodes that met an obstacle (collided or came within 0.3 m of its front face)",
    "stuck": "fraction of episodes ended as stuck",
    "time_out": "fraction of episodes that reached the time-out",
    "nan": "fraction of episodes ended by a NaN / solver-overflow reset",
}
"""Per-episode metrics of an evaluation summary, in table order."""

TABLE_COLUMNS = {
    "return": "return",
    "distance": "distance [m]",
    "collisions": "collisions / ep (met)",
    "collisions_force": "collisions F>1N / ep (met)",
    "heading": "heading error [deg]",
    "fall": "fall rate",
    "speed": "speed [m/s]",
    "length": "length [steps]",
    "met_obstacle": "met obstacle",
}
"""Metric -> column header of the printed / markdown tables (all metrics are in the JSON)."""

RATES = ("fall", "met_obstacle", "stuck", "time_out", "nan")

MET_ONLY = ("collisions", "collisions_force")
"""Metrics averaged over the episodes that met an obstacle only."""

OPTIONAL = ("collisions_force", "heading")
"""Metrics an env may not report: left out of summaries and tables where absent."""


# ---------------------------------------------------------------------------------------------------------------
# Episode accounting
def episode_quotas(episodes: int, num_envs: int) -> torch.Tensor:
    """``[num_envs]`` long: episodes counted per env, summing to ``episodes``."""
    if episodes < 1 or num_envs < 1:
        raise ValueError(f"episodes and num_envs must be >= 1, got {episodes} and {num_envs}")
    q = torch.full((num_envs,), episodes // num_envs, dtype=torch.long)
    q[: episodes % num_envs] += 1
    return q


class EpisodeRecorder:
    """Collects the per-env end-of-episode values of ``extras["episodes"]`` up to each env's quota.

    Batched: :meth:`add` writes with masks on the device; the only host sync is the ``complete`` check, once per
    call (the env already syncs on steps where an episode ends).
    """

    def __init__(self, quotas: torch.Tensor, device: str | torch.device = "cpu"):
        self.device = torch.device(device)
        self.quota = quotas.to(self.device, torch.long)  # [N]
        self.num_envs = int(self.quota.numel())
        self.max_quota = int(self.quota.max())
        self.count = torch.zeros(self.num_envs, dtype=torch.long, device=self.device)  # [N] episodes counted
        self.values: dict[str, torch.Tensor] = {}  # key -> [N, max_quota] float64
        self._rows = torch.arange(self.num_envs, device=self.device)
        self.complete = bool((self.count >= self.quota).all())

    def add(self, episodes: dict[str, torch.Tensor]) -> None:
        """Record one env step's ``{"done": [N] bool, key: [N] values}``; entries where ``done`` is set end an
        episode. Keys must stay the same from call to call."""
        done = episodes["done"].to(self.device).bool().view(-1)
        if done.numel() != self.num_envs:
            raise ValueError(f"done has {done.numel()} entries, expected {self.num_envs}")
        take = done & (self.count < self.quota)
        slot = self.count.clamp(max=self.max_quota - 1)
        for key, value in episodes.items():
            if key == "done":
                continue
            buf = self.values.get(key)
            if buf is None:
                if self.count.any():
                    raise ValueError(f"episode value '{key}' appeared after the first episodes were recorded")
                buf = self.values[key] = torch.full((self.num_envs, self.max_quota), math.nan, dtype=torch.float64,
                                                    device=self.device)
            v = value.to(self.device, torch.float64).view(-1)
            buf[self._rows, slot] = torch.where(take, v, buf[self._rows, slot])
        self.count += take.long()
        self.complete = bool((self.count >= self.quota).all())

    def episodes_done(self) -> int:
        """Episodes counted so far (a host sync)."""
        return int(self.count.sum())

    def result(self) -> dict[str, np.ndarray]:
        """Per-episode arrays, env-major (env 0's episodes in order, then env 1's, ...), plus ``env`` and
        ``index`` (the episode's number within its env, from 0)."""
        if not self.complete:
            raise RuntimeError("not every env reached its episode quota yet")
        keep = torch.arange(self.max_quota, device=self.device)[None, :] < self.quota[:, None]  # [N, Q]
        out = {k: v[keep].cpu().numpy() for k, v in self.values.items()}
        out["env"] = self._rows[:, None].expand_as(keep)[keep].cpu().numpy()
        out["index"] = torch.arange(self.max_quota, device=self.device)[None, :].expand_as(keep)[keep].cpu().numpy()
        return out


TRACE_COLUMNS = {
    "running": "episodes running",
    "heading": "heading error [deg]",
    "yaw": "yaw [deg], + left",
    "forward_speed": "forward speed [m/s]",
    "distance": "distance [m]",
    "obstacle_contact": "steps in obstacle contact",
}
"""The time-course metrics of :class:`StepTrace` -> table header."""


class StepTrace:
    """The time course of the counted episodes (``evaluate.py --trace``): for every episode step ``t`` (1-based),
    sums over the counted episodes still running at ``t`` of the |heading| [deg] (:attr:`LocoEnv.heading`), the
    signed heading (yaw [deg], positive counterclockwise, toward +y: a drift to one side), the base's forward
    (world +x) velocity [m/s], the distance walked [m] and the robot-obstacle contact (force above
    ``terminations.collision_force``: 1 or 0), read after each env step. The last step of an episode is not seen
    (the env has reset it by then). Batched: scatter-adds on the device, no host sync."""

    KEYS = ("heading", "yaw", "forward_speed", "distance", "obstacle_contact")

    def __init__(self, max_episode_length: int, device):
        self.sums = torch.zeros(len(self.KEYS), max_episode_length + 1, dtype=torch.float64, device=device)
        self.count = torch.zeros(max_episode_length + 1, dtype=torch.float64, device=device)

    def add(self, env, counting: torch.Tensor) -> None:
        """After an env step: add the state of the envs in ``counting [N]`` (bool: their episode is counted)."""
        t = env.episode_length_buf.long().clamp(max=self.count.numel() - 1)
        live = (counting & (t > 0)).double()  # t = 0: reset at this step, the state is the next episode's
        yaw = torch.rad2deg(env.heading)
        vals = torch.stack([yaw.abs(), yaw, env.base_lin_vel_world[:, 0], env.progress,
                            (env.obstacle_force > env.cfg.terminations.collision_force).float()]).double()
        self.sums.scatter_add_(1, t[None].expand_as(vals), vals * live)
        self.count.scatter_add_(0, t, live)

    def rows(self, episodes: int, bin_steps: int = 100) -> list[dict]:
        """Per bin of ``bin_steps`` episode steps: the share of the ``episodes`` still running, and the means of
        :attr:`KEYS` over the running episodes' steps (None where none ran)."""
        sums, count = self.sums.cpu().numpy(), self.count.cpu().numpy()
        out = []
        for lo in range(1, count.size, bin_steps):
            hi = min(lo + bin_steps, count.size)
            n = count[lo:hi].sum()
            row = {"steps": f"{lo}-{hi - 1}", "running": round(float(count[lo:hi].mean()) / max(episodes, 1), 3)}
            for i, key in enumerate(self.KEYS):
                row[key] = round(float(sums[i, lo:hi].sum() / n), 3) if n > 0 else None
            out.append(row)
        return out


def trace_markdown(rows: Sequence[dict]) -> str:
    """A :meth:`StepTrace.rows` table."""
    head = ["episode steps", *TRACE_COLUMNS.values()]
    lines = ["| " + " | ".join(head) + " |", "|---|" + "---:|" * len(TRACE_COLUMNS)]
    for r in rows:
        cells = [r["steps"]] + ["—" if r[k] is None else f"{r[k]:.2f}" for k in TRACE_COLUMNS]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


class StochasticPolicy:
    """An rsl-rl policy model that samples its actions (the training-time behaviour) instead of taking the mean.

    ``noise_scale`` multiplies the action noise's std (pre-tanh) of the policy's Gaussian: 1 samples as in
    training, 0 < s < 1 between that and the mean action. The policy's std parameter is changed in place (the
    policy is an inference copy that is not trained on)."""

    def __init__(self, policy, noise_scale: float = 1.0) -> None:
        if not noise_scale > 0 or not math.isfinite(noise_scale):
            raise ValueError(f"noise_scale must be a finite number > 0, got {noise_scale}")
        self.policy = policy
        if noise_scale != 1.0:
            dist = getattr(policy, "distribution", None)
            param = getattr(dist, "log_std_param", None)
            if param is None:
                raise ValueError("noise_scale needs a policy with a log-std Gaussian (the tanh-Gaussian head)")
            with torch.no_grad():
                param.add_(math.log(noise_scale))

    def __call__(self, obs):
        return self.policy(obs, stochastic_output=True)

    def reset(self, dones=None) -> None:
        self.policy.reset(dones)


class StateResets:
    """A recurrent policy whose carried state is dropped for every env after every ``every`` steps (on top of the
    resets at episode ends), so that it remembers at most ``every`` steps: how much of a policy's behaviour rides on
    the state it carries over long horizons (``evaluate.py --state_reset_every K``;
    docs/learning.md#does-the-mambas-long-memory-help). The schedule counts the env's steps from the start, the
    same for every env."""

    def __init__(self, policy, every: int, num_envs: int, device) -> None:
        if not isinstance(every, int) or every < 1:
            raise ValueError(f"every must be an integer >= 1, got {every!r}")
        self.policy, self.every, self.steps = policy, every, 0
        self._all = torch.ones(num_envs, dtype=torch.bool, device=device)

    def __call__(self, obs):
        actions = self.policy(obs)
        self.steps += 1
        if self.steps % self.every == 0:
            self.policy.reset(self._all)
        return actions

    def reset(self, dones=None) -> None:
        self.policy.reset(dones)


def with_state_resets(policy, actor, num_envs: int, device, every: int | None = None):
    """``policy`` with the carried state of ``actor`` (the policy's model) dropped every ``every`` steps
    (:class:`StateResets`; None: the model's own ``state_reset_every``, the schedule it was trained with; 0:
    never): ``policy`` itself where that is 0 or the model carries no state."""
    if every is None:
        every = getattr(actor, "state_reset_every", 0)
    if not every or not getattr(actor, "is_recurrent", False):
        return policy
    return StateResets(policy, every, num_envs, device)


def run_episodes(env, policy: Callable, episodes: int, progress: Callable[[int, int, int], None] | None = None,
                 progress_every: int = 100, trace: StepTrace | None = None) -> dict[str, np.ndarray]:
    """Roll ``policy`` (obs -> actions; its ``reset(dones)`` is called after every step) in a freshly built
    ``env`` until exactly ``episodes`` episodes ended (see the module docstring). Returns the per-episode arrays of
    :meth:`EpisodeRecorder.result`: the env's ``extras["episodes"]`` values plus ``time_out``.

    ``progress(episodes_done, episodes, steps)``, if given, is called every ``progress_every`` env steps (one host
    sync each) and once at the end. ``trace``, if given, gets every step of the counted episodes
    (:meth:`StepTrace.add`)."""
    if bool((env.episode_length_buf != 0).any()):
        raise ValueError("run_episodes needs an env whose episodes all just started (a freshly built env)")
    rec = EpisodeRecorder(episode_quotas(episodes, env.num_envs), env.device)
    limit = rec.max_quota * int(env.max_episode_length)  # every episode ends by its time-out
    obs = env.get_observations()
    steps = 0
    with torch.inference_mode():
        while not rec.complete:
            if steps >= limit:
                raise RuntimeError(f"episodes still running after {steps} steps (time-out {env.max_episode_length})")
            obs, _, dones, extras = env.step(policy(obs))
            policy.reset(dones)
            steps += 1
            ep = extras.get("episodes")
            if ep is not None:
                rec.add({**ep, "time_out": extras["time_outs"]})
            if trace is not None:
                trace.add(env, rec.count < rec.quota)
            if progress is not None and (rec.complete or steps % progress_every == 0):
                progress(rec.episodes_done(), episodes, steps)
    return rec.result()


# ---------------------------------------------------------------------------------------------------------------
# Summaries
def _stat(x: np.ndarray) -> dict:
    x = np.asarray(x, dtype=np.float64)
    if x.size == 0:
        return {"mean": None, "std": None, "n": 0}
    return {"mean": float(x.mean()), "std": float(x.std()), "n": int(x.size)}


def summarize(per_episode: dict[str, np.ndarray], control_dt: float) -> dict[str, dict]:
    """Per-run summary: ``metric -> {"mean", "std", "n"}`` over episodes (see :data:`METRICS`; a metric absent from
    ``per_episode`` is left out); the :data:`MET_ONLY` collision counts over the episodes that met an obstacle
    only (``n`` of them; mean ``None`` when there are none)."""
    length = per_episode["length"]
    speed = per_episode["distance"] / (np.maximum(length, 1) * control_dt)
    met = per_episode["met_obstacle"] > 0.5
    out = {}
    for key in METRICS:
        if key == "speed":
            out[key] = _stat(speed)
        elif key in MET_ONLY:
            if key in per_episode:
                out[key] = _stat(per_episode[key][met])
        elif key in per_episode:
            out[key] = _stat(per_episode[key] > 0.5 if key in RATES else per_episode[key])
    return out


def aggregate(summaries: Sequence[dict[str, dict]]) -> dict[str, dict]:
    """Mean +- std over runs of the per-run means (runs without a value, e.g. no episode met an obstacle, are
    left out of that metric); ``n`` = runs used."""
    keys = dict.fromkeys(k for s in summaries for k in s)
    return {k: _stat([s[k]["mean"] for s in summaries if k in s and s[k]["mean"] is not None]) for k in keys}


# ---------------------------------------------------------------------------------------------------------------
# The paper's protocol: R runs of 3 episodes (module docstring)
PROTOCOLS = ("episodes", "paper")
"""``evaluate.py --protocol``: ``episodes`` = statistics over episodes (the default); ``paper`` = also the paper's
runs of :data:`EPISODES_PER_RUN` episodes."""

EPISODES_PER_RUN = 3
DEFAULT_RUNS = 10

PROTOCOL_METRICS = {
    "distance": "a run's mean progress along +x over its 3 episodes [m]",
    "collisions": "a run's mean collision count over those of its episodes that met an obstacle [control steps]; "
                  "a run where none did has no value and is left out",
    "collisions_force": "the same with the contact-force count (optional: only where the env reports it)",
    "fall": "a run's fall rate (episodes of the 3 ended by a fall / 3)",
}
"""Per-run metrics of the paper's protocol, in table order (see :data:`METRICS` for the episode values)."""

PROTOCOL_COLUMNS = {
    "distance": "distance [m]",
    "collisions": "collisions / ep (met)",
    "collisions_force": "collisions F>1N / ep (met)",
    "fall": "fall rate",
}

PROTOCOL_SELECTION = ("R runs = the first 3 R episodes of per_episode in its stored order (env-major: env 0's "
                      "episodes in order, then env 1's, ...), run j = entries 3j, 3j+1, 3j+2")
"""How the paper's runs are drawn from a checkpoint's episodes (written into eval.json and the tables)."""


def protocol_run_values(per_episode: dict[str, np.ndarray], runs: int = DEFAULT_RUNS) -> dict[str, np.ndarray]:
    """``metric -> [runs]`` float64: each run's value of every :data:`PROTOCOL_METRICS` metric present in
    ``per_episode`` (per-episode arrays, at least ``3 runs`` entries each, as :func:`run_episodes` returns them or
    eval.json stores them), from its first ``3 runs`` episodes grouped as :data:`PROTOCOL_SELECTION` says.
    :data:`MET_ONLY` metrics average a run's episodes that met an obstacle (``met_obstacle`` > 0.5); NaN where none
    of its 3 did. Raises ValueError when there are too few episodes."""
    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    need = runs * EPISODES_PER_RUN
    have = len(per_episode["distance"])
    if have < need:
        raise ValueError(f"the paper's protocol with {runs} runs needs {need} episodes, got {have}")

    def first(key):
        return np.asarray(per_episode[key], dtype=np.float64)[:need].reshape(runs, EPISODES_PER_RUN)

    met = first("met_obstacle") > 0.5
    n_met = met.sum(1)
    out = {}
    for key in PROTOCOL_METRICS:
        if key not in per_episode:
            continue
        x = first(key)
        if key in RATES:
            x = (x > 0.5).astype(np.float64)
        if key in MET_ONLY:
            total = np.where(met, x, 0.0).sum(1)
            out[key] = np.where(n_met > 0, total / np.maximum(n_met, 1), np.nan)
        else:
            out[key] = x.mean(1)
    return out


def protocol_summary(per_episode: dict[str, np.ndarray], runs: int = DEFAULT_RUNS) -> dict:
    """One checkpoint under the paper's protocol: ``{"runs": R, "episodes_per_run": 3, "values": {metric: [R]
    per-run values, None where a run has none}, "stats": {metric: {"mean", "std", "n"}}}``, the stats over the
    runs that have a value (``n`` of them; mean None when none has). See :func:`protocol_run_values`."""
    values = protocol_run_values(per_episode, runs)
    stats = {k: _stat(v[np.isfinite(v)]) for k, v in values.items()}
    return {"runs": runs, "episodes_per_run": EPISODES_PER_RUN,
            "values": {k: [float(x) if np.isfinite(x) else None for x in v] for k, v in values.items()},
            "stats": stats}


def protocol_over_seeds(summaries: Sequence[dict]) -> dict[str, dict]:
    """Several checkpoints of one policy (its seeds) under the paper's protocol: ``metric -> {"mean", "std", "n"}``
    over the seeds, each seed's value its mean over its runs (:func:`protocol_summary`'s ``stats`` mean); a seed
    without a value is left out of that metric, ``n`` = seeds used."""
    return aggregate([s["stats"] for s in summaries])


def protocol_report(runs: Sequence[dict], num_runs: int = DEFAULT_RUNS) -> dict:
    """The ``"protocol"`` section of an eval.json report from its ``runs`` entries (each with ``task``, ``policy``,
    ``train_task``, ``run``, ``checkpoint`` and ``per_episode``, as scripts/evaluate.py writes them): every
    checkpoint's :func:`protocol_summary` and, per (task, policy, training task), the :func:`protocol_over_seeds`
    of its checkpoints."""
    checkpoints, groups = [], {}
    for r in runs:
        per = {k: np.asarray(v) for k, v in r["per_episode"].items()}
        entry = {k: r.get(k) for k in ("task", "policy", "train_task", "run", "checkpoint", "train_seed")}
        checkpoints.append({**entry, **protocol_summary(per, num_runs)})
        groups.setdefault((r["task"], r["policy"], r["train_task"]), []).append(checkpoints[-1])
    present = {k for c in checkpoints for k in c["stats"]}
    return {
        "name": "paper", "runs": num_runs, "episodes_per_run": EPISODES_PER_RUN, "selection": PROTOCOL_SELECTION,
        "std": "population (ddof=0): over a checkpoint's runs; over seeds of the seeds' means over their runs",
        "metrics": {k: v for k, v in PROTOCOL_METRICS.items() if k in present},
        "checkpoints": checkpoints,
        "over_seeds": [{"task": t, "policy": pol, "train_task": tt, "num_seeds": len(cs),
                        "checkpoints": [c["checkpoint"] for c in cs],
                        "summary": protocol_over_seeds(cs)} for (t, pol, tt), cs in groups.items()],
    }


def _fmt(stat: dict | None, key: str, pm: bool) -> str:
    if not stat or stat["mean"] is None:
        return "-"
    digits = 3 if key in RATES else 2
    text = f"{stat['mean']:.{digits}f}"
    return text + (f" ± {stat['std']:.{digits}f}" if pm else "")


def markdown_table(rows: Iterable[dict], label_cols: dict[str, str], rate_pm: bool,
                   columns: dict[str, str] = TABLE_COLUMNS) -> str:
    """Markdown table: ``label_cols`` (row key -> header) then one column per ``columns`` metric of
    ``row["summary"]`` (an :data:`OPTIONAL` one only where some row has it); rates get a ``±`` part only when
    ``rate_pm`` (std over runs, not over episodes)."""
    rows = list(rows)
    cols = [k for k in columns if k not in OPTIONAL or any(k in r["summary"] for r in rows)]
    head = [*label_cols.values(), *(columns[k] for k in cols)]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join("---" if i < len(label_cols) else "---:"
                                                             for i in range(len(head))) + "|"]
    for row in rows:
        cells = [str(row.get(c, "?")) for c in label_cols]
        cells += [_fmt(row["summary"].get(k), k, rate_pm or k not in RATES) for k in cols]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def policy_output_label(meta: dict) -> str:
    """How an eval.json's policy acted, for headers: ``meta["policy_output"]`` + " policy" ("deterministic
    policy", "stochastic policy", ...), with ``state_reset_every`` K: ", its state dropped every K steps" after it."""
    label = f"{meta.get('policy_output', 'deterministic')} policy"
    every = meta.get("state_reset_every")
    return f"{label}, its state dropped every {every} steps" if every else label


def evaluation_markdown(report: dict) -> str:
    """The markdown of an evaluation report (the dict written as JSON by scripts/evaluate.py)."""
    meta = report["meta"]
    out = [f"# Evaluation ({meta['episodes']} episodes per run and task, seed {meta['seed']}, "
           f"{policy_output_label(meta)})",
           "", "Per run (± = std over episodes; collisions over the episodes that met an obstacle):", ""]
    labels = {"task": "task", "policy": "policy", "train_task": "trained on"}
    out.append(markdown_table(report["runs"], {**labels, "run": "run", "episodes": "episodes",
                                               "reward_preset": "return under"}, rate_pm=False))
    if any(a["num_runs"] > 1 for a in report["aggregate"]):
        out += ["", "Over runs (mean ± std of the per-run means):", ""]
        out.append(markdown_table(report["aggregate"], {**labels, "num_runs": "runs"}, rate_pm=True))
    proto = report.get("protocol")
    if proto:
        out += ["", f"The paper's protocol (R = {proto['runs']}: {proto['selection']}; ± = std over the runs, "
                "collisions over a run's episodes that met an obstacle, runs where none did left out):", ""]
        rows = [{**c, "summary": c["stats"]} for c in proto["checkpoints"]]
        out.append(markdown_table(rows, {**labels, "run": "run"}, rate_pm=True, columns=PROTOCOL_COLUMNS))
        if any(g["num_seeds"] > 1 for g in proto["over_seeds"]):
            out += ["", "The paper's protocol over seeds (mean ± std of the seeds' means over their runs):", ""]
            out.append(markdown_table(proto["over_seeds"], {**labels, "num_seeds": "seeds"}, rate_pm=True,
                                      columns=PROTOCOL_COLUMNS))
    for r in report["runs"]:
        if r.get("trace"):
            out += ["", f"Time course of {r['task']} | {r['run']} (means over the episodes running at those steps; "
                    "contact: robot-obstacle force > the collision threshold):", "", trace_markdown(r["trace"])]
    return "\n".join(out) + "\n"
