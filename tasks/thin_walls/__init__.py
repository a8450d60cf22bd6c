"""Thin walls and poles a few cm thick, of random yaw, in an open 3 m lane on flat ground (50 Hz control); the
project's main task before the paper's layout (``thin_obstacle``) took the name, kept so its banks play as before."""

from loco_warp import register_task

from .config import make_env_cfg

register_task(
    "thin_walls",
    make_env_cfg=make_env_cfg,
    description="thin walls/poles of random yaw in an open lane on flat ground, density curriculum, 50 Hz",
)
