"""Thin obstacles (walls and poles a few cm thick) on flat ground; the paper's main task."""

from loco_warp import register_task

from .config import make_env_cfg

register_task(
    "thin_obstacle",
    make_env_cfg=make_env_cfg,
    description="thin walls/poles ahead on flat ground, density curriculum",
)
