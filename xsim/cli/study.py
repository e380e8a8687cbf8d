"""The study commands: ``xsim bench``, ``xsim stability``, ``xsim report``, ``xsim select``,
``xsim fidelity``, ``xsim sensitivity``.

Added to the main app by ``register(app)``; heavy work is imported inside each command.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.console import Console
from rich.table import Table

__all__ = ["register"]

console = Console()


def _floats(text: str, what: str) -> list[float]:
    from .common import UserError

    try:
        vals = [float(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise UserError(f"{what} {text!r}: expected comma-separated numbers, e.g. 0.5,1,2") from None
    if not vals or not all(math.isfinite(v) and v > 0 for v in vals):
        raise UserError(f"{what} {text!r}: expected positive numbers")
    return vals


def _ints(text: str, what: str) -> list[int]:
    from .common import UserError

    vals = _floats(text, what)
    if any(v != int(v) or v < 1 for v in vals):
        raise UserError(f"{what} {text!r}: expected whole numbers >= 1")
    return [int(v) for v in vals]


def _fmt(v, spec=".2f") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float) and not math.isfinite(v):
        return "nan"
    return format(v, spec)


def _load(paths: list[Path]) -> list[dict]:
    from .common import UserError
    from ..studies.report import ReportError, load_documents

    try:
        return [d for _, d in load_documents(paths)]
    except ReportError as err:
        raise UserError(str(err)) from None


def bench(
    out: Annotated[Path, typer.Option("--json", help="result JSON (written after every cell; resumed from)")] = Path("bench.json"),
    backend: Annotated[Optional[list[str]], typer.Option(help="backend (repeatable); default: all installed")] = None,
    roll: Annotated[str, typer.Option(help="roll angles, comma-separated (20-120)")] = "60",
    rings: Annotated[str, typer.Option(help="mesh rings to sweep, comma-separated")] = "2,3,4,6",
    dt_factors: Annotated[str, typer.Option(help="dt sweep, factors of each backend's default")] = "0.5,1,2,4",
    substeps_factors: Annotated[str, typer.Option(help="substeps sweep, factors of the default")] = "0.5,1,2",
    iterations_factors: Annotated[str, typer.Option(help="solver iterations sweep, factors of the default")] = "0.25,0.5,1,2",
    effects: Annotated[bool, typer.Option("--effects/--no-effects", help="also time optional effects on and off")] = True,
    effect_rings: Annotated[int, typer.Option(help="mesh rings of the effect-cost runs")] = 3,
    no_gravity: Annotated[bool, typer.Option("--no-gravity", help="roll without gravity")] = False,
    grip: Annotated[bool, typer.Option("--grip/--hang", help="the roll held by the mount (default) or by the apex "
                                                             "alone (diagnosis)")] = True,
    grid: Annotated[Optional[str], typer.Option(help="settings axes swept as a full grid, comma-separated "
                                                     "(e.g. substeps,iterations); the others one at a time")] = None,
    model: Annotated[bool, typer.Option("--model/--no-model", help="compare every cell with the shared model's "
                                                                 "static minimum (the exact backend)")] = True,
    fresh: Annotated[bool, typer.Option("--fresh", help="ignore finished cells in the JSON and rerun all")] = False,
    rerun: Annotated[Optional[list[str]], typer.Option(help="rerun this backend's cells even if finished (repeatable)")] = None,
    plot: Annotated[Optional[Path], typer.Option(help="folder for the speed-accuracy plots (default: beside the JSON)")] = None,
) -> None:
    """Accuracy versus time: sweep mesh, time step, substeps, iterations per backend; effect costs."""
    from ..studies.bench import BenchConfig, plot_bench, run_bench
    from .common import UserError, _backends, _roll, check_output_dir, check_output_file

    check_output_file(out, "--json")
    if plot is not None:
        check_output_dir(plot, "--plot")
    rolls = [_roll(r.strip()) for r in roll.split(",") if r.strip()]
    grid_axes = [a.strip() for a in (grid or "").split(",") if a.strip()]
    allowed = ("dt", "substeps", "iterations")
    bad = [a for a in grid_axes if a not in allowed]
    if bad or len(grid_axes) == 1 or len(set(grid_axes)) != len(grid_axes):
        raise UserError(f"--grid {grid!r}: expected two or more distinct axes of {', '.join(allowed)}, "
                        "comma-separated")
    config = BenchConfig(backends=_backends(backend), rolls_deg=rolls, rings=_ints(rings, "--rings"),
                         dt_factors=_floats(dt_factors, "--dt-factors"),
                         substeps_factors=_floats(substeps_factors, "--substeps-factors"),
                         iterations_factors=_floats(iterations_factors, "--iterations-factors"),
                         gravity=not no_gravity, grip=grip, effects=effects, effect_rings=effect_rings, grid=grid_axes,
                         model=model)
    with console.status("benchmarking") as status:
        doc = run_bench(config, out, resume=not fresh, rerun_backends=tuple(rerun or ()),
                        progress=lambda i, n, cid: status.update(f"[{i}/{n}] {cid}"))
    t = Table(title="speed-accuracy (errors: half-angle deg, out-of-round mm; energy: elastic energy over the model's)")
    for col in ("backend", "roll", "cell", "status", "half-angle", "err cone", "err finest", "Chamfer finest mm",
                "err model", "round err model", "energy", "wall s", "cpu s", "settled"):
        t.add_column(col, justify="right")
    for c in sorted(doc["cells"].values(), key=lambda c: (c["roll_deg"], c["backend"], c.get("cpu_s") or 0)):
        t.add_row(c["backend"], f"{c['roll_deg']:g}", c["label"], c["status"], _fmt(c.get("half_angle_deg")),
                  _fmt(c.get("half_angle_err_vs_cone_deg"), "+.2f"), _fmt(c.get("half_angle_err_vs_finest_deg"), "+.2f"),
                  _fmt(c.get("chamfer_vs_finest_mm")), _fmt(c.get("half_angle_err_vs_model_deg"), "+.2f"),
                  _fmt(c.get("out_of_round_err_vs_model_mm"), "+.2f"), _fmt(c.get("elastic_energy_ratio_vs_model")),
                  _fmt(c.get("wall_s"), ".1f"), _fmt(c.get("cpu_s"), ".1f"), _fmt(c.get("settled")))
    console.print(t)
    t = Table(title="time to a half-angle error <= 1 deg (wall s); to the model's targets (CPU s)")
    for col in ("backend", "roll", "vs developable cone", "vs own finest", "within the model's targets"):
        t.add_column(col)
    within = doc["summary"].get("within_model_targets", {})
    for name, per in doc["summary"]["time_to_1deg"].items():
        for r, v in per.items():
            w = within.get(name, {}).get(r, {})
            best = w.get("settled") or w.get("any")
            tail = ("never" if best is None else
                    f"{best['cpu_s']:.1f} s ({best['label']}{'' if w.get('settled') else ', not settled'})")
            t.add_row(name, r, *[f"{x['wall_s']:.1f} s ({x['label']})" if x else "never" for x in (v["vs_cone"], v["vs_finest"])],
                      tail)
    console.print(t)
    if doc.get("effects"):
        t = Table(title="cost of optional effects (wall s per simulated s)")
        for col in ("backend", "effect", "status", "without", "with", "ratio"):
            t.add_column(col, justify="right")
        for e in doc["effects"].values():
            t.add_row(e["backend"], e["effect"], e["status"], _fmt(e.get("without", {}).get("wall_per_sim_s")),
                      _fmt(e.get("with", {}).get("wall_per_sim_s")), _fmt(e.get("cost_ratio")))
        console.print(t)
    folder = plot or out.parent
    for r in rolls:
        path = folder / f"{out.stem}_roll{r:g}.png"
        folder.mkdir(parents=True, exist_ok=True)
        plot_bench(doc, r, path)
        console.print(f"wrote {path}")
    console.print(f"wrote {out} ({doc['resumed']} cells resumed)")


def stability(
    out: Annotated[Path, typer.Option("--json", help="result JSON (written after every cell; resumed from)")] = Path("stability.json"),
    backend: Annotated[Optional[list[str]], typer.Option(help="backend (repeatable); default: all installed")] = None,
    case: Annotated[Optional[list[str]], typer.Option(help="case (repeatable); default: all")] = None,
    quick: Annotated[bool, typer.Option("--quick", help="only the default-settings subset the tests run")] = False,
    roll: Annotated[str, typer.Option(help="base roll angle of cases that do not set their own")] = "60",
    rings: Annotated[str, typer.Option(help="mesh rings (a number or coarse/default/fine)")] = "default",
    fresh: Annotated[bool, typer.Option("--fresh", help="ignore finished cells in the JSON and rerun all")] = False,
    rerun: Annotated[Optional[list[str]], typer.Option(help="rerun this backend's cells even if finished (repeatable)")] = None,
    cell_timeout_s: Annotated[Optional[float], typer.Option(help="stop a cell after this many seconds (a 'timeout' result)")] = None,
    list_cases: Annotated[bool, typer.Option("--list", help="list the cases and exit")] = False,
) -> None:
    """The hard-case suite on every backend: ok / NaN / blow-up / constraint violation / penetration / refused."""
    from .common import UserError, _backends, _roll, check_output_file
    from ..studies.stability import CASES, QUICK_CASES, cell_text, run_stability

    if list_cases:
        t = Table(title="stability cases (* changes numerical settings)")
        t.add_column("case")
        t.add_column("what")
        t.add_column("run")
        for c in CASES.values():
            t.add_row(c.name + ("" if c.default_settings else " *"), c.what, c.kind)
        console.print(t)
        return
    if rings.isdigit():
        ring_value: int | str = int(rings)
    elif rings in ("coarse", "default", "fine"):
        ring_value = rings
    else:
        raise UserError(f"--rings {rings}: a whole number or one of coarse, default, fine")
    check_output_file(out, "--json")
    names = list(case) if case else (list(QUICK_CASES) if quick else list(CASES))
    for n in names:
        if n not in CASES:
            raise UserError(f"--case {n}: unknown; allowed: {', '.join(CASES)}")
    backends = _backends(backend)
    with console.status("running the hard cases") as status:
        doc = run_stability(backends, names, _roll(roll), ring_value, out, resume=not fresh,
                            rerun_backends=tuple(rerun or ()), timeout_s=cell_timeout_s,
                            progress=lambda i, n, key: status.update(f"[{i}/{n}] {key}"))
    t = Table(title="hard-case stability (* numerical settings changed)")
    t.add_column("case")
    for b in backends:
        t.add_column(b)
    colour = {"ok": "green", "refused": "yellow"}
    for n in names:
        row = [n + ("" if CASES[n].default_settings else " *")]
        for b in backends:
            c = doc["cells"][f"{n}|{b}"]
            row.append(f"[{colour.get(c['status'], 'red')}]{cell_text(c)}[/]")
        t.add_row(*row)
    console.print(t)
    for c in doc["cells"].values():
        if c["status"] not in ("ok",) and c.get("reason"):
            console.print(f"{c['case']} on {c['backend']}: {c['status']}: {c['reason']}", markup=False, highlight=False)
    console.print(f"wrote {out}")


def report(
    results: Annotated[list[Path], typer.Argument(help="result JSON files (validate, bench, stability, scoop)")],
    out: Annotated[Path, typer.Option("--out", help="output folder")] = Path("report"),
    title: Annotated[str, typer.Option(help="report title")] = "xsim report",
) -> None:
    """A self-contained HTML report (with Markdown and JSON beside it) from result files."""
    from .common import UserError, check_output_dir
    from ..studies.report import ReportError, build_report

    check_output_dir(out, "--out")
    try:
        summary = build_report(results, out, title=title)
    except ReportError as err:
        raise UserError(str(err)) from None
    console.print(f"wrote {out / 'report.html'}, {out / 'report.md'}, {out / 'report.json'} "
                  f"({len(summary['images'])} images; 3D: {', '.join(summary['renderer']) or 'none'})")


def select(
    results: Annotated[list[Path], typer.Argument(help="result JSON files (validate required; stability, bench)")],
    task: Annotated[str, typer.Option(help="roll, cup or scoop: decides the effects the backend must do")] = "roll",
    needs: Annotated[Optional[list[str]], typer.Option(help="another effect the task needs (repeatable)")] = None,
    roll: Annotated[Optional[str], typer.Option(help="roll angle of the task (default: every validate result)")] = None,
    accuracy_weight: Annotated[float, typer.Option(help="weight of fidelity to the cone and the reference")] = 1.0,
    speed_weight: Annotated[float, typer.Option(help="weight of time per rollout")] = 0.5,
    stability_weight: Annotated[float, typer.Option(help="weight of the hard-case suite")] = 0.5,
    half_angle_tol: Annotated[float, typer.Option(help="tolerance, degrees")] = 1.0,
    rim_tol: Annotated[float, typer.Option(help="tolerance, mm")] = 2.0,
    out_of_round_tol: Annotated[float, typer.Option(help="tolerance, mm")] = 2.0,
    max_wall_s: Annotated[Optional[float], typer.Option(help="budget: seconds of wall time per rollout")] = None,
    any_tolerance: Annotated[bool, typer.Option("--any-tolerance", help="rank backends outside the tolerances with the rest")] = False,
    json_path: Annotated[Optional[Path], typer.Option("--json", help="write the recommendation as JSON")] = None,
) -> None:
    """Recommend a backend for a task: fidelity, stability and cost, weighted; the reasons as a table."""
    from .common import UserError, _roll, check_output_file
    from ..io import write_json

    if json_path is not None:
        check_output_file(json_path, "--json")
    from ..scene import EFFECTS
    from ..studies.select import Tolerances, select_backend

    for n in needs or []:
        if n not in EFFECTS:
            raise UserError(f"--needs {n}: unknown effect; allowed: {', '.join(EFFECTS)}")
    for v, n in ((half_angle_tol, "--half-angle-tol"), (rim_tol, "--rim-tol"), (out_of_round_tol, "--out-of-round-tol")):
        if not (math.isfinite(v) and v > 0):
            raise UserError(f"{n} {v}: must be > 0")
    docs = _load(results)
    try:
        doc = select_backend(docs, task=task, needs=tuple(needs or ()), roll_deg=_roll(roll) if roll else None,
                             accuracy_weight=accuracy_weight, speed_weight=speed_weight,
                             stability_weight=stability_weight,
                             tolerances=Tolerances(half_angle_tol, rim_tol, out_of_round_tol),
                             require_tolerance=not any_tolerance, max_wall_s=max_wall_s)
    except ValueError as err:
        raise UserError(str(err)) from None
    w = doc["weights"]
    t = Table(title=f"backend for the {task} task (weights: accuracy {w['accuracy']:g}, speed {w['speed']:g}, "
                    f"stability {w['stability']:g})")
    for col in ("rank", "backend", "score", "accuracy", "speed", "stability", "s / rollout", "eligible",
                "in tolerance", "reasons"):
        t.add_column(col, justify="left" if col == "reasons" else "right")
    for i, r in enumerate(doc["ranking"], 1):
        t.add_row(str(i), r["backend"], _fmt(r["score"]), _fmt(r["accuracy"]), _fmt(r["speed"]), _fmt(r["stability"]),
                  _fmt(r["wall_s"], ".1f"), _fmt(r["eligible"]), _fmt(r["within_tolerance"]), "; ".join(r["reasons"]))
    console.print(t)
    for note in doc["notes"]:
        console.print(f"[yellow]note:[/] {escape(note)}")
    console.print(f"choice: [bold]{doc['choice'] or 'none'}[/]")
    if json_path is not None:
        write_json(json_path, doc)
        console.print(f"wrote {json_path}")


def fidelity(
    backend: Annotated[str, typer.Option(help="backend name")] = "mujoco",
    container: Annotated[str, typer.Option(help="container name (xsim containers)")] = "bowl-medium",
    media: Annotated[str, typer.Option(help="10-balls, 20-balls or rice")] = "10-balls",
    n: Annotated[int, typer.Option("--n", help="candidates (Latin hypercube over the paper's bounds)")] = 30,
    levels: Annotated[Optional[str], typer.Option(help="cheaper levels, comma-separated; default: every one the "
                                                       "backend defines (faithful is always measured)")] = None,
    seed: Annotated[int, typer.Option(help="seed of the candidates' Latin hypercube")] = 0,
    media_seed: Annotated[int, typer.Option(help="seed of the particles' pour (the same for every candidate)")] = 0,
    executor: Annotated[str, typer.Option(help="local (process pool), serial, ray or batch")] = "local",
    workers: Annotated[Optional[int], typer.Option(help="processes (local); default: all cores")] = None,
    out: Annotated[Path, typer.Option(help="output folder (JSON state + Markdown)")] = Path("reports/fidelity"),
    resume: Annotated[bool, typer.Option("--resume", help="continue the study in --out after a kill, or add "
                                                          "levels")] = False,
    objective: Annotated[str, typer.Option(hidden=True, help="scoop (the rollout) or analytic (a stand-in)")] = "scoop",
    analytic_delay: Annotated[float, typer.Option(hidden=True, help="seconds each analytic evaluation sleeps")] = 0.0,
    noise_floor: Annotated[bool, typer.Option("--noise-floor/--no-noise-floor", help="also score every candidate "
                                              "at faithful with the next pour seed: what the pour's randomness "
                                              "leaves of the ranking")] = True,
    hand: Annotated[str, typer.Option(help="hand model: sheet (the soft SCU-Hand) or spoon (the rigid spoon)")] = "sheet",
) -> None:
    """Cheap fidelity levels against faithful, picking the cheapest with Spearman rho >= 0.8.

    Per level: rank correlation of the losses, top-3 agreement, CPU per rollout."""
    from .common import UserError, check_output_dir
    from .optimize import _check_common
    from ..optimize.evaluators import EvaluatorError, make_evaluator
    from ..optimize.fidelity import FidelityError
    from ..studies.fidelity import FidelityStudyError, run_fidelity_study

    from .scoop import check_hand

    _check_common([backend], container, media, executor, objective)
    check_hand(hand)
    check_output_dir(out, "--out")
    if objective == "scoop":
        from ..backends.base import get_backend

        get_backend(backend)  # not installed: one line (BackendUnavailable), before any rollout
    names = [x.strip() for x in (levels or "").split(",") if x.strip()] or None
    try:
        with make_evaluator(executor, None, workers) as ev, console.status("fidelity study") as status:
            # a checkpoint per batch of rollouts: one per worker, a whole level at once for batch / ray
            chunk = int(ev.describe().get("workers") or (n if executor in ("batch", "ray") else 1))
            doc = run_fidelity_study(backend, container, media, n, names, seed, media_seed, ev, out, resume,
                                     objective=objective, analytic_delay_s=analytic_delay, chunk=chunk,
                                     noise_floor=noise_floor, hand=hand,
                                     progress=lambda i, k, what: status.update(f"[{i}/{k}] {what}"))
    except (FidelityError, FidelityStudyError, EvaluatorError) as err:
        raise UserError(str(err)) from None
    s = doc["summary"]
    t = Table(title=f"fidelity levels against faithful: {container}, {media}, {backend}, {hand}, "
                    f"{doc['manifest']['n_candidates']} candidates")
    for col in ("level", "Spearman rho", "p", "top-3 overlap", "faithful best in top 3", "CPU s / rollout",
                "speed-up", "penalised"):
        t.add_column(col, justify="right")
    for name, r in s["levels"].items():
        t.add_row(name, _fmt(r.get("spearman_rho"), "+.2f"), _fmt(r.get("spearman_p"), ".2g"),
                  "-" if name == "faithful" else f"{r['top3_overlap']}/3",
                  "-" if name == "faithful" else _fmt(r["faithful_best_in_top3"]),
                  _fmt(r["cpu_s_per_rollout"], ".3g"), _fmt(r["speedup"]), str(r["penalised"]))
    console.print(t)
    console.print(f"pick: {s['pick_note']}", highlight=False)
    if objective == "analytic":
        console.print("[yellow]objective: the analytic stand-in, not a rollout[/]")
    from ..studies.fidelity import study_path

    path = study_path(out, backend, container, media, hand)
    console.print(f"wrote {path} and {path.with_suffix('.md').name} ({doc['wall_s']:.1f} s)", highlight=False)


def sensitivity(
    backend: Annotated[str, typer.Option(help="backend name: mujoco or warp (the engines whose reads are stated)")] = "mujoco",
    container: Annotated[str, typer.Option(help="container name (xsim containers)")] = "bowl-medium",
    media: Annotated[str, typer.Option(help="10-balls, 20-balls or rice")] = "10-balls",
    pours: Annotated[int, typer.Option(help="pours per variant: media seeds 0 .. N-1")] = 3,
    trajectory: Annotated[Optional[list[str]], typer.Option(help="seed and/or optimum (repeatable); default: seed, "
                                                                 "and optimum where --optimum is given")] = None,
    optimum: Annotated[Optional[Path], typer.Option(help="the optimum's run folder or result.json (its best_theta)")] = None,
    parameter: Annotated[Optional[list[str]], typer.Option(help="only these parameters (repeatable); default: "
                                                                "every one the engine reads")] = None,
    executor: Annotated[str, typer.Option(help="serial (one rollout after another) or batch (a backend's batch of "
                                               "worlds: every pending rollout its own world)")] = "serial",
    batch_size: Annotated[int, typer.Option(help="worlds per batch with --executor batch; 0: all pending at once")] = 0,
    device: Annotated[Optional[str], typer.Option(help="Warp device of the rollouts: cpu, cuda or cuda:N")] = None,
    roll_device: Annotated[Optional[str], typer.Option(
        help="where a batch's phase 1 runs (each variant's and pour's one-world roll; warp): same (as --device), cpu, "
             "cuda or cuda:N")] = None,
    workers: Annotated[int, typer.Option(help="processes beside a batch (--executor batch): its rolls side by side "
                                              "where $XSIM_ROLL_CACHE names a folder and phase 1 runs on the CPU, "
                                              "and the host's per-world observation")] = 1,
    out: Annotated[Path, typer.Option(help="output folder")] = Path("reports/scoop-sensitivity"),
    resume: Annotated[bool, typer.Option("--resume", help="continue the study in --out (finished rollouts are "
                                                          "kept; new pours or parameters are added)")] = False,
    status: Annotated[bool, typer.Option("--status", help="run nothing: write the table, json and plot from the "
                                                           "rollouts in --out finished so far")] = False,
) -> None:
    """What moves the scooped count: one parameter at a time over stated ranges, several pours each.

    Writes OUT/sensitivity-B.json, a ranked table OUT/sensitivity-B.md and OUT/tornado-B.png
    (xsim.studies.sensitivity)."""
    import shlex

    from .common import UserError, check_output_dir
    from ..backends.base import get_backend
    from ..studies.sensitivity import TRAJECTORIES, SensitivityError, run_sensitivity

    if pours < 1:
        raise UserError(f"--pours {pours}: at least 1")
    if batch_size < 0:
        raise UserError(f"--batch-size {batch_size}: 0 (all at once) or more")
    if workers < 1:
        raise UserError(f"--workers {workers}: at least 1")
    if workers > 1 and executor != "batch":
        raise UserError(f"--workers {workers}: only with --executor batch (serial runs one rollout in this process)")
    if roll_device is not None and device is None:
        raise UserError(f"--roll-device {roll_device}: needs --device (where the batch runs)")
    if device is not None:
        from .common import check_device

        check_device(device)
    if roll_device is not None and not re.fullmatch(r"same|cpu|cuda(:\d+)?", roll_device):
        raise UserError(f"--roll-device {roll_device}: allowed same, cpu, cuda or cuda:N")
    names = list(dict.fromkeys(trajectory or (["seed", "optimum"] if optimum is not None else ["seed"])))
    for t in names:
        if t not in TRAJECTORIES:
            raise UserError(f"--trajectory {t}: allowed {', '.join(TRAJECTORIES)}")
    trajectories = {}
    for t in names:
        if t == "seed":
            trajectories[t] = None
            continue
        if optimum is None:
            raise UserError("--trajectory optimum needs --optimum RUN_FOLDER (or its result.json)")
        from ..scoop.trajectory import THETA_NAMES

        path = optimum / "result.json" if optimum.is_dir() else optimum
        try:
            theta = json.loads(path.read_text(encoding="utf-8"))["best_theta"]
            trajectories[t] = [float(theta[k]) for k in THETA_NAMES]
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise UserError(f"--optimum {optimum}: cannot read a best_theta from {path} ({type(err).__name__})") from None
    from ..containers import CONTAINERS
    from ..scoop.media import MEDIA

    if container not in CONTAINERS:
        raise UserError(f"--container {container}: allowed {', '.join(CONTAINERS)}")
    if media not in MEDIA:
        raise UserError(f"--media {media}: allowed {', '.join(MEDIA)}")
    check_output_dir(out, "--out")
    engine = get_backend(backend)  # not installed: one line, before any rollout
    if device is not None and engine.can("cuda"):
        from ..backends.base import BackendUnavailable
        from ..scene import SceneError

        try:  # e.g. no CUDA device here: refused now, not after the plan is built
            engine.check_settings(device=device, **({"roll_device": roll_device} if roll_device else {}))
        except (SceneError, BackendUnavailable) as err:
            raise UserError(f"--device {device}" + (f" --roll-device {roll_device}" if roll_device else "")
                            + f": {err}") from None
    # the command that makes this study (what --status and --resume continue), for the table's header
    args = ["--backend", backend, "--container", container, "--media", media, "--pours", str(pours)]
    args += [a for t in names for a in ("--trajectory", t)] + (["--optimum", str(optimum)] if optimum else [])
    args += [a for n in (parameter or []) for a in ("--parameter", n)]
    if executor != "serial":
        args += ["--executor", executor] + (["--batch-size", str(batch_size)] if batch_size else [])
    args += (["--device", device] if device else []) + (["--roll-device", roll_device] if roll_device else [])
    args += (["--workers", str(workers)] if workers > 1 else []) + ["--out", str(out)]
    command = "python -m xsim sensitivity " + shlex.join(args)
    try:
        with console.status("sensitivity study") as spinner:
            doc = run_sensitivity(backend, container, media, trajectories, pours, parameter, executor, batch_size,
                                  device, out, resume, command, progress=spinner.update, run=not status,
                                  roll_device=roll_device, workers=workers)
    except SensitivityError as err:
        raise UserError(str(err)) from None
    t = Table(title=f"sensitivity on {backend}: {container}, {media}, {pours} pours; change of the mean "
                    f"{doc['metric']} ({doc['unit']})")
    for col in ("rank", "parameter", "base", *[f"{name}: value change" for name in trajectories]):
        t.add_column(col, justify="right")
    for i, r in enumerate(doc["rows"], 1):
        t.add_row(str(i), r["parameter"], r["base"], *["; ".join(f"{c['value']} {_fmt(c['delta'], '+.2f')}" for c in
                                                                r["cells"] if c["trajectory"] == name)
                                                      for name in trajectories])
    console.print(t)
    console.print(f"wrote {out}/sensitivity-{backend}.json, .md and tornado-{backend}.png "
                  f"({doc['rollouts_this_call']} rollouts, {doc['wall_s_this_call']:.0f} s)", highlight=False)


def register(app: typer.Typer) -> None:
    """Add the study commands to the main ``xsim`` app."""
    app.command()(bench)
    app.command()(stability)
    app.command()(report)
    app.command()(select)
    app.command()(fidelity)
    app.command()(sensitivity)
