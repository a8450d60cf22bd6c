"""Moving Obstacle, the paper's dynamic task as the public LocoTransformer code lays it out: thin_obstacle's 50
boxes between the fences, moving at ~0.4 m/s, each turning or taking a new direction every 150 steps."""

from loco_warp import register_task
from tasks.thin_obstacle.config import make_train_cfg

from .config import make_env_cfg

register_task("dynamic_obstacle", make_env_cfg=make_env_cfg, make_train_cfg=make_train_cfg,
              description="thin_obstacle's boxes moving at 0.38-0.48 m/s, a new direction every 150 steps")
