"""The paper's Table I: per container, the seed trajectory (Initialization) and one optimisation per
row with the excluded parameter held at its seed value ("Full": none held); its progress read from
the run folders, and the paper's ordering Full >= each ablation."""

from __future__ import annotations

import re
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Sequence

from ..io import atomic_write_text, write_json
from ..optimize.cmaes import optimize
from ..optimize.evaluators import Evaluator
from ..optimize.fidelity import FAITHFUL, Fidelity
from ..optimize.problem import Budget, OptimizeError, Problem
from ..optimize.results import STOP_WORDS, OptimizeResult
from ..optimize.run_folder import run_state
from .reference import paper_reference

__all__ = ["ABLATION_ROWS", "ABLATION_FIXED", "ABLATION_CONTAINERS", "check_ablation_cell", "ablate",
           "ablation_progress", "write_ablation_progress", "ablation_markdown", "ablation_ordering"]

ABLATION_ROWS = ("Initialization", "No k1", "No k2", "No a1", "No b1", "No dangle", "Full")
ABLATION_FIXED = {"No k1": ("k1",), "No k2": ("k2",), "No a1": ("a1",), "No b1": ("b1",),
                  "No dangle": ("dangle_deg",), "Full": ()}
ABLATION_CONTAINERS = {"big": "bowl-big", "medium": "bowl-medium", "small": "bowl-small"}


def _slug(text: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def _paper_by_row(paper: dict) -> dict[str, dict[str, int]]:
    """The paper's Table I as {row: {column: balls scooped}}."""
    return {row: dict(zip(paper["columns"], paper[row])) for row in ABLATION_ROWS}


def check_ablation_cell(column: str, row: str, containers: dict[str, str] = ABLATION_CONTAINERS) -> None:
    """Raise ``OptimizeError`` unless (column, row) is an optimisation of the table."""
    if column not in containers or row not in ABLATION_ROWS[1:]:
        raise OptimizeError(f"ablation cell {column}:{row}: unknown; COLUMN one of {', '.join(containers)}, ROW one "
                            f"of {', '.join(ABLATION_ROWS[1:])} (Initialization comes with Full)")


def ablate(
    backend: str,
    media: str = "10-balls",
    budget: Budget = Budget(),
    evaluator: Evaluator | None = None,
    out: str | Path | None = None,
    resume: bool = False,
    containers: dict[str, str] = ABLATION_CONTAINERS,
    objective: str = "scoop",
    media_seed: int = 0,
    progress: Callable[[str, dict], None] | None = None,
    fidelity: Fidelity | None = None,
    only: Sequence[tuple[str, str]] | None = None,
) -> dict:
    """The paper's Table I: per container, the seed (Initialization) and one optimisation per
    row with the excluded parameter held at its seed value ("Full": none held).

    Returns {"rows", "columns", "cells": {row: {column: {scooped, n_particles, loss, ...}}},
    "paper": Table I, ...}; each optimisation keeps its own resumable run folder under ``out``.
    ``fidelity``: every optimisation's plan (``optimize``); the cells are what it reports.
    ``only``: (column, row) pairs: run just those optimisations (a share of the table, e.g. one
    per process or machine into the same ``out``). The table of a share is returned, not
    written: ``ablation.json`` is always the whole table, assembled by a run without ``only``
    (finished optimisations are read back from their folders, not rerun).
    """
    paper = paper_reference()["table1_simulation"]
    out = Path(out) if out is not None else None
    wanted = None if only is None else set(only)
    for column, row in wanted or ():
        check_ablation_cell(column, row, containers)
    cells: dict[str, dict[str, dict]] = {row: {} for row in ABLATION_ROWS}
    start = time.perf_counter()
    for column, container in containers.items():
        for row in ABLATION_ROWS[1:]:
            if wanted is not None and (column, row) not in wanted:
                continue
            problem = Problem(backend, container, media, media_seed, fixed=ABLATION_FIXED[row], objective=objective)
            folder = out / container / _slug(row) if out is not None else None
            r = optimize(problem, budget, evaluator, folder, resume, evaluate_seed=(row == "Full"),
                         progress=(lambda rec, _l=f"{column} {row}": progress(_l, rec)) if progress else None,
                         fidelity=fidelity)
            cells[row][column] = _cell(r.best, r)
            if row == "Full":
                cells["Initialization"][column] = _cell(r.seed_evaluation, None)
    doc = {
        "backend": backend, "media": media, "budget": asdict(budget), "objective": objective,
        "rows": list(ABLATION_ROWS), "columns": list(containers), "containers": dict(containers),
        "cells": cells, "paper": _paper_by_row(paper),
        "paper_source": paper["source"], "excluded_parameter": "held at its seed value (k1 = k2 = k, a1 = a, "
                                                                "b1 = b, dangle = 0)",
        "wall_s": time.perf_counter() - start,
    }
    if fidelity is not None and fidelity.mode != FAITHFUL:
        doc["fidelity"] = {k: r.fidelity[k] for k in ("mode", "cheap_level", "reported_level")}
    if out is not None and wanted is None:
        write_json(out / "ablation.json", doc)
        atomic_write_text(out / "ablation.md", ablation_markdown(doc))
    if out is not None:
        write_ablation_progress(out, containers)
    return doc


def ablation_progress(out: str | Path, containers: dict[str, str] = ABLATION_CONTAINERS) -> dict:
    """Where a Table I study in ``out`` stands, read from its run folders (``run_state``) without
    running anything: per cell done, checkpointed or not started; the Initialization cells from
    the Full runs' seed evaluations. Written to ``OUT/ablation-progress.md`` by
    ``write_ablation_progress``; a study spread over sessions or machines is read the same way."""
    out = Path(out)
    paper = paper_reference()["table1_simulation"]
    cells: dict[str, dict[str, dict]] = {row: {} for row in ABLATION_ROWS}
    for column, container in containers.items():
        for row in ABLATION_ROWS[1:]:
            cell = run_state(out / container / _slug(row))
            seed = cell.pop("seed", None)
            cells[row][column] = cell
            if row == "Full" and seed:
                cells["Initialization"][column] = {"state": "done", "best": seed}
    for column in containers:
        cells["Initialization"].setdefault(column, {"state": "not started"})
    return {"out": str(out), "rows": list(ABLATION_ROWS), "columns": list(containers), "containers": dict(containers),
            "cells": cells, "paper": _paper_by_row(paper),
            "paper_source": paper["source"]}


def ablation_progress_markdown(doc: dict) -> str:
    cols = doc["columns"]
    lines = [f"# Table I progress: {doc['out']}", "",
             "Per cell: balls scooped by the best so far (faithful), paper's in brackets; done (generations, wall) "
             "or checkpointed at generation g (a --resume continues it) or not started. Paper: "
             f"{doc['paper_source']}.", "",
             "| | " + " | ".join(f"{c} ({doc['containers'][c]})" for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    counts = {"done": 0, "checkpointed": 0, "not started": 0}
    for row in doc["rows"]:
        vals = []
        for c in cols:
            cell, paper = doc["cells"][row][c], doc["paper"][row].get(c, "-")
            if row != "Initialization":
                counts[cell["state"]] += 1
            best = cell.get("best")
            got = f"{best['scooped']}/{best['n_particles']}" if best else "-"
            if cell["state"] == "not started":
                vals.append(f"not started ({paper})")
            elif row == "Initialization":
                vals.append(f"{got} ({paper})")
            elif cell["state"] == "done":
                why = ", ".join(STOP_WORDS.get(k, k) for k in cell["stop"].split(", ") if k)
                vals.append(f"{got} ({paper}), done: {cell['generations']} gen ({why}), {cell['wall_s']:.0f} s")
            else:
                vals.append(f"{got} ({paper}), at gen {cell['generations']}, {cell['wall_s']:.0f} s")
        lines.append(f"| {row} | " + " | ".join(vals) + " |")
    lines += ["", f"Optimisations: {counts['done']} done, {counts['checkpointed']} checkpointed, "
                  f"{counts['not started']} not started.", "",
              "The paper's ordering, Full >= each ablation (finished cells only):", *ablation_ordering(doc)]
    return "\n".join(lines) + "\n"


def write_ablation_progress(out: str | Path, containers: dict[str, str] = ABLATION_CONTAINERS) -> dict:
    """``ablation_progress`` written to ``OUT/ablation-progress.md`` and ``.json`` (atomically)."""
    doc = ablation_progress(out, containers)
    write_json(Path(out) / "ablation-progress.json", doc)
    atomic_write_text(Path(out) / "ablation-progress.md", ablation_progress_markdown(doc))
    return doc


def _cell(ev: dict, r: OptimizeResult | None) -> dict:
    cell = {k: ev[k] for k in ("scooped", "n_particles", "overflow", "collision", "unreached", "loss", "penalised",
                               "theta")}
    if r is not None:
        cell.update(evaluations=r.evaluations, wall_s=r.wall_s, run_dir=r.run_dir)
    return cell


def ablation_ordering(doc: dict) -> list[str]:
    """The paper's ordering, Full >= each ablation row (balls scooped), per column: for ours and for
    the paper's, over the cells that have a count (a progress document's finished ones)."""
    def count(row, c):
        cell = doc["cells"][row].get(c) or {}
        if cell.get("state", "done") != "done":
            return None
        return cell["best"]["scooped"] if "best" in cell else cell.get("scooped")

    lines = []
    for c in doc["columns"]:
        full, paper_full = count("Full", c), doc["paper"]["Full"].get(c)
        rows = [r for r in doc["rows"] if r not in ("Full",) and count(r, c) is not None]
        if full is None or not rows:
            lines.append(f"- {c}: not yet comparable (Full {'done' if full is not None else 'not done'}, "
                         f"{len(rows)} other rows done)")
            continue
        beat = [f"{r} {count(r, c)}" for r in rows if count(r, c) > full]
        paper_beat = [r for r in rows if doc["paper"][r].get(c, -1) > paper_full]
        ours = "holds" if not beat else "broken by " + ", ".join(beat)
        lines.append(f"- {c}: Full {full} >= {', '.join(f'{r} {count(r, c)}' for r in rows)}: {ours}; in the paper "
                     + ("it holds on these rows" if not paper_beat else "broken by " + ", ".join(paper_beat)))
    return lines


def ablation_markdown(doc: dict) -> str:
    cols = doc["columns"]
    head = f"# Ablation (paper Table I layout): {doc['media']} on {doc['backend']}"
    lines = [head, "", f"Balls scooped by the best trajectory: xsim (paper). Budget: popsize "
                       f"{doc['budget']['popsize']}, generations {doc['budget']['generations']}, seed "
                       f"{doc['budget']['seed']}; objective {doc['objective']}. An excluded parameter is "
                       f"{doc['excluded_parameter']}. Paper: {doc['paper_source']}.", "",
             *([f"Fidelity {doc['fidelity']['mode']}: searched on level {doc['fidelity']['cheap_level']}; the counts "
                f"are {doc['fidelity']['reported_level']} evaluations.", ""] if doc.get("fidelity") else []),
             "| | " + " | ".join(f"{c} ({doc['containers'][c]})" for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for row in doc["rows"]:
        vals = []
        for c in cols:
            cell = doc["cells"][row].get(c)
            ours = "-" if cell is None else f"{cell['scooped']}/{cell['n_particles']}"
            vals.append(f"{ours} ({doc['paper'][row].get(c, '-')})")
        lines.append(f"| {row} | " + " | ".join(vals) + " |")
    lines += ["", "The paper's ordering, Full >= each ablation:", *ablation_ordering(doc)]
    return "\n".join(lines) + "\n"
