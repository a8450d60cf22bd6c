"""The selective scan as a compiled C kernel for the CPU (``impl="cpu"``, what ``impl="auto"`` runs there).

:class:`CpuScan` has the contract of :class:`loco_warp.models.scan.ChunkedScan` (same inputs, outputs and
gradients; the states at chunk starts kept for the backward, which recomputes a chunk at a time) but runs each
trajectory's scan in one OpenMP thread with the ``[E, N]`` state in cache and the state loop vectorized, instead
of torch ops over ``[CHUNK, Bt, E, N]`` buffers. ``cpu_scan.c`` is compiled on first use with the system's C
compiler (``$CC``, else ``cc``; ``-O3 -march=native -ffast-math -fopenmp``) into
``$LOCO_WARP_CACHE`` (default ``~/.cache/loco_warp``), keyed by the source, the flags and the CPU model, and
loaded with ctypes (calls release the GIL). Without a compiler :func:`available` is False and ``auto`` keeps the
torch scan (one warning).

The source is compiled with ``-ffast-math`` (vectorized ``expf``/``log1pf``, reassociated reductions) but linked
without it: a ``-ffast-math`` link adds ``crtfastmath.o``, whose constructor switches on flush-to-zero and
denormals-are-zero in MXCSR when the library loads, i.e. for the whole process (torch and numpy then read
``1e-310`` as 0). The scan is float32 only; a float64 model runs the torch scans (``auto`` picks them)."""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import torch

_SRC = Path(__file__).with_name("cpu_scan.c")
_FLAGS = ["-O3", "-march=native", "-ffast-math", "-fopenmp", "-fPIC"]
"""Compile flags (``-c``) of ``cpu_scan.c``."""
_LINK_FLAGS = ["-shared", "-fopenmp"]
"""Link flags: no ``-ffast-math`` here (it would link ``crtfastmath.o``; see the module docstring)."""
_lib: ctypes.CDLL | None = None
_tried = False


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("model name", "flags")):
                return line
    except OSError:
        pass
    return platform.processor()


def _build() -> ctypes.CDLL:
    cc = os.environ.get("CC") or shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        raise RuntimeError("no C compiler (set $CC)")
    src = _SRC.read_bytes()
    key = hashlib.sha256(src + " ".join([cc, *_FLAGS, "|", *_LINK_FLAGS, _cpu_model(), platform.machine()])
                         .encode()).hexdigest()[:16]
    cache = Path(os.environ.get("LOCO_WARP_CACHE", Path.home() / ".cache" / "loco_warp"))
    so = cache / f"cpu_scan_{key}.so"
    if not so.exists():
        cache.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=cache) as tmp:  # build aside, then rename: no half-written library
            out, obj = Path(tmp) / so.name, Path(tmp) / "cpu_scan.o"
            for cmd in ([cc, *_FLAGS, "-c", str(_SRC), "-o", str(obj)],
                        [cc, *_LINK_FLAGS, str(obj), "-o", str(out), "-lm"]):
                res = subprocess.run(cmd, capture_output=True, text=True)
                if res.returncode != 0:
                    raise RuntimeError(f"{cc} failed: {res.stderr.strip()[-500:]}")
            os.replace(out, so)
    lib = ctypes.CDLL(str(so))
    i, p = ctypes.c_int, ctypes.c_void_p
    lib.scan_fwd.argtypes = [i] * 5 + [p] * 12 + [i]
    lib.scan_fwd.restype = ctypes.c_int
    lib.scan_bwd.argtypes = [i] * 5 + [p] * 17 + [i]
    lib.scan_bwd.restype = ctypes.c_int
    return lib


def available() -> bool:
    """Whether the compiled CPU scan can run here (compiled and loaded on the first call)."""
    global _lib, _tried
    if not _tried:
        _tried = True
        try:
            _lib = _build()
        except (OSError, RuntimeError) as e:
            warnings.warn(f"loco_warp: the compiled CPU scan is not available ({e}); using the torch scan",
                          stacklevel=2)
    return _lib is not None


def _ptr(t: torch.Tensor | None):
    return None if t is None else t.data_ptr()


def _f32(t: torch.Tensor) -> torch.Tensor:
    return t.detach().to(torch.float32).contiguous()


class CpuScan(torch.autograd.Function):
    """The scan on the CPU in C (see the module docstring); float32, any state width N."""

    @staticmethod
    def forward(ctx, u, dt, dt_bias, A, B, C, D, h0, keep=None, chunk: int = 16):
        if not available():
            raise RuntimeError("the compiled CPU scan is not available (no C compiler); use impl='chunked'")
        if u.dtype == torch.float64:
            raise ValueError("the compiled CPU scan computes in float32 only, got float64 inputs; use impl='chunked'")
        bt, L, e = u.shape
        n = A.shape[-1]
        xs = [_f32(x) for x in (u, dt, dt_bias, A, B, C, D, h0)]
        kp = None if keep is None else _f32(keep)
        f32 = torch.float32
        y, hL = torch.empty(bt, L, e, dtype=f32), torch.empty(bt, e, n, dtype=f32)
        need_grad = any(ctx.needs_input_grad[:8])
        ckpt = torch.empty(bt, (L + chunk - 1) // chunk, e, n, dtype=f32) if need_grad else None
        if _lib.scan_fwd(bt, L, e, n, chunk, *(_ptr(x) for x in xs), _ptr(kp), _ptr(y), _ptr(hL), _ptr(ckpt),
                         torch.get_num_threads()):
            raise MemoryError("the CPU scan's forward could not allocate its workspace")
        if need_grad:
            ctx.chunk, ctx.has_keep = chunk, kp is not None
            ctx.save_for_backward(*xs[:7], ckpt, *([kp] if kp is not None else []))
        return y.to(u.dtype), hL.to(u.dtype)

    @staticmethod
    def backward(ctx, gy, gh_last):
        u, dt, dt_bias, A, B, C, D, ckpt, *kp = ctx.saved_tensors
        kp = kp[0] if ctx.has_keep else None
        bt, L, e = u.shape
        n = A.shape[-1]
        gy = torch.zeros_like(u) if gy is None else _f32(gy)
        ghL = None if gh_last is None else _f32(gh_last)
        gu, gdt, gB, gC = torch.empty_like(u), torch.empty_like(dt), torch.empty_like(B), torch.empty_like(C)
        gA_part, gh0 = torch.empty(bt, e, n, dtype=torch.float32), torch.empty(bt, e, n, dtype=torch.float32)
        failed = _lib.scan_bwd(bt, L, e, n, ctx.chunk, *(_ptr(x) for x in (u, dt, dt_bias, A, B, C, D, kp, ckpt,
                                                                             gy, ghL, gu, gdt, gA_part, gB, gC, gh0)),
                               torch.get_num_threads())
        if failed:
            raise MemoryError("the CPU scan's backward could not allocate its workspace")
        gbias = gdt.sum((0, 1))
        gD = (gy * u).sum((0, 1))
        return gu, gdt, gbias, gA_part.sum(0), gB, gC, gD, gh0, None, None
