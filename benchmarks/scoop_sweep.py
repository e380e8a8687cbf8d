"""The scoop sweep: ``xsim scoop`` (the seed trajectory) on every backend x container x media.

    python benchmarks/scoop_sweep.py --out reports/scoop-sweep            # everything, resumable
    python benchmarks/scoop_sweep.py --backend warp --media 10-balls --timeout 600
    python benchmarks/scoop_sweep.py --backend mujoco --media 10-balls --hand sheet spoon --out reports/soft-vs-rigid
    python benchmarks/scoop_sweep.py --backend mujoco --container bowl-medium --media rice-150 rice rice-600 \
        --params K1,K2,A1,B1,DANGLE --seeds 3 --out reports/rice-grain-count   # one trajectory, pours 0-2

Each combination runs as its own ``python -m xsim scoop --json`` process under a wall-time limit,
so a run that stalls or crashes is recorded as a result ("timeout after N s", "exit 1: ...")
instead of stopping the sweep. Finished combinations are kept in ``OUT/<backend>-<container>-
<media>.json`` (written atomically by ``xsim scoop``) and skipped on the next start, so a killed
sweep resumes (``--summarise-only`` tabulates what is there, "not run" for the rest). ``OUT/summary.md`` and ``OUT/summary.json`` are rewritten after every run, with
the check ``scooped + overflow + remaining + through_sheet == n_particles`` per row (a result
written before ``through_sheet`` existed counts it 0) and each row's verdict. ``--hand sheet
spoon`` runs both hand models (the rigid spoon's files end in ``-spoon``) and adds
``OUT/soft-vs-rigid.md`` and ``.png``: per container, the soft hand's count beside the rigid spoon's.
``--params`` replaces the seed trajectory by one theta (``xsim scoop --params``) and ``--seeds N``
runs pours 0..N-1 of each combination (files end in ``-seedK`` for K > 0).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from xsim.containers import CONTAINERS  # noqa: E402
from xsim.io import atomic_write_bytes, atomic_write_text, write_json  # noqa: E402

BACKENDS = ("mujoco", "warp", "pybullet")
MEDIA = ("10-balls", "20-balls")
KEYS = ("scooped", "overflow", "remaining", "through_sheet", "verdict", "collision", "unreached", "loss", "n_particles",
        "wall_s")


def run_one(out: Path, backend: str, container: str, media: str, timeout: float, run: bool = True,
            hand: str = "sheet", params: str | None = None, seed: int = 0) -> dict:
    stem = f"{backend}-{container}-{media}" + ("" if hand == "sheet" else f"-{hand}") + (f"-seed{seed}" if seed else "")
    path, failed = out / f"{stem}.json", out / f"{stem}.failed.json"
    tag = {"backend": backend, "container": container, "media": media, "hand": hand, "pour": seed}
    if path.exists():
        return {**tag, **json.loads(path.read_text())}
    if failed.exists():
        return {**tag, **json.loads(failed.read_text())}
    if not run:
        return {**tag, "error": "not run", "wall_s": 0.0}
    cmd = [sys.executable, "-m", "xsim", "scoop", "--backend", backend, "--container", container, "--media", media,
           "--hand", hand, "--seed", str(seed), "--json", str(path), *(["--params", params] if params else [])]
    start = time.perf_counter()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        err = None if proc.returncode == 0 else f"exit {proc.returncode}: {(proc.stderr or proc.stdout).strip()[-300:]}"
    except subprocess.TimeoutExpired:
        err = f"timeout after {timeout:.0f} s (killed)"
    if err is None and path.exists():
        return {**tag, **json.loads(path.read_text())}
    row = {**tag, "error": err, "wall_s": time.perf_counter() - start}
    write_json(failed, row)
    return row


def summary(rows: list[dict]) -> str:
    lines = ["| backend | container | media | scooped | overflow | remaining | through sheet | n | sum ok | collision "
             "| unreached | loss | verdict | wall s | note |", "|" + "---|" * 15]
    for r in rows:
        where = (f"| {r['backend']} | {r['container']}" + ("" if r["hand"] == "sheet" else f" ({r['hand']})")
                 + (f", pour {r['pour']}" if r.get("pour") else ""))
        if r.get("error"):
            lines.append(f"{where} | {r['media']} | - | - | - | - | - | - | - | - | - | - | "
                         f"{r['wall_s']:.0f} | {r['error']} |")
            continue
        through = r.get("through_sheet") or 0
        ok = r["scooped"] + r["overflow"] + r["remaining"] + through == r["n_particles"]
        note = r.get("failure") or ""
        lines.append(f"{where} | {r['media']} | {r['scooped']} | {r['overflow']} | "
                     f"{r['remaining']} | {through} | {r['n_particles']} | {'yes' if ok else 'NO'} | {r['collision']} | "
                     f"{r['unreached']} | {r['loss']:+.3f} | {r.get('verdict') or '-'} | {r['wall_s']:.0f} | {note} |")
    return "\n".join(lines) + "\n"


def soft_vs_rigid(rows: list[dict]) -> str:
    """Per backend, container and media: the soft sheet's scoop beside the rigid spoon's."""
    by = {(r["backend"], r["container"], r["media"], r["hand"]): r for r in rows}

    def cell(r: dict | None) -> str:
        if r is None or r.get("error"):
            return "-" if r is None else r["error"]
        flag = "" if (r.get("verdict") or "ok") == "ok" else f", {r['verdict']}"
        return f"{r['scooped']}/{r['n_particles']} (spilled {r['overflow']}, collision {r['collision']}{flag})"

    lines = ["| backend | container | media | soft sheet: scooped | rigid spoon: scooped | sheet - spoon |",
             "|---|---|---|---|---|---|"]
    totals: dict[tuple, list[int]] = {}
    for b, c, m in dict.fromkeys((r["backend"], r["container"], r["media"]) for r in rows):
        sheet, spoon = by.get((b, c, m, "sheet")), by.get((b, c, m, "spoon"))
        both = all(x is not None and not x.get("error") for x in (sheet, spoon))
        diff = f"{sheet['scooped'] - spoon['scooped']:+d}" if both else "-"
        if both:
            t = totals.setdefault((b, m), [0, 0, 0])
            t[0], t[1], t[2] = t[0] + sheet["scooped"], t[1] + spoon["scooped"], t[2] + sheet["n_particles"]
        lines.append(f"| {b} | {c} | {m} | {cell(sheet)} | {cell(spoon)} | {diff} |")
    for (b, m), (a, s, n) in totals.items():
        lines.append(f"| {b} | all | {m} | {a}/{n} ({100 * a / n:.0f} %) | {s}/{n} ({100 * s / n:.0f} %) | {a - s:+d} |")
    return "\n".join(lines) + "\n"


def soft_vs_rigid_png(rows: list[dict]) -> bytes:
    """Grouped bars: scooped per container, the soft sheet beside the rigid spoon, per backend."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = [r for r in rows if not r.get("error") and r.get("scooped") is not None and not r.get("pour")]
    backends = list(dict.fromkeys(r["backend"] for r in ok))
    containers = list(dict.fromkeys(r["container"] for r in ok))
    fig, axes = plt.subplots(len(backends), 1, figsize=(11, 3.2 * len(backends)), squeeze=False)
    for ax, b in zip(axes[:, 0], backends):
        for k, (hand, colour) in enumerate((("sheet", "tab:blue"), ("spoon", "tab:gray"))):
            vals = [next((r["scooped"] for r in ok if (r["backend"], r["container"], r["hand"]) == (b, c, hand)), 0)
                    for c in containers]
            ax.bar([i + (k - 0.5) * 0.4 for i in range(len(containers))], vals, 0.4, color=colour,
                   label={"sheet": "soft sheet (SCU-Hand)", "spoon": "rigid spoon"}[hand])
        ax.set_xticks(range(len(containers)), containers, rotation=30, ha="right")
        ax.set_ylabel("scooped")
        ax.set_title(f"{b}: seed trajectory, {', '.join(dict.fromkeys(r['media'] for r in ok))}")
        ax.legend(loc="upper right")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("reports/scoop-sweep"))
    ap.add_argument("--backend", nargs="*", default=list(BACKENDS))
    ap.add_argument("--container", nargs="*", default=list(CONTAINERS))
    ap.add_argument("--media", nargs="*", default=list(MEDIA))
    ap.add_argument("--hand", nargs="*", default=["sheet"], choices=("sheet", "spoon"))
    ap.add_argument("--params", help="k1,k2,a1,b1,dangle for every run (default: each container's seed)")
    ap.add_argument("--seeds", type=int, default=1, help="pours 0..N-1 of each combination")
    ap.add_argument("--timeout", type=float, default=900.0, help="wall seconds per run before it is killed")
    ap.add_argument("--summarise-only", action="store_true", help="run nothing: tabulate what OUT holds")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for backend in args.backend:
        for container in args.container:
            for media in args.media:
                for hand, pour in ((h, k) for h in args.hand for k in range(args.seeds)):
                    r = run_one(args.out, backend, container, media, args.timeout, run=not args.summarise_only,
                                hand=hand, params=args.params, seed=pour)
                    rows.append({k: r.get(k) for k in ("backend", "container", "media", "hand", "pour", "error",
                                                       "failure", "scooped_g", *KEYS)})
                    print(json.dumps(rows[-1]), flush=True)
                    atomic_write_text(args.out / "summary.md", summary(rows))
                    write_json(args.out / "summary.json", rows)
                    if len(args.hand) > 1:
                        atomic_write_text(args.out / "soft-vs-rigid.md", soft_vs_rigid(rows))
                        atomic_write_bytes(args.out / "soft-vs-rigid.png", soft_vs_rigid_png(rows))


if __name__ == "__main__":
    main()
