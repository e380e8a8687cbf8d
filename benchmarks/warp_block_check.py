"""Does the Warp step give the same roll with many threads a world as with one?

    python benchmarks/warp_block_check.py                    # the CPU: Warp's cooperative CPU blocks
    python benchmarks/warp_block_check.py --device cuda      # and the card

The reference is the CPU's one thread a world. The roll has no contacts, so no atomic sums: with
correct barriers a block of any size applies every colour's constraints to the same positions, and
the result is the reference bit for bit. On the CPU the blocks are Warp's cooperative fibers
(``wp.config.enable_cpu_blocks``, experimental in Warp 1.20), switching at each block barrier; on a
card they are real threads, where only fused multiply-adds may change the last bits. Prints, per
device and block, how many vertices differ from the reference and by how much.
"""

from __future__ import annotations

import argparse

import numpy as np
import warp as wp


def roll(device: str, block: int, steps: int, precision: str):
    from xsim.backends.warp import WarpBackend
    from xsim.scene import roll_scene

    scene = roll_scene(60).with_updates(**{"hand.sheet.rings": "coarse"})
    sim = WarpBackend.build(scene, device=device, graph=False, precision=precision)
    sim.engine.block = block  # the CPU builds one thread a world; the fibers take more
    sim.set_roll_stage(1)
    sim.step(steps)
    e = sim.engine
    return e.x.numpy().astype(np.float64), e.v.numpy().astype(np.float64)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--blocks", type=int, nargs="+", default=[2, 64])
    ap.add_argument("--precision", choices=("float64", "float32"), default="float64")
    args = ap.parse_args()
    wp.config.enable_cpu_blocks = True
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    x0, v0 = roll("cpu", 1, args.steps, args.precision)
    for device in ("cpu", args.device) if args.device != "cpu" else ("cpu",):
        for block in args.blocks:
            x, v = roll(device, block, args.steps, args.precision)
            dx = np.abs(x - x0).max(axis=1)
            print(f"{device:>6} block {block:4d}: {int((dx > 0).sum())} of {len(dx)} vertices differ, max {dx.max():.3e} m; "
                  f"velocities differ at {int((np.abs(v - v0).max(axis=1) > 0).sum())}", flush=True)


if __name__ == "__main__":
    main()
