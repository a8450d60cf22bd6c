"""Robot definitions: one ``<name>.xml`` (MJCF) + ``<name>.py`` (``ROBOT: RobotCfg``) pair per robot."""

from __future__ import annotations

import importlib
import pkgutil

from loco_warp.robot import RobotCfg


def list_robots() -> list[str]:
    """Names of the robots shipped in this package."""
    return sorted(m.name for m in pkgutil.iter_modules(__path__) if not m.name.startswith("_"))


def get_robot(name: str) -> RobotCfg:
    """Return the :class:`RobotCfg` of robot ``name`` (a fresh copy; edit it freely)."""
    if name not in list_robots():
        raise KeyError(f"unknown robot '{name}'; available: {', '.join(list_robots())}")
    module = importlib.import_module(f"{__name__}.{name}")
    return module.make_robot_cfg()
