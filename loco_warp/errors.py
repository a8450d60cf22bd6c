"""The two errors a command ends with: bad input (:class:`UserError`) and a training that had to stop
(:class:`TrainingError`). :func:`loco_warp.cli.run_main` prints either as one line and exits with its code."""

from __future__ import annotations


class UserError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""


class TrainingError(Exception):
    """Training had to stop (non-finite policy, out of GPU memory): printed as one line, exit code 3. The
    checkpoints written so far are left as they were."""
