"""World-steps per second of MuJoCo Warp (MJWarp) through the ``mujoco-warp`` backend.

    python benchmarks/bench_mjwarp.py --device cuda --worlds 1 64 1024 8192 --json reports/gpu/mjwarp.json
    python benchmarks/bench_mjwarp.py --device cuda --summary reports/gpu/summary.json   # adds its key there
    python benchmarks/bench_mjwarp.py --device cpu --worlds 1 2 --steps 3                  # a CPU check (slow)

Two scenes, each the model the MuJoCo backend compiles (``xsim.backends.mujoco``'s MJCF builder
and settings), stepped by ``mujoco_warp.step`` inside the backend's captured CUDA graph, with
the mass damping -c m v applied before every step as on MuJoCo C:

* ``roll60``: the roll-60 sheet (dt 0.25 ms), world w at roll stage 1 + w mod 12 (the staged
  links switched per world), from the flat start;
* ``scoop``: bowl-medium with 10 balls (the scoop scene, dt 1 ms, one settling seed per world),
  the hand rolled (last stage, grip engaged), the balls released into the bowl.

``njmax`` / ``nconmax`` / ``njmax_nnz`` are the backend's, sized from the scene. Per row:
world-steps per wall second and simulated seconds per wall second summed over worlds
(``world_sim_s_per_s`` = world-steps/s x dt, comparable across step sizes). ``--json`` writes
the rows with the key ``mjwarp_world_steps_per_s`` ({scene: {worlds: value}}); ``--summary``
merges that key (and the card) into an existing JSON file such as ``reports/gpu/summary.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

SCENES = ("roll60", "scoop")


def scenes_for(kind: str, n_worlds: int):
    from xsim.scene import roll_scene
    from xsim.scoop.media import scoop_scene

    if kind == "roll60":
        return [roll_scene(60.0)] * n_worlds
    return [scoop_scene("bowl-medium", "10-balls", None, seed=w) for w in range(n_worlds)]


def measure(kind: str, n_worlds: int, steps: int, device: str) -> dict:
    """Build ``n_worlds`` worlds of scene ``kind`` on ``device``, step them ``steps`` times (after
    one untimed step); world-steps per second and what the worlds held."""
    import warp as wp

    from xsim.backends.mujoco_warp import MujocoWarpBackend

    t0 = time.perf_counter()
    batch = MujocoWarpBackend.build(scenes_for(kind, n_worlds), device=device)
    build_s = time.perf_counter() - t0
    top = batch.world(0).hand.schedule.steps
    if kind == "roll60":
        batch.set_roll_stage([1 + w % top for w in range(n_worlds)])
    else:
        batch.set_roll_stage(top)
        batch.engage_grip()
        batch.release_particles()
    batch.step(1)  # kernels compiled (CPU) or graph warm (CUDA)
    wp.synchronize_device(device)
    start = time.perf_counter()
    batch.step(steps)
    wp.synchronize_device(device)
    wall = time.perf_counter() - start
    group = batch.groups[0]
    x = group.read("qpos")
    return {"scene": kind, "worlds": n_worlds, "steps": steps, "dt": batch.dt, "wall_s": wall, "build_s": build_s,
            "world_steps_per_s": n_worlds * steps / wall, "world_sim_s_per_s": n_worlds * steps * batch.dt / wall,
            "graph": group.graph is not None, "capture_error": group.capture_error, "finite": bool(np.isfinite(x).all()),
            "nconmax": group.nconmax, "njmax": group.njmax, "njmax_nnz": group.njmax_nnz,
            "nefc_max": int(group.read("nefc").max()), "nacon": int(group.read("nacon")[0]),
            "iteration_capped_worlds": int(group.iteration_capped.sum())}


def run(worlds: list[int], scenes: list[str], steps: int, device: str) -> dict:
    """Every (scene, world count) measured; a world count that fails is a row with its error."""
    import mujoco
    import warp as wp

    from xsim.backends.mujoco_warp import MujocoWarpBackend

    dev = wp.get_device(device)
    doc = {"device": f"{dev.alias} ({dev.name})", "backend": MujocoWarpBackend.version(), "mujoco": mujoco.__version__,
           "rows": [], "mjwarp_world_steps_per_s": {s: {} for s in scenes}}
    print(json.dumps({k: doc[k] for k in ("device", "backend")}), flush=True)
    for kind in scenes:
        for n in worlds:
            try:
                row = measure(kind, n, steps, device)
                doc["mjwarp_world_steps_per_s"][kind][str(n)] = row["world_steps_per_s"]
            except Exception as exc:  # noqa: BLE001 - a world count that does not fit is a result
                row = {"scene": kind, "worlds": n, "error": f"{type(exc).__name__}: {str(exc)[:300]}"}
            doc["rows"].append(row)
            print(json.dumps(row), flush=True)
    return doc


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda", help="cpu, cuda or cuda:N")
    ap.add_argument("--worlds", type=int, nargs="*", default=[1, 64, 1024, 8192])
    ap.add_argument("--scenes", nargs="*", default=list(SCENES), help=f"of {', '.join(SCENES)}")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--json", default=None, help="write the rows to this file")
    ap.add_argument("--summary", default=None, help="merge mjwarp_world_steps_per_s into this JSON file")
    args = ap.parse_args(argv)
    bad = [s for s in args.scenes if s not in SCENES]
    if bad:
        print(f"--scenes {bad[0]}: allowed {', '.join(SCENES)}", file=sys.stderr)
        return 2
    if any(n < 1 for n in args.worlds) or args.steps < 1:
        print("--worlds and --steps: allowed integers >= 1", file=sys.stderr)
        return 2
    from pathlib import Path

    from xsim.io import write_json

    doc = run(args.worlds, args.scenes, args.steps, args.device)
    if args.json:
        write_json(args.json, doc)
    if args.summary:
        path = Path(args.summary)
        summary = json.loads(path.read_text()) if path.exists() else {}
        summary["mjwarp_world_steps_per_s"] = doc["mjwarp_world_steps_per_s"]
        summary["mjwarp_device"] = doc["device"]
        write_json(path, summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
