"""Rugged terrain: uneven, discontinuous ground up to 5 cm high that asks for foothold placement."""

from loco_warp import register_task

from .config import make_env_cfg

register_task("rugged", make_env_cfg=make_env_cfg,
              description="blocky heightfield <= 5 cm, terrain-difficulty curriculum")
