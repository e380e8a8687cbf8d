"""What a batched scoop costs per control step on the Warp backend, for 1, 10, 40 and 120 worlds.

    python benchmarks/bench_warp_scoop.py --device cuda --worlds 1 10 40 120 --control-steps 100
    python benchmarks/bench_warp_scoop.py --worlds 1 2 --control-steps 5      # CPU, a quick look

Each world is a scoop scene on the seed trajectory (10 balls, pour seed 0: one roll per container, as an optimiser population shares its roll), the
containers taken in turn from ``--containers`` (default all twelve), so a batch of 120 is what
twelve CMA-ES populations of 10 would be. Phase 1 (the roll, one world per roll bucket, cached) is
timed once (on ``--roll-device``) and kept out of the per-step numbers; ``--roll-only`` times one
roll on that device, compiled first. Then ``--control-steps`` control steps of the
motion run in lock-step exactly as ``xsim.scoop.rollout.run_scoop_batch`` runs them, and the wall
time is split into the engine's step (set pose + step, synchronised) and the per-world
observation on the host (state read, sheet-crossing count, mount clearance:
``xsim.scoop.rollout.observe_worlds``, as the batch runs it), in ``--observe-workers`` forked
processes; or, with ``--observe device``, the observation's kernels on the engine's device
(``xsim.scoop.rollout.observe_worlds_device``: a few numbers per world come back), timed the same
way (``observe_s_per_control_step``, the launches, their wait and the host's bookkeeping). The question it
answers: does a batch of N worlds cost about what one world costs (then several populations
belong in one batch) or N times as much (then batching does not pay).

Prints one JSON line per world count and, at the end, the full rollout's estimated wall time
(``n_control`` control steps of the bowl-medium seed motion) for each count.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import warp as wp

from xsim.backends.base import get_backend
from xsim.containers import CONTAINERS
from xsim.scoop.media import scoop_scene
from xsim.scoop.clearance import container_surface
from xsim.scoop.config import ScoopConfig
from xsim.scoop.pose import commanded_poses
from xsim.scoop.roll_cache import rolled_hand
from xsim.scoop.rollout import WorldMotion, forked_observers, observation_limits, observe_worlds, observe_worlds_device
from xsim.scoop.trajectory import seed_trajectory


def scenes_for(n: int, containers: list[str], roll_device: str) -> list:
    specs = {c: seed_trajectory(c) for c in dict.fromkeys(containers[:n])}
    out = []
    for w in range(n):
        c = containers[w % len(containers)]
        traj, spec = specs[c]
        out.append(scoop_scene(c, "10-balls", spec, seed=0, roll_deg=traj.roll_bucket_deg,
                               settings={"warp": {"device": roll_device}}))
    return out


def kernel_profile(batch, chunk: int, device: str, top: int = 15) -> list | None:
    """One control step launched kernel by kernel (no graph), each launch timed on the card:
    ``[name, launches, total ms]`` of the ``top`` costliest kernels (None off CUDA)."""
    if not wp.get_device(device).is_cuda:
        return None
    engine = batch.engine
    graph, want = engine.graph, engine._want_graph
    engine.graph, engine._want_graph = None, False
    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
    batch.step(chunk)
    results = wp.timing_end()
    engine.graph, engine._want_graph = graph, want
    total: dict[str, list] = {}
    for r in results:
        entry = total.setdefault(r.name, [r.name, 0, 0.0])
        entry[1] += 1
        entry[2] += r.elapsed
    return sorted(total.values(), key=lambda e: -e[2])[:top]


# --without: an effect left out of the batch's engine (the rolls and the observation keep it), so
# that the control step's time splits by what the step computes; each variant is timed in turn
WITHOUT = {"bending": "sheet_bending", "stretch": "sheet_stretch", "damping": "sheet_damping",
           "ball-sheet": "particle_sheet_contact", "ball-ball": "particle_contact", "container": "container_contact"}


def without_effect(scene, name: str):
    """``scene`` with one effect off, unvalidated: the container stays named (the observation reads it)
    where its contact is off, a pairing a scene file may not ask for."""
    return scene.model_copy(update={"effects": scene.effects.model_copy(update={WITHOUT[name]: False})})


def measure(n: int, containers: list[str], device: str, control_steps: int, roll_device: str,
            workers: int, profile: bool = False, observe: bool = True, precision: str | None = None,
            where: str = "host", without: str | None = None, iterations: int | None = None) -> dict:
    config = ScoopConfig()
    scenes = scenes_for(n, containers, roll_device)
    t0 = time.perf_counter()
    rolled = [rolled_hand("warp", sc, True) for sc in scenes]
    roll_s = time.perf_counter() - t0
    settings = {**rolled[0][0].settings, "device": device}
    if precision is not None:
        settings["precision"] = precision
    if iterations is not None:
        settings["iterations"] = iterations
    engine_scenes = [without_effect(sc, without) for sc in scenes] if without else scenes
    t0 = time.perf_counter()
    batch = get_backend("warp").build(engine_scenes, **settings)
    snaps = {}
    for sim, *_ in rolled:
        snaps.setdefault(id(sim), sim.get_state())
    batch.load_worlds({w: snaps[id(r[0])] for w, r in enumerate(rolled)})
    views = [batch.world(w) for w in range(n)]
    motions = WorldMotion.many(scenes, config, batch.dt, [r[1] for r in rolled])
    for m, v in zip(motions, views):
        m.begin(v)
    build_s = time.perf_counter() - t0
    for c in {sc.container for sc in scenes}:
        container_surface(c)  # built once per process, outside the timing
    chunk = motions[0].chunk
    observation = None
    if where == "device":
        observation = batch.device_observation(config, **observation_limits())
        observation.begin({w: m.fates.outcome for w, m in enumerate(motions)})
    observers = forked_observers(batch, motions, views, min(workers, n)) if observation is None else None
    step_s = observe_s = 0.0
    steps = min(control_steps, min(m.n_control for m in motions) - 1)
    for k in range(1, steps + 1):
        t0 = time.perf_counter()
        batch.set_hand_pose(*commanded_poses(motions, k), worlds=list(range(n)))
        batch.step(chunk)
        wp.synchronize_device(device)
        t1 = time.perf_counter()
        live = [w for w, m in enumerate(motions) if not m.done]
        if observe and observation is not None:
            observe_worlds_device(k, motions, views, live, batch, observation)
        elif observe:
            observe_worlds(k, motions, views, live, observers)
        step_s += t1 - t0
        observe_s += time.perf_counter() - t1
    if observers is not None:
        observers.close()
    kernels = kernel_profile(batch, chunk, device) if profile else None
    failed = sum(m.failure is not None for m in motions)
    per = (step_s + observe_s) / steps
    return {"without": without, "observed": observe, "observe": where, "precision": batch.settings.get("precision"),
            "world_steps_per_s": n * chunk / (step_s / steps), "worlds": n, "containers": len(set(sc.container for sc in scenes)), "control_steps": steps,
            "roll_device": roll_device, "observe_workers": workers if observation is None else 0,
            "substeps_per_control_step": chunk * int(batch.settings.get("substeps", 1)),
            "roll_s": roll_s, "build_and_load_s": build_s,
            "engine_step_s_per_control_step": step_s / steps, "observe_s_per_control_step": observe_s / steps,
            "wall_s_per_control_step": per, "world_control_steps_per_s": n / per,
            "n_control_bowl_medium": next((m.n_control for m, sc in zip(motions, scenes)
                                           if sc.container == "bowl-medium"), motions[0].n_control),
            "failed_worlds": failed, "graph": bool(getattr(batch.engine, "graph_used", False)),
            "kernels_one_control_step": kernels,
            "settings": {k: v for k, v in batch.settings.items() if isinstance(v, (int, float, str, bool))}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--worlds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--control-steps", type=int, default=20)
    ap.add_argument("--containers", nargs="+", default=list(CONTAINERS))
    ap.add_argument("--observe-workers", type=int, nargs="+", default=[1],
                    help="forked observer processes (run_scoop_batch's observe_workers); several: each measured")
    ap.add_argument("--roll-device", default="cpu", help="where phase 1 (each roll bucket's one world) runs")
    ap.add_argument("--kernel-profile", action="store_true",
                    help="on CUDA, also time one control step kernel by kernel (graph off): the costliest kernels")
    ap.add_argument("--without", nargs="+", choices=("none", *WITHOUT), default=["none"],
                    help="leave this effect out of the engine (the rolls and the observation keep it); several: each "
                         "in turn, 'none' the full step")
    ap.add_argument("--iterations", type=int, nargs="+", default=[None],
                    help="the engine's constraint sweeps per substep (default: the backend's); several: each in turn")
    ap.add_argument("--json", default=None, help="also write every row to this file")
    ap.add_argument("--no-observe", action="store_true",
                    help="step the engine only (no host observation): the engine's world-steps/s at large counts")
    ap.add_argument("--observe", nargs="+", choices=("host", "device"), default=["host"],
                    help="where the per-step observation runs (run_scoop_batch's observe); several: each measured")
    ap.add_argument("--precision", choices=("float64", "float32"), default=None, help="of the batch (the rolls keep theirs)")
    ap.add_argument("--roll-only", action="store_true",
                    help="time only the first container's roll (uncached, after a warm-up roll that compiles)")
    args = ap.parse_args()
    unknown = [c for c in args.containers if c not in CONTAINERS]
    if unknown:
        raise SystemExit(f"unknown container {unknown[0]!r}; allowed: {', '.join(CONTAINERS)}")
    wp.init()
    print(json.dumps({"device": args.device, "name": wp.get_device(args.device).name, "warp": wp.__version__}))
    if args.roll_only:
        from xsim.scoop.roll_cache import clear_roll_cache

        scene = scenes_for(1, args.containers, args.roll_device)[0]
        rolled_hand("warp", scene, False)  # compile
        t0 = time.perf_counter()
        rolled_hand("warp", scene, False)
        print(json.dumps({"roll_device": args.roll_device, "container": scene.container,
                          "roll_deg": scene.hand.roll_deg, "roll_s": time.perf_counter() - t0}))
        clear_roll_cache()
        return
    rows = []
    for n in args.worlds:
        for workers in args.observe_workers:
            variants = [(wo, it) for wo in args.without for it in args.iterations]
            for without, iterations in variants:
                for where in args.observe:
                    if where == "device" and workers > 1 and workers != args.observe_workers[0]:
                        continue  # the device observation forks no observers: measured once
                    row = measure(n, args.containers, args.device, args.control_steps, args.roll_device, workers,
                                  args.kernel_profile, not args.no_observe, args.precision, where,
                                  None if without == "none" else without, iterations)
                    rows.append(row)
                    print(json.dumps(row), flush=True)
                    if args.json:
                        with open(args.json + ".tmp", "w") as fh:
                            json.dump(rows, fh, indent=1)
                        os.replace(args.json + ".tmp", args.json)
    base = rows[0]
    for r in rows:
        full = r["wall_s_per_control_step"] * r["n_control_bowl_medium"]
        variant = (f" without {r['without']}" if r.get("without") else "") + (
            f" iterations {r['settings']['iterations']}" if len(args.iterations) > 1 else "")
        print(f"{r['worlds']:5d} worlds{variant}, {r['observe']:>6} observation, {r['observe_workers']:2d} observers: {1e3 * r['wall_s_per_control_step']:8.2f} ms per control step "
              f"(engine {1e3 * r['engine_step_s_per_control_step']:.2f}, observe "
              f"{1e3 * r['observe_s_per_control_step']:.2f}); x{r['wall_s_per_control_step'] / base['wall_s_per_control_step']:.2f} "
              f"the {base['worlds']}-world step; full motion ~{full:.0f} s for all {r['worlds']} worlds")


if __name__ == "__main__":
    main()
