"""The cross-backend transfer matrix: optimise on each backend, run every optimum on every backend,
the paper's real-robot row (Table II) beside it."""

from __future__ import annotations

import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

from ..io import atomic_write_text, write_json
from ..optimize.cmaes import optimize
from ..optimize.evaluators import Evaluator
from ..optimize.objectives import raise_uncounted
from ..optimize.fidelity import FAITHFUL, Fidelity
from ..optimize.problem import Budget, OptimizeError, Problem
from ..optimize.run_folder import read_json
from .reference import paper_reference

__all__ = ["transfer", "transfer_markdown"]


def transfer(
    backends: list[str],
    container: str = "bowl-medium",
    media: str = "10-balls",
    budget: Budget = Budget(),
    evaluator: Evaluator | None = None,
    out: str | Path | None = None,
    resume: bool = False,
    objective: str = "scoop",
    media_seed: int = 0,
    progress: Callable[[str, dict], None] | None = None,
    fidelity: Fidelity | None = None,
) -> dict:
    """Optimise on each backend, then evaluate every optimum on every backend.

    ``matrix[i][j]``: particles scooped when the optimum found on ``backends[i]`` runs on
    ``backends[j]`` (the diagonal re-runs each optimum on its own engine). The paper's
    real-robot row (Table II, a MuJoCo-optimised trajectory) is reported beside it.
    ``fidelity``: the plan of every optimisation (each backend's own cheap level); the matrix's
    cross-evaluations are always on the faithful level.
    """
    from ..optimize.evaluators import SerialEvaluator

    if not backends:
        raise OptimizeError("transfer needs at least one backend")
    evaluator = evaluator or SerialEvaluator()
    out = Path(out) if out is not None else None
    start = time.perf_counter()
    optima, runs = {}, {}
    for b in backends:
        problem = Problem(b, container, media, media_seed, objective=objective)
        r = optimize(problem, budget, evaluator, out / f"optimise-{b}" if out is not None else None, resume,
                     evaluate_seed=False, progress=(lambda rec, _b=b: progress(f"optimise on {_b}", rec))
                     if progress else None, fidelity=fidelity)
        optima[b], runs[b] = r.best["theta"], r
    cells: dict[str, dict[str, dict]] = {b: {} for b in backends}
    cache = out / "cross-evaluations.json" if out is not None else None
    done = read_json(cache) if (cache is not None and resume and cache.exists()) else {}
    for target in backends:
        objective_j = Problem(target, container, media, media_seed, objective=objective).make_objective()
        todo = [src for src in backends if f"{src}->{target}" not in done]
        if todo:
            evs = evaluator.evaluate(objective_j, [optima[src] for src in todo])
            for src, ev in zip(todo, evs):
                if not ev.raised:
                    done[f"{src}->{target}"] = ev.as_dict()
            if cache is not None:
                write_json(cache, done)
            raise_uncounted([f"{src}->{target}" for src in todo], evs, "transfer cross-evaluations")
        for src in backends:
            ev = done[f"{src}->{target}"]
            cells[src][target] = {k: ev[k] for k in ("scooped", "n_particles", "loss", "penalised", "failure")}
    real = _real_robot_row(media)
    doc = {
        "container": container, "media": media, "budget": asdict(budget), "objective": objective,
        "backends": list(backends), "optima": optima,
        "matrix": [[cells[s][t]["scooped"] for t in backends] for s in backends],
        "cells": cells, "real_robot": real,
        "optimised_on": {b: {"best_loss": runs[b].best_loss, "evaluations": runs[b].evaluations,
                             "wall_s": runs[b].wall_s, "run_dir": runs[b].run_dir} for b in backends},
        "wall_s": time.perf_counter() - start,
    }
    if fidelity is not None and fidelity.mode != FAITHFUL:
        doc["fidelity"] = {"mode": fidelity.mode, "cheap_level": {b: runs[b].fidelity["cheap_level"] for b in backends},
                           "matrix_level": FAITHFUL}
    if out is not None:
        write_json(out / "transfer.json", doc)
        atomic_write_text(out / "transfer.md", transfer_markdown(doc))
    return doc


def _real_robot_row(media: str) -> dict:
    t2 = paper_reference()["table2_real_robot"]
    key = {"10-balls": ("balls_10_mean", "balls", 10), "20-balls": ("balls_20_mean", "balls", 20),
           "rice": ("rice_50g_mean_g", "g of 50 g", 50.0)}.get(media)
    if key is None:
        return {"value": None, "note": f"the paper has no real-robot figure for {media}"}
    return {"value": t2[key[0]], "unit": key[1], "of": key[2], "optimised_on": "mujoco (the paper's own model)",
            "source": t2["source"]}


def transfer_markdown(doc: dict) -> str:
    bs = doc["backends"]
    n = next(iter(doc["cells"][bs[0]].values()))["n_particles"]
    lines = [f"# Transfer: {doc['container']}, {doc['media']}", "",
             f"Particles scooped (of {n}) by the optimum found on the row's backend, run on the column's. Budget: "
             f"popsize {doc['budget']['popsize']}, generations {doc['budget']['generations']}, seed "
             f"{doc['budget']['seed']}; objective {doc['objective']}.", "",
             *([f"Fidelity {doc['fidelity']['mode']}: each optimisation searched on its backend's cheap level "
                f"({', '.join(f'{b}: {v}' for b, v in doc['fidelity']['cheap_level'].items())}); the matrix is "
                "evaluated on the faithful level.", ""] if doc.get("fidelity") else []),
             "| optimised on \\ run on | " + " | ".join(bs) + " | real robot (paper) |",
             "|---" * (len(bs) + 2) + "|"]
    real = doc["real_robot"]
    for s, row in zip(bs, doc["matrix"]):
        cells = [f"{v}" + (" (penalised)" if doc["cells"][s][t]["penalised"] else "") for v, t in zip(row, bs)]
        lines.append(f"| {s} | " + " | ".join(cells) + " | - |")
    if real.get("value") is not None:
        lines.append("| paper: MuJoCo (theirs) | " + " | ".join("-" for _ in bs) +
                     f" | {real['value']:g} {real['unit']} (mean of 10 trials) |")
        lines += ["", f"Real robot: {real['source']}."]
    else:
        lines += ["", real["note"]]
    return "\n".join(lines) + "\n"
