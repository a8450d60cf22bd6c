"""Compile the Warp CUDA kernels of a training run ahead of time, on a machine without a GPU (NVRTC needs none),
into the Warp kernel cache, so a fresh GPU machine loads them instead of compiling (~3 min on an H100 host).

    python scripts/gpu_host/aot.py --arch 90 [--part K/N] -- --task thin_obstacle --num_envs 4 --max_iterations 1

runs scripts/train.py with the given arguments on the CPU (every Warp module the run uses gets loaded), then
compiles each loaded module for sm_<arch>. ``--part K/N`` compiles every N-th module starting at K (N processes
in parallel). ``--script PATH`` runs another script instead (e.g. ``scripts/gpu_host/rendertime.py -- --device
cpu --num_envs 2 --calls 1``, which loads every render variant it times), ``--only TEXT`` compiles only the
modules whose name contains it (``render_megakernel``). Ship the cache's sm_<arch> entries with ``tar`` and point
``WARP_CACHE_PATH`` at them there.
"""

import argparse
import contextlib
import runpy
import sys
import time

p = argparse.ArgumentParser()
p.add_argument("--arch", type=int, default=90)
p.add_argument("--part", default="0/1")
p.add_argument("--script", default="scripts/train.py")
p.add_argument("--only", default="")
args, rest = p.parse_known_args()
rest = rest[1:] if rest[:1] == ["--"] else rest
k, n = (int(v) for v in args.part.split("/"))

sys.argv = [args.script, *(["--device", "cpu"] if args.script.endswith("train.py") else []), *rest]
with contextlib.suppress(SystemExit):
    runpy.run_path(args.script, run_name="__main__")

import warp as wp  # noqa: E402
from warp._src import context  # noqa: E402

mods = sorted(context.user_modules.items())
done = 0
for i, (name, module) in enumerate(mods):
    if i % n != k or not module.kernels or args.only not in name:
        continue
    t = time.time()
    try:
        wp.compile_aot_module(module, arch=args.arch)
        done += 1
        print(f"aot {i}/{len(mods)} {name}: {time.time() - t:.1f} s", flush=True)
    except Exception as e:
        print(f"aot {i}/{len(mods)} {name}: FAILED {type(e).__name__}: {e}", flush=True)
print(f"aot: {done} modules compiled for sm_{args.arch}")

# The scan kernels run with launch-time block sizes and an optional fast-math build, each its own binary.
# Then again with the state-split lever of window.sh (split 4, 128 registers) added: a new kernel is a new module.
scan = context.user_modules.get("loco_warp.models.scan")
if scan is not None and k == 0 and not args.only:
    from loco_warp.models.scan import tiled_bwd_kernel

    for levers in ("default", "split4_cap128"):
        if levers == "split4_cap128":
            tiled_bwd_kernel(4, 128)
        for block_dim in (64, 256):
            for fast_math in (False, True):
                wp.set_module_options({"block_dim": block_dim, "fast_math": fast_math}, module="loco_warp.models.scan")
                t = time.time()
                wp.compile_aot_module(scan, arch=args.arch)
                print(f"aot loco_warp.models.scan {levers} block_dim={block_dim} fast_math={fast_math}: "
                      f"{time.time() - t:.1f} s", flush=True)
