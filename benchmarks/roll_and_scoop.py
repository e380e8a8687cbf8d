"""What one roll and one scoop cost on each backend, measured in one run on one machine.

    python benchmarks/roll_and_scoop.py --out reports/roll-and-scoop    # every installed backend that scoops
    python benchmarks/roll_and_scoop.py --backend mujoco --backend warp

Per backend, one after the other in this process: the staged roll of ``xsim validate --roll 60``
(built from the shared roll scene, ``xsim.roll.roll_to_rest``), then the seed scoop of
bowl-medium / 10 balls (``xsim.scoop.rollout.run_scoop`` without the rolled-hand cache, so it
rolls again in its own bucket, settles, sweeps, lifts and holds). Each is timed twice: wall
seconds (``time.perf_counter``) and this process's CPU seconds (``time.process_time``, every
thread), build included; the scoop also gives its phases' wall times. Kernel compilation (Warp,
Newton) falls in the first build of a process: the roll pays it, not the scoop. Quote CPU
seconds on a shared machine and ratios within one run; absolute times say nothing across
machines.

``OUT/roll-and-scoop.json`` is rewritten after every backend (``xsim.io.write_json``) and a
finished backend is skipped on the next start (``--fresh`` measures everything again);
``OUT/summary.md`` is the table. A backend that is not installed or fails is a row with its
reason, not a stop.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import traceback
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from xsim.backends.base import BackendUnavailable, backend_versions, get_backend, installed_backends  # noqa: E402
from xsim.io import atomic_write_text, write_json  # noqa: E402

ROLL_DEG = 60.0
CONTAINER, MEDIA = "bowl-medium", "10-balls"


def _timed(fn):
    w, c = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w, time.process_time() - c


def measure(backend: str) -> dict:
    from xsim.roll import roll_to_rest
    from xsim.scene import roll_scene
    from xsim.scoop.media import scoop_scene
    from xsim.scoop.rollout import run_scoop
    from xsim.scoop.trajectory import seed_trajectory

    try:
        cls = get_backend(backend)
    except BackendUnavailable as err:
        return {"backend": backend, "error": f"unavailable: {err}"}
    row: dict = {"backend": backend}
    try:
        roll, wall, cpu = _timed(lambda: roll_to_rest(cls.build(roll_scene(ROLL_DEG))))
        row["roll"] = {"roll_deg": ROLL_DEG, "wall_s": wall, "cpu_s": cpu, "stable": roll.stable,
                       "half_angle_deg": roll.half_angle_deg,
                       "sim_s": roll.sim_s}
        traj, spec = seed_trajectory(CONTAINER)
        scene = scoop_scene(CONTAINER, MEDIA, spec, roll_deg=traj.roll_bucket_deg)
        res, wall, cpu = _timed(lambda: run_scoop(backend, scene, use_cache=False, media=MEDIA))
        row["scoop"] = {"container": CONTAINER, "media": MEDIA, "wall_s": wall, "cpu_s": cpu,
                        "phase_wall_s": res.phase_wall_s, "sim_s": res.sim_s, "scooped": res.scooped,
                        "overflow": res.overflow, "remaining": res.remaining, "through_sheet": res.through_sheet,
                        "collision": res.collision, "verdict": res.verdict, "settings": res.settings}
    except Exception as err:  # a failure is a result: recorded with where it happened
        row["error"] = f"{type(err).__name__}: {err}"
        row["traceback"] = traceback.format_exc(limit=4)
    return row


def summary(doc: dict) -> str:
    rows = doc["rows"]
    ref = rows.get("mujoco", {}).get("scoop", {}).get("cpu_s")
    lines = ["# One roll and one scoop per backend, one run", "",
             f"Host: {doc['host']}. Roll {ROLL_DEG:g} deg (the validate scene); scoop: the seed trajectory, "
             f"{CONTAINER} / {MEDIA}, without the rolled-hand cache. Seconds; CPU is this process's.", "",
             "| backend | roll CPU | roll wall | scoop CPU | scoop wall | scoop CPU / MuJoCo's | scooped/overflow/remaining | verdict |",
             "|---|---|---|---|---|---|---|---|"]
    for name, r in rows.items():
        if "error" in r:
            lines.append(f"| {name} | {r['error']} | | | | | | |")
            continue
        ro, sc = r["roll"], r["scoop"]
        ratio = f"{sc['cpu_s'] / ref:.2f}" if ref else "-"
        lines.append(f"| {name} | {ro['cpu_s']:.1f} | {ro['wall_s']:.1f} | {sc['cpu_s']:.1f} | {sc['wall_s']:.1f} | "
                     f"{ratio} | {sc['scooped']}/{sc['overflow']}/{sc['remaining']} | {sc['verdict']} |")
    lines += ["", f"Versions: {doc['versions']}"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", action="append", help="backend (repeatable); default: every installed one that scoops")
    ap.add_argument("--out", type=Path, default=Path("reports/roll-and-scoop"))
    ap.add_argument("--fresh", action="store_true", help="measure every backend again")
    a = ap.parse_args(argv)
    backends = a.backend or [b for b in installed_backends() if get_backend(b).can("particles")]
    path = a.out / "roll-and-scoop.json"
    doc = json.loads(path.read_text()) if path.exists() and not a.fresh else {"rows": {}}
    doc.update(host=f"{platform.node()}, {platform.processor() or platform.machine()}, python {platform.python_version()}",
               versions={b: v.get("version") for b, v in backend_versions(backends).items()})
    for b in backends:
        if b in doc["rows"] and "error" not in doc["rows"][b]:
            continue
        print(f"{b} ...", flush=True)
        doc["rows"][b] = measure(b)
        write_json(path, doc)
        atomic_write_text(a.out / "summary.md", summary(doc))
        print(summary(doc), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
