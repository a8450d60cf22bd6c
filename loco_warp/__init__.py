"""loco_warp: massively parallel vision-driven quadruped locomotion on Newton/Warp, trained with rsl-rl."""

from .config import CameraCfg, DomainRandCfg, EnvCfg, ObstacleCfg, RewardTerm, SimCfg, TerminationCfg, TerrainCfg
from .registry import get_task, list_tasks, register_task

__all__ = [
    "CameraCfg", "DomainRandCfg", "EnvCfg", "ObstacleCfg", "RewardTerm", "SimCfg", "TerminationCfg", "TerrainCfg",
    "get_task", "list_tasks", "register_task",
]
