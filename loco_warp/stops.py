"""How a training run stops other than by finishing: a signal (Ctrl-C, SIGTERM), its time budget spent and GPU
memory running out.

:class:`TrainingInterrupted` is what :meth:`loco_warp.loco_runner.LocoRunner.learn` raises after a signal,
:class:`StopAfterIteration` its internal unwinding, :class:`TimeBudgetReached` the unwinding after the iteration
that spent ``train.max_minutes`` (learn() then returns as at the last iteration), :func:`is_out_of_memory` the
test that turns an allocation failure into one line.
"""

from __future__ import annotations

import signal


def is_out_of_memory(e: BaseException) -> bool:
    """A GPU allocation failure from PyTorch, cuBLAS/cuDNN or Warp (a failed allocation or graph launch)."""
    import torch

    if isinstance(e, torch.cuda.OutOfMemoryError):
        return True
    if not isinstance(e, RuntimeError):
        return False
    text = str(e).lower()
    return ("out of memory" in text or "alloc_failed" in text
            or ("failed to allocate" in text and "cuda" in text))


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C (SIGINT) or SIGTERM stopped :meth:`~loco_warp.loco_runner.LocoRunner.learn`; the message is one
    line saying where (``checkpoint``: the final checkpoint written, or None; ``signum``: the signal that
    stopped it, the second one when a second abandoned the iteration). A KeyboardInterrupt, so callers that do
    not know it treat it as one; scripts/train.py prints it and exits with :attr:`exit_code` (130 for SIGINT,
    143 for SIGTERM)."""

    def __init__(self, message: str, checkpoint: str | None = None, signum: int = signal.SIGINT):
        super().__init__(message)
        self.checkpoint = checkpoint
        self.signum = signal.Signals(signum)

    @property
    def exit_code(self) -> int:
        """128 + the signal number, as a shell reports a process that the signal ended."""
        return 128 + int(self.signum)


class TimeBudgetReached(BaseException):
    """Raised after the log of the first iteration that ended ``max_minutes`` into training, once its checkpoint
    is written (``checkpoint``: its path, or None without a log folder); ``minutes``: the training time then."""

    def __init__(self, iteration: int, checkpoint: str | None, minutes: float):
        super().__init__(iteration, checkpoint, minutes)
        self.iteration, self.checkpoint, self.minutes = iteration, checkpoint, minutes


class StopAfterIteration(BaseException):
    """Raised by the interrupt check after the iteration that saw Ctrl-C or SIGTERM, once its checkpoint is
    written."""

    def __init__(self, iteration: int, checkpoint: str | None):
        super().__init__(iteration, checkpoint)
        self.iteration, self.checkpoint = iteration, checkpoint
