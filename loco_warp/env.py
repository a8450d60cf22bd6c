"""``LocoEnv``: the LocoMamba MDP over ``num_envs`` Newton worlds, implementing rsl-rl's ``VecEnv``.

Observations (TensorDict, batch ``[N]``) are named terms in groups (:mod:`loco_warp.observations`, which
documents them; ``EnvCfg.observations`` / ``observation_terms``). The defaults: ``proprio [N, 93]``, the last 3
control steps, newest first, of one of two 31-value sets (``EnvCfg.proprio``: "base" with the base quaternion,
"paper" the LocoMamba paper's yaw-free 93-D), and ``depth [N, 4, 64, 64]`` in [0, 1], the 4 most recent depth
frames / max range with salt noise.

Actions ``[N, 12]`` in [-1, 1] (the policy squashes with tanh; anything else is clipped) are joint-position
offsets: ``target = default_pose + action_scale * action``, tracked by the PD drives of SolverMuJoCo.
Sensor latency (domain randomization) delays the sensed terms of ``proprio`` and ``depth`` by a per-env
whole number of control steps (``env.delay``); the action term is never delayed.

Episode ends are named termination terms (``EnvCfg.terminations``, :func:`loco_warp.mdp.termination_terms`),
resets and intervals run named events (``EnvCfg.events``, :func:`loco_warp.mdp.event_terms`), rewards are named
reward terms. A control step: actions -> physics -> interval events -> state check (NaN / solver overflow) ->
contact bookkeeping (collision counts, stuck tracker) -> termination terms -> reward terms -> reset of the done
envs -> observations.

Everything in :meth:`step` is batched over envs and, off the CPU, free of host synchronisation: the reset path
runs at every step, masked (``EnvCfg.sync_free_resets``); on the CPU it runs after one ``any(dones)``.
"""

from __future__ import annotations

import math

import newton
import torch
import warp as wp
from rsl_rl.env import VecEnv
from tensordict import TensorDict

from . import mdp
from .actions import ActionMap
from .config import EnvCfg
from .episode_log import EPISODES_ENDED
from .faults import FaultInjector
from .math_utils import quat_rotate, quat_rotate_inverse, quat_yaw, yaw_quat
from .observations import ObservationManager, observation_groups
from .robot import RobotCfg
from .sim import SOLVER_LIMIT_BITS, Simulation
from .step_graph import StepGraph

MET_OBSTACLE_MARGIN = 0.3
"""An episode met an obstacle when its progress came this close to the nearest obstacle's front face [m]."""


def resolve_device(device: str | None) -> str:
    """``cuda`` when Warp sees a GPU (or the requested device), else ``cpu``; clear error for a bad name."""
    if device is None:
        return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"
    try:
        d = wp.get_device(device)
    except Exception:
        raise ValueError(f"unknown or unavailable device '{device}' (have: cpu"
                         + "".join(f", cuda:{i}" for i in range(wp.get_cuda_device_count())) + ")") from None
    return str(d)


class LocoEnv(VecEnv):
    """Vision-driven quadruped locomotion over obstacles/terrain. See the module docstring for the MDP."""

    def __init__(self, cfg: EnvCfg, robot: RobotCfg):
        if not isinstance(cfg.num_envs, int) or cfg.num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {cfg.num_envs!r}")
        self.cfg = cfg
        self.robot = robot
        self.observation_groups = observation_groups(cfg)
        """Resolved observation groups: the defaults with the task's ``observations`` and ``observation_terms``."""
        self.reward_terms = mdp.reward_terms(cfg.reward_preset, cfg.rewards, cfg.reward_weights)
        """Resolved reward terms: the preset's plus the task's."""
        self.termination_terms = mdp.termination_terms(cfg.terminations)
        """Resolved termination terms: the defaults with the task's ``terminations.terms`` applied."""
        self.event_terms = mdp.event_terms(cfg.events)
        """Resolved events, in the order they run: the defaults with the task's ``events`` applied."""
        self.curriculum_terms = mdp.curriculum_terms(cfg.curricula)
        """Resolved curricula, in the order they run at every reset: the defaults with the task's ``curricula``."""
        self._reset_events = [t for t in self.event_terms.values() if t.mode == "reset"]
        self._interval_events = [t for t in self.event_terms.values() if t.mode == "interval"]
        self._failure_terms = [(k, t) for k, t in self.termination_terms.items() if not t.time_out]
        self._time_out_terms = [(k, t) for k, t in self.termination_terms.items() if t.time_out]
        self.device = resolve_device(cfg.device)
        self.num_envs = n = cfg.num_envs
        self.action_map = ActionMap(cfg.actions, robot, self.device)
        self.num_actions = self.action_map.num_actions
        """Policy outputs per step (``env.actions.space``); ``self.actions`` holds the ``[N, J]`` joint action."""
        self.max_episode_length = int(cfg.episode_length)
        self.control_dt = cfg.sim.dt * cfg.sim.substeps
        self.sync_free_resets = (cfg.sync_free_resets if cfg.sync_free_resets is not None
                                 else torch.device(self.device).type != "cpu" or bool(cfg.cuda_graph_step))
        """Whether :meth:`step` runs the reset path at every step (``EnvCfg.sync_free_resets`` resolved)."""
        self.gen = torch.Generator(device=self.device)
        self.gen.manual_seed(cfg.seed)

        self.sim = Simulation(cfg, robot, self.device)
        self.terrain = self.sim.terrain
        dev = self.device
        self.default_joint_pos = torch.tensor(robot.default_joint_pos, device=dev)
        self.episode_length_buf = torch.zeros(n, dtype=torch.long, device=dev)
        self.common_step_counter = 0
        self.last_inertial_step: int | None = None  # control step of the last mass/inertia redraw
        self.shapes_changed = False  # an event changed shapes and the solver was not notified yet
        self.actions = torch.zeros(n, robot.num_joints, device=dev)

        dr = cfg.domain_rand
        self.max_delay = int(math.ceil(dr.latency[1] / self.control_dt - 1e-6)) if dr.enabled else 0
        """Largest sensor latency [control steps]."""
        self.delay = torch.zeros(n, dtype=torch.long, device=dev)
        """Per-env sensor latency ``[N]`` [control steps], drawn at reset (``DomainRandCfg.latency``)."""

        # Per-env episode bookkeeping.
        self.origin = torch.zeros(n, 3, device=dev)  # course origin: obstacle layouts, terrain tile [m]
        self.spawn_pos = torch.zeros(n, 3, device=dev)  # where the episode's base started; distances from here [m]
        self.prev_base_pos = torch.zeros(n, 3, device=dev)  # base position at the last observation [m]
        self.tile_row = torch.zeros(n, dtype=torch.long, device=dev)
        self.tile_col = torch.zeros(n, dtype=torch.long, device=dev)
        self.episode_sums = {name: torch.zeros(n, device=dev) for name in self.reward_terms}
        self.episode_return = torch.zeros(n, device=dev)
        self.collisions = torch.zeros(n, device=dev)  # steps of the episode with a collision, the paper's count
        self.collisions_force = torch.zeros(n, device=dev)  # steps of the episode with obstacle force > threshold
        self.heading_sum = torch.zeros(n, device=dev)  # sum over the episode's steps of |heading| [rad]
        self.contact_steps = torch.zeros(n, dtype=torch.long, device=dev)  # consecutive steps in obstacle contact
        self.contact_start_x = torch.zeros(n, device=dev)  # base x where the current obstacle contact began [m]
        self.obstacle_force = torch.zeros(n, device=dev)  # robot-obstacle contact force of the last step [N]
        self.trunk_ground_force = torch.zeros(n, device=dev)  # trunk-ground contact force of the last step [N]
        self._no_env = torch.zeros(n, dtype=torch.bool, device=dev)
        self.term_dones = {name: self._no_env for name in self.termination_terms}
        """Per termination term, ``[N]`` bool: the episodes it ended on the last step (each end credited to one)."""
        self.term_fall = self.term_stuck = self.term_failure = self._no_env
        self.nan_resets_total = torch.zeros((), dtype=torch.long, device=dev)  # bad envs reset, running (no sync)
        self.solver_limit_steps = torch.zeros(n, device=dev)  # steps of the episode where the solver hit its limit
        self.depth_faults_total = torch.zeros((), dtype=torch.long, device=dev)  # frames with NaN/Inf depth
        self.obstacle_vel = torch.zeros(n, max(1, self.sim.num_obstacles), 2, device=dev)
        self.obstacle_active = torch.zeros(n, max(1, self.sim.num_obstacles), dtype=torch.bool, device=dev)
        self.obstacle_density = cfg.obstacles.density[0]

        # Per-env physics parameters (nominal until the first reset samples them).
        self.kp = torch.full((n,), robot.stiffness, device=dev)
        self.kd = torch.full((n,), robot.damping, device=dev)
        self.motor_friction = torch.zeros(n, device=dev)
        self.motor_strength = torch.ones(n, device=dev)
        self.friction = torch.ones(n, device=dev)
        self.mass_scale = torch.ones(n, self.sim.bodies_per_world, device=dev)
        self.inertia_scale = torch.ones(n, self.sim.bodies_per_world, device=dev)

        if not self.terrain.flat:  # starting rows: the easiest ones under the curriculum, else all
            hi = cfg.terrain.init_max_row if cfg.terrain.curriculum else self.terrain.num_rows - 1
            self.tile_row = torch.randint(0, min(hi, self.terrain.num_rows - 1) + 1, (n,), device=dev,
                                          generator=self.gen)
        self._fk_mask = wp.from_torch(self.sim.reset_mask[:n], dtype=wp.bool)
        # Constants used every step, made once (a per-step torch.tensor() would copy host -> device each time).
        self._world_up = torch.tensor([[0.0, 0.0, 1.0]], device=dev).expand(n, 3)
        oc = cfg.obstacles
        self.course_lo = torch.tensor([oc.x_range[0], oc.y_range[0]], device=dev)
        """Lower corner (x, y) of the obstacle course from the env origin ``[2]`` [m]."""
        self.course_hi = torch.tensor([oc.x_range[1], oc.y_range[1]], device=dev)
        """Upper corner (x, y) of the obstacle course from the env origin ``[2]`` [m]."""
        self._all_envs = torch.ones(n, dtype=torch.bool, device=dev)
        self.extras: dict = {"log": {}}
        self.faults = FaultInjector(cfg.faults, n, dev, self.gen)  # off unless env.faults.* is set
        self.observation_manager = ObservationManager(self, self.observation_groups)
        self.rew_buf = torch.zeros(n, device=dev)
        """``[N]`` rewards of the last step."""
        self.reset_buf = self._no_env.clone()
        """``[N]`` bool: the episodes that ended at the last step (terminated or timed out)."""
        self.bad_buf = self._no_env.clone()
        """``[N]`` bool: the envs whose state was unusable at the last step (:meth:`_check_state`)."""
        self._actions_in = torch.zeros(n, self.num_actions, device=dev)  # the step's actions, as given
        self.step_graph = None
        """The step through CUDA graphs (``EnvCfg.cuda_graph_step``, :class:`~loco_warp.step_graph.StepGraph`), or
        None: the eager step."""
        if cfg.compile_step:  # instance attributes shadow the methods: the step, its graph and the synced path
            for name, graphed in self.STEP_PHASES:
                if graphed and name != "act":  # act: the physics' Warp launches and 9 torch ops
                    setattr(self, f"_phase_{name}", torch.compile(getattr(self, f"_phase_{name}"), dynamic=False))
        self.restart_all_episodes()
        graph = cfg.cuda_graph_step
        if graph is None:  # the default: on for a sync-free step on CUDA
            graph = torch.device(self.device).type == "cuda" and self.sync_free_resets
        if graph:
            self.step_graph = StepGraph(self)

    def restart_all_episodes(self) -> None:
        """A fresh episode in every env (what `_reset_envs` does to a done env) and new observations, e.g. after
        the curriculum was changed from outside (:func:`loco_warp.checkpoints.restore_curriculum`)."""
        self._reset_envs(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))
        self._obs = self._compute_observations()
        if self.step_graph is not None:
            self.step_graph.new_observations()

    # ------------------------------------------------------------------------------------------
    # VecEnv API
    def get_observations(self) -> TensorDict:
        if self.step_graph is not None:  # its buffers change at every step: what the last step returned
            return self.step_graph.observations()
        return self._obs

    STEP_PHASES: tuple[tuple[str, bool], ...] = (
        ("act", True), ("interval", False), ("outcome", True), ("curricula", False), ("reset_state", True),
        ("reset_events", False), ("finish", True),
    )
    """The control step as phases ``(name, graphed)``, run in order by ``_phase_<name>`` (the sync-free step; the
    CPU's synced step runs the same methods): with ``EnvCfg.cuda_graph_step`` the graphed ones are replayed from
    CUDA graphs, the others run as Python (:mod:`loco_warp.step_graph`). A graphed phase changes no host state."""

    def step(self, actions: torch.Tensor):
        if actions.shape != (self.num_envs, self.num_actions):
            raise ValueError(f"actions must have shape {(self.num_envs, self.num_actions)}, got {tuple(actions.shape)}")
        if self.step_graph is not None:
            return self.step_graph(actions)
        self._actions_in = actions
        self._phase_act()
        self._phase_interval()
        self._outcome()
        if self.sync_free_resets or bool(self.reset_buf.any()):  # the CPU default's host sync (sync_free_resets)
            self._log_episodes(self.reset_buf, self.bad_buf)
            self._reset_envs(self.reset_buf)
        self._obs = self._compute_observations()
        return self._obs, self.rew_buf, self.reset_buf, self.extras

    def _phase_act(self) -> None:
        """The actions into joint targets, the physics substeps."""
        actions = torch.nan_to_num(self._actions_in.to(self.device, torch.float32), 0.0).clamp(-1.0, 1.0)
        self.actions, self.sim.target_q[:, 7:] = self.action_map(actions)
        self.sim.step()
        self.episode_length_buf += 1

    def _phase_interval(self) -> bool:
        """The step counter, the interval events (e.g. moving obstacles), the injected faults; False where there is
        nothing but the counter (no tensor changed)."""
        self.common_step_counter += 1
        for event in self._interval_events:
            if self.common_step_counter % event.interval_steps == 0:
                event.func(self, self._all_envs, **event.params)
        self.faults.inject_state(self.sim)  # after the physics step, as a real fault would appear
        return bool(self._interval_events) or self.faults.active

    def _outcome(self) -> None:
        """State check, contact bookkeeping, terminations, rewards: ``bad_buf``, ``rew_buf``, ``reset_buf`` and
        ``extras`` (time-outs) of the step."""
        bad = self._check_state()
        self.nan_resets_total += bad.sum()
        self._update_contacts()
        self.heading_sum += self.heading.abs()
        terminated, truncated = self._check_terminations(bad)
        rewards = self._compute_rewards(bad)
        self.episode_return += rewards
        self.bad_buf, self.rew_buf, self.reset_buf = bad, rewards, terminated | truncated
        self.extras = {"time_outs": truncated, "log": {}}

    def _phase_outcome(self) -> None:
        """:meth:`_outcome` and the episode log of the done envs (the sync-free step logs at every step)."""
        self._outcome()
        self._log_episodes(self.reset_buf, self.bad_buf)

    def _phase_curricula(self) -> None:
        self._update_curricula(self.reset_buf)

    def _phase_reset_state(self) -> None:
        self._reset_state(self.reset_buf)

    def _phase_reset_events(self) -> None:
        self._run_reset_events(self.reset_buf)

    def _phase_finish(self) -> None:
        """The reset's bookkeeping of the done envs, then the observations."""
        self._reset_tail(self.reset_buf)
        self._obs = self._compute_observations()

    # ------------------------------------------------------------------------------------------
    # State helpers (all [N, ...])
    @property
    def base_pos(self) -> torch.Tensor:
        return self.sim.joint_q[:, 0:3]

    @property
    def base_quat(self) -> torch.Tensor:
        return self.sim.joint_q[:, 3:7]

    @property
    def base_lin_vel_world(self) -> torch.Tensor:
        return self.sim.joint_qd[:, 0:3]

    @property
    def base_ang_vel(self) -> torch.Tensor:
        """Base angular velocity in the base frame [rad/s]."""
        return quat_rotate_inverse(self.base_quat, self.sim.joint_qd[:, 3:6])

    @property
    def joint_pos(self) -> torch.Tensor:
        return self.sim.joint_q[:, 7:]

    @property
    def joint_vel(self) -> torch.Tensor:
        return self.sim.joint_qd[:, 6:]

    @property
    def joint_torque(self) -> torch.Tensor:
        """Drive torques ``[N, 12]`` the joints really got in the last physics substep, i.e. clamped to
        :attr:`torque_limit` (MuJoCo ``qfrc_actuator`` at the actuated dofs) [N*m]."""
        return self.sim.joint_torque

    @property
    def torque_sq_integral(self) -> torch.Tensor:
        """Sum over the substeps of the last control step of ``||joint_torque||^2 * dt``, ``[N]`` [N^2*m^2*s]."""
        return self.sim.torque_sq_integral

    @property
    def torque_limit(self) -> torch.Tensor:
        """Per-env drive torque limit ``[N, 12]`` (effort limit x randomized motor strength) [N*m]."""
        return self.sim.torque_limit

    @property
    def progress(self) -> torch.Tensor:
        """Distance walked along +x since the episode start (from the spawn point) [m]."""
        return self.base_pos[:, 0] - self.spawn_pos[:, 0]

    @property
    def base_height(self) -> torch.Tensor:
        """Base height above the ground under it [m]."""
        return self.base_pos[:, 2] - self.terrain.height_at(self.base_pos[:, :2])

    @property
    def heading(self) -> torch.Tensor:
        """Yaw of the base from the task's +x direction, ``[N]`` in (-pi, pi] [rad] (the Z-Y-X Euler yaw)."""
        return quat_yaw(torch.nan_to_num(self.base_quat))

    @property
    def base_tilt(self) -> torch.Tensor:
        """Angle between the base z axis and world up [rad]."""
        up = quat_rotate(torch.nan_to_num(self.base_quat), self._world_up)
        return torch.acos(up[:, 2].clamp(-1.0, 1.0))

    # ------------------------------------------------------------------------------------------
    def _check_state(self) -> torch.Tensor:
        """``[N]`` bool: envs whose state is unusable (non-finite or huge joint state, contact/constraint capacity
        overflow); they get reward 0, are reset and are credited to no termination term ("nan")."""
        q, qd = self.sim.joint_q, self.sim.joint_qd
        # Capacity overflows make the state suspect; the solver's iteration-limit bits do not (a walking policy
        # met them in ~5% of its episodes, state finite and calm: they ended those episodes as "NaN" before).
        overflow = self.sim.overflow
        self.solver_limit_steps += ((overflow & SOLVER_LIMIT_BITS) != 0).float()
        bad = ~(torch.isfinite(q).all(dim=1) & torch.isfinite(qd).all(dim=1)) | ((overflow & ~SOLVER_LIMIT_BITS) != 0)
        bad |= (q.abs() > 1e4).any(dim=1) | (qd.abs() > 1e3).any(dim=1)  # positions [m], quat, joint angles [rad]
        return bad

    def _update_contacts(self) -> None:
        """Contact bookkeeping of the step: contact forces, the episode's two collision counts and the stuck
        tracker (consecutive steps in obstacle contact, base x where the contact began).

        ``collisions`` is the paper's (the reference code's) count: a control step counts once if, in its last
        physics step, any robot shape touches an obstacle or any robot shape but a foot touches the ground.
        ``collisions_force`` counts the steps with a robot-obstacle force above ``terminations.collision_force``."""
        self.obstacle_force, self.trunk_ground_force, touch_obstacle, body_on_ground = self.sim.contact_summary()
        self.collisions += (touch_obstacle | body_on_ground).float()
        in_contact = self.obstacle_force > self.cfg.terminations.collision_force
        self.collisions_force += in_contact.float()
        self.contact_steps = torch.where(in_contact, self.contact_steps + 1, torch.zeros_like(self.contact_steps))
        self.contact_start_x = torch.where(self.contact_steps == 1, self.base_pos[:, 0], self.contact_start_x)

    def _term(self, name: str, term) -> torch.Tensor:
        out = term.func(self, **term.params)
        if out.shape != (self.num_envs,) or out.dtype != torch.bool:
            raise ValueError(f"termination term '{name}' returned {out.dtype} {tuple(out.shape)}, "
                             f"expected torch.bool ({self.num_envs},)")
        return out

    def _check_terminations(self, bad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Evaluate the termination terms; ``(terminated, truncated)`` ``[N]`` bool, disjoint. Each episode end is
        credited to one term (:attr:`term_dones`): the first failure term that fired, else the first time-out
        term; ``bad`` envs terminate, credited to none."""
        ended = bad
        done = {}
        for name, term in self._failure_terms:
            hit = self._term(name, term) & ~ended
            done[name], ended = hit, ended | hit
        terminated = ended
        for name, term in self._time_out_terms:
            hit = self._term(name, term) & ~ended
            done[name], ended = hit, ended | hit
        self.term_dones = {name: done[name] for name in self.termination_terms}
        self.term_fall = done.get("fall", self._no_env)
        self.term_stuck = done.get("stuck", self._no_env)
        self.term_failure = terminated & ~bad
        return terminated, ended & ~terminated

    def _compute_rewards(self, bad: torch.Tensor | None = None) -> torch.Tensor:
        """``sum_k weight_k * term_k`` per env ``[N]``; 0 for the envs in ``bad`` (NaN/overflow, about to reset)."""
        total = torch.zeros(self.num_envs, device=self.device)
        for name, term in self.reward_terms.items():
            value = term.weight * torch.nan_to_num(term.func(self, **term.params), 0.0, 0.0, 0.0)
            if bad is not None:
                value = torch.where(bad, torch.zeros_like(value), value)
            self.episode_sums[name] += value
            total += value
        return total

    def _log_episodes(self, dones: torch.Tensor, bad: torch.Tensor) -> None:
        """``extras["log"]``: the means over the episodes ending at this step (0-dim tensors), and
        ``extras["episodes"]``: their per-env values. The float metrics go through one stacked ``[M, N]`` tensor
        and the termination flags through one ``[T, N]`` one: a handful of kernels instead of a few per metric (this
        runs at almost every rollout step)."""
        n_ended = dones.float().sum()
        cnt = n_ended.clamp(min=1.0)
        # Episode metrics average over episodes that ended normally: a NaN/overflow env's state is garbage.
        d = (dones & ~bad).float()
        cnt_valid = d.sum().clamp(min=1.0)
        length = self.episode_length_buf.float()
        per_step = self.solver_limit_steps / length.clamp(min=1.0)  # share of the steps at the solver's limit
        metrics = {"return": self.episode_return, "distance": self.progress, "collisions": self.collisions,
                   "collisions_force": self.collisions_force, "heading": self.heading_deg(),
                   "length_incl_random_start": length,  # rsl-rl logs the true length
                   **{f"rew_{name}": s for name, s in self.episode_sums.items()},
                   "solver_iteration_limit": per_step}
        values = torch.stack(list(metrics.values()))  # [M, N], a copy of the env's state
        means = (torch.nan_to_num(values, 0.0, 0.0, 0.0) * d).sum(dim=1) / cnt_valid
        flags = {"fall": self.term_fall, "stuck": self.term_stuck, "nan": bad,
                 **{name: ended for name, ended in self.term_dones.items() if name not in ("fall", "stuck")}}
        ended = torch.stack(list(flags.values()))  # [T, N] bool, a copy
        shares = (ended & dones).float().sum(dim=1) / cnt  # share of the ended episodes

        log = self.extras["log"]
        mean_of = dict(zip(metrics, means.unbind(), strict=True))
        share_of = dict(zip(flags, shares.unbind(), strict=True))
        for name in list(metrics)[:-1]:
            log[name] = mean_of[name]
        for name in ("fall", "stuck", *self.term_dones):
            log[f"term_{name}"] = share_of[name]
        log["nan_resets"] = bad.float().sum()
        log[EPISODES_ENDED] = n_ended  # 0 at a step that ended none: the runner's logger drops such steps
        log["solver_iteration_limit"] = mean_of["solver_iteration_limit"]
        log["obstacle_density"] = torch.tensor(self.obstacle_density)
        # Per-env values at this step, ``[N]`` each; entries where ``done`` is set end an episode (play.py
        # aggregates these). Rows of the stacked copies, not boolean indexing: indexing would sync the host three
        # more times per step during training, where nobody reads them.
        rows = dict(zip(metrics, values.unbind(), strict=True))
        flag_rows = dict(zip(flags, ended.unbind(), strict=True))
        self.extras["episodes"] = {
            "done": dones,
            **{k: rows[k] for k in ("return", "distance", "collisions", "collisions_force", "heading")},
            "length": self.episode_length_buf.clone(),
            **{k: flag_rows[k] for k in ("fall", "stuck", "nan")},
            "met_obstacle": self._met_obstacle(),
        }
        for name in self.term_dones:  # one flag per termination term ("fall" and "stuck" above)
            self.extras["episodes"].setdefault(name, flag_rows[name])
        if not self.terrain.flat:
            log["terrain_level"] = self.tile_row.float().mean()

    def heading_deg(self) -> torch.Tensor:
        """``[N]``: the mean |heading| over the episode's control steps so far [deg] (how far off the course's
        direction the robot walked; 0 before the first step)."""
        return torch.rad2deg(self.heading_sum / self.episode_length_buf.clamp(min=1))

    def _met_obstacle(self) -> torch.Tensor:
        """``[N]`` bool: the episode reached an obstacle -- it touched one (force above the collision threshold), or
        the base walked past the nearest front face ahead of the spawn point of an active obstacle, minus
        :data:`MET_OBSTACLE_MARGIN` (the paper counts collisions over such episodes). An obstacle whose front face
        lies behind the spawn point (a side wall along the course) is never the nearest. Poses are those at the
        episode end (exact for static obstacles)."""
        met = self.collisions_force > 0
        if self.sim.num_obstacles == 0:
            return met
        xform, half = self.sim.obstacle_state()  # [N, K, 7] (pos, quat xyzw), [N, K, 3]
        qx, qy, qz, qw = xform[..., 3], xform[..., 4], xform[..., 5], xform[..., 6]
        # Half extent of the rotated box along world x: sum_j |R[0, j]| * half_j.
        r0 = torch.stack([1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)], dim=-1)
        front = xform[..., 0] - (r0.abs() * half).sum(-1) - self.spawn_pos[:, None, 0]  # [N, K] from the spawn [m]
        ahead = self.obstacle_active & (front > 0.0)
        nearest = torch.where(ahead, front, torch.full_like(front, math.inf)).min(dim=1).values
        return met | (self.progress >= nearest - MET_OBSTACLE_MARGIN)

    # ------------------------------------------------------------------------------------------
    @property
    def learning_iteration(self) -> int:
        return self.common_step_counter // max(1, self.cfg.steps_per_iteration)

    def _update_curricula(self, mask: torch.Tensor) -> None:
        """Run the curriculum terms (:attr:`curriculum_terms`) for the envs in ``mask [N]`` about to be reset."""
        for term in self.curriculum_terms.values():
            term.func(self, mask, **term.params)

    def _reset_envs(self, mask: torch.Tensor) -> None:
        """Reset the envs in ``mask [N]`` (bool); every other env is left untouched: curricula, the new episode's
        state, the reset events, the bookkeeping."""
        self._update_curricula(mask)
        self._reset_state(mask)
        self._run_reset_events(mask)
        self._reset_tail(mask)

    def _reset_state(self, mask: torch.Tensor) -> None:
        """Tile, origin, spawn pose and joint state of the envs in ``mask``, their solver buffers cleared and their
        body poses brought up to date."""
        n, dev, g = self.num_envs, self.device, self.gen
        if not self.terrain.flat:
            col = torch.randint(0, self.terrain.num_cols, (n,), device=dev, generator=g)
            self.tile_col = torch.where(mask, col, self.tile_col)
        xy = self.terrain.tile_origin(self.tile_row, self.tile_col)
        ground = self.terrain.height_at(xy)
        origin = torch.cat([xy, ground[:, None]], dim=-1)
        self.origin = torch.where(mask[:, None], origin, self.origin)

        r = self.cfg.spawn_xy_range
        spawn = self.origin.clone()
        if r > 0.0:
            spawn[:, :2] += (torch.rand(n, 2, device=dev, generator=g) * 2 - 1) * r
        if not self.terrain.flat:
            spawn[:, 2] = self.terrain.max_height_near(spawn[:, :2], self.cfg.spawn_footprint)
        self.spawn_pos = torch.where(mask[:, None], spawn, self.spawn_pos)

        self.sim.reset_worlds(mask)
        yaw = (torch.rand(n, device=dev, generator=g) * 2 - 1) * self.cfg.spawn_yaw_range
        q = self.sim.default_joint_q.clone()
        q[:, 0:2] = self.spawn_pos[:, 0:2]
        q[:, 2] = self.spawn_pos[:, 2] + self.robot.init_base_height
        q[:, 3:7] = yaw_quat(yaw)
        q[:, 7:] += (torch.rand(n, self.robot.num_joints, device=dev, generator=g) * 2 - 1) * self.cfg.init_joint_noise
        m = mask[:, None]
        self.sim.joint_q[:] = torch.where(m, q, self.sim.joint_q)
        self.sim.joint_qd[:] = torch.where(m, torch.zeros_like(self.sim.joint_qd), self.sim.joint_qd)
        self.sim.target_q[:] = torch.where(m, self.sim.default_joint_q, self.sim.target_q)
        # Bring body poses (camera, BVH) up to date for the reset worlds before the next render.
        newton.eval_fk(self.sim.model, self.sim.state_0.joint_q, self.sim.state_0.joint_qd, self.sim.state_0,
                       mask=self._fk_mask)

    def _run_reset_events(self, mask: torch.Tensor) -> None:
        """The reset events for the envs in ``mask``, then one solver notification if they changed shapes."""
        for event in self._reset_events:
            event.func(self, mask, **event.params)
        if self.shapes_changed:
            self.sim.notify_shapes()
            self.shapes_changed = False

    def _reset_tail(self, mask: torch.Tensor) -> None:
        """The episode's bookkeeping of the envs in ``mask`` starts anew (sums, counters, last action, histories)."""
        m = mask[:, None]
        zero = torch.zeros_like(self.episode_return)
        self.episode_length_buf = torch.where(mask, torch.zeros_like(self.episode_length_buf), self.episode_length_buf)
        self.episode_return = torch.where(mask, zero, self.episode_return)
        for name in self.episode_sums:
            self.episode_sums[name] = torch.where(mask, zero, self.episode_sums[name])
        self.collisions = torch.where(mask, zero, self.collisions)
        self.collisions_force = torch.where(mask, zero, self.collisions_force)
        self.heading_sum = torch.where(mask, zero, self.heading_sum)
        self.solver_limit_steps = torch.where(mask, zero, self.solver_limit_steps)
        self.contact_steps = torch.where(mask, torch.zeros_like(self.contact_steps), self.contact_steps)
        self.actions = torch.where(m, torch.zeros_like(self.actions), self.actions)
        self.observation_manager.reset(mask)

    def uniform(self, lo_hi: tuple[float, float], *shape: int) -> torch.Tensor:
        """Uniform samples in ``[lo, hi)`` of the given shape from the env's generator."""
        lo, hi = lo_hi
        return lo + (hi - lo) * torch.rand(*shape, device=self.device, generator=self.gen)

    # ------------------------------------------------------------------------------------------
    def _compute_observations(self) -> TensorDict:
        """The observation groups of this control step (:class:`~loco_warp.observations.ObservationManager`)."""
        return self.observation_manager.compute()

    def close(self) -> None:
        pass
