"""World-substeps per second of the Warp sheet solver for 1, 64, 1024 and 8192 worlds.

    python benchmarks/bench_warp.py                                  # CPU, small counts (1, 4, 16)
    python benchmarks/bench_warp.py --device cuda --worlds 1 64 1024 8192
    python benchmarks/bench_warp.py --device cuda --precision float32  # the cost of float64
    python benchmarks/bench_warp.py --device cuda --threads-per-world 64 --json out.json  # the CUDA block

Each figure also carries the bytes the step's kernels load and store per world-substep (counted
from the element functions' reads and writes, ``bytes_per_world_substep``) and, with
``--peak-bandwidth-gbs``, the fraction of the card's memory bandwidth that traffic implies.

Each world is the roll-60 scene (293 vertices, 796 springs, 716 hinges), with its stage-1 links
switched on; the step (all substeps) is captured as a graph where the device allows (always on
CUDA). Needs only warp, numpy, scipy, trimesh, pydantic and xsim (no MuJoCo, PyBullet or PyVista
on this path). Prints the device's alias and name and the settings it ran with.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import warp as wp

from xsim.backends.warp import WarpBackend
from xsim.scene import roll_scene


def bytes_per_world_substep(model, settings: dict) -> float:
    """Bytes the step's element functions load and store per world-substep (every access counted,
    cached or not): an upper bound on the memory traffic, the denominator of bandwidth use."""
    real = 8 if settings.get("precision", "float64") == "float64" else 4
    W = model.n_worlds
    particles = len(model.x0) / W
    edges, hinges, links = len(model.edges) / W, len(model.hinges) / W, len(model.links) / W
    it = int(settings["iterations"])
    # predict: x r/w, x_prev w, v r/w, inv_mass, damping, target pair (kinematic) ~ 12 reals + index
    predict = particles * (12 * real + 4)
    # stretch: 2 indices, rest, k, lambda r/w, x_i x_j r/w, x_prev_i x_prev_j, two inverse masses
    stretch = edges * (8 + 4 * real + 12 * real + 6 * real + 2 * real)
    # bending: 4 indices, rest, k, lambda r/w, 4 x r/w, 4 x_prev, 4 inverse masses
    bending = hinges * (16 + 4 * real + 24 * real + 12 * real + 4 * real)
    link = links * (8 + 4 + 2 * real + 12 * real + 2 * real)
    velocity = particles * (3 * 3 * real + real)
    damping = edges * (8 + 2 * real + 12 * real + 2 * real) + hinges * (16 + 2 * real + 24 * real + 4 * real)
    damped = bool((model.edge_damping_s > 0).any() or (model.hinge_damping_s > 0).any())
    return predict + it * (stretch + bending + link) + velocity + (damping if damped else 0.0)


def state_bytes_per_world_substep(model, settings: dict) -> float:
    """The world's changing state (positions, previous positions, velocities, multipliers) read and
    written once per substep: the traffic of a step that keeps the world on chip."""
    real = 8 if settings.get("precision", "float64") == "float64" else 4
    W = model.n_worlds
    return 2 * real * (9 * len(model.x0) + len(model.edges) + len(model.hinges)) / W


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
            "bytes_per_world_substep": bytes_per_world_substep(batch.engine.model, batch.settings),
            "state_bytes_per_world_substep": state_bytes_per_world_substep(batch.engine.model, batch.settings),
            "settings": batch.settings}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N")
    ap.add_argument("--worlds", type=int, nargs="*", default=None)
    ap.add_argument("--steps", type=int, default=None, help="protocol steps of dt per measurement")
    ap.add_argument("--precision", choices=("float64", "float32"), default=None)
    ap.add_argument("--substeps", type=int, default=None)
    ap.add_argument("--iterations", type=int, default=None)
    ap.add_argument("--threads-per-world", type=int, default=None, help="CUDA block of the step: threads per world")
    ap.add_argument("--peak-bandwidth-gbs", type=float, default=None, help="the card's memory bandwidth, GB/s")
    ap.add_argument("--json", default=None, help="write every figure to this file")
    args = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    worlds = args.worlds or ([1, 4, 16] if args.device == "cpu" else [1, 64, 1024, 8192])
    steps = args.steps or (50 if args.device == "cpu" else 200)
    overrides = {k: getattr(args, k) for k in ("precision", "substeps", "iterations", "threads_per_world")
                 if getattr(args, k) is not None}
    dev = wp.get_device(args.device)
    settings = {**WarpBackend.default_settings(), **overrides, "device": args.device}
    print(f"device: {dev.alias} ({dev.name}); warp {wp.__version__}; settings {settings}", flush=True)
    print(f"{'worlds':>7} {'world-substeps/s':>17} {'world-steps/s':>14} {'wall_s':>8} "
          f"{'B/w-substep':>11} {'bw_frac':>8} graph")
    rows = []
    for n in worlds:
        r = measure(n, args.device, steps, overrides)
        if args.peak_bandwidth_gbs:
            r["bandwidth_fraction"] = r["bytes_per_world_substep"] * r["world_substeps_per_s"] / (
                args.peak_bandwidth_gbs * 1e9)
        rows.append(r)
        frac = f"{r['bandwidth_fraction']:.2e}" if "bandwidth_fraction" in r else "-"
        print(f"{r['worlds']:>7} {r['world_substeps_per_s']:>17.3e} "
              f"{r['world_steps_per_s']:>14.3e} {r['wall_s']:>8.2f} {r['bytes_per_world_substep']:>11.3e} "
              f"{frac:>8} {r['graph']}"
              f"{'' if r['finite'] else ' NON-FINITE'}", flush=True)
        if args.json:
            with open(args.json + ".tmp", "w") as fh:
                json.dump({"device": f"{dev.alias} ({dev.name})", "warp": wp.__version__, "rows": rows}, fh, indent=1)
            os.replace(args.json + ".tmp", args.json)


if __name__ == "__main__":
    main()
