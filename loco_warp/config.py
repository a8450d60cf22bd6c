"""Environment configuration: plain ``kw_only`` dataclasses, one docstring per field.

Tasks build an :class:`EnvCfg` with a factory function (``tasks/<name>/config.py``); the CLI overrides
fields; the resolved config is saved next to every run (:func:`to_dict`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any


@dataclass(kw_only=True)
class SimCfg:
    """Physics: SolverMuJoCo (mujoco_warp) with MuJoCo contacts."""

    dt: float = 0.005
    """Physics step [s] (at most obstacles.contact_timeconst / 2)."""
    substeps: int = 4
    """Physics steps per control step (control at 1 / (dt * substeps) = 50 Hz)."""
    iterations: int = 10
    """Newton-solver iterations of MuJoCo."""
    ls_iterations: int = 10
    """Line-search iterations of MuJoCo."""
    nconmax: int = 100
    """Contact capacity per world (overflow is detected and resets the world)."""
    njmax: int = 200
    """Constraint-row capacity per world."""
    use_graph: bool = True
    """Capture the substep loop in a Warp graph (CUDA graph on GPU, Warp CPU graph on CPU)."""
    graph_notify: bool = True
    """Replay the solver's model-change notifications (the resets' domain randomization) from captured graphs
    instead of launching their kernels (a set_const over all worlds) one by one from Python; same constants,
    less launch overhead (docs/design.md#captured-model-change-notifications). Needs ``use_graph``."""


@dataclass(kw_only=True)
class CameraCfg:
    """Egocentric depth camera rendered by Newton's ray-traced ``SensorCamera``."""

    enabled: bool = True
    """Render depth; when False the depth group is all max-range (for physics-only benchmarks)."""
    width: int = 64
    """Image width [px]."""
    height: int = 64
    """Image height [px]."""
    max_range: float = 3.0
    """Depth is clipped to ``[min_range, max_range]`` and encoded into [0, 1] (``encoding``); rays that hit nothing
    read max range [m]."""
    min_range: float = 0.0
    """Depth below this reads this [m] (the reference camera's near clip, 0.3 m)."""
    encoding: str = "linear"
    """Depth to observation: "linear", ``d / max_range``; "log_sqrt", the reference code's
    ``sqrt(log(d + 1))`` rescaled so that ``min_range`` reads 0 and ``max_range`` 1 (finer steps near the robot)."""
    pos: tuple[float, float, float] | None = None
    """Camera position in the base frame [m]; None: the robot's ``RobotCfg.camera_pos``."""
    pitch_deg: float | None = None
    """Downward pitch of the camera [deg]; None: the robot's ``RobotCfg.camera_pitch_deg``."""
    vfov_deg: float | None = None
    """Vertical field of view [deg]; None: the robot's ``RobotCfg.camera_vfov_deg``."""
    hfov_deg: float | None = None
    """Horizontal field of view [deg]; None: as wide as square pixels make it (``vfov_deg`` on a square image).
    The reference's 64 x 64 image has 60 deg vertically and an aspect of 1.6 in its projection, 85.5 deg across."""
    stack: int = 4
    """Number of most recent frames stacked along the channel axis."""
    salt_min: int = 3
    """Minimum number of pixels per frame set to max range (the paper's perturbation)."""
    salt_max: int = 30
    """Maximum number of pixels per frame set to max range (inclusive)."""
    render_order: str = "tiled"
    """How the renderer's threads walk the pixels: "tiled" (16 x 8 pixel tiles of one view), "view" (neighbouring
    pixels of one view, whose rays cross the same boxes) or "pixel" (Newton's default: a warp of 32 threads traces
    one pixel of 32 views, i.e. 32 worlds' boxes). The same rays and depths in any order; "tiled" because it renders
    fastest on an H100 (docs/benchmarking.md#the-depth-render)."""
    ray_range: float | None = None
    """Longest ray traced [m]. None: the shortest that still sees every forward depth up to ``max_range`` (max range
    over the smallest forward cosine of the pixel rays); the observation is the same as with an unbounded ray, since
    depth beyond ``max_range`` reads ``max_range`` (docs/benchmarking.md#the-depth-render)."""


@dataclass(kw_only=True)
class DomainRandCfg:
    """Per-env physical randomization sampled at every reset (ranges of the paper)."""

    enabled: bool = True
    """Sample the ranges below at reset; when False every env uses the nominal values."""
    kp: tuple[float, float] = (40.0, 90.0)
    """PD stiffness Kp [N*m/rad]."""
    kd: tuple[float, float] = (0.4, 0.8)
    """PD damping Kd [N*m*s/rad]."""
    inertia_scale: tuple[float, float] = (0.5, 1.5)
    """Multiplier of every link's rotational inertia."""
    friction: tuple[float, float] = (0.5, 1.25)
    """Lateral friction coefficient of the robot's geoms (ground and obstacles use the range's lower end,
    and MuJoCo combines frictions with max(), so this is the effective foot-ground friction)."""
    mass_scale: tuple[float, float] = (0.8, 1.2)
    """Multiplier of every link's mass."""
    motor_friction: tuple[float, float] = (0.0, 0.05)
    """Viscous motor friction, added to the drive damping [N*m*s/rad]."""
    motor_strength: tuple[float, float] = (0.8, 1.2)
    """Multiplier of the drive gains and of the torque limit."""
    latency: tuple[float, float] = (0.0, 0.04)
    """Sensor latency of proprioception and depth, quantized to whole control steps [s]."""
    inertial_interval: int = 1
    """Fewest control steps between two redraws of link mass and inertia [steps]; 1 (default) = at every reset.
    Changing them makes the solver recompute its mass-dependent constants for every world (MuJoCo's set_const),
    so with K > 1 at most one step in K redraws them, for the envs that reset on it, and envs that reset on
    other steps keep the draw of their previous episode (every episode still runs with fixed, randomly drawn
    values). A speed lever, not the default (docs/design.md#mass-and-inertia-redraws)."""


@dataclass(kw_only=True)
class ObstacleCfg:
    """K static thin cuboids per world, re-laid at every reset (and moved each step if ``speed`` > 0)."""

    num_obstacles: int = 0
    """Obstacle slots per world (same in every world; unused slots are parked underground)."""
    x_range: tuple[float, float] = (1.5, 22.0)
    """Range of obstacle centers along +x, relative to the env origin [m]."""
    y_range: tuple[float, float] = (-1.5, 1.5)
    """Range of obstacle centers along y, relative to the env origin [m]."""
    thickness: tuple[float, float] = (0.03, 0.08)
    """Full thickness of walls / diameter of poles [m]."""
    wall_length: tuple[float, float] = (0.3, 1.0)
    """Full length of walls (poles are thickness x thickness) [m]."""
    height: tuple[float, float] = (0.4, 1.0)
    """Full height [m]."""
    pole_fraction: float = 0.5
    """Fraction of slots that are poles (square cross-section) instead of walls."""
    yaw_range: float = 3.14159
    """Walls get a yaw in [-yaw_range, yaw_range] [rad]."""
    density: tuple[float, float] = (0.25, 1.0)
    """Fraction of active slots at the start and at the end of the density curriculum."""
    density_ramp_iterations: int = 1000
    """Learning iterations over which density ramps linearly from density[0] to density[1]."""
    speed: tuple[float, float] = (0.0, 0.0)
    """Obstacle speed range, per env [m/s]; > 0 makes obstacles move during the episode."""
    clear_radius: float = 1.0
    """No obstacle center closer than this to the spawn point (xy) when obstacles are laid out [m]; a sampled
    center inside the circle is moved along +x onto it. Moving obstacles may enter it later."""
    contact_timeconst: float = 0.01
    """MuJoCo solref time constant of robot-obstacle contacts [s]; must be >= 2 * sim.dt (MuJoCo's floor).
    0.01 = 2 * dt, the stiffest MuJoCo allows: thin obstacles stay solid where MuJoCo's default 0.02 lets the
    robot pass through (docs/design.md#obstacle-contacts; tests/test_physics.py asserts it)."""
    friction: float = 1.0
    """Friction coefficient of robot-obstacle contacts (the obstacle's geom priority makes it win over the robot's
    randomized friction): 1.0, the robot's nominal friction; at 0.5 a robot pressed into a thin wall slides and
    bounces off instead of staying against it (docs/design.md#newton-19)."""
    contact_dampratio: float = 1.0
    """MuJoCo solref damping ratio of robot-obstacle contacts."""
    contact_solimp: tuple[float, float, float, float, float] = (0.9, 0.99, 0.001, 0.5, 2.0)
    """MuJoCo solimp (dmin, dmax, width [m], midpoint, power) of robot-obstacle contacts; dmax 0.99 (MuJoCo's
    default 0.95) keeps a held push from pressing in (docs/design.md#solid-obstacles)."""
    contact_margin: float = 0.01
    """MuJoCo geom margin of the obstacles [m]: robot-obstacle contacts act from this distance out, so the robot
    stops that far from the surface and a push held at 4 m/s stays < 1 cm in (docs/design.md#solid-obstacles).
    > 0 moves box-box pairs (the robot's boxes against obstacles) off MuJoCo's native CCD, which drops margins."""


@dataclass(kw_only=True)
class TerrainCfg:
    """Ground: a plane, or one shared heightfield whose tiles give envs different ground."""

    generator: Callable[..., Any] | None = None
    """``fn(cfg, rng, shape=(ny, nx), difficulty=d) -> heights [ny, nx]`` [m] of ONE tile, or None for a flat
    plane. Tile row r gets ``difficulty = r / (num_rows - 1)``; ``rng`` is a seeded ``numpy.random.Generator``."""
    params: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments of ``generator``."""
    num_rows: int = 10
    """Tile rows along y (difficulty levels)."""
    num_cols: int = 2
    """Tile columns along x (variants of each difficulty)."""
    tile_length: float = 34.0
    """Tile extent along +x, the walking direction (an episode at 1.6 m/s covers ~32 m) [m]."""
    tile_width: float = 3.0
    """Tile extent along y [m]."""
    cell_size: float = 0.05
    """Heightfield resolution [m]."""
    max_height: float = 0.05
    """Maximum height of the roughest tile [m]."""
    seed: int = 0
    """Seed of the terrain generator (terrain is deterministic per seed)."""
    curriculum: bool = True
    """Promote envs that walk far to harder rows, demote those that do not (legged_gym's rule)."""
    init_max_row: int = 0
    """Highest tile row an env may start on when the curriculum is on."""


@dataclass(kw_only=True)
class RewardTerm:
    """One weighted reward term: ``weight * func(env, **params)`` per env and control step."""

    func: Callable[..., Any]
    """``func(env, **params) -> [N]`` tensor."""
    weight: float
    """Scale of the term."""
    params: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments of ``func``."""


@dataclass(kw_only=True)
class TerminationTerm:
    """One named episode end: ``func(env, **params) -> bool [N]``, evaluated for every env after each control step."""

    func: Callable[..., Any]
    """``func(env, **params) -> [N]`` bool tensor: True where the episode ends."""
    params: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments of ``func``."""
    time_out: bool = False
    """True: a time limit -- the episode is truncated and reported in ``extras["time_outs"]`` (PPO bootstraps the
    value of its last state); False: a failure (terminated, no bootstrap)."""


@dataclass(kw_only=True)
class EventTerm:
    """One named event: ``func(env, env_mask, **params)`` for the envs in ``env_mask`` ``[N]`` (bool). A "reset"
    event runs at every reset, for the envs being reset, after the robot was placed at its spawn pose; an
    "interval" event runs every ``interval_steps`` control steps for all envs, after the physics step (mjlab's
    ``EventTermCfg(mode="interval")``, counted in steps)."""

    func: Callable[..., Any]
    """``func(env, env_mask, **params) -> None``; must leave the envs outside ``env_mask`` untouched."""
    params: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments of ``func``."""
    mode: str = "reset"
    """When it runs: "reset" or "interval"."""
    interval_steps: int = 1
    """Control steps between two runs of an "interval" event (1: every step)."""


@dataclass(kw_only=True)
class CurriculumTerm:
    """One named curriculum: ``func(env, env_mask, **params)`` at every reset, for the envs in ``env_mask`` ``[N]``
    (bool), before they are placed and their events run (mjlab's ``CurriculumTermCfg``). It moves the env's
    difficulty state (e.g. ``env.obstacle_density``, ``env.tile_row``) from the finished episodes' outcome or the
    learning iteration (``env.learning_iteration``)."""

    func: Callable[..., Any]
    """``func(env, env_mask, **params) -> None``; must leave the per-env state of envs outside ``env_mask``
    untouched."""
    params: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments of ``func``."""


@dataclass(kw_only=True)
class ObservationTerm:
    """One named observation term: ``func(env, **params)`` per env and control step, then, in this order, its
    non-finite values replaced, its noise, clip and scale (mjlab's ``ObservationTermCfg``). The terms of a group
    are concatenated along the last axis into the group's frame (:class:`ObservationGroup`)."""

    func: Callable[..., Any]
    """``func(env, **params) -> [N, D]`` float tensor (an image term: ``[N, H, W]``), batched over envs, no host
    synchronisation; it may return a view of the env's state (the env copies it)."""
    params: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments of ``func``."""
    noise: Callable[..., Any] | None = None
    """``noise(env, x, **noise_params) -> [N, ...]``, a new tensor of ``x``'s shape: the term's sensor noise,
    drawn from the env's generator (``loco_warp.observations.uniform_noise``, ``salt_noise``); None: none."""
    noise_params: dict[str, Any] = field(default_factory=dict)
    """Extra keyword arguments of ``noise``."""
    clip: tuple[float, float] | None = None
    """``(lo, hi)``: the noisy value is clamped to this range (in the term's units); None: not clamped."""
    scale: float | None = None
    """Factor applied last (after the clip); None: 1, no multiplication."""
    nan_to_zero: bool = True
    """Non-finite values (NaN, +-Inf) of ``func``'s output read 0; False for a term that returns finite values
    itself (the depth image reads max range where a ray hit nothing or the reading is invalid)."""
    latency: bool = True
    """The term is sensed: the sensor latency of its group delays it (:attr:`ObservationGroup.latency`); False for
    what the policy knows without a sensor, e.g. its own last action."""


@dataclass(kw_only=True)
class ObservationGroup:
    """One observation group, one key of the env's observation ``TensorDict`` (``proprio``, ``depth``; rsl-rl's
    ``obs_groups`` name the keys the actor and the critic read). Per control step its terms, in order, are
    concatenated along the last axis into one frame; the group is the last ``history_length`` frames, newest
    first, each term read ``env.delay`` control steps late where latency applies. In the first observation of an
    episode every frame of the history is that observation's frame (mjlab's ``ObservationGroupCfg``)."""

    terms: dict[str, ObservationTerm]
    """The group's terms by name, in concatenation order."""
    history_length: int = 1
    """Frames in the group (1: the current one only)."""
    flatten_history: bool = True
    """True: ``[N, history_length * D]``, the frames one after the other, newest first (``proprio``); False:
    ``[N, history_length, ...]``, the frames along a new axis 1 (``depth [N, 4, 64, 64]``)."""
    latency: bool = True
    """The env's per-env sensor latency (``env.delay [N]`` whole control steps, drawn at reset from
    ``DomainRandCfg.latency``) delays the group's terms with ``ObservationTerm.latency``; False: the group is read
    without delay (e.g. privileged observations of a critic)."""


@dataclass(kw_only=True)
class TerminationCfg:
    """Episode ends: the default termination terms (``loco_warp.mdp.default_terminations``: ``fall`` and ``stuck``
    terminate, ``time_out`` truncates) take the thresholds below; ``terms`` adds, replaces or removes terms."""

    min_base_height: float = 0.14
    """Fall when the base is lower than this above the ground [m]."""
    max_tilt: float = 1.0
    """Fall when the angle between the base z axis and world up exceeds this [rad]."""
    trunk_contact_force: float = 1.0
    """Fall when the trunk touches the ground with more than this force [N]."""
    stuck_steps: int = 50
    """Unrecoverable collision: obstacle contact for this many consecutive control steps while the base moved
    less than ``stuck_distance`` meanwhile."""
    stuck_distance: float = 0.1
    """Forward progress below which a robot in continuous obstacle contact counts as stuck [m]."""
    collision_force: float = 1.0
    """Robot-obstacle contact force that counts as a collision [N]."""
    terms: dict[str, TerminationTerm | None] = field(default_factory=dict)
    """The task's termination terms, added to the defaults (a term of the same name replaces the default's, None
    removes it). Each term's episode ends are logged as ``Episode/term_<name>`` and flagged in
    ``extras["episodes"][<name>]``."""


@dataclass(kw_only=True)
class FaultCfg:
    """Fault injection for robustness tests (:mod:`loco_warp.faults`); all off by default.

    Each control step, every env independently (Bernoulli, drawn from the env's seeded generator) gets each
    enabled fault with its probability. Faults are written after the physics step, so they take the paths real
    faults take: a poisoned joint state or a forced overflow makes the env "bad" (reward 0, reset, counted in
    ``nan_resets`` / ``env.nan_resets_total``). Batched, no host synchronisation.
    """

    state_fraction: float = 0.0
    """Probability per env and control step that one random coordinate of the joint state (``joint_q [N, 19]``
    or ``joint_qd [N, 18]``) is overwritten with a value of ``kind``; the env is detected as bad and reset."""
    depth_fraction: float = 0.0
    """Probability per env and control step that ``depth_pixels`` random pixels of the rendered depth image are
    overwritten with a value of ``kind``. A depth fault is a sensor fault, the physics is intact: the env is not
    reset; invalid pixels (NaN, +-Inf) read max range, as no-hit pixels do, and frames holding any are counted
    in ``env.depth_faults_total``; finite values (kind "huge") are clipped to max range like any far reading
    and are not counted. Nothing of a depth fault reaches an observation as NaN/Inf."""
    overflow_fraction: float = 0.0
    """Probability per env and control step that the solver's contact-overflow flag (``sim.overflow [N]``) is
    forced on; the env is reset as bad (as on a real nconmax/njmax overflow). 1.0 forces it for every env."""
    overflow_envs: tuple[int, ...] = ()
    """Env ids whose overflow flag is forced on at every control step (in addition to ``overflow_fraction``)."""
    kind: str = "mixed"
    """Poison value: "nan", "inf" (random sign), "huge" (+-``huge_value``) or "mixed" (one of the three per env
    and step, uniformly)."""
    huge_value: float = 1e8
    """Magnitude of "huge" values; the env detects joint states above 1e4 (positions) / 1e3 (velocities), so
    smaller values inject a perturbation, not a detected fault."""
    depth_pixels: int = 64
    """Pixels overwritten per depth fault (random, possibly repeated)."""


@dataclass(kw_only=True)
class ActionCfg:
    """What the policy's outputs drive (``loco_warp.actions``)."""

    space: str = "joint"
    """"joint": one output per joint, an offset from the stance (``RobotCfg.action_scale``); "mirrored": the
    reference code's 6 outputs, absolute (hip, thigh, calf) targets of the front legs copied to the diagonal rear
    legs (a trot)."""
    center: tuple[float, float, float] = (0.0, 0.9, -1.8)
    """"mirrored": (hip, thigh, calf) target at output 0 [rad] (the reference's A1 values)."""
    half_range: tuple[float, float, float] = (0.05, 0.5, 0.5)
    """"mirrored": (hip, thigh, calf) target change at output +-1 [rad] (the reference's)."""


@dataclass(kw_only=True)
class EnvCfg:
    """Everything that defines a vectorized locomotion environment."""

    task: str = ""
    """Registry name of the task that built this config."""
    robot: str = "a1"
    """Robot name in the ``robots`` package."""
    num_envs: int = 64
    """Number of parallel worlds."""
    device: str | None = None
    """Warp/torch device ("cuda", "cuda:1", "cpu"); None picks cuda when available."""
    seed: int = 0
    """Seed for resets, randomization and noise."""
    episode_length: int = 999
    """Control steps before a time-out (the control period is ``sim.dt * sim.substeps``)."""
    sim: SimCfg = field(default_factory=SimCfg)
    """Physics settings."""
    actions: ActionCfg = field(default_factory=ActionCfg)
    """Action space."""
    camera: CameraCfg = field(default_factory=CameraCfg)
    """Depth camera."""
    domain_rand: DomainRandCfg = field(default_factory=DomainRandCfg)
    """Domain randomization."""
    obstacles: ObstacleCfg = field(default_factory=ObstacleCfg)
    """Per-world obstacles."""
    terrain: TerrainCfg = field(default_factory=TerrainCfg)
    """Ground."""
    reward_preset: str = "learnable"
    """Named reward (``loco_warp.mdp.REWARD_PRESETS``): "learnable" (default), "paper_literal",
    "locotransformer" or "none"; see loco_warp/mdp.py for the terms and why the default is not the literal one."""
    rewards: dict[str, RewardTerm] = field(default_factory=dict)
    """The task's reward terms, added to the preset's (a term of the same name replaces the preset's). Each term
    is logged per episode as ``Episode/rew_<name>``."""
    reward_weights: dict[str, float] = field(default_factory=dict)
    """Weights replacing those of the resolved terms by name, e.g. ``--set "env.reward_weights={'energy': -1e-3}"``
    (an unknown name is an error)."""
    terminations: TerminationCfg = field(default_factory=TerminationCfg)
    """Fall / collision / time-out rules and the task's termination terms."""
    events: dict[str, EventTerm | None] = field(default_factory=dict)
    """The task's events, run after the defaults (``loco_warp.mdp.default_events``: the reset events ``obstacles``,
    then ``domain_rand``, and the interval event ``moving_obstacles``); a term of the same name replaces the
    default's in its place, None removes it."""
    curricula: dict[str, CurriculumTerm | None] = field(default_factory=dict)
    """The task's curricula, run after the defaults (``loco_warp.mdp.default_curricula``: ``obstacle_density``,
    then ``terrain_levels``); a term of the same name replaces the default's in its place, None removes it."""
    steps_per_iteration: int = 24
    """Control steps per learning iteration (set by the runner; drives the curricula)."""
    proprio: str = "base"
    """Proprioceptive set, the terms of the default ``proprio`` group, 31 values per frame x 3 frames
    (``loco_warp.observations.PROPRIO_SETS``, layouts ``PROPRIO_LAYOUTS``): "base" (base quaternion, base angular
    velocity, joint angles, last action) or "paper" (the LocoMamba paper's 93-D from the reference code's sensors:
    roll, pitch, their rates, joint angles, last action, base displacement; no yaw)."""
    observations: dict[str, ObservationGroup | None] = field(default_factory=dict)
    """The task's observation groups, applied to the defaults (``loco_warp.observations.default_observations``:
    ``proprio`` of the set ``proprio``, then ``depth`` from ``camera``): a new name is added after them, a known
    one replaced in its place, None removes it."""
    observation_terms: dict[str, dict[str, ObservationTerm | None]] = field(default_factory=dict)
    """Per group name, the task's terms, applied after ``observations``: a new name is appended to the group's
    terms, a known one replaced in its place, None removes it (an unknown group is an error)."""
    spawn_xy_range: float = 0.0
    """The robot spawns at the env origin shifted by U(-r, r) in x and in y [m] (the reference code's 1 m);
    distances are measured from the spawn point, obstacle layouts from the origin."""
    spawn_footprint: float = 0.3
    """Half extent of the square around the spawn point [m] whose highest ground the base spawns above (plus the
    robot's ``init_base_height``): on rough ground no foot or leg starts inside a block higher than the one under
    the spawn point (docs/design.md#spawning-on-rough-ground). 0: the ground under the spawn point."""
    spawn_yaw_range: float = 0.1
    """Initial yaw in [-range, range] [rad]."""
    init_joint_noise: float = 0.05
    """Uniform noise added to the initial joint positions [rad]."""
    sync_free_resets: bool | None = None
    """True: the reset path (episode log, resets of the done envs: masked, a no-op for the others) runs at every
    step, so the step never asks the host whether an episode ended; False: only at steps that end one, after that
    one host sync. None: True off the CPU (a sync stalls the GPU's queue; at 1024 envs every step ends an episode
    anyway), False on the CPU (asking is free there) unless ``cuda_graph_step``; evaluation and play set False
    (they read the episode ends on the host at every step anyway). docs/benchmarking.md#a-step-without-a-host-sync"""
    cuda_graph_step: bool | None = None
    """Replay the step's device work from CUDA graphs (:mod:`loco_warp.step_graph`: the phases without host-side
    decisions captured once, the events and curricula run as Python between them); needs the sync-free step. None:
    on for a CUDA device whose step is sync-free (training; evaluation and play step synced, without it), off on
    the CPU, where True runs the same phases eagerly through the same buffers, with nothing to gain. On because
    it takes the env step from 11.4 to 7.5 ms at 1024 envs (docs/benchmarking.md#the-env-step-as-cuda-graphs)."""
    compile_step: bool = False
    """``torch.compile`` the step's graphed phases (:attr:`~loco_warp.env.LocoEnv.STEP_PHASES`: outcome and episode
    log, the done envs' state, their bookkeeping and the observations) before they run or are captured: Inductor
    fuses their small torch ops into fewer kernels; Warp's launches (physics, render, resets) run eagerly between
    the compiled pieces. Same results to float rounding (the order of fused additions); static shapes (an env of
    another size recompiles). Off: its first step compiles for about a minute on a GPU, a quarter of a five-minute
    training, for a few percent of the iteration (docs/benchmarking.md#the-steps-torch-work-compiled)."""
    faults: FaultCfg = field(default_factory=FaultCfg)
    """Fault injection for robustness tests (off by default)."""


def to_dict(obj: Any) -> Any:
    """JSON-friendly view of a (nested) config; callables become ``module:qualname`` strings."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_dict(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if callable(obj):
        return f"{getattr(obj, '__module__', '?')}:{getattr(obj, '__qualname__', repr(obj))}"
    return obj
