"""loco_warp: massively parallel vision-driven quadruped locomotion on Newton/Warp, trained with rsl-rl."""

from .config import (
    CameraCfg,
    CurriculumTerm,
    DomainRandCfg,
    EnvCfg,
    EventTerm,
    ObservationGroup,
    ObservationTerm,
    ObstacleCfg,
    RewardTerm,
    SimCfg,
    TerminationCfg,
    TerminationTerm,
    TerrainCfg,
)
from .registry import get_task, list_tasks, register_task

__all__ = [
    "CameraCfg", "CurriculumTerm", "DomainRandCfg", "EnvCfg", "EventTerm", "ObservationGroup", "ObservationTerm",
    "ObstacleCfg", "RewardTerm", "SimCfg", "TerminationCfg", "TerminationTerm", "TerrainCfg", "get_task", "list_tasks",
    "register_task",
]
