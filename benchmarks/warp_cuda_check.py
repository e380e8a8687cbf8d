"""CPU vs CUDA agreement of the Warp solver: roll 60 to rest on both, print both and the gaps.

    python benchmarks/warp_cuda_check.py                # roll 60, default settings
    python benchmarks/warp_cuda_check.py --roll 100 --precision float32
    python benchmarks/warp_cuda_check.py --scoop --json out.json   # ... and the bowl-medium seed scoop's counts

Runs ``xsim.roll.roll_to_rest(WarpBackend.build(roll_scene(roll), device=...))`` on "cpu" and
on "cuda" and prints half-angle, rim, out-of-roundness, drift and wall time for each, then their
differences and the largest distance between the two runs' vertices (mm). The runs use the same
kernels; they differ by floating-point order (atomics, fused multiply-adds), which a stiff,
slightly chaotic sheet amplifies over ~2 s of simulated time: compare the shape metrics with the
acceptance tolerances (1 deg, 2 mm), not the vertices with float rounding.

``--scoop`` also runs the bowl-medium / 10-ball seed scoop (no roll cache) on both devices and
compares the counts, which must be equal; ``--json`` writes every figure and the verdicts.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np
import warp as wp

from xsim.backends.warp import WarpBackend
from xsim.roll import roll_to_rest
from xsim.scene import roll_scene

FIELDS = ("half_angle_deg", "rim_diameter_mm", "out_of_round_mm", "half_angle_drift_deg_per_s", "wall_s")
# The stated CPU-CUDA tolerance: 10x what float32 instead of float64 changes on the CPU at roll 60
# (measured: half-angle 0.004 deg, rim 0.002 mm, out-of-round 0.009 mm).
TOLERANCE = {"half_angle_deg": 0.05, "rim_diameter_mm": 0.05, "out_of_round_mm": 0.1}


COUNTS = ("scooped", "overflow", "remaining", "through_sheet")


def optimum_counts(path: str, friction: float | None, devices, over: dict) -> dict:
    """The scoop of the optimum's trajectory (pour 0, ``friction`` if given) on each device: a scoop
    whose outcome is far from a tipping point, where equal counts test the engines, not the chaos."""
    from xsim.optimize.objectives import ScoopObjective
    from xsim.scoop.rollout import run_scoop

    with open(path) as f:
        doc = json.load(f)
    scene, _ = ScoopObjective("warp", doc["container"], doc["media"]).scene(list(doc["theta"]))
    if friction is not None:
        scene = scene.with_updates(**{"balls.friction": friction})
    counts = {}
    for device in devices:
        sc = scene.with_updates(settings={**scene.settings, "warp": {**scene.settings.get("warp", {}), "device": device,
                                                                     **over}})
        r = run_scoop("warp", sc, use_cache=False, media=doc["media"])
        counts[device] = {k: int(getattr(r, k)) for k in COUNTS}
        print(f"optimum scoop {device:>6}: {counts[device]}, wall {r.wall_s:.1f} s", flush=True)
    equal = len({json.dumps(c, sort_keys=True) for c in counts.values()}) == 1
    print(f"optimum scoop counts equal over {', '.join(counts)}: {'yes' if equal else 'NO'}")
    return {"source": path, "theta": doc["theta"], "friction": friction, "counts": counts, "counts_equal": equal}


def seed_spread(runs: int, eps: float, over: dict) -> dict:
    """The bowl-medium seed scoop on the CPU, unperturbed and ``runs`` times with every ball's start
    moved by N(0, eps) per coordinate (rng seeds 0..): the counts each gives, and the largest ball
    displacement at the motion's start from the unperturbed run. Counts that move this much under a
    nudge far below the CPU-CUDA roll difference say that a CPU-CUDA count difference is the scoop's
    sensitivity, not a solver difference."""
    from xsim.scoop.media import scoop_scene
    from xsim.scoop.rollout import run_scoop
    from xsim.scoop.trajectory import seed_trajectory

    traj, spec = seed_trajectory("bowl-medium")
    scene = scoop_scene("bowl-medium", "10-balls", spec, seed=0, roll_deg=traj.roll_bucket_deg,
                        settings={"warp": {"device": "cpu", **over}})
    runs_out, x0 = [], None
    for k in range(-1, runs):
        sim = WarpBackend.build(scene)
        if k >= 0:
            state = sim.engine.get_state()
            balls = sim.engine.model.ball_particle
            state["x"][balls] += np.random.default_rng(k).normal(0.0, eps, (len(balls), 3))
            state["target"][balls] = state["x"][balls]
            state["target_prev"][balls] = state["x"][balls]
            sim.engine.set_state(state)
        start = {}

        def observer(t, s, last=False):
            if t == 0.0:
                start["x"] = s.particles().copy()

        r = run_scoop("warp", scene, use_cache=False, media="10-balls", sim=sim, observer=observer)
        if x0 is None:
            x0 = start["x"]
        run = {"rng_seed": k if k >= 0 else None, "eps_m": eps if k >= 0 else 0.0,
               **{c: int(getattr(r, c)) for c in COUNTS},
               "start_gap_mm": float(1e3 * np.abs(start["x"] - x0).max())}
        print(json.dumps({"spread": run}), flush=True)
        runs_out.append(run)
    return {"scoop": "bowl-medium seed, 10 balls, pour 0, CPU", "eps_m": eps, "runs": runs_out}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--roll", type=float, default=60.0)
    ap.add_argument("--cuda", default="cuda", help="the CUDA device to compare (cuda or cuda:N)")
    ap.add_argument("--precision", choices=("float64", "float32"), default=None)
    ap.add_argument("--scoop", action="store_true", help="also the bowl-medium seed scoop's counts on both devices")
    ap.add_argument("--scoop-devices", nargs="+", default=None,
                    help="devices of the scoop (default: cpu and --cuda); a card's run of cuda alone is compared with a "
                         "CPU run elsewhere through --against")
    ap.add_argument("--against", default=None, help="a JSON of this script whose scoop counts the ones here must equal")
    ap.add_argument("--no-roll", action="store_true", help="skip the roll comparison")
    ap.add_argument("--optimum", default=None,
                    help="a scoop-gap JSON (theta of an optimum): also that trajectory's scoop (pour 0) on the scoop "
                         "devices, with --optimum-friction, counts compared")
    ap.add_argument("--optimum-friction", type=float, default=None, help="the scene's friction for --optimum")
    ap.add_argument("--spread", type=int, default=0,
                    help="N: the seed scoop on the CPU N more times with every ball's start moved by N(0, "
                         "--spread-eps) per coordinate: how far the counts move on one device alone")
    ap.add_argument("--spread-eps", type=float, default=1e-9, help="m (default 1e-9)")
    ap.add_argument("--json", default=None, help="write the figures and verdicts to this file")
    args = ap.parse_args()
    wp.config.log_level = wp.LOG_WARNING
    wp.init()
    over = {"precision": args.precision} if args.precision else {}
    card = wp.get_device(args.cuda).name if wp.get_cuda_device_count() else None
    out: dict = {"card": card, "precision": args.precision}
    if not args.no_roll:
        results, sims = {}, {}
        for device in ("cpu", args.cuda):
            sim = WarpBackend.build(roll_scene(args.roll), device=device, **over)
            results[device] = roll_to_rest(sim)
            sims[device] = sim
            dev = wp.get_device(device)
            r = results[device]
            print(f"{device:>6} ({dev.name}): " + ", ".join(f"{k} {getattr(r, k):.4f}" for k in FIELDS)
                  + f", stable {r.stable}, settled {r.settled}, graph {sim.engine.graph_used}", flush=True)
        a, b = results["cpu"], results[args.cuda]
        gap = np.linalg.norm(sims["cpu"].sheet_vertices() - sims[args.cuda].sheet_vertices(), axis=1)
        print("difference (cuda - cpu): " + ", ".join(f"{k} {getattr(b, k) - getattr(a, k):+.4f}" for k in FIELDS[:4])
              + f"; max vertex distance {1e3 * gap.max():.4f} mm, mean {1e3 * gap.mean():.4f} mm")
        within = {k: abs(getattr(b, k) - getattr(a, k)) <= tol for k, tol in TOLERANCE.items()}
        print("within the stated tolerance " + ", ".join(f"{k} {TOLERANCE[k]:g}: {'yes' if ok else 'NO'}"
                                                         for k, ok in within.items()))
        print(f"ideal: half-angle {np.rad2deg(sims['cpu'].hand.cone.half_angle):.3f} deg, "
              f"rim {1e3 * sims['cpu'].hand.cone.rim_diameter:.2f} mm")
        out.update({"roll_deg": args.roll, "precision": args.precision,
               "roll": {d: {k: float(getattr(r, k)) for k in FIELDS} for d, r in results.items()},
               "roll_within_tolerance": {k: bool(v) for k, v in within.items()}, "tolerance": TOLERANCE,
               "max_vertex_distance_mm": float(1e3 * gap.max())})
    if args.scoop:
        from xsim.scoop.rollout import scoop

        counts = {}
        for device in args.scoop_devices or ("cpu", args.cuda):
            settings = {"warp": {"device": device, **over}}
            r = scoop("warp", "bowl-medium", "10-balls", settings=settings, use_cache=False)
            counts[device] = {k: int(getattr(r, k)) for k in ("scooped", "overflow", "remaining", "through_sheet")}
            print(f"scoop {device:>6}: {counts[device]}, wall {r.wall_s:.1f} s", flush=True)
        if args.against:
            with open(args.against) as f:
                counts.update({f"{d} ({args.against})": c for d, c in json.load(f)["scoop"].items()})
        out["scoop"] = counts
        out["scoop_counts_equal"] = len({json.dumps(c, sort_keys=True) for c in counts.values()}) == 1
        print(f"scoop counts equal over {', '.join(counts)}: {'yes' if out['scoop_counts_equal'] else 'NO'}")
    if args.optimum:
        out["optimum"] = optimum_counts(args.optimum, args.optimum_friction, args.scoop_devices or ("cpu", args.cuda),
                                        over)
        if args.against:
            with open(args.against) as f:
                theirs = json.load(f).get("optimum")
            if theirs:
                counts = {**out["optimum"]["counts"], **{f"{d} ({args.against})": c for d, c in theirs["counts"].items()}}
                out["optimum"]["counts"] = counts
                out["optimum"]["counts_equal"] = len({json.dumps(c, sort_keys=True) for c in counts.values()}) == 1
                print(f"optimum scoop counts equal over {', '.join(counts)}: "
                      f"{'yes' if out['optimum']['counts_equal'] else 'NO'}")
    if args.spread:
        out["spread"] = seed_spread(args.spread, args.spread_eps, over)
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(out, f, indent=1)
        os.replace(tmp, args.json)


if __name__ == "__main__":
    main()
