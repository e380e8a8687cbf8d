"""Collect one GPU call's raw outputs (``gpu_session.sh native`` and ``mjwarp``) into reports/gpu/.

    python benchmarks/gpu_summary.py GPU_OUT_DIR [--reports reports/gpu]

Copies the raw files (card.txt, *.json, *.txt) into ``REPORTS/raw/`` and writes
``REPORTS/summary.json``: the card, world-substeps/s per precision and world count for each step
kernel, the scoop control step's wall and engine time per world count, MJWarp's world-steps/s
(where measured) and the optimiser's wall times (null until measured). Figures that a call did
not measure keep the value of an earlier summary, with the card that measured them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path


def _read(path: Path):
    return json.loads(path.read_text()) if path.exists() else None


def _atomic_json(path: Path, data) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    os.replace(tmp, path)


def summarise(raw: Path, previous: dict | None) -> dict:
    card = (raw / "card.txt").read_text().strip().splitlines()[-1] if (raw / "card.txt").exists() else None
    out = dict(previous or {})
    out["card"] = card
    cloth: dict = {}
    for kernel in ("one-launch", "per-launch"):
        for prec in ("float32", "float64"):
            data = _read(raw / f"cloth-{kernel}-{prec}.json")
            if not data:
                continue
            cloth.setdefault(kernel, {})[prec] = {str(r["worlds"]): r["world_substeps_per_s"] for r in data["rows"]}
            cloth.setdefault(f"{kernel}_bandwidth_fraction", {})[prec] = {
                str(r["worlds"]): r.get("bandwidth_fraction") for r in data["rows"]}
    if cloth:
        out["warp_world_substeps_per_s"] = cloth.get("one-launch", {})
        out["warp_world_substeps_per_s_per_launch"] = cloth.get("per-launch", {})
        out["warp_bandwidth_fraction"] = cloth.get("one-launch_bandwidth_fraction", {})
        out["warp_cloth_card"] = card
    scoop = _read(raw / "scoop-control-step.json")
    if scoop:
        for kernel, key in (("one-launch", "scoop_control_step_ms"), ("per-launch", "scoop_control_step_ms_per_launch")):
            rows = [r for r in scoop if r.get("step_kernel", "one-launch") == kernel]
            out[key] = {str(r["worlds"]): 1e3 * r["wall_s_per_control_step"] for r in rows}
            out[key.replace("control_step_ms", "engine_ms")] = {
                str(r["worlds"]): 1e3 * r["engine_step_s_per_control_step"] for r in rows}
        out["scoop_card"] = card
    mj = _read(raw / "mjwarp.json")
    if mj:
        rows = mj["rows"] if isinstance(mj, dict) and "rows" in mj else mj
        out["mjwarp_world_steps_per_s"] = {str(r["worlds"]): r["world_steps_per_s"] for r in rows}
        out["mjwarp_card"] = card
    out.setdefault("optimize_paper_scale_wall_s", None)
    out.setdefault("optimize_popsize256_wall_s", None)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("raw", type=Path, help="the folder a GPU call returned ($OUT)")
    ap.add_argument("--reports", type=Path, default=Path("reports/gpu"))
    args = ap.parse_args()
    dest = args.reports / "raw"
    dest.mkdir(parents=True, exist_ok=True)
    for f in sorted(args.raw.iterdir()):
        if f.is_file() and f.suffix in (".json", ".txt"):
            shutil.copyfile(f, dest / f.name)
    summary = summarise(dest, _read(args.reports / "summary.json"))
    _atomic_json(args.reports / "summary.json", summary)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
