"""CMA-ES over the paper's theta = (k1, k2, a1, b1, dangle), checkpointed every generation
(``xsim.optimize.run_folder``; the result files: ``xsim.optimize.results``; what is optimised:
``xsim.optimize.problem``). The paper's Table I and the transfer matrix are studies built on it
(``xsim.studies.ablation``, ``xsim.studies.transfer``).

    problem = Problem("mujoco", "bowl-medium", "10-balls")
    with make_evaluator("local") as ev:
        result = optimize(problem, Budget(popsize=10, generations=30, seed=0), ev, out="runs/x")
    result.best_theta, result.best, result.trajectory, result.history

The loop is pycma's ask/tell and nothing else; evaluation is an ``xsim.optimize.evaluators.Evaluator``.

**Bounds.** CMA-ES searches the unit box x in [0, 1]^d (d free parameters): theta_i = lower_i +
x_i (upper_i - lower_i), with the paper's data-driven bounds (``xsim.scoop.trajectory.
parameter_bounds``). pycma keeps candidates inside the box with its ``bounds`` option (its default
``BoundTransform``: a smooth, piecewise-quadratic map of the sampled point into [0, 1], so the
search distribution is not truncated and every ``ask()`` is feasible). The paper's bounds are
half-open (k1, k2: sign(k) (2|k|, 20|k|], (0.8|k|, 1.2|k|]; b1: (b, b + 0.01]); pycma's box is
closed, and the open end itself (reached only exactly at x = 0 or 1) is moved inside by
``OPEN_END_EPS`` = 1e-9 of the width. CMA-ES starts at the box centre with step ``sigma0`` (in
units of the box width; 0.3 by default). An ablation fixes excluded parameters at their **seed**
values (k1 = k2 = k, a1 = a, b1 = b, dangle = 0), which may lie outside the box (the seed's k1
and b1 do), and searches the others.

**Failures.** A rollout that blows up, goes non-finite or raises gets the penalty loss of
``xsim.optimize.objectives.penalty_loss`` (w1 + w2 + w3 + lam = 3.0 by default, worse than any finite
rollout); it is told to CMA-ES like any loss, counted per generation (``penalised``) and in
the result, and never ends the run, with one exception: a generation in which every rollout
raised is the machine's or the setup's failure (a device lost), not a result, and stops the run
with ``RolloutsRaised`` before CMA-ES is told, its checkpoint at the last whole generation.

**Early stop at the floor.** The loss cannot go below ``xsim.optimize.objectives.loss_floor`` = -w1
(every particle scooped, nothing spilled, no collision, every waypoint reached). Once a candidate
reaches it the run stops (pycma's ``ftarget``; the result's ``stop`` says ``ftarget``): no later
generation could find a better one. The budget's generations are an upper limit. A flat
generation does not stop it: the loss is counts over n, so a generation in which nothing is
scooped anywhere is all zeros, and pycma's f-value stops (``tolfun``, ``tolfunhist``,
``tolflatfitness``) would end the search where it starts; they are off, its ``tolx`` and
stagnation stops stay on.

**Fidelity** (``fidelity=Fidelity(mode, cheap_level)``, ``xsim.optimize.fidelity``). ``faithful``
(the default) is the above, unchanged. ``cheap`` is the same loop on a cheap level's objective:
everything it reports is that level's. ``multi`` searches on the cheap level (CMA-ES is told the
cheap losses) and evaluates each generation's best candidate (by the cheap loss) on the faithful
level; at the end the run's 3 best distinct candidates by the cheap loss are evaluated there too
(a generation best's evaluation is reused). The seed is evaluated at both levels. The result's
best is the least faithful loss among these (first in (generation, index) order), its history's
``best_loss`` / ``best_so_far_loss`` are faithful (``median_loss`` is None; the cheap level's
generation best and median are under ``cheap``, the faithful evaluation under ``faithful``),
and the stop at the loss's floor is on the faithful evaluations (pycma's ``ftarget`` is off; the
final top 3 is not re-evaluated once the floor is reached). A record's ``evaluations`` are the
cheap level's (``evaluations_level`` names it, in ``cheap`` runs too). The manifest records the plan and
the cheap level's updates (a resume with another plan is refused); the result's ``fidelity``
counts the cheap and faithful rollouts and holds the seed's cheap evaluation and the final top 3.

**Determinism.** CMA-ES draws its samples from a private ``numpy.random.RandomState(seed)``
(pycma's ``randn`` option; pycma's own ``seed`` option is unused), so nothing else in the process
(an engine, a serial rollout) perturbs the sampling, and a replayed strategy continues the very
same stream. Every rollout
uses the same pour seed (``Problem.media_seed``) and depends on theta alone, results are taken
in candidate order, and the best is the first minimum in (generation, index) order. Hence a run
resumed after a kill ends with the same best parameters as an uninterrupted run, and every
executor gives the same result for the same seed (to the extent that the engine is itself
deterministic for one scene).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .evaluators import Evaluator
from .objectives import RolloutsRaised, objective_at
from .fidelity import FAITHFUL, Fidelity, FidelityError
from .problem import Budget, OptimizeError, Problem
from .results import OptimizeResult, write_result_files
from .run_folder import Run, manifest_of, prepare_folder
from ..io import write_json
from ..scoop.trajectory import THETA_NAMES

__all__ = ["optimize"]


# --- the optimiser ----------------------------------------------------------------------------
def optimize(
    problem: Problem,
    budget: Budget = Budget(),
    evaluator: Evaluator | None = None,
    out: str | Path | None = None,
    resume: bool = False,
    evaluate_seed: bool = True,
    objective=None,
    progress: Callable[[dict], None] | None = None,
    fidelity: Fidelity | None = None,
    cheap_objective=None,
) -> OptimizeResult:
    """CMA-ES (ask/tell) over the free parameters of ``problem``; see the module doc.

    ``objective`` overrides ``problem.make_objective()`` (any picklable theta -> Evaluation: the
    faithful level's). ``fidelity`` (default: faithful) searches on a cheap level instead
    (``cheap``) or on the cheap level with faithful re-evaluations (``multi``);
    ``cheap_objective`` overrides the cheap level's objective
    (``xsim.optimize.objectives.objective_at``). ``progress`` is called with each finished
    generation's record.
    """
    from .evaluators import SerialEvaluator

    budget.check()
    try:
        plan = (fidelity or Fidelity()).resolved(problem.backend, problem.hand)
        cheap = None if plan.mode == FAITHFUL else (cheap_objective or objective_at(problem, plan.cheap_level))
    except FidelityError as err:
        raise OptimizeError(str(err)) from None
    multi = plan.mode == "multi"
    evaluator = evaluator or SerialEvaluator()
    faithful = None if plan.mode == "cheap" else (objective or problem.make_objective())
    search = cheap if cheap is not None else faithful  # what CMA-ES is told
    bounds = problem.bounds()
    manifest = manifest_of(problem, budget, evaluate_seed, plan)
    out = Path(out) if out is not None else None
    run = Run(problem, budget, manifest, out)
    resumed, extended_from = prepare_folder(out, manifest, resume) if out is not None else (False, None)
    # the stop at the loss's floor: on the reported (faithful) numbers in multi, checked here,
    # not by pycma's ftarget on the cheap losses it is told
    floor = float(getattr(faithful if multi else search, "floor", -math.inf))
    es_floor = -math.inf if multi else floor
    run.new_strategy(es_floor)  # this budget's stop criteria, also for a run extended on resume
    if resumed and run.load() and extended_from is not None:
        run.extensions.append({"generations_from": extended_from, "generations_to": budget.generations,
                               "at_generation": len(run.history)})
    if extended_from is not None:
        write_json(out / "manifest.json", manifest)  # the checkpoint is loaded: the folder now holds this run
    session_start = time.perf_counter()
    ran = False  # whether this session evaluated anything (a resume of a finished run does not)

    def wall() -> float:
        return run.wall_before + (time.perf_counter() - session_start if ran else 0.0)

    def floor_reached() -> bool:
        return multi and run.best is not None and run.best["loss"] <= floor

    if evaluate_seed and run.seed_evaluation is None:
        ran = True
        run.seed_evaluation = evaluator.evaluate(faithful or search, [problem.seed_theta()])[0].as_dict()
        if multi:
            run.multi["seed_evaluation_cheap"] = evaluator.evaluate(search, [problem.seed_theta()])[0].as_dict()
        run.save(wall())
    while len(run.history) < budget.generations and not run.es.stop() and not floor_reached():
        g, ran = len(run.history) + 1, True
        t0 = time.perf_counter()
        X = run.es.ask()
        thetas = [problem.theta_of(x, bounds) for x in X]
        evaluated = evaluator.evaluate(search, thetas)
        if len(evaluated) > 1 and all(e.raised for e in evaluated):
            raise RolloutsRaised(
                f"generation {g}: every one of its {len(evaluated)} rollouts raised (first: "
                f"{evaluated[0].error}): a failure of the machine or the setup, not of the "
                f"candidates; nothing was told to CMA-ES and the checkpoint stays at generation {g - 1} "
                "(--resume reruns it)")
        evals = [e.as_dict() for e in evaluated]
        losses = [e["loss"] for e in evals]
        run.es.tell(X, losses)
        i_best = int(np.argmin(losses))
        if multi:  # the generation's best (by the cheap loss) on the faithful level
            judged = evaluator.evaluate(faithful, [thetas[i_best]])[0].as_dict()
            run.consider(judged, g)
            extra = {"cheap": {"level": plan.cheap_level, "best_loss": float(losses[i_best]),
                               "median_loss": float(np.median(losses)), "best_index": i_best},
                     "faithful": {"index": i_best, "evaluation": judged}}
            best_loss, median_loss, penalised = float(judged["loss"]), None, int(judged["penalised"])
        else:
            for e in evals:
                run.consider(e, g)
            extra, best_loss, median_loss, penalised = {}, float(losses[i_best]), float(np.median(losses)), 0
        record = {
            "generation": g,
            "x": [list(map(float, x)) for x in X],
            "evaluations": evals,
            "best_loss": best_loss,
            "median_loss": median_loss,
            "best_theta": evals[i_best]["theta"],
            "best_so_far_loss": float(run.best["loss"]),
            "sigma": float(run.es.sigma),
            "penalised": int(sum(e["penalised"] for e in evals)) + penalised,
            "wall_s": time.perf_counter() - t0,
            **({"evaluations_level": plan.search_level} if plan.mode != FAITHFUL else {}),
            **extra,
        }
        run.history.append(record)
        run.save(wall())
        if progress:
            progress(record)
    if multi and run.history and run.multi.get("final_top3_at") != len(run.history):  # (again after an extension)
        ran = True
        _final_top3(run, faithful, evaluator, floor_reached())
        run.save(wall())
    if multi and run.history:
        _multi_best(run)
    if run.best is None:  # zero generations run (stopped at once): the seed stands in
        run.best, run.best_generation = run.seed_evaluation, 0
    best_theta = np.asarray(run.best["theta"], float)
    stop = {k: (v if isinstance(v, (int, float, str)) else str(v)) for k, v in dict(run.es.stop()).items()}
    if floor_reached():
        stop["ftarget"] = floor
    if len(run.history) >= budget.generations:
        stop.setdefault("generations", budget.generations)
    n_cheap = n_faithful = 0
    pen = sum(h["penalised"] for h in run.history) + int(bool(run.seed_evaluation and
                                                              run.seed_evaluation["penalised"]))
    if multi:
        seed_cheap = run.multi.get("seed_evaluation_cheap")
        fresh = [e["faithful"] for e in run.multi.get("final_top3", []) if not e["reused"]]
        n_cheap = sum(len(h["evaluations"]) for h in run.history) + (1 if seed_cheap else 0)
        n_faithful = len(run.history) + (1 if run.seed_evaluation else 0) + len(fresh)
        pen += int(bool(seed_cheap and seed_cheap["penalised"])) + sum(bool(e["penalised"]) for e in fresh)
    result = OptimizeResult(
        best_theta=dict(zip(THETA_NAMES, map(float, best_theta))),
        best_loss=float(run.best["loss"]),
        best=run.best,
        best_generation=run.best_generation,
        trajectory=problem.trajectory(best_theta).to_dict(),
        seed_evaluation=run.seed_evaluation,
        history=run.history,
        evaluations=(n_cheap + n_faithful if multi else
                     sum(len(h["evaluations"]) for h in run.history) + (1 if run.seed_evaluation else 0)),
        penalised=pen,
        generations_done=len(run.history),
        stop=stop,
        wall_s=wall(),
        manifest=manifest,
        run_dir=str(out) if out is not None else None,
        executor=evaluator.describe(),
        budget_extensions=list(run.extensions),
        fidelity={**plan.manifest(problem.backend), "search_level": plan.search_level,
                  "reported_level": FAITHFUL if plan.mode != "cheap" else plan.cheap_level,
                  **({"evaluations": {"cheap": n_cheap, "faithful": n_faithful},
                      "seed_evaluation_cheap": run.multi.get("seed_evaluation_cheap"),
                      "final_top3": run.multi.get("final_top3", []),
                      "final_top3_note": run.multi.get("final_top3_note")} if multi else {})},
    )
    if out is not None and (ran or not (out / "result.json").exists()):
        write_result_files(result, out)  # a resume that ran nothing leaves the finished run's files as they are
    return result


def _final_top3(run: Run, faithful, evaluator: Evaluator, floor_reached: bool) -> None:
    """--fidelity multi: the run's 3 best distinct candidates by the cheap loss, each with its
    faithful evaluation (a generation best's is reused: the objective depends on theta alone)."""
    run.multi["final_top3_at"] = len(run.history)
    if floor_reached:
        run.multi["final_top3"] = []
        run.multi["final_top3_note"] = "not re-evaluated: a faithful evaluation reached the loss's floor"
        return
    ranked = sorted(((e["loss"], h["generation"], i, e) for h in run.history for i, e in enumerate(h["evaluations"])),
                    key=lambda t: t[:3])
    known = {tuple(h["faithful"]["evaluation"]["theta"]): h["faithful"]["evaluation"] for h in run.history}
    top, seen = [], set()
    for loss, g, i, e in ranked:
        key = tuple(e["theta"])
        if key not in seen:
            seen.add(key)
            top.append({"generation": g, "index": i, "cheap_loss": float(loss), "theta": e["theta"]})
        if len(top) == 3:
            break
    todo = [t for t in top if tuple(t["theta"]) not in known]
    fresh = evaluator.evaluate(faithful, [t["theta"] for t in todo]) if todo else []
    for t, ev in zip(todo, fresh):
        known[tuple(t["theta"])] = ev.as_dict()
    fresh_keys = {tuple(t["theta"]) for t in todo}
    for t in top:
        t["reused"] = tuple(t["theta"]) not in fresh_keys
        t["faithful"] = known[tuple(t["theta"])]
    run.multi["final_top3"] = top
    run.multi["final_top3_note"] = "the 3 best distinct candidates by the cheap loss, on the faithful level"


def _multi_best(run: Run) -> None:
    """--fidelity multi: the best of every faithful evaluation (generation bests, the final top
    3), the first minimum in (generation, index) order."""
    judged = [(h["generation"], h["faithful"]["index"], h["faithful"]["evaluation"]) for h in run.history]
    judged += [(t["generation"], t["index"], t["faithful"]) for t in run.multi.get("final_top3", [])]
    g, _, ev = min(sorted(judged, key=lambda t: t[:2]), key=lambda t: t[2]["loss"])
    run.best, run.best_generation = ev, g
