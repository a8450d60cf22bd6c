"""Config factories of the rugged task."""

from loco_warp.config import EnvCfg, TerrainCfg
from loco_warp.terrain import rugged_blocks


def make_terrain_cfg() -> TerrainCfg:
    """10 difficulty rows x 2 variants of 34 m x 3 m blocky tiles, highest point 5 cm."""
    return TerrainCfg(generator=rugged_blocks, max_height=0.05, num_rows=10, num_cols=2, tile_length=34.0,
                      tile_width=3.0, cell_size=0.05, curriculum=True, init_max_row=3)


def make_env_cfg(play: bool = False) -> EnvCfg:
    cfg = EnvCfg(task="rugged", terrain=make_terrain_cfg())
    if play:  # evaluate on every difficulty, without promotion/demotion
        cfg.terrain.curriculum = False
    return cfg
