"""The Warp solver on the CPU against the solver at an earlier commit, timed in turn in one run.

    python benchmarks/bench_warp_cpu.py                      # roll 60 and the bowl-medium seed scoop, 2 pairs
    python benchmarks/bench_warp_cpu.py --pairs 3 --json reports/warp-cpu/bench.json
    python benchmarks/bench_warp_cpu.py --baseline-ref REF   # "before": the solver at commit REF
    python benchmarks/bench_warp_cpu.py --cases rice --json reports/warp-cpu/rice.json  # 300 grains in the bowl

"before": the tree at git commit ``--baseline-ref`` (default 00569a7, the solver before the
one-launch step) with its own default settings, in a detached worktree in a temporary folder;
"after": this tree with its defaults. Every run is a fresh process (a warm-up run, then the timed
one) whose ``xsim`` is its tree's, so neither side inherits the other's memory or caches. Each pair
runs before then after (then the next pair after then before), each in a fresh simulation without
the roll cache, and records CPU seconds (``time.process_time``: the figure a loaded machine
distorts least), the shape (roll) and the counts (scoop). Prints the ratio before / after of the
medians and whether the results are equal (they need not be: the arithmetic may differ in the last
bits).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

from xsim.backends.warp import WarpBackend
from xsim.scene import roll_scene

BASELINE_REF = "00569a7"  # the solver before the one-launch step
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def roll() -> dict:
    from xsim.roll import roll_to_rest

    sim = WarpBackend.build(roll_scene(60).model_copy(update={"settings": {"warp": {}}}))
    t = time.process_time()
    r = roll_to_rest(sim)
    cpu = time.process_time() - t
    return {"cpu_s": cpu, "half_angle_deg": r.half_angle_deg, "rim_diameter_mm": r.rim_diameter_mm}


def scoop() -> dict:
    from xsim.scoop.rollout import scoop as run

    t = time.process_time()
    r = run("warp", "bowl-medium", "10-balls", settings={"warp": {}}, use_cache=False)
    cpu = time.process_time() - t
    return {"cpu_s": cpu, "scooped": r.scooped, "overflow": r.overflow, "remaining": r.remaining, "through_sheet": r.through_sheet,
            "loss": r.loss}


def rice() -> dict:
    """300 grains of rice (6 mm, 50 g, friction 0.4) released over the coarse sheet in bowl-medium,
    0.3 s: the balls' contacts with each other and the sheet at the rice media's count."""
    import hashlib

    import numpy as np
    from xsim.scene import parse_scene

    scene = parse_scene({
        "name": "rice-drop", "container": "bowl-medium",
        "balls": {"count": 300, "diameter": 0.006, "mass": 0.050 / 300, "friction": 0.4},
        "hand": {"sheet": {"rings": "coarse"}, "position": (0.0, 0.0, 0.3)},
        "effects": {"particles": True, "container_contact": True, "table": True, "friction": True,
                    "particle_contact": True, "particle_sheet_contact": True}})
    sim = WarpBackend.build(scene)
    sim.release_particles()
    t = time.process_time()
    sim.step(300)
    cpu = time.process_time() - t
    balls = np.ascontiguousarray(sim.particles(), dtype=np.float64)
    return {"cpu_s": cpu, "balls_sha1": hashlib.sha1(balls.tobytes()).hexdigest(),
            "mean_ball_z_mm": float(balls[:, 2].mean() * 1e3)}


def in_tree(tree: str, case: str) -> dict:
    """One run of ``case`` with the default settings in a subprocess whose xsim is ``tree``'s."""
    env = {**os.environ, "PYTHONPATH": tree}
    res = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", case], env=env, cwd=tree,
                         capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=2)
    ap.add_argument("--baseline-ref", default=BASELINE_REF,
                    help=f"git commit whose solver is 'before' (default {BASELINE_REF}: the solver before the one-launch step)")
    ap.add_argument("--worker", choices=("roll", "scoop", "rice"), default=None, help=argparse.SUPPRESS)
    ap.add_argument("--cases", nargs="+", choices=("roll", "scoop", "rice"), default=["roll", "scoop"])
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    cases = {"roll": roll, "scoop": scoop, "rice": rice}
    if args.worker:  # a warm-up run first: the baseline tree's kernels may not be in the kernel cache yet
        cases[args.worker]()
        print(json.dumps(cases[args.worker]()))
        return
    git = ["git", "-C", ROOT]
    out = {"baseline_ref": subprocess.run([*git, "rev-parse", args.baseline_ref], capture_output=True, text=True,
                                          check=True).stdout.strip()}
    tree = tempfile.mkdtemp(prefix="xsim-baseline-")
    subprocess.run([*git, "worktree", "add", "--detach", tree, out["baseline_ref"]], check=True, capture_output=True)
    try:
        for name in args.cases:
            runs = {"before": [], "after": []}
            for k in range(args.pairs):
                order = ("before", "after") if k % 2 == 0 else ("after", "before")
                for which in order:
                    r = in_tree(tree if which == "before" else ROOT, name)
                    runs[which].append(r)
                    print(name, which, json.dumps(r), flush=True)
            med = {w: statistics.median(r["cpu_s"] for r in rs) for w, rs in runs.items()}
            results = {w: [{k: v for k, v in r.items() if k != "cpu_s"} for r in rs] for w, rs in runs.items()}
            same = all(r == results["before"][0] for rs in results.values() for r in rs)
            out[name] = {"runs": runs, "median_cpu_s": med, "before_over_after": med["before"] / med["after"],
                         "results_equal": same}
            print(f"{name}: CPU before {med['before']:.1f} s, after {med['after']:.1f} s, "
                  f"x{med['before'] / med['after']:.2f}; results equal: {same}", flush=True)
    finally:
        subprocess.run([*git, "worktree", "remove", "--force", tree], capture_output=True)
    if args.json:
        os.makedirs(os.path.dirname(args.json) or ".", exist_ok=True)
        with open(args.json + ".tmp", "w") as fh:
            json.dump(out, fh, indent=1)
        os.replace(args.json + ".tmp", args.json)


if __name__ == "__main__":
    main()
