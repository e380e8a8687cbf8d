"""Collect GPU calls' raw outputs (``gpu_session.sh measure``, ``sidebyside``) into reports/gpu/summary.json.

    python benchmarks/gpu_summary.py reports/gpu/h200-native reports/gpu/h100-sidebyside

Each folder is what one call returned ($OUT, copied under reports/gpu/), with its card.txt. Every
figure in the summary names the card it was measured on; where two folders measured the same
figure, the later folder's stands. Figures no call measured are null. The README and docs/gpu.md
quote this file (``xsim docs``). Older calls measured two step kernels (one-launch, per-launch) and
two world states (shared, global); rows without these keys are the one step, counted as one-launch
and global.
"""

from __future__ import annotations

import argparse
import json
import os
import re
from pathlib import Path


def _read(path: Path):
    return json.loads(path.read_text()) if path.exists() else None


def _card(folder: Path) -> str | None:
    lines = (folder / "card.txt").read_text().strip().splitlines() if (folder / "card.txt").exists() else []
    return lines[-1].split(",")[0].strip() if lines else None


def _by_worlds(rows, key: str, **match) -> dict:
    return {str(r["worlds"]): r[key] for r in rows if key in r and all(r.get(k, v) == v for k, v in match.items())}


_STEP_LINE = re.compile(r"^\s*(?:(?P<kernel>one-launch|per-launch)\s+)?(?P<worlds>\d+) worlds,\s+(?P<observe>device|host) observation,"
                        r"\s+(?P<workers>\d+) observers:\s+(?P<wall>[\d.]+) ms per control step \(engine (?P<engine>[\d.]+), "
                        r"observe (?P<obs>[\d.]+)\)")


def _control_step_rows(folder: Path):
    """The control-step rows of ``scoop-control-step.json``, or, where that file did not come back (a
    device call returns a few files only), the same rows read from the call's console output
    (``measure-output.txt``: ``bench_warp_scoop.py``'s lines). A row whose world count was measured
    first in its call includes the compilation of what the kernel cache lacked: ``first_in_call``."""
    rows = _read(folder / "scoop-control-step.json")
    if rows is not None or not (folder / "measure-output.txt").exists():
        return rows
    rows = []
    for line in (folder / "measure-output.txt").read_text().splitlines():
        m = _STEP_LINE.match(line)
        if m:
            kernel = {"step_kernel": m["kernel"]} if m["kernel"] else {}  # older calls name the step kernel
            rows.append({**kernel, "worlds": int(m["worlds"]), "observe": m["observe"],
                         "observe_workers": int(m["workers"]), "wall_s_per_control_step": float(m["wall"]) / 1e3,
                         "engine_step_s_per_control_step": float(m["engine"]) / 1e3,
                         "observe_s_per_control_step": float(m["obs"]) / 1e3, "first_in_call": not rows})
    return rows or None


def summarise(folders: list[Path]) -> dict:
    out: dict = {"optimize_paper_scale_wall_s": None, "optimize_popsize256_wall_s": None}
    for folder in folders:
        card, source = _card(folder), folder.name
        for kernel, key in (("one-launch", "warp_world_substeps_per_s"), ("per-launch", "warp_world_substeps_per_s_per_launch")):
            for prec in ("float32", "float64"):
                data = _read(folder / f"cloth-{kernel}-{prec}.json")
                if data:
                    entry = out.setdefault(key, {})
                    # the default world state's rows (global, the setting's default; files from before the
                    # setting have no world_state and count as global); world counts this call did not
                    # measure keep an earlier call's figure where that call had the same card
                    figures = _by_worlds(data["rows"], "world_substeps_per_s", world_state="global")
                    if entry.get("card") == card:
                        figures = {**entry.get(prec, {}), **figures}
                        sources = entry.get("sources", [entry.get("source")])
                    else:
                        entry.clear()
                        sources = []
                    entry[prec] = dict(sorted(figures.items(), key=lambda kv: int(kv[0])))
                    entry["card"], entry["source"] = card, source
                    entry["sources"] = sources + [source] if source not in sources else sources
                    states = {r.get("world_state") for r in data["rows"]} - {None}
                    if kernel == "one-launch" and states:
                        by = out.setdefault("warp_world_substeps_per_s_by_world_state", {})
                        by[prec] = {st: _by_worlds(data["rows"], "world_substeps_per_s", world_state=st) for st in sorted(states)}
                        by["card"], by["source"] = card, source
                    same = _read(folder / f"cloth-one-launch-{prec}.json")
                    if kernel == "per-launch" and same:  # the one-launch figure of the same call, for the ratio
                        entry.setdefault("one_launch_same_call", {})[prec] = _by_worlds(same["rows"], "world_substeps_per_s")
                    if kernel == "one-launch":
                        frac = out.setdefault("warp_bandwidth_fraction", {})
                        frac[prec] = _by_worlds(data["rows"], "bandwidth_fraction")
                        frac["card"], frac["source"] = card, source
        scoop = _control_step_rows(folder)
        if scoop:
            # observed on the device (the batch's default) and on the host; files from before the
            # device observation have no "observe" and count as host
            pairs = [(("one-launch", "device"), "scoop_control_step_ms"), (("one-launch", "host"), "scoop_control_step_ms_host_observation"),
                     (("per-launch", "host"), "scoop_control_step_ms_per_launch")]
            for (kernel, where), key in pairs:
                rows = [r for r in scoop if r.get("step_kernel", "one-launch") == kernel and r.get("observe", "host") == where
                        and r.get("observed", True) and not r.get("first_in_call")
                        and r.get("world_state", "global") == "global"]  # the setting's default
                if not rows:
                    continue
                out[key] = {**{str(r["worlds"]): 1e3 * r["wall_s_per_control_step"] for r in rows},
                            "engine": {str(r["worlds"]): 1e3 * r["engine_step_s_per_control_step"] for r in rows},
                            **({"observation": {str(r["worlds"]): 1e3 * r["observe_s_per_control_step"] for r in rows}}
                               if all("observe_s_per_control_step" in r for r in rows) else {}),
                            "observers": rows[0]["observe_workers"] if rows else None, "observed_on": where,
                            "card": card, "source": source}
            states = sorted({r.get("world_state") for r in scoop if r.get("observe") == "device"} - {None})
            if len(states) > 1:  # the same control step with the world state in shared memory and in global memory
                out["scoop_control_step_ms_by_world_state"] = {
                    st: {str(r["worlds"]): 1e3 * r["wall_s_per_control_step"] for r in scoop
                         if r.get("world_state") == st and r.get("observe") == "device" and r.get("step_kernel") == "one-launch"}
                    for st in states} | {"card": card, "source": source}
        for pop in ("10", "256"):
            run = _read(folder / f"optimize-{pop}-result.json") or _read(folder / f"optimize-{pop}-checkpoint.json")
            if run and run.get("history"):
                entry = out.setdefault("optimize_generation_wall_s", {})
                entry[pop] = [h["wall_s"] for h in run["history"]]
                seed = (run.get("seed_evaluation") or {}).get("wall_s")
                if seed is not None:
                    entry.setdefault("seed_evaluation", {})[pop] = seed
                entry["card"], entry["source"] = card, source
            done = _read(folder / f"optimize-{pop}.json")
            if done and done.get("exit") == 0 and done.get("generations") == 30:
                # the run folder's wall time counts every call that ran it (a run resumed over several calls)
                result = _read(folder / f"optimize-{pop}-result.json") or {}
                key = {"10": "optimize_paper_scale_wall_s", "256": "optimize_popsize256_wall_s"}[pop]
                out[key] = {"wall_s": result.get("wall_s", done["wall_s"]), "card": card, "source": source}
        check = _read(folder / "cuda-check.json")
        if check:  # CPU against CUDA counts: the seed scoop and a robust one (the optimum), where measured
            entry = out.setdefault("cpu_cuda_scoop_counts", {})
            for key, counts, equal in (("seed", check.get("scoop"), check.get("scoop_counts_equal")),
                                       ("optimum", (check.get("optimum") or {}).get("counts"),
                                        (check.get("optimum") or {}).get("counts_equal"))):
                if counts:
                    entry[key] = {"counts": counts, "equal": equal, "card": card, "source": source}
            if check.get("optimum"):
                entry["optimum"]["friction"] = check["optimum"].get("friction")
        for prec in ("float32", "float64"):
            engine = _read(folder / f"scoop-engine-{prec}.json")
            if engine:
                entry = out.setdefault("warp_scoop_engine_world_steps_per_s", {})
                entry[prec] = _by_worlds(engine, "world_steps_per_s")
                entry["card"], entry["source"] = card, source
        for name in ("mjwarp-roll60.json", "mjwarp-scoop.json", "mjwarp.json"):
            data = _read(folder / name)
            if data:
                entry = out.setdefault("mjwarp_world_steps_per_s", {})
                for r in data["rows"]:
                    if "world_steps_per_s" in r:
                        entry.setdefault(r["scene"], {})[str(r["worlds"])] = r["world_steps_per_s"]
                    else:
                        entry.setdefault(f"{r['scene']}_errors", {})[str(r["worlds"])] = r.get("error")
                entry["card"], entry["source"] = card, source
                # our solver's figures of the same call, so that a ratio compares two things measured together
                same = entry["warp_same_call"] = {}
                for prec in ("float32", "float64"):
                    cloth, engine = _read(folder / f"cloth-one-launch-{prec}.json"), _read(folder / f"scoop-engine-{prec}.json")
                    same[f"roll60_{prec}_world_substeps_per_s"] = (
                        _by_worlds(cloth["rows"], "world_substeps_per_s", world_state="global") if cloth else {})
                    same[f"scoop_{prec}_world_steps_per_s"] = _by_worlds(engine, "world_steps_per_s") if engine else {}
    # the card of the newest call, and every call's: each figure above names its own card and call
    out["cards"] = {folder.name: _card(folder) for folder in folders}
    out["card"] = _card(folders[-1]) if folders else None
    if "scoop_control_step_ms" not in out and "scoop_control_step_ms_host_observation" in out:
        out["scoop_control_step_ms"] = out["scoop_control_step_ms_host_observation"]  # no device-observed figure yet
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folders", type=Path, nargs="+", help="the calls' folders, oldest first")
    ap.add_argument("--out", type=Path, default=Path("reports/gpu/summary.json"))
    args = ap.parse_args()
    summary = summarise(args.folders)
    tmp = args.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(summary, indent=1) + "\n")
    os.replace(tmp, args.out)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
