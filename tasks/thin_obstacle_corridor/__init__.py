"""Thin-obstacle corridor: the obstacle layout of the public LocoTransformer code (vision4leg) -- 50 boxes ahead
on flat ground, >= 1 m apart, between two side walls the robot cannot walk around."""

from loco_warp import register_task

from .config import make_env_cfg

register_task(
    "thin_obstacle_corridor",
    make_env_cfg=make_env_cfg,
    description="50 boxes >= 1 m apart in a 5.9 m wide walled corridor (LocoTransformer layout), density curriculum",
)
