"""Registers, spill frame and occupancy of the scan's CUDA kernels, compiled on this machine (NVRTC needs no GPU).

    python scripts/gpu_host/kernel_regs.py [--arch 90] [--split 1 2 4] [--max_registers 0 128] [--fast_math]

Builds the tiled backward for each (state split, register cap), compiles the scan module for sm_<arch> into a
temporary folder and reads each kernel's register count (EIATTR_REGCOUNT) and stack frame (EIATTR_FRAME_SIZE:
spills and local arrays) from the cubin's ``.nv.info``. Occupancy is the resident threads per SM for blocks of
256 threads (65,536 registers per SM, allocated per warp in units of 256; at most 2,048 threads).
"""

import argparse
import struct
import sys
import tempfile
from pathlib import Path

EIATTR_REGCOUNT, EIATTR_FRAME_SIZE = 0x2F, 0x11


def kernel_attributes(cubin: bytes) -> dict[str, dict[str, int]]:
    """``{kernel symbol: {"regs": n, "frame": bytes}}`` from an ELF64 cubin's ``.nv.info`` sections."""
    shoff = struct.unpack_from("<Q", cubin, 0x28)[0]
    shentsize, shnum, shstrndx = struct.unpack_from("<HHH", cubin, 0x3A)
    secs = [struct.unpack_from("<IIQQQQIIQQ", cubin, shoff + i * shentsize) for i in range(shnum)]

    def cstr(off):
        return cubin[off:cubin.index(b"\0", off)].decode()

    names = [cstr(secs[shstrndx][4] + s[0]) for s in secs]
    symtab = next(s for s in secs if s[1] == 2)  # SHT_SYMTAB; its sh_link is the string table
    strtab = secs[symtab[6]][4]
    syms = [cstr(strtab + struct.unpack_from("<I", cubin, symtab[4] + i * 24)[0]) for i in range(symtab[5] // 24)]
    out: dict[str, dict[str, int]] = {}
    for name, s in zip(names, secs, strict=True):
        if not name.startswith(".nv.info"):
            continue
        o, end = s[4], s[4] + s[5]
        while o < end:
            fmt, attr = cubin[o], cubin[o + 1]
            if fmt == 4:  # EIFMT_SVAL: u16 size, then the value
                size = struct.unpack_from("<H", cubin, o + 2)[0]
                if attr in (EIATTR_REGCOUNT, EIATTR_FRAME_SIZE) and size >= 8:
                    sym, val = struct.unpack_from("<II", cubin, o + 4)
                    out.setdefault(syms[sym], {})["regs" if attr == EIATTR_REGCOUNT else "frame"] = val
                o += 4 + size
            else:  # EIFMT_HVAL (u16 value), EIFMT_BVAL (u8), EIFMT_NVAL (none)
                o += {3: 4, 2: 3}.get(fmt, 2)
    return out


def threads_per_sm(regs: int, block: int = 256) -> int:
    per_warp = -(-regs * 32 // 256) * 256  # registers are allocated per warp in units of 256
    blocks = min(65536 // (per_warp * (block // 32)), 2048 // block)
    return blocks * block


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--arch", type=int, default=90, help="SM architecture to compile for (90: H100 / H200)")
    p.add_argument("--split", type=int, nargs="+", default=[1, 2, 4], help="state splits of the tiled backward")
    p.add_argument("--max_registers", type=int, nargs="+", default=[0, 128], help="register caps (0: none)")
    p.add_argument("--fast_math", action="store_true", help="compile with CUDA fast math")
    args = p.parse_args()
    import warp as wp

    from loco_warp.models import scan

    wp.init()
    for split in args.split:
        for regs in args.max_registers:
            scan.tiled_bwd_kernel(split, regs or None)
    wp.set_module_options({"block_dim": 256, "fast_math": args.fast_math}, module=scan.__name__)
    with tempfile.TemporaryDirectory() as tmp:
        wp.compile_aot_module(wp.get_module(scan.__name__), arch=args.arch, module_dir=tmp, strip_hash=True)
        cubin = next(Path(tmp).glob(f"*.sm{args.arch}.cubin")).read_bytes()
    print(f"sm_{args.arch}, fast_math={args.fast_math}, blocks of 256 threads")
    print(f"{'kernel':40s} {'registers':>9s} {'frame [B]':>9s} {'threads/SM':>10s}")
    for name, a in sorted(kernel_attributes(cubin).items()):
        if "regs" in a:
            kernel = name.removesuffix("_cuda_kernel_forward")
            print(f"{kernel:40s} {a['regs']:9d} {a.get('frame', 0):9d} {threads_per_sm(a['regs']):10d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
