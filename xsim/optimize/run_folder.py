"""The run folder of one optimisation: its manifest, the checkpoint written after every
generation, the check that a resume continues the same run, and where a folder stands.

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
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from .fidelity import FAITHFUL, Fidelity
from .problem import OPEN_END_EPS, Budget, OptimizeError, Problem
from ..io import write_json

__all__ = ["RUN_FORMAT", "REPLAY_ATOL", "BOUNDS_RESUME_RTOL", "manifest_of", "read_json", "Run", "prepare_folder",
           "run_state"]

RUN_FORMAT = "xsim-optimize-run/1"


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
    from ..containers import user_container_loader

    # (``CONTAINERS`` finds a user's spec too: ask whether the name is one)
    if user_container_loader(problem.container) is not None and problem.backend in ("mujoco", "pybullet"):
        from .. import user_container

        # a user's container reaches these engines as convex pieces: which ones is part of the problem
        doc["collision_pieces"] = user_container.CONVEX_METHOD
    return _canon(doc)


def read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as err:
        raise OptimizeError(f"{path}: unreadable ({type(err).__name__}); the run folder is damaged") from None


class Run:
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
        ck = read_json(path)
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


def prepare_folder(out: Path, manifest: dict, resume: bool) -> tuple[bool, int | None]:
    """Check or write the manifest: (whether an earlier checkpoint is to be resumed, the folder's
    generation count when this run extends it, else None)."""
    mpath = out / "manifest.json"
    if resume:
        if not mpath.exists():
            if out.exists() and any(out.iterdir()):
                raise OptimizeError(f"--resume {out}: no manifest.json there; not a run folder of xsim optimize")
            write_json(mpath, manifest)  # killed before it wrote anything: start afresh
            return False, None
        extended_from = _resume_check(out, _canon(read_json(mpath)), manifest)
        if (out / "result.json").exists() and not (out / "checkpoint.json").exists():
            raise OptimizeError(f"--resume {out}: a finished run without its checkpoint.json (not kept with the "
                                "result): nothing to continue from; rerun it into another --out")
        return (out / "checkpoint.json").exists(), extended_from
    if (out / "checkpoint.json").exists() or mpath.exists():
        raise OptimizeError(f"--out {out} already holds a run; pass --resume to continue it or choose another --out")
    write_json(mpath, manifest)
    return False, None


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
