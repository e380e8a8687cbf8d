"""World-steps per second of MuJoCo Warp (MJWarp) on the MuJoCo backend's own roll-60 model.

    python benchmarks/bench_mjwarp.py --device cuda --worlds 1 64 1024 8192
    python benchmarks/bench_mjwarp.py --device cpu --worlds 1 --steps 5   # debugging only (slow)

The model is exactly what ``xsim.backends.mujoco`` compiles for ``roll_scene(60)`` (same MJCF
builder, same dt, solver, tolerance and equality solref), with the stage-1 roll links switched on
in every world, stepped by ``mujoco_warp.step`` inside a CUDA graph. Two differences from the C
MuJoCo run, stated here so the figures are not over-read: the paper's mass damping (which the C
backend applies through ``qfrc_applied`` before each step) is left out, and every world starts
from the same state. ``nconmax`` / ``njmax`` are sized from the compiled model (the equality rows
plus a small contact allowance), not MJWarp's defaults, which ran out of GPU memory at 4096
worlds. Prints one JSON line per world count, then a summary line; ``--json`` writes them all.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def measure(mjm, n_worlds: int, steps: int, stage_ids: list[int], device: str) -> dict:
    import mujoco
    import mujoco_warp as mjw
    import warp as wp

    with wp.ScopedDevice(device):
        m = mjw.put_model(mjm)
        mjd = mujoco.MjData(mjm)
        mjd.eq_active[:] = 0
        mjd.eq_active[stage_ids] = 1
        mujoco.mj_forward(mjm, mjd)
        njmax = int(max(64, 2 * mjd.nefc + 64))
        nconmax = int(max(16, 2 * mjd.ncon + 16))
        d = mjw.put_data(mjm, mjd, nworld=n_worlds, nconmax=nconmax, njmax=njmax)
        mjw.step(m, d)  # compile
        wp.synchronize_device()
        graph = None
        if wp.get_device().is_cuda:
            with wp.ScopedCapture() as cap:
                mjw.step(m, d)
            graph = cap.graph
        wp.synchronize_device()
        start = time.perf_counter()
        for _ in range(steps):
            if graph is not None:
                wp.capture_launch(graph)
            else:
                mjw.step(m, d)
        wp.synchronize_device()
        wall = time.perf_counter() - start
        qpos = d.qpos.numpy()
    return {"worlds": n_worlds, "steps": steps, "wall_s": wall, "world_steps_per_s": n_worlds * steps / wall,
            "sim_s_per_wall_s_per_world": steps * mjm.opt.timestep / wall, "graph": graph is not None,
            "finite": bool(np.isfinite(qpos).all()), "nconmax": nconmax, "njmax": njmax,
            "nefc_single_world": int(mjd.nefc)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--worlds", type=int, nargs="*", default=[1, 64, 1024, 8192])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--roll", type=float, default=60.0)
    ap.add_argument("--json", default=None, help="write the rows to this file")
    args = ap.parse_args()
    import mujoco
    try:
        import mujoco_warp
    except ImportError:
        sys.exit("bench_mjwarp.py needs mujoco-warp: pip install 'xsim[gpu]'")
    import warp as wp

    from xsim.backends.mujoco import MujocoBackend
    from xsim.scene import roll_scene

    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    sim = MujocoBackend.build(roll_scene(args.roll))
    mjm = sim.model
    stage_ids = [int(i) for i in sim._stage_eq[0]]
    dev = wp.get_device(args.device)
    head = {"device": f"{dev.alias} ({dev.name})", "mujoco": mujoco.__version__,
            "mujoco_warp": getattr(mujoco_warp, "__version__", "?"), "warp": wp.__version__,
            "nv": int(mjm.nv), "nflexvert": int(mjm.nflexvert), "neq": int(mjm.neq), "dt": float(mjm.opt.timestep),
            "settings": sim.settings}
    print(json.dumps(head, default=str), flush=True)
    rows = []
    for n in args.worlds:
        try:
            r = measure(mjm, n, args.steps, stage_ids, args.device)
        except Exception as exc:  # a world count that does not fit is a result, not a crash
            r = {"worlds": n, "error": f"{type(exc).__name__}: {str(exc)[:300]}"}
        rows.append(r)
        print(json.dumps(r), flush=True)
    if args.json:
        from xsim.io import write_json

        write_json(args.json, {**head, "rows": rows})


if __name__ == "__main__":
    main()
