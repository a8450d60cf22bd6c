"""Config factories of thin_obstacle_rugged: the obstacles of thin_walls on the ground of rugged."""

from tasks.rugged.config import make_terrain_cfg
from tasks.thin_walls.config import make_env_cfg as make_thin_walls_cfg


def make_env_cfg(play: bool = False):
    cfg = make_thin_walls_cfg(play=play)
    cfg.task = "thin_obstacle_rugged"
    cfg.terrain = make_terrain_cfg()
    if play:
        cfg.terrain.curriculum = False
    return cfg
