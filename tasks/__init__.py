"""Task folders. Importing this package imports every sub-package, and each one registers itself with
:func:`loco_warp.register_task`. Adding a task = adding a folder here (see docs/adding_a_task.md)."""

import importlib
import pkgutil

for _m in pkgutil.iter_modules(__path__):
    if _m.ispkg and not _m.name.startswith("_"):
        importlib.import_module(f"{__name__}.{_m.name}")
