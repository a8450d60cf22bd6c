"""Thin Obstacle, the LocoMamba paper's main task as the public LocoTransformer code (vision4leg) lays it out: 50
boxes >= 1 m apart ahead on flat ground between two fences the robot cannot walk around, 40 ms control, 999-step
episodes, the paper's 93-D proprioception."""

from loco_warp import register_task

from .config import make_env_cfg, make_train_cfg

register_task(
    "thin_obstacle",
    make_env_cfg=make_env_cfg,
    make_train_cfg=make_train_cfg,
    description="the paper's Thin Obstacle: 50 boxes >= 1 m apart between fences, 40 ms control, full density",
)
