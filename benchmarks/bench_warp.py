"""World-substeps per second of the Warp sheet solver for 1, 64, 1024 and 8192 worlds.

    python benchmarks/bench_warp.py                                  # CPU, small counts (1, 4, 16)
    python benchmarks/bench_warp.py --device cuda --worlds 1 64 1024 8192
    python benchmarks/bench_warp.py --device cuda --precision float32  # the cost of float64

Each world is the roll-60 scene (293 vertices, 796 springs, 716 hinges), with its stage-1 links
switched on; the step (all substeps) is captured as a graph where the device allows (always on
CUDA). Needs only warp, numpy, scipy, trimesh, pydantic and xsim (no MuJoCo, PyBullet or PyVista
on this path). Prints the device's alias and name and the settings it ran with.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import warp as wp

from xsim.backends.warp import WarpBackend
from xsim.scene import roll_scene


def measure(n_worlds: int, device: str, steps: int, overrides: dict) -> dict:
    batch = WarpBackend.build_batch([roll_scene(60)] * n_worlds, device=device, **overrides)
    batch.set_roll_stage(1)
    batch.step(2)  # compile, capture, warm up
    wp.synchronize_device(device)
    start = time.perf_counter()
    batch.step(steps)
    wp.synchronize_device(device)
    wall = time.perf_counter() - start
    substeps = steps * int(batch.settings["substeps"])
    finite = bool(np.isfinite(batch.sheet_vertices()).all())
    return {"worlds": n_worlds, "wall_s": wall, "world_substeps_per_s": n_worlds * substeps / wall,
            "world_steps_per_s": n_worlds * steps / wall, "graph": batch.engine.graph_used, "finite": finite,
            "settings": batch.settings}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    ap.add_argument("--worlds", type=int, nargs="*", default=None)
    ap.add_argument("--steps", type=int, default=None, help="protocol steps of dt per measurement")
    ap.add_argument("--precision", choices=("float64", "float32"), default=None)
    ap.add_argument("--substeps", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=None)
    args = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    worlds = args.worlds or ([1, 4, 16] if args.device == "cpu" else [1, 64, 1024, 8192])
    steps = args.steps or (50 if args.device == "cpu" else 200)
    overrides = {k: getattr(args, k) for k in ("precision", "substeps", "iterations") if getattr(args, k) is not None}
    dev = wp.get_device(args.device)
    settings = {**WarpBackend.default_settings(), **overrides, "device": args.device}
    print(f"device: {dev.alias} ({dev.name}); warp {wp.__version__}; settings {settings}", flush=True)
    print(f"{'worlds':>7} {'world-substeps/s':>17} {'world-steps/s':>14} {'wall_s':>8} graph")
    for n in worlds:
        r = measure(n, args.device, steps, overrides)
        print(f"{r['worlds']:>7} {r['world_substeps_per_s']:>17.3e} {r['world_steps_per_s']:>14.3e} "
              f"{r['wall_s']:>8.2f} {r['graph']}{'' if r['finite'] else ' NON-FINITE'}", flush=True)


if __name__ == "__main__":
    main()
