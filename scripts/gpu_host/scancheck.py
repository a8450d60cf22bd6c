"""CUDA scan kernels against the float64 reference, without pytest (the GPU host has none):
the checks of tests/test_models.py::test_cuda_warp_scan_matches_reference, every impl x shape x fast_math.
Run from the repository root with it on PYTHONPATH (scripts/gpu_host/env.sh sets it; the check imports
tests/test_models.py): python scripts/gpu_host/scancheck.py [IMPL ...] (default: every CUDA_SCANS entry); exit
status 1 when any check fails or an IMPL is unknown."""

import sys
import types

try:
    import pytest  # noqa: F401
except ImportError:  # the test module only needs pytest's decorators at import time
    stub = types.ModuleType("pytest")
    stub.mark = types.SimpleNamespace(parametrize=lambda *a, **k: (lambda f: f), skipif=lambda *a, **k: (lambda f: f))
    stub.fixture = lambda *a, **k: (a[0] if a and callable(a[0]) else (lambda f: f))
    sys.modules["pytest"] = stub

import torch

from loco_warp.models.scan import set_fast_math
from tests.test_models import CUDA_SCANS, _check_cuda_scan

torch.backends.cuda.matmul.allow_tf32 = False
impls = sys.argv[1:] or CUDA_SCANS
unknown = [i for i in impls if i not in CUDA_SCANS]
if unknown:
    sys.exit(f"scancheck: unknown impl {', '.join(unknown)}; known: {', '.join(CUDA_SCANS)}")
failed = 0
for fast_math in (False, True):
    set_fast_math(fast_math)
    for impl in impls:
        for shape in ((5, 130, 64), (3, 1560, 256), (2, 65, 256)):
            try:
                _check_cuda_scan(impl, shape)
                verdict = "PASS"
            except AssertionError as e:
                verdict, failed = f"FAIL {e}", failed + 1
            print(f"scancheck fast_math={fast_math} impl={impl} shape={shape}: {verdict}", flush=True)
set_fast_math(False)
print(f"scancheck: {failed} failed")
sys.exit(1 if failed else 0)
