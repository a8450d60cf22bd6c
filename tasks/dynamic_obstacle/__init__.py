"""Dynamic obstacles: thin obstacles that move in random directions during the episode."""

from loco_warp import register_task

from .config import make_env_cfg

register_task("dynamic_obstacle", make_env_cfg=make_env_cfg,
              description="thin obstacles moving at 0.2-1.0 m/s, bouncing inside the course")
