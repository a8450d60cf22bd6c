"""Thin obstacles on rugged ground (the paper's Fig. 3b)."""

from loco_warp import register_task

from .config import make_env_cfg

register_task("thin_obstacle_rugged", make_env_cfg=make_env_cfg,
              description="thin walls/poles on the rugged heightfield")
