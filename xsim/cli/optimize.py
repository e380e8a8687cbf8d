"""``xsim optimize``, ``xsim ablate``, ``xsim transfer``, ``xsim realgap``, ``xsim softrigid``: CMA-ES
over the scoop trajectory, and its optima against the paper's tables and a rigid spoon.

Registered on the main CLI by ``register(app)``. Every command writes a run folder (``--out``)
that ``--resume`` continues after a kill; see ``xsim.optimize.cmaes`` for bounds, penalties and
checkpoints, and ``xsim.optimize.fidelity`` for ``--fidelity faithful|cheap|multi``. Units at
this edge: --bound takes theta's own units (k1, k2 in 1/m; a1, b1 in m; dangle_deg in degrees).
"""

from __future__ import annotations

import math
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from .container_option import Camera, ContainerUnits, Depth, Mask, container_label, container_name

__all__ = ["register", "optimize_cmd", "ablate_cmd", "transfer_cmd", "realgap_cmd", "softrigid_cmd", "scoopgap_cmd", "seeds_cmd", "parse_bound"]

console = Console()

Executor = Annotated[str, typer.Option(help="local (process pool, all cores), serial, ray, batch, or lockstep (softrigid: every "
                                                  "cell at once, one batch of worlds per round; elsewhere as batch)")]
Address = Annotated[Optional[str], typer.Option(help="Ray cluster address (with --executor ray); default: local")]
Workers = Annotated[Optional[int], typer.Option(help="processes (local), CPUs of a local Ray, or forked observer "
                                                    "processes of each batch (lockstep; default 1); default: all cores")]
Popsize = Annotated[int, typer.Option(help="CMA-ES population size (>= 2)")]
Generations = Annotated[int, typer.Option(help="CMA-ES generations")]
Seed = Annotated[int, typer.Option(help="CMA-ES seed (the same seed gives the same run)")]
Sigma0 = Annotated[float, typer.Option(help="initial step, in widths of the unit box (0-1]")]
Resume = Annotated[bool, typer.Option("--resume", help="continue the run in --out after a kill, or extend it "
                                                      "to a larger --generations")]
MediaSeed = Annotated[int, typer.Option(help="seed of the particles' pour (the same for every candidate)")]
# A cheap analytic stand-in for the rollout: for tests and for trying the tooling out.
ObjectiveOpt = Annotated[str, typer.Option(hidden=True, help="scoop (the rollout) or analytic (a stand-in)")]
DelayOpt = Annotated[float, typer.Option(hidden=True, help="seconds each analytic evaluation sleeps")]
FidelityOpt = Annotated[str, typer.Option(help="faithful (the default scene), cheap (search and score on a cheap "
                                               "level) or multi (search cheap, report faithful re-evaluations)")]
CheapLevelOpt = Annotated[Optional[str], typer.Option(help="the cheap level of --fidelity cheap|multi "
                                                           "(xsim.optimize.fidelity); default: the backend's "
                                                           "DEFAULT_CHEAP_LEVEL (MuJoCo coarse-dt2, Warp none, others coarse); "
                                                           "BACKEND=LEVEL[,...] names one per backend")]


def _user_error(msg: str) -> Exception:
    from .common import UserError

    return UserError(msg)


def parse_bound(text: str) -> tuple[str, float, float]:
    """("k1", lo, hi) from "k1=LO:HI" (theta's units), checked: finite and lo < hi."""
    from ..scoop.trajectory import THETA_NAMES

    name, sep, rest = text.partition("=")
    lo_s, sep2, hi_s = rest.partition(":")
    if not sep or not sep2:
        raise _user_error(f"--bound {text}: expected NAME=LOWER:UPPER, e.g. dangle_deg=-20:20")
    name = name.strip()
    if name not in THETA_NAMES:
        raise _user_error(f"--bound {text}: unknown parameter {name!r}; allowed {', '.join(THETA_NAMES)}")
    try:
        lo, hi = float(lo_s), float(hi_s)
    except ValueError:
        raise _user_error(f"--bound {text}: LOWER and UPPER must be numbers") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise _user_error(f"--bound {text}: LOWER and UPPER must be finite")
    if not lo < hi:
        raise _user_error(f"--bound {text}: inverted bounds, lower {lo:g} is not below upper {hi:g}")
    return name, lo, hi


def _check_common(backends: list[str], container: str | None, media: str, executor: str, objective: str) -> None:
    from .scoop import _check
    from ..optimize.evaluators import EXECUTORS

    if executor not in EXECUTORS:
        raise _user_error(f"--executor {executor}: unknown; allowed: {', '.join(EXECUTORS)}")
    if objective not in ("scoop", "analytic"):
        raise _user_error(f"--objective {objective}: allowed scoop, analytic")
    for b in backends:
        _check(b, container or "bowl-medium", media)


@contextmanager
def _translated():
    """The optimiser's and evaluators' input errors as one-line user errors."""
    from ..optimize.evaluators import EvaluatorError
    from ..optimize.problem import OptimizeError

    try:
        yield
    except (OptimizeError, EvaluatorError) as err:
        raise _user_error(str(err)) from None


def _progress(total: int) -> Progress:
    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"),
                    TimeElapsedColumn(), console=console, transient=False)


def _note_objective(objective: str) -> None:
    if objective == "analytic":
        console.print("[yellow]objective: the analytic stand-in (xsim.optimize.objectives.AnalyticObjective), not a rollout[/]")


def _budget(popsize: int, generations: int, seed: int, sigma0: float):
    from ..optimize.problem import Budget

    b = Budget(popsize=popsize, generations=generations, sigma0=sigma0, seed=seed)
    with _translated():
        b.check()
    return b


def _device(backend: str, device: str | None, roll_device: str | None = None) -> tuple:
    """Problem settings for ``--device`` and ``--roll-device`` (backends with ``cuda``)."""
    from ..backends.base import BackendUnavailable, get_backend
    from ..scene import SceneError
    from .common import check_device

    if device is None:
        return ()
    check_device(device)
    if not get_backend(backend).can("cuda"):
        raise _user_error(f"--device {device}: backend {backend} has no compute device setting (no cuda)")
    if roll_device is not None and not re.fullmatch(r"same|cpu|cuda(:\d+)?", roll_device):
        raise _user_error(f"--roll-device {roll_device}: allowed same, cpu, cuda or cuda:N")
    pairs = (("device", device),) + ((("roll_device", roll_device),) if roll_device is not None else ())
    try:  # e.g. no CUDA device here: refused now, not scored as a failed rollout per candidate
        get_backend(backend).check_settings(**dict(pairs))
    except (SceneError, BackendUnavailable) as err:
        named = f"--device {device}" + (f" --roll-device {roll_device}" if roll_device is not None else "")
        raise _user_error(f"{named}: {err}") from None
    return ((backend, pairs),)


def _check_out(out: Path) -> None:
    from .common import check_output_dir

    check_output_dir(out, "--out")


def _default_out(kind: str, *parts) -> Path:
    return Path("runs") / "-".join([kind, *map(str, parts)])


def _fidelity_plan(mode: str, cheap_level: str | None, backends: list[str], hand: str = "sheet"):
    """The --fidelity / --cheap-level plan, checked against every backend with ``hand`` (one-line errors)."""
    from ..optimize.fidelity import Fidelity, FidelityError

    try:
        plan = Fidelity.parse(mode, cheap_level)
        unknown = [b for b, _ in plan.per_backend if b not in backends]
        if unknown:
            raise FidelityError(f"--cheap-level {cheap_level}: {unknown[0]} is not one of this run's backends "
                                f"({', '.join(backends)})")
        plans = [plan.resolved(b, hand) for b in backends]
    except FidelityError as err:
        raise _user_error(str(err)) from None
    return plans[0] if len({p.cheap_level for p in plans}) == 1 else plan


def _with_fidelity(out: Path, plan, seed: int) -> Path:
    """A default run folder named for a cheap or multi plan (a faithful one's name unchanged)."""
    if plan.mode == "faithful":
        return out
    level = f"-{plan.cheap_level}" if plan.cheap_level else ""
    return out.with_name(out.name.replace(f"-seed{seed}", f"-{plan.mode}{level}-seed{seed}"))


def _note_fidelity(f: dict) -> None:
    if f.get("mode") == "cheap":
        console.print(f"fidelity cheap: searched and scored on level {f['cheap_level']}", highlight=False)
    elif f.get("mode") == "multi":
        n = f["evaluations"]
        console.print(f"fidelity multi: searched on level {f['cheap_level']}; the best and the plot are faithful "
                      f"evaluations ({n['cheap']} cheap and {n['faithful']} faithful rollouts)", highlight=False)


def _run_labelled(description: str, total: int, executor: str, address: str | None, workers: int | None, run):
    """``run(evaluator, progress)`` for a command of several labelled optimisations (ablate,
    transfer) under one evaluator and one bar: ``progress(label, record)`` sets that label's
    generation, the bar shows their sum. Returns what ``run`` returns."""
    from ..optimize.evaluators import make_evaluator

    with _translated(), make_evaluator(executor, address, workers) as ev, _progress(total) as bar:
        task = bar.add_task(description, total=total, info="")
        seen: dict[str, int] = {}

        def step(label, rec):
            seen[label] = rec["generation"]
            bar.update(task, completed=sum(seen.values()), info=f"{label}: best {rec['best_so_far_loss']:+.3f}")

        return run(ev, step)


def optimize_cmd(
    backend: Annotated[str, typer.Option(help="backend name")] = "mujoco",
    container: Annotated[str, typer.Option(help="container name (xsim containers) or a mesh file with "
                                                "--container-units")] = "bowl-medium",
    container_units: ContainerUnits = None,
    depth: Depth = None,
    camera: Camera = None,
    mask: Mask = None,
    media: Annotated[str, typer.Option(help="10-balls, 20-balls or rice")] = "10-balls",
    popsize: Popsize = 10,
    generations: Generations = 30,
    seed: Seed = 0,
    sigma0: Sigma0 = 0.3,
    executor: Executor = "local",
    address: Address = None,
    workers: Workers = None,
    out: Annotated[Optional[Path], typer.Option(help="run folder; default runs/optimize-B-C-M-seedN")] = None,
    resume: Resume = False,
    bound: Annotated[Optional[list[str]], typer.Option(help="NAME=LOWER:UPPER replacing a paper bound (repeatable)")] = None,
    fix: Annotated[Optional[list[str]], typer.Option(help="hold a parameter at its seed value (repeatable)")] = None,
    media_seed: MediaSeed = 0,
    device: Annotated[Optional[str], typer.Option(help="warp's compute device: cpu, cuda or cuda:N")] = None,
    fidelity: FidelityOpt = "faithful",
    cheap_level: CheapLevelOpt = None,
    objective: ObjectiveOpt = "scoop",
    analytic_delay: DelayOpt = 0.0,
    hand: Annotated[str, typer.Option(help="hand model: sheet (the soft SCU-Hand) or spoon (a rigid spoon of the "
                                           "rolled cone's opening and depth)")] = "sheet",
    direction: Annotated[str, typer.Option(help="compass direction d* of the seed path (N, NE, ... NW)")] = "N",
) -> None:
    """CMA-ES over (k1, k2, a1, b1, dangle) in the paper's bounds; checkpointed, resumable."""
    from ..optimize.evaluators import make_evaluator
    from ..optimize.cmaes import optimize
    from ..optimize.problem import Problem

    from .scoop import check_hand

    from ..containers import COMPASS_DIRECTIONS

    if direction not in COMPASS_DIRECTIONS:
        raise _user_error(f"--direction {direction}: unknown; allowed: {', '.join(COMPASS_DIRECTIONS)}")
    container = container_name(container, container_units, depth, camera, mask)
    _check_common([backend], container, media, executor, objective)
    check_hand(hand)
    plan = _fidelity_plan(fidelity, cheap_level, [backend], hand)
    budget = _budget(popsize, generations, seed, sigma0)
    bounds = tuple(parse_bound(b) for b in bound or [])
    out_default = out is None
    out = out or _default_out("optimize", backend, container_label(container), media, *(["spoon"] if hand == "spoon" else []),
                              f"seed{seed}")
    if out_default:
        out = _with_fidelity(out, plan, seed)
    _check_out(out)
    with _translated():
        problem = Problem(backend, container, media, media_seed, fixed=tuple(fix or ()), bounds_override=bounds,
                          objective=objective, analytic_delay_s=analytic_delay, settings=_device(backend, device),
                          hand=hand, direction=direction)
        problem.bounds()
        with make_evaluator(executor, address, workers) as ev, _progress(generations) as bar:
            task = bar.add_task(f"{container} {media} {backend}", total=generations, info="")

            def step(rec):
                bar.update(task, completed=rec["generation"],
                           info=f"best {rec['best_so_far_loss']:+.3f}, penalised {rec['penalised']}")

            r = optimize(problem, budget, ev, out, resume, evaluate_seed=True, progress=step, fidelity=plan)
            bar.update(task, completed=r.generations_done, info=f"best {r.best_loss:+.3f}")
    t = Table(title=f"{container}, {media}, {backend}: {r.evaluations} rollouts ({r.penalised} penalised), "
                    f"wall {r.wall_s:.1f} s")
    for col in ("", "k1 1/m", "k2 1/m", "a1 mm", "b1 mm", "dangle deg", "roll", "scooped", "overflow", "collision",
                "unreached", "loss"):
        t.add_column(col, justify="right")
    for label, e in (("seed", r.seed_evaluation), (f"best (gen {r.best_generation})", r.best)):
        if e is None:
            continue
        k1, k2, a1, b1, da = e["theta"]
        t.add_row(label, f"{k1:.2f}", f"{k2:.2f}", f"{1e3 * a1:.2f}", f"{1e3 * b1:.2f}", f"{da:+.1f}",
                  "-" if e.get("roll_bucket_deg") is None else f"{e['roll_bucket_deg']:g}",
                  f"{e['scooped']}/{e['n_particles']}", str(e["overflow"]), str(e["collision"]), str(e["unreached"]),
                  f"{e['loss']:+.3f}" + (" (penalised)" if e["penalised"] else ""))
    console.print(t)
    for e in r.budget_extensions:
        console.print(f"extended on resume: generations {e['generations_from']} -> {e['generations_to']} "
                      f"(continued after generation {e['at_generation']}; none rerun)", highlight=False)
    _note_fidelity(r.fidelity)
    _note_objective(objective)
    console.print(f"wrote {out}/result.json, result.md, convergence.png (checkpoint: {out}/checkpoint.json)")


def ablate_cmd(
    backend: Annotated[str, typer.Option(help="backend name")] = "mujoco",
    media: Annotated[str, typer.Option(help="10-balls, 20-balls or rice")] = "10-balls",
    popsize: Popsize = 10,
    generations: Generations = 30,
    seed: Seed = 0,
    sigma0: Sigma0 = 0.3,
    executor: Executor = "local",
    address: Address = None,
    workers: Workers = None,
    out: Annotated[Optional[Path], typer.Option(help="run folder; default runs/ablate-B-M-seedN")] = None,
    resume: Resume = False,
    media_seed: MediaSeed = 0,
    fidelity: FidelityOpt = "faithful",
    cheap_level: CheapLevelOpt = None,
    objective: ObjectiveOpt = "scoop",
    analytic_delay: DelayOpt = 0.0,
    cell: Annotated[Optional[list[str]], typer.Option(
        help="COLUMN:ROW, e.g. 'medium:No b1' (repeatable): run only these optimisations, a share of the "
             "table for one process or machine; a later run without --cell --resume assembles ablation.json")] = None,
    status: Annotated[bool, typer.Option(
        help="run nothing: read where the study in --out stands (done, checkpointed, not started per cell) and "
             "write it to OUT/ablation-progress.md (every ablate run also writes it)")] = False,
) -> None:
    """The paper's Table I: one optimisation per parameter held at its seed value and bowl size, beside the paper's.

    Each cell is a row (a parameter held at its seed value) and a bowl size."""
    from ..studies.ablation import ABLATION_CONTAINERS, ABLATION_ROWS, ablate, write_ablation_progress

    if status:
        if out is None or not out.is_dir():
            raise _user_error(f"--status needs --out, a folder of an ablate study (got {out})")
        write_ablation_progress(out)
        console.print((out / "ablation-progress.md").read_text(encoding="utf-8"), highlight=False, markup=False)
        return
    _check_common([backend], None, media, executor, objective)
    only = None if not cell else [_parse_cell(c) for c in cell]
    plan = _fidelity_plan(fidelity, cheap_level, [backend])
    budget = _budget(popsize, generations, seed, sigma0)
    out = out or _with_fidelity(_default_out("ablate", backend, media, f"seed{seed}"), plan, seed)
    _check_out(out)
    n_runs = len(only) if only else len(ABLATION_CONTAINERS) * (len(ABLATION_ROWS) - 1)
    doc = _run_labelled(f"ablation, {n_runs} optimisations", n_runs * generations, executor, address, workers,
                        lambda ev, step: ablate(backend, media, budget, ev, out, resume, objective=objective,
                                                media_seed=media_seed, progress=step, fidelity=plan, only=only))
    t = Table(title=f"ablation (paper Table I layout), {media} on {backend}: balls scooped, xsim (paper)")
    t.add_column("")
    for c in doc["columns"]:
        t.add_column(f"{c} bowl", justify="right")
    for row in doc["rows"]:
        t.add_row(row, *["-" if (x := doc["cells"][row].get(c)) is None else
                         f"{x['scooped']}/{x['n_particles']} ({doc['paper'][row][c]})" for c in doc["columns"]])
    console.print(t)
    _note_objective(objective)
    if only:
        console.print(f"ran {len(only)} of the table's optimisations into {out} ({doc['wall_s']:.1f} s); "
                      f"ablation.json is written by a run without --cell (add --resume)")
    else:
        console.print(f"wrote {out}/ablation.json and ablation.md ({doc['wall_s']:.1f} s)")


def _parse_cell(text: str) -> tuple[str, str]:
    """("medium", "No b1") from "medium:No b1", checked against the table's columns and rows."""
    from ..optimize.problem import OptimizeError
    from ..studies.ablation import check_ablation_cell

    column, _, row = (part.strip() for part in text.partition(":"))
    try:
        check_ablation_cell(column, row)
    except OptimizeError as err:
        raise _user_error(f"--cell {text}: {err}") from None
    return column, row


def transfer_cmd(
    backends: Annotated[Optional[list[str]], typer.Option(help="backends, comma-separated or repeated; default: all installed")] = None,
    container: Annotated[str, typer.Option(help="container name")] = "bowl-medium",
    media: Annotated[str, typer.Option(help="10-balls, 20-balls or rice")] = "10-balls",
    popsize: Popsize = 10,
    generations: Generations = 30,
    seed: Seed = 0,
    sigma0: Sigma0 = 0.3,
    executor: Executor = "local",
    address: Address = None,
    workers: Workers = None,
    out: Annotated[Optional[Path], typer.Option(help="run folder; default runs/transfer-C-M-seedN")] = None,
    resume: Resume = False,
    media_seed: MediaSeed = 0,
    fidelity: FidelityOpt = "faithful",
    cheap_level: CheapLevelOpt = None,
    objective: ObjectiveOpt = "scoop",
    analytic_delay: DelayOpt = 0.0,
) -> None:
    """Optimise on each backend, run every optimum on every backend: a matrix of scoop counts."""
    from ..backends.base import installed_backends
    from ..studies.transfer import transfer

    names = [n.strip() for entry in (backends or []) for n in entry.split(",") if n.strip()]
    names = list(dict.fromkeys(names)) or installed_backends()
    if not names:
        raise _user_error("no backend is installed")
    _check_common(names, container, media, executor, objective)
    plan = _fidelity_plan(fidelity, cheap_level, names)
    budget = _budget(popsize, generations, seed, sigma0)
    out = out or _with_fidelity(_default_out("transfer", container, media, f"seed{seed}"), plan, seed)
    _check_out(out)
    doc = _run_labelled(f"transfer over {', '.join(names)}", len(names) * generations, executor, address, workers,
                        lambda ev, step: transfer(names, container, media, budget, ev, out, resume, objective=objective,
                                                  media_seed=media_seed, progress=step, fidelity=plan))
    n = doc["cells"][names[0]][names[0]]["n_particles"]
    t = Table(title=f"transfer, {container}, {media}: particles scooped (of {n}); row: optimised on, column: run on")
    t.add_column("optimised on")
    for b in names:
        t.add_column(b, justify="right")
    t.add_column("real robot (paper)", justify="right")
    for b, row in zip(names, doc["matrix"]):
        t.add_row(b, *map(str, row), "-")
    real = doc["real_robot"]
    if real.get("value") is not None:
        t.add_row("paper: MuJoCo (theirs)", *["-"] * len(names), f"{real['value']:g} {real['unit']}")
    console.print(t)
    _note_objective(objective)
    console.print(f"wrote {out}/transfer.json and transfer.md ({doc['wall_s']:.1f} s)")


def softrigid_cmd(
    backends: Annotated[Optional[list[str]], typer.Option(help="backends, comma-separated or repeated")] = None,
    media: Annotated[str, typer.Option(help="10-balls, 20-balls or rice")] = "10-balls",
    container: Annotated[Optional[list[str]], typer.Option(help="container (repeatable); default: all twelve")] = None,
    cell: Annotated[Optional[list[str]], typer.Option(
        help="BACKEND:CONTAINER:HAND, e.g. mujoco:bowl-small:spoon (repeatable): run only these optimisations, a "
             "share of the study for one process or machine")] = None,
    status: Annotated[bool, typer.Option(
        help="run nothing: rewrite and print the table of the study in --out from its run folders")] = False,
    popsize: Popsize = 10,
    generations: Generations = 30,
    seed: Seed = 0,
    sigma0: Sigma0 = 0.3,
    executor: Executor = "local",
    address: Address = None,
    workers: Workers = None,
    out: Annotated[Optional[Path], typer.Option(help="study folder; default runs/softrigid-M-seedN")] = None,
    resume: Resume = False,
    media_seed: MediaSeed = 0,
    device: Annotated[Optional[str], typer.Option(help="compute device of the backends that have one (warp): cpu, "
                                                       "cuda or cuda:N")] = None,
    roll_device: Annotated[Optional[str], typer.Option(
        help="where a batch's phase 1 runs (each roll bucket's one world; warp): same (as --device) or cpu")] = None,
    fidelity: FidelityOpt = "faithful",
    cheap_level: CheapLevelOpt = None,
    objective: ObjectiveOpt = "scoop",
    pours: Annotated[int, typer.Option(help="replay each finished cell's optimum on this many pours (the "
                                            "optimisation's own and the next ones), faithful: mean and std")] = 1,
) -> None:
    """The soft hand against a rigid spoon, each optimised on every container, beside the project page's claim.

    Seed and optimised counts side by side (xsim.studies.softrigid)."""
    from ..backends.base import get_backend
    from ..containers import CONTAINERS
    from ..optimize.fidelity import Fidelity
    from ..studies.softrigid import SoftRigidError, parse_cell, run_soft_vs_rigid, write_soft_vs_rigid

    if status:
        if out is None or not out.is_dir():
            raise _user_error(f"--status needs --out, a folder of a softrigid study (got {out})")
        try:
            write_soft_vs_rigid(out)
        except SoftRigidError as err:
            raise _user_error(str(err)) from None
        console.print((out / "soft-vs-rigid.md").read_text(encoding="utf-8"), highlight=False, markup=False,
                      soft_wrap=True)
        return
    try:
        only = [parse_cell(c) for c in cell or []]
    except SoftRigidError as err:
        raise _user_error(f"--cell: {err}") from None
    names = [n.strip() for entry in (backends or []) for n in entry.split(",") if n.strip()]
    names = list(dict.fromkeys(names or [b for b, _, _ in only]))
    if not names:
        raise _user_error("--backends: name at least one backend (or give --cell)")
    containers = list(dict.fromkeys(container or [])) or None
    for c in containers or ["bowl-medium"]:
        _check_common(names, c, media, executor, objective)
    checked = _fidelity_plan(fidelity, cheap_level, names)  # as the sheet's cells run it
    plan = Fidelity.parse(fidelity, cheap_level)  # unresolved: each hand takes its own default level
    budget = _budget(popsize, generations, seed, sigma0)
    if device is not None:
        with_device = [b for b in names if get_backend(b).can("cuda")]
        if not with_device:
            raise _user_error(f"--device {device}: none of {', '.join(names)} has a compute device setting (no cuda)")
    if roll_device is not None and device is None:
        raise _user_error(f"--roll-device {roll_device}: needs --device (where the batch runs)")
    settings = {b: _device(b, device, roll_device) if device is not None and get_backend(b).can("cuda") else ()
                for b in names}
    out = out or _with_fidelity(_default_out("softrigid", media, f"seed{seed}"), checked, seed)
    _check_out(out)
    n_runs = len(only) or len(names) * len(containers or CONTAINERS) * 2
    try:
        doc = _run_labelled(f"soft vs rigid, {n_runs} optimisations", n_runs * generations, executor, address, workers,
                            lambda ev, step: run_soft_vs_rigid(
                                names, out, media, containers, only or None, budget, ev, resume, plan,
                                settings=settings.__getitem__, media_seed=media_seed, objective=objective,
                                progress=step, pours=pours))
    except SoftRigidError as err:
        raise _user_error(str(err)) from None
    console.print((out / "soft-vs-rigid.md").read_text(encoding="utf-8"), highlight=False, markup=False,
                      soft_wrap=True)
    for note in doc.get("notes", []):
        console.print(note, highlight=False, markup=False, soft_wrap=True)
    _note_objective(objective)
    console.print(f"wrote {out}/soft-vs-rigid.md, .json and .png ({doc['cells']['done']} cells done)")


def _optimum_of(entry: str) -> tuple[str, list[float]]:
    """``B=PATH``: backend B's optimum from a run folder (its ``result.json``) or that file."""
    name, sep, where = entry.partition("=")
    if not sep or not name.strip() or not where.strip():
        raise _user_error(f"--optimum {entry!r}: expected BACKEND=RUN_FOLDER (or BACKEND=path/result.json)")
    return name.strip(), _best_theta(where.strip(), f"--optimum {entry!r}")


def _best_theta(where: str, option: str) -> list[float]:
    """theta from a run folder (its ``result.json``) or that file's ``best_theta``."""
    import json

    from ..scoop.trajectory import THETA_NAMES

    path = Path(where)
    path = path / "result.json" if path.is_dir() else path
    try:
        theta = json.loads(path.read_text(encoding="utf-8"))["best_theta"]
        return [float(theta[k]) for k in THETA_NAMES]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise _user_error(f"{option}: cannot read a best_theta from {path} ({type(err).__name__}: {err})") from None


def realgap_cmd(
    backends: Annotated[Optional[list[str]], typer.Option(help="backends, comma-separated or repeated; default: all installed that scoop")] = None,
    container: Annotated[str, typer.Option(help="container of the robot trials (the paper does not name it)")] = "bowl-medium",
    seeds: Annotated[int, typer.Option(help="trials per task: pour seeds 0 .. N-1 (the paper ran 10)")] = 10,
    task: Annotated[Optional[list[str]], typer.Option(help="10-balls, 20-balls, rice (repeatable); default: all three")] = None,
    optimum: Annotated[Optional[list[str]], typer.Option(help="BACKEND=RUN_FOLDER: that backend's 10-ball optimum from an earlier run instead of optimising (repeatable)")] = None,
    popsize: Popsize = 10,
    generations: Generations = 30,
    seed: Seed = 0,
    sigma0: Sigma0 = 0.3,
    executor: Executor = "local",
    address: Address = None,
    workers: Workers = None,
    out: Annotated[Optional[Path], typer.Option(help="study folder; default runs/realgap-C")] = None,
    resume: Resume = False,
    fidelity: FidelityOpt = "faithful",
    cheap_level: CheapLevelOpt = None,
    objective: ObjectiveOpt = "scoop",
) -> None:
    """The paper's robot experiments predicted: each backend's 10-ball optimum over N pours, beside Table II.

    The tasks are 10 balls, 20 balls and rice; per cell the mean and std (xsim.studies.realgap)."""
    from ..backends.base import get_backend, installed_backends
    from ..optimize.evaluators import make_evaluator
    from ..studies.realgap import TASKS, RealGapError, run_realgap

    names = [n.strip() for entry in (backends or []) for n in entry.split(",") if n.strip()]
    names = list(dict.fromkeys(names)) or [b for b in installed_backends() if get_backend(b).can("particles")]
    if not names:
        raise _user_error("no backend that scoops is installed")
    tasks = tuple(dict.fromkeys(task or TASKS))
    for t in tasks:
        if t not in TASKS:
            raise _user_error(f"--task {t}: allowed {', '.join(TASKS)}")
        _check_common(names, container, t, executor, objective)
    if seeds < 2:
        raise _user_error(f"--seeds {seeds}: at least 2 (a standard deviation needs two trials)")
    optima = dict(_optimum_of(e) for e in (optimum or []))
    unknown = [b for b in optima if b not in names]
    if unknown:
        raise _user_error(f"--optimum {unknown[0]}=...: not among the backends ({', '.join(names)})")
    plan = _fidelity_plan(fidelity, cheap_level, names)
    budget = _budget(popsize, generations, seed, sigma0)
    out = out or _default_out("realgap", container)
    _check_out(out)
    with _translated(), make_evaluator(executor, address, workers) as ev:
        try:
            doc = run_realgap(names, container, seeds, tasks, optima, budget, ev, out, resume, plan, objective,
                              progress=lambda msg: console.print(msg, highlight=False))
        except RealGapError as err:
            raise _user_error(str(err)) from None
    t = Table(title=f"sim-to-real, {container}: the 10-ball optimum over {seeds} pours, beside the real robot (Table II)")
    for c in ("optimised on", "run on", "task", "sim mean +- std", "real robot", "gap", "flagged"):
        t.add_column(c)
    for r in doc["rows"]:
        t.add_row(r["optimised_on"], r["run_on"], r["task"], f"{r['mean']:.2f} +- {r['std']:.2f} {r['unit']}",
                  f"{r['real_mean']:g}", f"{r['gap']:+.2f}", str(len(r["flagged"])))
    console.print(t)
    _note_objective(objective)
    console.print(f"wrote {out}/realgap.json, realgap.md and realgap.png ({doc['wall_s']:.1f} s)")


def scoopgap_cmd(
    optimum: Annotated[str, typer.Option(help="the trajectory: RUN_FOLDER (its result.json's best_theta) or path/result.json")],
    engines: Annotated[str, typer.Option(help="engines, comma-separated, the first the reference of the difference")] = "mujoco,warp",
    container: Annotated[str, typer.Option(help="container")] = "bowl-medium",
    media: Annotated[str, typer.Option(help="media, e.g. 10-balls")] = "10-balls",
    seeds: Annotated[int, typer.Option(help="pours: media seeds 0 .. N-1")] = 10,
    device: Annotated[Optional[str], typer.Option(help="compute device of the engines that have one (cpu, cuda, cuda:N)")] = None,
    executor: Executor = "local",
    address: Address = None,
    workers: Workers = None,
    out: Annotated[Optional[Path], typer.Option(help="study folder; default runs/scoopgap-C")] = None,
    resume: Resume = False,
) -> None:
    """Where the engines part ways on one trajectory: per phase, outcome and exit of every particle, over N pours.

    Tables and a figure in --out (xsim.studies.scoopgap)."""
    import shlex
    import sys

    from ..backends.base import get_backend
    from ..optimize.evaluators import make_evaluator
    from ..studies.scoopgap import ScoopGapError, run_scoopgap

    names = list(dict.fromkeys(n.strip() for n in engines.split(",") if n.strip()))
    if not names:
        raise _user_error("--engines: name at least one engine")
    _check_common(names, container, media, executor, "scoop")
    if executor not in ("local", "serial", "ray"):
        raise _user_error(f"--executor {executor}: scoopgap runs one rollout per process; allowed local, serial, ray")
    if seeds < 1:
        raise _user_error(f"--seeds {seeds}: at least 1 pour")
    theta = _best_theta(optimum, f"--optimum {optimum}")
    settings = {b: dict(pairs) for name in names if device is not None and get_backend(name).can("cuda")
                for b, pairs in _device(name, device)}
    out = out or _default_out("scoopgap", container)
    _check_out(out)
    command = "python -m xsim scoopgap " + " ".join(shlex.quote(a) for a in sys.argv[1:] if a != "scoopgap")
    with _translated(), make_evaluator(executor, address, workers) as ev:
        try:
            run_scoopgap(names, theta, container, media, seeds, ev, out, resume, settings,
                         source=f"best_theta of {optimum}", progress=lambda m: console.print(m, highlight=False),
                         command=command)
        except ScoopGapError as err:
            raise _user_error(str(err)) from None
    console.print((out / "scoop-gap.md").read_text(encoding="utf-8"), highlight=False, markup=False, soft_wrap=True)
    console.print(f"wrote {out}/scoop-gap.json, scoop-gap.md and scoop-gap.png")


def seeds_cmd(
    cell: Annotated[Optional[list[str]], typer.Option(help="CONTAINER:VARIANT[:POUR], repeatable; default: bowl-medium with every variant, pour 0")] = None,
    backend: Annotated[str, typer.Option(help="engine")] = "mujoco",
    executor: Executor = "local",
    workers: Workers = None,
    out: Annotated[Optional[Path], typer.Option(help="study folder; default runs/seeds-B")] = None,
    resume: Resume = False,
    frames_every: Annotated[Optional[float], typer.Option(help="side views every S seconds of each rollout run now, in OUT/frames/")] = None,
) -> None:
    """What a seed trajectory scoops, one modelling choice at a time (speed, lift, mount, apex offset, balls, threshold).

    One rollout per cell (xsim.studies.seeds); the variants are xsim.studies.seeds.VARIANTS."""
    import shlex
    import sys

    from ..containers import CONTAINERS
    from ..optimize.evaluators import make_evaluator
    from ..studies.seeds import VARIANTS, SeedsError, run_seeds

    cells = []
    for entry in cell or [f"bowl-medium:{v}" for v in VARIANTS]:
        parts = entry.split(":")
        if len(parts) not in (2, 3) or parts[0] not in CONTAINERS or parts[1] not in VARIANTS \
                or (len(parts) == 3 and not parts[2].isdigit()):
            raise _user_error(f"--cell {entry}: expected CONTAINER:VARIANT[:POUR], a container of xsim containers, "
                              f"a variant of {', '.join(VARIANTS)}, a pour >= 0")
        cells.append((parts[0], parts[1], int(parts[2]) if len(parts) == 3 else 0))
    _check_common([backend], cells[0][0], "10-balls", executor, "scoop")
    if frames_every is not None and not frames_every > 0:
        raise _user_error(f"--frames-every {frames_every:g}: expected a positive number of seconds")
    if executor not in ("local", "serial"):
        raise _user_error(f"--executor {executor}: allowed local, serial")
    out = out or _default_out("seeds", backend)
    _check_out(out)
    command = "python -m xsim seeds " + " ".join(shlex.quote(a) for a in sys.argv[1:] if a != "seeds")
    with _translated(), make_evaluator(executor, None, workers) as ev:
        try:
            run_seeds(backend, list(dict.fromkeys(cells)), ev, out, resume,
                      progress=lambda m: console.print(m, highlight=False), command=command,
                      frames_every_s=frames_every)
        except SeedsError as err:
            raise _user_error(str(err)) from None
    console.print((out / "seeds.md").read_text(encoding="utf-8"), highlight=False, markup=False, soft_wrap=True)
    console.print(f"wrote {out}/seeds.json and seeds.md")


def register(app: typer.Typer) -> None:
    app.command("optimize")(optimize_cmd)
    app.command("ablate")(ablate_cmd)
    app.command("transfer")(transfer_cmd)
    app.command("realgap")(realgap_cmd)
    app.command("softrigid")(softrigid_cmd)
    app.command("scoopgap")(scoopgap_cmd)
    app.command("seeds")(seeds_cmd)
