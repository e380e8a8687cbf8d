"""Fill Warp's kernel cache with CUDA binaries on a machine without a GPU.

A bare GPU machine compiles every Warp module at its first launch, and a generic module once
more for every overload added later (on the H200 the first rolled hand took 119 s, most of it
compilation: reports/gpu-h200-scoop-batch). This script runs an ``xsim`` command on the CPU and,
each time Warp loads a module there, compiles the same module (same hash, so the same overloads)
for the CUDA architectures asked for, as CUBIN and as PTX, into Warp's kernel cache. Ship that
cache with the job: a GPU run of the same code then finds its modules ``(cached)``.

    python benchmarks/warp_cuda_cache.py --arch 90 --tar cache.tgz -- softrigid --executor lockstep \
        --device cpu --cell warp:bowl-medium:sheet --cell warp:bowl-medium:spoon ...

The hash covers the kernels' source and options, not the device; a module whose overloads are
created in another order on the card (another code path) misses and compiles as before.
"""

from __future__ import annotations

import argparse
import os
import sys
import tarfile
import tempfile
from pathlib import Path

import warp as wp


def device_is_cuda(device) -> bool:
    return str(getattr(device, "alias", device)).startswith("cuda")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--arch", type=int, nargs="+", default=[90], help="CUDA architectures (90: H100, H200)")
    ap.add_argument("--tar", type=Path, required=True, help="tarball of the cache's CUDA files (gzip)")
    ap.add_argument("--script", type=Path, default=None,
                    help="run this Python script (with the arguments after --) instead of an xsim command")
    ap.add_argument("xsim_args", nargs=argparse.REMAINDER, help="-- then an xsim command run on the CPU")
    args = ap.parse_args()
    cmd = args.xsim_args[1:] if args.xsim_args[:1] == ["--"] else args.xsim_args

    wp.init()
    from warp._src.context import Module  # the load hook has no public equivalent

    done: set[tuple[str, bytes]] = set()
    load = Module.load

    def load_and_compile(self, device, *a, **kw):
        out = load(self, device, *a, **kw)
        key = (self.name, self.get_module_hash(self.options["block_dim"]))
        if key not in done and not device_is_cuda(device):
            done.add(key)
            for ptx in (False, True):
                wp.compile_aot_module(self, arch=args.arch, use_ptx=ptx)
        return out

    Module.load = load_and_compile

    try:
        if args.script is not None:
            import runpy

            sys.argv = [str(args.script), *cmd]
            runpy.run_path(str(args.script), run_name="__main__")
        else:
            from xsim.cli import main as xsim_main

            xsim_main(cmd)
    finally:
        Module.load = load
        cache = Path(wp.config.kernel_cache_dir)
        files = [p for p in cache.rglob("*") if p.is_file() and (".sm" in p.name or p.suffix in (".meta", ".cu"))]
        args.tar.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=args.tar.parent, suffix=".tmp")
        os.close(fd)
        with tarfile.open(tmp, "w:gz") as t:
            for p in files:
                t.add(p, arcname=str(p.relative_to(cache)))
        os.replace(tmp, args.tar)
        print(f"{len(done)} module loads compiled for sm{args.arch}; {len(files)} files in {args.tar} "
              f"({args.tar.stat().st_size / 1e6:.1f} MB), to untar into the GPU's {cache.name} kernel cache",
              file=sys.stderr)


if __name__ == "__main__":
    main()
