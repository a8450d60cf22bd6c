"""Config factory of thin_obstacle_rugged: the paper's Thin Obstacle on rugged ground: ``thin_obstacle``'s course
(50 boxes between two fences, 40 ms control, the paper's 93-D proprioception) on blocks 0-10 cm high and ~0.24 m
wide."""

from __future__ import annotations

import numpy as np

from loco_warp.config import EnvCfg, TerrainCfg
from loco_warp.terrain import rugged_blocks
from tasks.thin_obstacle.config import WALL_THICKNESS, WALL_X, WALL_Y
from tasks.thin_obstacle.config import make_env_cfg as make_thin_obstacle_cfg

BLOCK_SIZE = (0.2, 0.28)
"""Edge range of the ground's square blocks [m] (~0.24 m)."""
BLOCK_HEIGHT = 0.10
"""Highest block [m]: heights are uniform in [0, 0.10] m."""


def paper_blocks(cfg: TerrainCfg, rng: np.random.Generator, *, shape, difficulty: float) -> np.ndarray:
    """Every tile at full roughness: :func:`loco_warp.terrain.rugged_blocks` with ~0.24 m blocks, whatever the
    tile row (this task has no terrain curriculum)."""
    return rugged_blocks(cfg, rng, shape=shape, difficulty=1.0, block_size=BLOCK_SIZE)


def make_terrain_cfg() -> TerrainCfg:
    """4 x 1 tiles, each one corridor wide (between the fences' faces) and from 1 m behind the course origin to
    the fences' end; off the tiles (behind the spawn) the ground is the plane below them."""
    return TerrainCfg(generator=paper_blocks, max_height=BLOCK_HEIGHT, num_rows=4, num_cols=1,
                      tile_length=WALL_X[1] + 1.0, tile_width=2 * WALL_Y - WALL_THICKNESS, cell_size=0.04,
                      curriculum=False)


def make_env_cfg(play: bool = False) -> EnvCfg:
    cfg = make_thin_obstacle_cfg(play=play)
    cfg.task = "thin_obstacle_rugged"
    cfg.terrain = make_terrain_cfg()
    return cfg
