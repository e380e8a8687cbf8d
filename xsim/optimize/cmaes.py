"""CMA-ES over the paper's theta = (k1, k2, a1, b1, dangle), checkpointed every generation;
the ablation (the paper's Table I) and the cross-backend transfer matrix.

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
``xsim.optimize.evaluators.penalty_loss`` (w1 + w2 + w3 + lam = 3.0 by default, worse than any finite
rollout); it is told to CMA-ES like any loss, counted per generation (``penalised``) and in
the result, and never ends the run, with one exception: a generation in which every rollout
raised is the machine's or the setup's failure (a device lost), not a result, and stops the run
with ``RolloutsRaised`` before CMA-ES is told, its checkpoint at the last whole generation.

**Early stop at the floor.** The loss cannot go below ``xsim.optimize.evaluators.loss_floor`` = -w1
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

**Checkpoints and resume.** The run folder holds ``manifest.json`` (what is optimised: problem,
budget, bounds; written first) and, after the seed evaluation and after every generation,
``checkpoint.json`` (history, best so far, the seed trajectory's score), written atomically
(temporary file + rename): a kill at any moment leaves the previous generation's checkpoint
intact, so at most one generation is lost. The strategy is not stored: a resume builds the
strategy a fresh run builds and replays the history into it (each generation's ``ask`` must
return exactly the candidates the checkpoint holds, which are then told their recorded losses),
so nothing but JSON is ever read back from a run folder; a checkpoint that does not replay (an
edited file, another pycma) is refused in one line. A resume may raise the budget's generations
(nothing else: the same problem, popsize, sigma0 and seed): the replayed strategy has the stop
criteria a fresh run of the larger budget has, so it ends where that run ends; the manifest then
names the larger budget and the result lists the extension (``budget_extensions``). A resume of
a finished run that evaluates nothing (the same budget) returns its result and leaves the folder's
files as they are: its ``wall_s`` is the sessions' that ran.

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

import json
import math
import re
import time
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .evaluators import (AnalyticObjective, Evaluator, RolloutsRaised, ScoopObjective, objective_at, raise_uncounted,
                         trajectory_of)
from .fidelity import FAITHFUL, Fidelity, FidelityError
from ..studies.reference import VALIDATION_DIR
from ..io import atomic_write_bytes, atomic_write_text, write_json
from ..scoop.trajectory import THETA_NAMES, ParameterBounds, parameter_bounds

__all__ = [
    "OptimizeError",
    "Budget",
    "Problem",
    "OptimizeResult",
    "optimize",
    "ABLATION_ROWS",
    "ABLATION_CONTAINERS",
    "ablate",
    "ablation_progress",
    "transfer",
    "paper_reference",
    "OPEN_END_EPS",
    "RUN_FORMAT",
]

OPEN_END_EPS = 1e-9
RUN_FORMAT = "xsim-optimize-run/1"
REFERENCE_FILE = VALIDATION_DIR / "reference" / "scooping_paper.toml"
OBJECTIVES = ("scoop", "analytic")


class OptimizeError(ValueError):
    """Bad optimiser input or an unusable run folder (one line for the user)."""


@dataclass(frozen=True)
class Budget:
    """CMA-ES settings: population size, generations, initial step (unit-box widths), seed."""

    popsize: int = 10
    generations: int = 30
    sigma0: float = 0.3
    seed: int = 0

    def check(self) -> None:
        if not isinstance(self.popsize, int) or self.popsize < 2:
            raise OptimizeError(f"popsize {self.popsize}: need an integer >= 2 (CMA-ES recombines at least 2)")
        if not isinstance(self.generations, int) or self.generations < 1:
            raise OptimizeError(f"generations {self.generations}: need an integer >= 1")
        if not (math.isfinite(self.sigma0) and 0 < self.sigma0 <= 1):
            raise OptimizeError(f"sigma0 {self.sigma0}: allowed 0 < sigma0 <= 1 (unit-box widths)")
        if not isinstance(self.seed, int) or self.seed < 0:
            raise OptimizeError(f"seed {self.seed}: need an integer >= 0")


@dataclass(frozen=True)
class Problem:
    """What is optimised: the scene (backend, container, media, pour seed), the trajectory's
    discretisation, parameters held at their seed values, bound overrides, and the objective
    ("scoop": the rollout; "analytic": ``AnalyticObjective``, the cheap stand-in)."""

    backend: str
    container: str
    media: str
    media_seed: int = 0
    direction: str = "N"
    n_waypoints: int = 21
    fixed: tuple[str, ...] = ()
    bounds_override: tuple = ()  # ((name, lower, upper), ...) replacing the paper's bounds
    objective: str = "scoop"
    analytic_delay_s: float = 0.0
    settings: tuple = ()  # ((backend, ((key, value), ...)), ...): scene settings, e.g. warp's device
    hand: str = "sheet"  # the hand model: the soft sheet or the rigid spoon (xsim.hand_models.HAND_MODELS)

    def __post_init__(self):
        from ..hand_models import HAND_MODELS

        if self.hand not in HAND_MODELS:
            raise OptimizeError(f"hand {self.hand!r}: allowed {', '.join(HAND_MODELS)}")
        for name in self.fixed:
            if name not in THETA_NAMES:
                raise OptimizeError(f"fixed parameter {name!r}: allowed {', '.join(THETA_NAMES)}")
        if len(set(self.fixed)) > len(THETA_NAMES) - 2:
            raise OptimizeError("at most 3 of the 5 parameters may be fixed (CMA-ES needs 2 free)")
        if self.objective not in OBJECTIVES:
            raise OptimizeError(f"objective {self.objective!r}: allowed {', '.join(OBJECTIVES)}")
        for entry in self.bounds_override:
            name, lo, hi = entry
            if name not in THETA_NAMES:
                raise OptimizeError(f"bound {name}: unknown parameter; allowed {', '.join(THETA_NAMES)}")
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise OptimizeError(f"bound {name}={lo:g}:{hi:g}: both ends must be finite")
            if not lo < hi:
                raise OptimizeError(f"bound {name}={lo:g}:{hi:g}: inverted or empty (lower must be below upper)")

    # the seed, the bounds, theta <-> unit box
    def seed(self):
        from .evaluators import _seed

        return _seed(self.container, self.direction)[0]

    def seed_theta(self) -> np.ndarray:
        return self.seed().theta(0.0)

    def bounds(self) -> ParameterBounds:
        b = parameter_bounds(self.seed(), self.n_waypoints)
        lower, upper = b.lower.copy(), b.upper.copy()
        lo_open, hi_open = b.lower_open.copy(), b.upper_open.copy()
        for name, lo, hi in self.bounds_override:
            i = THETA_NAMES.index(name)
            lower[i], upper[i], lo_open[i], hi_open[i] = lo, hi, False, False
        bad = [n for n, lo, hi in zip(THETA_NAMES, lower, upper) if not lo < hi]
        if bad:
            raise OptimizeError(f"bounds of {bad[0]} are inverted or empty for {self.container}")
        return ParameterBounds(lower, upper, lo_open, hi_open)

    @property
    def free(self) -> list[int]:
        return [i for i, n in enumerate(THETA_NAMES) if n not in self.fixed]

    def theta_of(self, x, bounds: ParameterBounds | None = None) -> np.ndarray:
        """Full theta from a unit-box point of the free parameters (fixed ones at the seed)."""
        b = bounds or self.bounds()
        theta = self.seed_theta()
        free = self.free
        x = np.clip(np.asarray(x, float), 0.0, 1.0)
        x = np.where(b.lower_open[free] & (x <= 0.0), OPEN_END_EPS, x)
        x = np.where(b.upper_open[free] & (x >= 1.0), 1.0 - OPEN_END_EPS, x)
        theta[free] = b.lower[free] + x * (b.upper[free] - b.lower[free])
        return theta

    def make_objective(self):
        if self.objective == "analytic":
            from ..scoop.media import MEDIA

            b = self.bounds()
            n = MEDIA[self.media]["count"] if self.media in MEDIA else 10
            return AnalyticObjective(self.backend, tuple(map(float, b.lower)), tuple(map(float, b.upper)), n,
                                     self.analytic_delay_s)
        return ScoopObjective(self.backend, self.container, self.media, self.media_seed, self.direction,
                              self.n_waypoints, settings=self.settings, hand=self.hand)

    def trajectory(self, theta):
        return trajectory_of(self.container, theta, self.direction, self.n_waypoints)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["fixed"] = list(self.fixed)
        d["bounds_override"] = [list(e) for e in self.bounds_override]
        d["settings"] = {b: dict(kv) for b, kv in self.settings}
        if self.hand == "sheet":  # the default: a sheet run's fingerprint is what it was before the spoon
            del d["hand"]
        return d


@dataclass
class OptimizeResult:
    """The best candidate, its trajectory and terms, the seed's score, and every generation."""

    best_theta: dict
    best_loss: float
    best: dict  # Evaluation.as_dict() of the best candidate
    best_generation: int
    trajectory: dict  # ScoopTrajectory.to_dict() of the best
    seed_evaluation: dict | None
    history: list[dict]
    evaluations: int
    penalised: int
    generations_done: int
    stop: dict
    wall_s: float  # summed over every session of the run (resumes included)
    manifest: dict
    run_dir: str | None = None
    executor: dict = field(default_factory=dict)
    # each resume that raised the budget: {"generations_from", "generations_to", "at_generation"}
    budget_extensions: list[dict] = field(default_factory=list)
    # the fidelity plan and, for multi, the cheap and faithful evaluations' bookkeeping (module doc)
    fidelity: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


# --- the run folder ---------------------------------------------------------------------------
def _canon(obj) -> Any:
    return json.loads(json.dumps(obj, sort_keys=True, allow_nan=True))


def _first_difference(a, b, path="") -> str | None:
    if isinstance(a, dict) and isinstance(b, dict):
        first = [k for k in ("problem", "budget") if k in a or k in b]
        for k in first + sorted((set(a) | set(b)) - set(first)):
            d = _first_difference(a.get(k), b.get(k), f"{path}.{k}" if path else k)
            if d:
                return d
        return None
    return None if a == b else f"{path}: that run has {a!r}, this one {b!r}"


def manifest_of(problem: Problem, budget: Budget, evaluate_seed: bool, fidelity: Fidelity | None = None) -> dict:
    b = problem.bounds()
    doc = {"format": RUN_FORMAT, "problem": problem.to_dict(), "budget": asdict(budget),
           "bounds": b.to_dict(), "evaluate_seed": evaluate_seed, "open_end_eps": OPEN_END_EPS}
    if fidelity is not None and fidelity.mode != FAITHFUL:  # a faithful run's manifest is what it always was
        doc["fidelity"] = fidelity.manifest(problem.backend)
    return _canon(doc)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise OptimizeError(f"{path}: unreadable ({type(err).__name__}); the run folder is damaged") from None


class _Run:
    """The mutable state of one optimisation: the strategy (with its random stream), history, best."""

    def __init__(self, problem: Problem, budget: Budget, manifest: dict, out: Path | None):
        self.problem, self.budget, self.manifest, self.out = problem, budget, manifest, out
        self.history: list[dict] = []
        self.seed_evaluation: dict | None = None
        self.best: dict | None = None
        self.best_generation = -1
        self.wall_before = 0.0
        self.es = None
        self.extensions: list[dict] = []
        # --fidelity multi: {"seed_evaluation_cheap": ..., "final_top3": [...] once re-evaluated}
        self.multi: dict = {}

    def new_strategy(self, floor: float) -> None:
        import cma

        d = len(self.problem.free)
        opts = {
            "bounds": [0.0, 1.0],
            "popsize": self.budget.popsize,
            "seed": float("nan"),  # NaN: pycma seeds nothing; it samples from randn below
            "randn": np.random.RandomState(self.budget.seed).randn,
            "maxiter": self.budget.generations,
            # integer counts give flat generations (nothing scooped anywhere: every loss 0); pycma's
            # flat-fitness and f-range stops would end such a search at its first generation
            "tolflatfitness": self.budget.generations + 1,
            "tolfun": 0.0,
            "tolfunhist": 0.0,
            "ftarget": floor,  # the loss's floor: stop once a candidate reaches it
            "verbose": -9,
            "verb_log": 0,
            "verb_disp": 0,
        }
        self.es = cma.CMAEvolutionStrategy(np.full(d, 0.5), self.budget.sigma0, opts)

    def consider(self, ev: dict, generation: int) -> None:
        if self.best is None or ev["loss"] < self.best["loss"]:
            self.best, self.best_generation = ev, generation

    # checkpoint / resume
    def save(self, wall_s: float) -> None:
        if self.out is None:
            return
        write_json(self.out / "checkpoint.json", {
            "format": RUN_FORMAT, "generation": len(self.history),
            "seed_evaluation": self.seed_evaluation, "best": self.best, "best_generation": self.best_generation,
            "history": self.history, "wall_s": wall_s, "budget_extensions": self.extensions,
            **({"multi": self.multi} if self.multi else {}),
        })

    def load(self) -> bool:
        """Read the checkpoint back (manifest already checked) and replay its history into the new
        strategy; False when there is none."""
        path = self.out / "checkpoint.json"
        if not path.exists():
            return False
        ck = _read_json(path)
        try:
            history = list(ck["history"])
            for h in history:
                X = self.es.ask()
                stored = np.asarray(h["x"], float)
                if stored.shape != np.shape(X) or not np.all(np.abs(stored - np.asarray(X)) <= REPLAY_ATOL):
                    raise OptimizeError(f"{path}: generation {h['generation']} does not replay (the strategy asks "
                                        "other candidates than the checkpoint holds: an edited file or another "
                                        "pycma); start another --out")
                self.es.tell(X, [float(e["loss"]) for e in h["evaluations"]])
        except (KeyError, TypeError, ValueError) as err:
            raise OptimizeError(f"{path}: not a checkpoint of this tool ({type(err).__name__}: {err})") from None
        self.history = history
        self.seed_evaluation = ck["seed_evaluation"]
        self.best, self.best_generation = ck["best"], ck["best_generation"]
        self.wall_before = float(ck.get("wall_s", 0.0))
        self.extensions = list(ck.get("budget_extensions", []))
        self.multi = dict(ck.get("multi", {}))
        return True


# A checkpoint is resumed by replaying its history into a new strategy, which must ask the same
# candidates. On another platform (numpy's linear algebra) they come out ~1e-14 apart in the unit
# box, and stay so (measured over 25 generations): within this they are the same candidates.
REPLAY_ATOL = 1e-9

# The bounds are derived from the seed, which perception derives from a rendered depth image: on
# another platform (numpy, scipy) they come out a few ulp to ~1e-5 of their width apart. Bounds
# that agree to this fraction of each parameter's width are the same run's; the resumed run then
# maps its candidates through this machine's bounds.
BOUNDS_RESUME_RTOL = 1e-4


def _bounds_agree(a, b) -> bool:
    try:
        if set(a) != set(b):
            return False
        for name in a:
            width = abs(float(b[name]["upper"]) - float(b[name]["lower"]))
            if any(a[name][k] != b[name][k] for k in ("lower_open", "upper_open")):
                return False
            if any(abs(float(a[name][k]) - float(b[name][k])) > BOUNDS_RESUME_RTOL * width for k in ("lower", "upper")):
                return False
        return True
    except (KeyError, TypeError, ValueError):
        return False


def _resume_check(out: Path, theirs: dict, manifest: dict) -> int | None:
    """None when ``manifest`` is the folder's run; the folder's generation count when it is that
    run with more generations; else a one-line OptimizeError naming the first other difference.
    Bounds are the same when they agree to ``BOUNDS_RESUME_RTOL`` of each width."""
    if "bounds" in theirs and "bounds" in manifest and _bounds_agree(theirs["bounds"], manifest["bounds"]):
        theirs = {**theirs, "bounds": manifest["bounds"]}
    diff = _first_difference(theirs, manifest)
    if diff is None:
        return None
    old = theirs["budget"].get("generations") if isinstance(theirs.get("budget"), dict) else None
    new = manifest["budget"]["generations"]
    other = diff if old is None else _first_difference(
        {**theirs, "budget": {**theirs["budget"], "generations": new}}, manifest)
    if other is not None:
        raise OptimizeError(f"--resume {out}: the folder holds another run ({other}); a resume may change only "
                            "budget.generations (to a larger count)")
    if not (isinstance(old, int) and old < new):
        raise OptimizeError(f"--resume {out}: the folder holds another run ({diff}); a resume may raise the "
                            "generations, not lower them")
    return old


def _prepare_folder(out: Path, manifest: dict, resume: bool) -> tuple[bool, int | None]:
    """Check or write the manifest: (whether an earlier checkpoint is to be resumed, the folder's
    generation count when this run extends it, else None)."""
    mpath = out / "manifest.json"
    if resume:
        if not mpath.exists():
            if out.exists() and any(out.iterdir()):
                raise OptimizeError(f"--resume {out}: no manifest.json there; not a run folder of xsim optimize")
            write_json(mpath, manifest)  # killed before it wrote anything: start afresh
            return False, None
        extended_from = _resume_check(out, _canon(_read_json(mpath)), manifest)
        if (out / "result.json").exists() and not (out / "checkpoint.json").exists():
            raise OptimizeError(f"--resume {out}: a finished run without its checkpoint.json (not kept with the "
                                "result): nothing to continue from; rerun it into another --out")
        return (out / "checkpoint.json").exists(), extended_from
    if (out / "checkpoint.json").exists() or mpath.exists():
        raise OptimizeError(f"--out {out} already holds a run; pass --resume to continue it or choose another --out")
    write_json(mpath, manifest)
    return False, None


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
    (``xsim.optimize.evaluators.objective_at``). ``progress`` is called with each finished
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
    run = _Run(problem, budget, manifest, out)
    resumed, extended_from = _prepare_folder(out, manifest, resume) if out is not None else (False, None)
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


def _final_top3(run: _Run, faithful, evaluator: Evaluator, floor_reached: bool) -> None:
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


def _multi_best(run: _Run) -> None:
    """--fidelity multi: the best of every faithful evaluation (generation bests, the final top
    3), the first minimum in (generation, index) order."""
    judged = [(h["generation"], h["faithful"]["index"], h["faithful"]["evaluation"]) for h in run.history]
    judged += [(t["generation"], t["index"], t["faithful"]) for t in run.multi.get("final_top3", [])]
    g, _, ev = min(sorted(judged, key=lambda t: t[:2]), key=lambda t: t[2]["loss"])
    run.best, run.best_generation = ev, g


# --- what a run folder shows ------------------------------------------------------------------
_STOP_WORDS = {"ftarget": "the loss's floor reached", "maxiter": "CMA-ES maxiter",
               "generations": "the budget's generations"}


def result_markdown(r: OptimizeResult) -> str:
    p = r.manifest["problem"]
    b = r.best
    lines = [f"# xsim optimize: {p['container']}, {p['media']}, {p['backend']}", "",
             f"popsize {r.manifest['budget']['popsize']}, generations {r.generations_done}/"
             f"{r.manifest['budget']['generations']}, seed {r.manifest['budget']['seed']}, "
             f"evaluations {r.evaluations} ({r.penalised} penalised), wall {r.wall_s:.1f} s", "",
             "stopped by: " + ", ".join(_STOP_WORDS.get(k, k) + f" ({v})" for k, v in r.stop.items()), "",
             *[f"extended on resume: generations {e['generations_from']} -> {e['generations_to']} "
               f"(after generation {e['at_generation']})" for e in r.budget_extensions],
             *([""] if r.budget_extensions else []),
             *_fidelity_lines(r.fidelity),
             "| | " + " | ".join(THETA_NAMES) + " | scooped | overflow | collision | unreached | loss |",
             "|---" * (len(THETA_NAMES) + 6) + "|"]

    def row(label, ev):
        th = " | ".join(f"{v:.6g}" for v in ev["theta"])
        return (f"| {label} | {th} | {ev['scooped']}/{ev['n_particles']} | {ev['overflow']} | {ev['collision']} | "
                f"{ev['unreached']} | {ev['loss']:+.4f} |")

    multi = r.fidelity.get("mode") == "multi"
    tag = " (faithful)" if multi else (f" ({r.fidelity['cheap_level']})" if r.fidelity.get("mode") == "cheap" else "")
    if r.seed_evaluation:
        lines.append(row("seed" + tag, r.seed_evaluation))
    if multi and r.fidelity.get("seed_evaluation_cheap"):
        lines.append(row(f"seed ({r.fidelity['cheap_level']})", r.fidelity["seed_evaluation_cheap"]))
    lines.append(row(f"best (generation {r.best_generation}){tag}", b))
    if multi:
        for t in r.fidelity.get("final_top3", []):
            lines.append(row(f"final top 3: generation {t['generation']} #{t['index']}, {r.fidelity['cheap_level']} "
                             f"loss {t['cheap_loss']:+.4f}; faithful", t["faithful"]))
    return "\n".join(lines) + "\n"


def _fidelity_lines(f: dict) -> list[str]:
    if not f or f.get("mode", FAITHFUL) == FAITHFUL:
        return []
    if f["mode"] == "cheap":
        return [f"fidelity cheap: searched and scored on level {f['cheap_level']} ({_updates_text(f)}); every loss "
                "here is that level's", ""]
    n = f.get("evaluations", {})
    return [f"fidelity multi: searched on level {f['cheap_level']} ({_updates_text(f)}); each generation's best and "
            f"the final top 3 re-evaluated on faithful; the best, the plot and the stop at the floor use the faithful "
            f"numbers; rollouts: {n.get('cheap', 0)} cheap, {n.get('faithful', 0)} faithful", ""]


def _updates_text(f: dict) -> str:
    return ", ".join(f"{k}={v}" for k, v in f.get("cheap_updates", {}).items())


def convergence_plot(history: list[dict], path: Path, seed_loss: float | None = None, title: str = "",
                     final_best: float | None = None) -> Path:
    """Best-so-far and per-generation best/median loss against generation (PNG). A multi-fidelity
    run (records with "cheap"): the faithful best so far and generation bests, the cheap level's
    generation best and median beside them, and ``final_best`` (after the final top 3)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = [h["generation"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
    multi = bool(history) and "cheap" in history[0]
    word = " (faithful)" if multi else ""
    ax.plot(g, [h["best_so_far_loss"] for h in history], "-", lw=2, label="best so far" + word)
    ax.plot(g, [h["best_loss"] for h in history], ".", label="generation best" + word)
    if multi:
        level = history[0]["cheap"]["level"]
        ax.plot(g, [h["cheap"]["best_loss"] for h in history], "+", ms=5, label=f"generation best ({level})")
        ax.plot(g, [h["cheap"]["median_loss"] for h in history], "x", ms=4, label=f"generation median ({level})")
        if final_best is not None:
            ax.plot([g[-1]], [final_best], "k*", ms=9, label="best after the final top 3 (faithful)")
    else:
        ax.plot(g, [h["median_loss"] for h in history], "x", ms=4, label="generation median")
    pen = [(h["generation"], h["penalised"]) for h in history if h["penalised"]]
    if pen:
        ax.plot([p[0] for p in pen], [h["best_so_far_loss"] for h in history if h["penalised"]], "rv",
                label="generation with penalised rollouts")
    if seed_loss is not None:
        ax.axhline(seed_loss, color="grey", ls="--", label="seed trajectory")
    ax.set_xlabel("generation")
    ax.set_ylabel("loss (lower is better)")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = __import__("io").BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def write_result_files(r: OptimizeResult, out: Path) -> None:
    doc = r.as_dict()
    write_json(out / "result.json", doc)
    atomic_write_text(out / "result.md", result_markdown(r))
    if r.history:
        p = r.manifest["problem"]
        seed_loss = r.seed_evaluation["loss"] if r.seed_evaluation else None
        mode = r.fidelity.get("mode", FAITHFUL)
        level = "" if mode == FAITHFUL else f", fidelity {mode} ({r.fidelity['cheap_level']})"
        convergence_plot(r.history, out / "convergence.png", seed_loss,
                         f"{p['container']} {p['media']} {p['backend']} (fixed: {', '.join(p['fixed']) or 'none'}"
                         f"{level})", final_best=r.best_loss if mode == "multi" else None)


# --- the paper's numbers ----------------------------------------------------------------------
def paper_reference(path: Path = REFERENCE_FILE) -> dict:
    """The paper's Table I and Table II as stored in ``validation/reference/scooping_paper.toml``."""
    with open(path, "rb") as fh:
        return tomllib.load(fh)


# --- ablation (Table I) -----------------------------------------------------------------------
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


def run_state(folder: str | Path) -> dict:
    """Where one optimisation's run folder stands, read without running anything: ``state`` is
    ``done`` (its result: best, generations, stop reason, wall), ``checkpointed`` (the best so far
    and the generations done: what a ``--resume`` continues) or ``not started``; ``seed`` is the
    seed trajectory's evaluation where the run made one. A run resumed past its result (e.g.
    extended) reads as checkpointed."""
    folder = Path(folder)
    result, ckpt = folder / "result.json", folder / "checkpoint.json"
    ck = json.loads(ckpt.read_text(encoding="utf-8")) if ckpt.exists() else None
    doc = json.loads(result.read_text(encoding="utf-8")) if result.exists() else None
    if doc is not None and ck is not None and ck["generation"] > doc["generations_done"]:
        doc = None
    if doc is not None:
        cell = {"state": "done", "generations": doc["generations_done"], "wall_s": doc["wall_s"],
                "best": doc["best"], "best_generation": doc["best_generation"], "stop": ", ".join(doc.get("stop", {}))}
    elif ck is not None:
        doc = ck
        cell = {"state": "checkpointed", "generations": doc["generation"], "wall_s": doc["wall_s"],
                "best": doc.get("best"), "best_generation": doc.get("best_generation")}
    else:
        return {"state": "not started"}
    if doc.get("seed_evaluation"):
        cell["seed"] = doc["seed_evaluation"]
    return cell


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
                why = ", ".join(_STOP_WORDS.get(k, k) for k in cell["stop"].split(", ") if k)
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


# --- transfer matrix --------------------------------------------------------------------------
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
    from .evaluators import SerialEvaluator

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
    done = _read_json(cache) if (cache is not None and resume and cache.exists()) else {}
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
