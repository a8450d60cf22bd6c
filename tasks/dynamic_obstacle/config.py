"""Config factories of the dynamic_obstacle task."""

from loco_warp.config import EnvCfg, ObstacleCfg


def make_env_cfg(play: bool = False) -> EnvCfg:
    """Flat ground, 16 thin obstacles per world moving in random directions; speed per env in [0.2, 1.0] m/s."""
    cfg = EnvCfg(
        task="dynamic_obstacle",
        obstacles=ObstacleCfg(
            num_obstacles=16, x_range=(1.5, 30.0), y_range=(-1.5, 1.5), density=(0.25, 1.0),
            density_ramp_iterations=1000, speed=(0.2, 1.0),
        ),
    )
    if play:
        cfg.obstacles.density = (1.0, 1.0)
    return cfg
