"""What building a batch of N scoop worlds costs on the host, against the tree at an earlier commit.

    python benchmarks/bench_batch_build.py --worlds 1024 8192 --json reports/warp-cpu/batch-build.json
    python benchmarks/bench_batch_build.py --baseline-ref REF --worlds 4096

The worlds are ``bench_warp_scoop.scenes_for``'s (the seed trajectory of each of the twelve
containers in turn, 10 balls, pour seed 0), each built with ``--device`` (default cpu). Phases,
in the order a batched scoop runs them: ``build`` (``Backend.build`` of the scenes), ``load``
(the rolled states into every world), ``views`` (one per world), ``motions``
(``WorldMotion.many``: every world's plan and readers) and ``begin`` (every world's outcome at
the start of the motion); ``scenes`` (making the scene objects) and the rolls (one per roll
bucket, from a roll cache on disk that a warm-up run fills) are not counted. Each side runs in a
fresh process of its own tree (the "before" tree in a detached worktree at ``--baseline-ref``),
before then after for each world count, wall seconds per phase and the process's peak resident
memory. Prints the ratio before / after of the phases' sum.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

BASELINE_REF = "cb92454"  # the batch build before it was vectorised
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PHASES = ("build", "load", "views", "motions", "begin")


def measure(n: int, device: str) -> dict:
    """One batch of ``n`` worlds built in this process, each phase's wall seconds."""
    sys.path.insert(0, os.path.join(os.getcwd(), "benchmarks"))
    from bench_warp_scoop import scenes_for

    from xsim.backends.base import get_backend
    from xsim.containers import CONTAINERS
    from xsim.scoop.config import ScoopConfig
    from xsim.scoop.roll_cache import rolled_hand
    from xsim.scoop.rollout import WorldMotion

    scenes = scenes_for(n, list(CONTAINERS), "cpu")
    rolled = [rolled_hand("warp", sc, True) for sc in scenes]
    settings = {**rolled[0][0].settings, "device": device}
    out: dict = {"worlds": n}
    t = time.perf_counter()

    def tick(name: str) -> None:
        nonlocal t
        now = time.perf_counter()
        out[name] = now - t
        t = now

    batch = get_backend("warp").build(scenes, **settings)
    tick("build")
    snaps: dict = {}
    for sim, *_ in rolled:
        snaps.setdefault(id(sim), sim.get_state())
    batch.load_worlds({w: snaps[id(r[0])] for w, r in enumerate(rolled)})
    tick("load")
    views = [batch.world(w) for w in range(n)]
    tick("views")
    motions = WorldMotion.many(scenes, ScoopConfig(), batch.dt, [r[1] for r in rolled])
    tick("motions")
    for m, v in zip(motions, views):
        m.begin(v)
    tick("begin")
    out["total_s"] = sum(out[p] for p in PHASES)
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def run_side(tree: str, n: int, device: str, env: dict) -> dict:
    """``measure`` in a fresh process whose ``xsim`` is ``tree``'s."""
    code = (f"import json, sys; sys.path.insert(0, {os.path.join(ROOT, 'benchmarks')!r}); "
            f"import bench_batch_build as b; print('RESULT', json.dumps(b.measure({n}, {device!r})))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=tree, env={**env, "PYTHONPATH": tree},
                          capture_output=True, text=True)
    line = next((ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")), None)
    if proc.returncode != 0 or line is None:
        raise SystemExit(f"the run in {tree} failed: {proc.stderr.strip().splitlines()[-1:]}")
    return json.loads(line[len("RESULT "):])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, nargs="+", default=[1024, 8192])
    ap.add_argument("--baseline-ref", default=BASELINE_REF)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    bad = [n for n in args.worlds if n < 1]
    if bad:
        raise SystemExit(f"--worlds {bad[0]}: a world count is at least 1")
    rev = subprocess.run(["git", "rev-parse", "--short", args.baseline_ref], cwd=ROOT, capture_output=True, text=True)
    if rev.returncode != 0:
        raise SystemExit(f"--baseline-ref {args.baseline_ref!r}: not a commit of this repository")
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        before = os.path.join(tmp, "before")
        subprocess.run(["git", "worktree", "add", "--detach", before, args.baseline_ref], cwd=ROOT, check=True,
                       capture_output=True)
        try:
            env = {**os.environ, "XSIM_ROLL_CACHE": os.path.join(tmp, "rolls"), "OMP_NUM_THREADS": "1"}
            for tree in (before, ROOT):  # warm-up: compiles, and fills the roll cache
                run_side(tree, 12, args.device, env)
            for n in args.worlds:
                b = run_side(before, n, args.device, env)
                a = run_side(ROOT, n, args.device, env)
                row = {"worlds": n, "before": b, "after": a, "ratio_total": b["total_s"] / a["total_s"]}
                rows.append(row)
                print(json.dumps(row), flush=True)
        finally:
            subprocess.run(["git", "worktree", "remove", "--force", before], cwd=ROOT, capture_output=True)
    for r in rows:
        print(f"{r['worlds']:5d} worlds: {r['before']['total_s']:.2f} s -> {r['after']['total_s']:.2f} s "
              f"(x{r['ratio_total']:.1f}); peak memory {r['before']['peak_rss_mb']:.0f} -> {r['after']['peak_rss_mb']:.0f} MB")
    if args.json:
        doc = {"command": "python benchmarks/bench_batch_build.py --worlds " + " ".join(map(str, args.worlds)),
               "baseline_ref": rev.stdout.strip(), "after_ref": head, "device": args.device,
               "machine": os.uname().machine, "cpus": os.cpu_count(), "rows": rows}
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json + ".tmp", "w") as fh:
            json.dump(doc, fh, indent=1)
        os.replace(args.json + ".tmp", args.json)


if __name__ == "__main__":
    main()
