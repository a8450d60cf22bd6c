"""Task folders. Importing this package imports every sub-package, and each one registers itself with
:func:`loco_warp.register_task`. Adding a task = adding a folder here (see docs/adding_a_task.md)."""

import importlib
import pkgutil


def discover() -> None:
    """Import every task sub-package on ``__path__`` (idempotent; picks up folders added later)."""
    for m in pkgutil.iter_modules(__path__):
        if m.ispkg and not m.name.startswith("_"):
            importlib.import_module(f"{__name__}.{m.name}")


discover()
