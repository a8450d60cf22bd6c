"""Config factories of the thin_walls task."""

from loco_warp.config import EnvCfg, ObstacleCfg


def make_env_cfg(play: bool = False) -> EnvCfg:
    """Flat ground, 24 thin obstacles per world along +x; density ramps from 25% to 100% of the slots."""
    cfg = EnvCfg(
        task="thin_walls",
        obstacles=ObstacleCfg(
            num_obstacles=24,
            x_range=(1.5, 30.0),
            y_range=(-1.5, 1.5),
            thickness=(0.03, 0.08),
            wall_length=(0.3, 1.0),
            height=(0.4, 1.0),
            density=(0.25, 1.0),
            density_ramp_iterations=1000,
        ),
    )
    if play:
        cfg.obstacles.density = (1.0, 1.0)  # evaluate at the full target density
    return cfg
