"""The paper's Thin Obstacle on rugged ground (its Fig. 3b): thin_obstacle's boxes and fences on 0-10 cm blocks."""

from loco_warp import register_task
from tasks.thin_obstacle.config import make_train_cfg

from .config import make_env_cfg

register_task("thin_obstacle_rugged", make_env_cfg=make_env_cfg, make_train_cfg=make_train_cfg,
              description="thin_obstacle's boxes between fences on 0-10 cm blocks of ~0.24 m, 40 ms control")
