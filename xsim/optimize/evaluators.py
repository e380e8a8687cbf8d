"""Evaluate a population of theta: the objectives (the scoop rollout, a cheap stand-in) and the
evaluators that run them (serial, process pool, Ray, batch, lock-step), all behind one small
interface.

    objective = ScoopObjective("mujoco", "bowl-medium", "10-balls")   # picklable, theta -> Evaluation
    with make_evaluator("local") as ev:                                # all cores, a process pool
        evaluations = ev.evaluate(objective, thetas)                   # in the order of thetas

An **objective** is a picklable callable ``theta -> Evaluation`` that depends on theta only: the
particles' pour seed, the scene and the numerical settings are fields of the objective, so a
candidate scores the same whichever worker runs it and in whichever order (what makes a resumed
optimisation end where an uninterrupted one does). An objective may also have
``batch(thetas) -> list[Evaluation]`` (one call for a whole population); the batch evaluator
uses it.

**Penalty.** A rollout that blows up or goes non-finite (``ScoopResult.failure`` set), returns a
non-finite loss, or raises, scores ``penalty_loss(weights) = w1 + w2 + w3 + lam`` (3.0 with the
default weights): worse than any finite rollout, whose loss is at most w2 + w3 + lam (everything
spilled, a collision, no waypoint reached). The evaluation is marked ``penalised`` with the
reason in ``failure``; the optimiser counts these per generation. A worker process that dies
(a segfault in an engine) is restarted once per candidate; a candidate that kills it twice is
penalised the same way.

**A population that only raised is no result.** When every candidate of a generation (two or
more) raised, the error is the machine's or the setup's (a CUDA device lost, a missing file), not
the candidates': ``xsim.optimize.optimize`` stops with ``RolloutsRaised`` before telling CMA-ES
anything, so the run's checkpoint stays at the last whole generation and ``--resume`` reruns it.
A blow-up or a non-finite rollout is a result (``ScoopResult.failure``), never a raise.
"""

from __future__ import annotations

import math
import os
import time
import warnings
import traceback
import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Callable, Protocol

import numpy as np

from .fidelity import ANALYTIC_COST, ANALYTIC_SHIFT, FAITHFUL, FidelityError, apply_updates, level_updates

__all__ = [
    "Evaluation",
    "Objective",
    "loss_floor",
    "penalty_loss",
    "ScoopObjective",
    "AnalyticObjective",
    "scoop_batch",
    "Evaluator",
    "SerialEvaluator",
    "ProcessPoolEvaluator",
    "RayEvaluator",
    "BatchEvaluator",
    "LockstepEvaluator",
    "scoop_pairs",
    "objective_at",
    "EXECUTORS",
    "make_evaluator",
    "EvaluatorError",
    "RolloutsRaised",
    "RAISED",
    "raise_uncounted",
]

EXECUTORS = ("local", "serial", "ray", "batch", "lockstep")


class EvaluatorError(ValueError):
    """An evaluator cannot be made as asked (one line for the user)."""


class RolloutsRaised(RuntimeError):
    """Every rollout asked for raised: nothing to score; the run stops at its last checkpoint."""


RAISED = "error: "  # how ``Evaluation.failure`` begins for a candidate whose rollout raised


def raise_uncounted(labels: Sequence[str], evaluations: Sequence["Evaluation"], what: str) -> None:
    """``RolloutsRaised`` naming the evaluations that raised, if any: a replay or study stores the
    others and leaves these out (no count), so that its ``--resume`` runs them again."""
    bad = [f"{label}: {ev.error}" for label, ev in zip(labels, evaluations) if ev.raised]
    if bad:
        raise RolloutsRaised(f"{what}: {len(bad)} of {len(evaluations)} rollouts raised and are not counted "
                             f"(--resume runs them again); first, {bad[0]}")


def _raised(theta, err: BaseException, where: str = "", wall_s: float = 0.0) -> "Evaluation":
    return Evaluation(theta=[float(t) for t in theta], loss=math.nan,
                      failure=f"{RAISED}{type(err).__name__}: {err}{where}", wall_s=wall_s)


def penalty_loss(weights=None) -> float:
    """Loss of a failed rollout: w1 + w2 + w3 + lam, above the worst finite loss w2 + w3 + lam."""
    from ..scoop.config import ScoopWeights

    w = weights or ScoopWeights()
    return float(w.w1 + w.w2 + w.w3 + w.lam)


def loss_floor(weights=None) -> float:
    """The least loss a rollout can have: -w1 (every particle scooped, no spill, no collision,
    every waypoint reached; the other terms are non-negative). No candidate can improve on it."""
    from ..scoop.config import ScoopWeights

    w = weights or ScoopWeights()
    return -float(w.w1)


@dataclass
class Evaluation:
    """One candidate's score and the loss's terms (counts as in ``xsim.scoop.rollout``)."""

    theta: list[float]
    loss: float  # the loss the optimiser was told (the penalty where penalised)
    scooped: int = 0
    overflow: int = 0
    remaining: int = 0
    through_sheet: int = 0  # particles that passed through the sheet (an engine failure, flagged)
    collision: int = 0
    unreached: int = 0
    n_particles: int = 0
    n_waypoints: int = 0
    roll_bucket_deg: float | None = None
    raw_loss: float | None = None  # the rollout's own loss before any penalty
    penalised: bool = False
    failure: str | None = None
    wall_s: float = 0.0
    detail: dict = field(default_factory=dict)

    @property
    def error(self) -> str | None:
        """What the rollout raised ("Type: message"), or None where it ran (a blow-up included)."""
        return self.failure[len(RAISED):] if self.failure and self.failure.startswith(RAISED) else None

    @property
    def raised(self) -> bool:
        """Whether the rollout raised (rather than ran, or blew up as a result)."""
        return self.error is not None

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "Evaluation":
        return cls(**d)


def _penalised(ev: Evaluation, penalty: float) -> Evaluation:
    """Apply the documented penalty to a failed or non-finite evaluation."""
    if ev.failure is None and ev.raw_loss is not None and math.isfinite(ev.raw_loss):
        ev.loss = float(ev.raw_loss)
        return ev
    if ev.failure is None:
        ev.failure = f"non-finite loss {ev.raw_loss!r}"
    ev.loss, ev.penalised = penalty, True
    return ev


class Objective(Protocol):
    def __call__(self, theta: Sequence[float]) -> Evaluation: ...


def safe_call(objective: Objective, theta: Sequence[float]) -> Evaluation:
    """``objective(theta)``, with an exception turned into a penalised evaluation."""
    start = time.perf_counter()
    try:
        ev = objective(theta)
    except Exception as err:  # a rollout error must not end the run: it is a result
        tb = traceback.extract_tb(err.__traceback__)
        where = f" ({tb[-1].filename.rsplit('/', 1)[-1]}:{tb[-1].lineno})" if tb else ""
        ev = _raised(theta, err, where, time.perf_counter() - start)
    return _penalised(ev, getattr(objective, "penalty", penalty_loss()))


# --- objectives -------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScoopObjective:
    """theta -> one scoop rollout (``xsim.scoop.rollout.run_scoop``) on a fixed scene and pour seed."""

    backend: str
    container: str
    media: str
    media_seed: int = 0  # the particles' pour: the same for every candidate
    direction: str = "N"
    n_waypoints: int = 21
    speed: float | None = None  # m/s; None: xsim.scoop.trajectory.DEFAULT_SPEED
    settings: tuple = ()  # ((backend, ((key, value), ...)), ...): hashable scene settings overrides
    weights: tuple = ()  # ((name, value), ...) overriding ScoopWeights
    sheet: tuple = ()  # ((field, value), ...) overriding the hand's SheetSpec, e.g. (("rings", 2),): a coarser fidelity
    updates: tuple = ()  # ((dotted scene key, value), ...): a fidelity level's updates (xsim.optimize.fidelity)
    hand: str = "sheet"  # the hand model: sheet or spoon (xsim.scoop.media.scoop_scene)

    @property
    def penalty(self) -> float:
        return penalty_loss(self._config().weights)

    @property
    def floor(self) -> float:
        return loss_floor(self._config().weights)

    def _config(self):
        from ..scoop.config import ScoopConfig, with_weights

        return with_weights(ScoopConfig(), **dict(self.weights)) if self.weights else ScoopConfig()

    def scene(self, theta):
        """(Scene, ScoopTrajectory) of theta."""
        from ..scoop.media import scoop_scene
        from ..scoop.trajectory import trajectory_of, trajectory_spec

        traj = trajectory_of(self.container, theta, self.direction, self.n_waypoints)
        spec = trajectory_spec(traj, self.speed)
        settings = {b: dict(kv) for b, kv in self.settings} or None
        scene = scoop_scene(self.container, self.media, spec, seed=self.media_seed, roll_deg=traj.roll_bucket_deg,
                            settings=settings, hand_model=self.hand)
        if self.sheet:
            scene = scene.with_updates(**{f"hand.sheet.{k}": v for k, v in self.sheet})
        if self.updates:
            scene = apply_updates(scene, dict(self.updates))
        return scene, traj

    def _evaluation(self, theta, r) -> Evaluation:
        return Evaluation(
            theta=[float(t) for t in theta], loss=float(r.loss), raw_loss=float(r.loss), scooped=r.scooped,
            overflow=r.overflow, remaining=r.remaining, through_sheet=r.through_sheet, collision=r.collision,
            unreached=r.unreached,
            n_particles=r.n_particles, n_waypoints=r.n_waypoints, roll_bucket_deg=r.roll_bucket_deg,
            failure=r.failure, wall_s=r.wall_s,
            detail={"cpu_s": r.cpu_s, "sim_s": r.sim_s, "roll_cached": r.roll_cached, "phase_wall_s": r.phase_wall_s,
                    "min_mount_clearance_mm": r.detail.get("min_mount_clearance_mm")},
        )

    def __call__(self, theta) -> Evaluation:
        from ..scoop.rollout import run_scoop

        scene, _ = self.scene(theta)
        return self._evaluation(theta, run_scoop(self.backend, scene, self._config(), media=self.media))

    def batch(self, thetas) -> list[Evaluation]:
        """A whole population in one call (``scoop_batch``); failures penalised per candidate."""
        return scoop_pairs([(self, t) for t in thetas])

    def batch_key(self) -> "ScoopObjective":
        """What objectives must share to run in one batch of worlds: all but the container, the
        pour and the seed's direction (each world has its own container mesh and particles)."""
        return replace(self, container="", media_seed=0, direction="N")


def scoop_pairs(pairs: Sequence[tuple["ScoopObjective", Sequence[float]]], observe_workers: int = 1
                ) -> list[Evaluation]:
    """Each (objective, theta) pair's penalised evaluation, in order, the pairs whose objectives
    share a ``batch_key`` run as one ``scoop_batch`` (several containers' and pours' worlds side
    by side); a theta whose scene cannot be built is penalised alone. ``observe_workers``: see
    ``xsim.scoop.rollout.run_scoop_batch``."""
    out: list[Evaluation | None] = [None] * len(pairs)
    groups: dict[Any, list[tuple[int, Any]]] = {}
    for i, (objective, theta) in enumerate(pairs):
        try:
            groups.setdefault(objective.batch_key(), []).append((i, objective.scene(theta)[0]))
        except Exception as err:  # noqa: BLE001 - a bad candidate is a result, not the end of the batch
            out[i] = _penalised(_raised(theta, err), objective.penalty)
    for key, members in groups.items():
        results = scoop_batch(key.backend, [sc for _, sc in members], key._config(), media=key.media,
                              observe_workers=observe_workers)
        for (i, _), r in zip(members, results):
            objective, theta = pairs[i]
            ev = objective._evaluation(theta, r) if not isinstance(r, Exception) else _raised(theta, r)
            out[i] = _penalised(ev, objective.penalty)
    return out


@dataclass(frozen=True)
class AnalyticObjective:
    """A cheap, deterministic stand-in for the rollout (tests, and trying the tooling out).

    In the unit box x = (theta - lower) / (upper - lower) the "scooped fraction" is
    s = exp(-|x - x*|^2 / 0.15), with an optimum x* that depends on ``backend`` (so that the
    transfer matrix has an off-diagonal). Counts: scooped = round(n s), overflow =
    round(0.3 (n - scooped)), the rest remain; collision when x[4] > 0.95; loss =
    -s + 0.15 (1 - s) + 0.5 collision. Where x[0] > ``blowup_above`` (an "unstable" sharp curve)
    it reports a blow-up, which the evaluators penalise. ``delay_s`` sleeps per call to stand in
    for a rollout's cost. ``shift`` (unit-box widths) moves the optimum along every coordinate:
    a cheap fidelity level's biased stand-in (``xsim.optimize.fidelity``). No engine is imported.
    """

    backend: str
    lower: tuple
    upper: tuple
    n_particles: int = 10
    delay_s: float = 0.0
    blowup_above: float = 0.97
    shift: float = 0.0

    @property
    def penalty(self) -> float:
        return penalty_loss()

    @property
    def floor(self) -> float:
        return loss_floor()  # -1: s = 1 at the optimum, no collision

    def optimum(self) -> np.ndarray:
        h = zlib.crc32(self.backend.encode())
        return np.array([0.25 + 0.5 * (((h >> (5 * i)) & 31) / 31.0) for i in range(5)]) + self.shift

    def __call__(self, theta) -> Evaluation:
        if self.delay_s:
            time.sleep(self.delay_s)
        t = np.asarray(theta, float)
        lo, hi = np.asarray(self.lower, float), np.asarray(self.upper, float)
        x = (t - lo) / (hi - lo)
        n = self.n_particles
        if x[0] > self.blowup_above:
            return Evaluation(theta=t.tolist(), loss=math.nan, raw_loss=math.nan, overflow=n, n_particles=n,
                              failure="blow-up (analytic stand-in: x[k1] above its stable range)")
        s = float(np.exp(-np.sum((x - self.optimum()) ** 2) / 0.15))
        scooped = int(round(n * s))
        overflow = int(round(0.3 * (n - scooped)))
        collision = int(x[4] > 0.95)
        loss = -s + 0.15 * (1.0 - s) + 0.5 * collision
        return Evaluation(theta=t.tolist(), loss=loss, raw_loss=loss, scooped=scooped, overflow=overflow,
                          remaining=n - scooped - overflow, collision=collision, n_particles=n, n_waypoints=21)

    def batch(self, thetas) -> list[Evaluation]:
        return [safe_call(self, t) for t in thetas]


def objective_at(problem, level: str):
    """``problem``'s objective at fidelity ``level`` (``faithful``: ``problem.make_objective()``)."""
    updates = level_updates(problem.backend, level)
    objective = problem.make_objective()
    if level == FAITHFUL:
        return objective
    if isinstance(objective, AnalyticObjective):
        return replace(objective, shift=ANALYTIC_SHIFT, delay_s=objective.delay_s * ANALYTIC_COST)
    if isinstance(objective, ScoopObjective):
        return replace(objective, updates=tuple(sorted(updates.items())))
    raise FidelityError(f"objective {type(objective).__name__} has no fidelity levels")


# --- a population in one engine call ----------------------------------------------------------
def scoop_batch(backend: str, scenes: Sequence, config=None, media: str | None = None,
                observe_workers: int = 1) -> list:
    """One ``ScoopResult`` (or the exception it raised) per scene, for a whole population.

    On a backend with the ``batch`` and ``snapshot`` capabilities the population runs as one
    batch of worlds (``xsim.scoop.rollout.run_scoop_batch``: one set of launches per step, every
    world measured as alone); if the batch as a whole raises, and on every other backend, the
    scenes run one after another through ``run_scoop`` (the rolled-hand cache makes every
    rollout after the first of a roll bucket skip roll-and-settle).
    """
    from ..backends.base import BackendUnavailable, get_backend
    from ..scoop.config import ScoopConfig
    from ..scoop.rollout import run_scoop, run_scoop_batch

    config = config or ScoopConfig()
    engine = get_backend(backend)
    if engine.can("batch") and engine.can("snapshot") and len(scenes) > 1:
        try:
            return run_scoop_batch(backend, list(scenes), config, media=media, observe_workers=observe_workers)
        except BackendUnavailable:
            raise  # this machine cannot run it (a missing device): no candidate's failure
        except Exception as err:  # noqa: BLE001 - fall back to one world at a time, each caught alone
            warnings.warn(f"{backend} batch failed ({type(err).__name__}: {err}); running the worlds one by one")
    out = []
    for scene in scenes:
        try:
            out.append(run_scoop(backend, scene, config, media=media))
        except BackendUnavailable:
            raise
        except Exception as err:  # one bad world must not sink the population
            out.append(err)
    return out


# --- evaluators -------------------------------------------------------------------------------
class Evaluator:
    """Runs an objective over a population; results come back in the order of ``thetas``."""

    name = "base"

    def evaluate(self, objective: Objective, thetas: Sequence[Sequence[float]]) -> list[Evaluation]:
        raise NotImplementedError

    def evaluate_pairs(self, pairs: Sequence[tuple[Objective, Sequence[float]]]) -> list[Evaluation]:
        """Each (objective, theta) pair, results in order; the objectives may differ (one pour
        seed each, say). By default one after the other; a pool runs them side by side."""
        return [self.evaluate(objective, [theta])[0] for objective, theta in pairs]

    @property
    def width(self) -> int:
        """How many rollouts it runs at once."""
        return 1

    def describe(self) -> dict:
        return {"executor": self.name}

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SerialEvaluator(Evaluator):
    """One candidate after another in this process."""

    name = "serial"

    def evaluate(self, objective, thetas):
        return [safe_call(objective, t) for t in thetas]


def _mp_context(method: str | None = None):
    import multiprocessing as mp

    methods = mp.get_all_start_methods()
    method = method or ("forkserver" if "forkserver" in methods else "spawn")
    if method not in ("spawn", "forkserver"):
        raise EvaluatorError(f"start method {method!r}: allowed 'spawn', 'forkserver' (fork is unsafe with engines)")
    return mp.get_context(method)


class ProcessPoolEvaluator(Evaluator):
    """A ``concurrent.futures.ProcessPoolExecutor`` (forkserver, else spawn), kept for the run so
    that each worker keeps its rolled-hand cache; ``max_workers`` None: every core."""

    name = "local"

    def __init__(self, max_workers: int | None = None, start_method: str | None = None):
        if max_workers is not None and max_workers < 1:
            raise EvaluatorError(f"workers {max_workers}: need at least 1")
        self.max_workers = max_workers or os.cpu_count() or 1
        self._ctx = _mp_context(start_method)
        self._pool = None

    def _executor(self):
        from concurrent.futures import ProcessPoolExecutor

        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=self.max_workers, mp_context=self._ctx)
        return self._pool

    def _restart(self):
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
        self._pool = None

    @property
    def width(self) -> int:
        return self.max_workers

    def evaluate(self, objective, thetas):
        return self.evaluate_pairs([(objective, t) for t in thetas])

    def evaluate_pairs(self, pairs):
        from concurrent.futures.process import BrokenProcessPool

        futures = [self._executor().submit(safe_call, objective, t) for objective, t in pairs]
        out: list[Evaluation | None] = []
        broken = []
        for i, f in enumerate(futures):
            try:
                out.append(f.result())
            except BrokenProcessPool:
                out.append(None)
                broken.append(i)
        if broken:  # a worker died: retry each lost candidate alone in a fresh pool, once
            for i in broken:
                objective, theta = pairs[i]
                self._restart()
                try:
                    out[i] = self._executor().submit(safe_call, objective, theta).result()
                except BrokenProcessPool:
                    ev = Evaluation(theta=[float(t) for t in theta], loss=math.nan,
                                    failure="worker process died twice on this candidate")
                    out[i] = _penalised(ev, getattr(objective, "penalty", penalty_loss()))
            self._restart()
        return out

    def describe(self):
        return {"executor": self.name, "workers": self.max_workers, "start_method": self._ctx.get_start_method()}

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def __exit__(self, exc_type, *exc):
        if exc_type is not None and self._pool is not None:
            # interrupted or terminated (the CLI turns SIGTERM into SystemExit): stop the running
            # rollouts too, or the workers would outlive the run computing what nobody collects
            # (the finished generations are in the checkpoint)
            for proc in list(getattr(self._pool, "_processes", {}).values()):
                proc.terminate()
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None
        self.close()


class RayEvaluator(Evaluator):
    """Ray tasks, one per candidate: a running cluster at ``address`` or, with no address, a
    local instance (``ray.init(num_cpus=num_cpus)``). Needs the optional ``ray`` extra."""

    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None):
        try:
            import ray
        except ImportError:
            raise EvaluatorError("--executor ray needs Ray: pip install 'xsim[ray]'") from None
        self._ray = ray
        self.address = address
        self._started = False
        if not ray.is_initialized():
            kwargs: dict[str, Any] = {"ignore_reinit_error": True, "include_dashboard": False,
                                      "log_to_driver": False}
            if address:
                kwargs["address"] = address
            elif num_cpus:
                kwargs["num_cpus"] = int(num_cpus)
            try:
                ray.init(**kwargs)
            except Exception as err:  # e.g. no cluster at that address
                raise EvaluatorError(f"--executor ray: cannot connect ({address or 'local'}): "
                                     f"{str(err).splitlines()[0] if str(err) else type(err).__name__}") from None
            self._started = True
        self._task = ray.remote(safe_call)

    def evaluate(self, objective, thetas):
        ref = self._ray.put(objective)
        return self._ray.get([self._task.remote(ref, [float(v) for v in t]) for t in thetas])

    def describe(self):
        return {"executor": self.name, "address": self.address or "local",
                "cpus": self._ray.cluster_resources().get("CPU")}

    def close(self):
        if self._started:
            self._ray.shutdown()
            self._started = False


class BatchEvaluator(Evaluator):
    """A whole population per call through ``objective.batch`` (Warp's many worlds); an
    objective without ``batch`` runs serially."""

    name = "batch"

    def evaluate(self, objective, thetas):
        batch: Callable | None = getattr(objective, "batch", None)
        if batch is None:
            return [safe_call(objective, t) for t in thetas]
        try:
            out = batch([list(map(float, t)) for t in thetas])
        except Exception:  # the batch as a whole failed: score candidates one by one instead
            return [safe_call(objective, t) for t in thetas]
        pen = getattr(objective, "penalty", penalty_loss())
        return [_penalised(ev, pen) for ev in out]


class LockstepEvaluator(Evaluator):
    """Several optimisations in lock-step, one batch of worlds for all of them: each runs in its
    own thread (``parties`` of them, announced with ``add_parties`` before any starts and each
    ending with ``leave``), and a call to ``evaluate`` waits until every running party has asked;
    then all their candidates run at once (``scoop_pairs``: one ``scoop_batch`` per batch key, so
    every container's population shares each set of launches). On a backend whose step costs
    about the same for 10 worlds as for 100 (Warp on CUDA, launch-bound) this makes N cells cost
    about what one costs. Without parties it is the batch evaluator. An objective without
    ``batch_key`` runs candidate by candidate, penalised as ``safe_call`` does. ``observe_workers``:
    the batch's per-step observation in that many forked processes (``xsim.scoop.observers``)."""

    name = "lockstep"

    def __init__(self, observe_workers: int | None = None):
        import threading

        if observe_workers is not None and observe_workers < 1:
            raise EvaluatorError(f"workers {observe_workers}: need at least 1")
        self.observe_workers = observe_workers or 1
        self._cv = threading.Condition()
        self._parties = 0
        self._pending: list[dict] = []
        self.rounds: list[int] = []  # candidates per round, for the record

    def add_parties(self, n: int) -> None:
        with self._cv:
            self._parties += int(n)

    def leave(self) -> None:
        """A party has finished (or failed): the others no longer wait for it."""
        with self._cv:
            self._parties -= 1
            self._run_if_all_asked()

    def evaluate(self, objective, thetas):
        return self.evaluate_pairs([(objective, t) for t in thetas])

    def evaluate_pairs(self, pairs):
        request = {"pairs": list(pairs), "out": None}
        with self._cv:
            self._pending.append(request)
            self._run_if_all_asked()
            while request["out"] is None:
                self._cv.wait()
        if isinstance(request["out"], BaseException):
            raise request["out"]
        return request["out"]

    def _run_if_all_asked(self) -> None:
        """With the lock held: if every running party is waiting, run their round (lock released
        meanwhile; nobody else can ask, since every party is waiting for it)."""
        if not self._pending or len(self._pending) < self._parties:
            return
        round_, self._pending = self._pending, []
        pairs = [p for r in round_ for p in r["pairs"]]
        self._cv.release()
        try:
            out = _run_pairs(pairs, self.observe_workers)
        except BaseException as err:  # noqa: BLE001 - every party of the round gets the error
            out = err
        finally:
            self._cv.acquire()
        self.rounds.append(len(pairs))
        start = 0
        for r in round_:
            r["out"] = out if isinstance(out, BaseException) else out[start:start + len(r["pairs"])]
            start += len(r["pairs"])
        self._cv.notify_all()

    def describe(self):
        return {"executor": self.name, "rounds": len(self.rounds),
                "largest_round": max(self.rounds, default=0), "observe_workers": self.observe_workers}


def _run_pairs(pairs, observe_workers: int = 1) -> list[Evaluation]:
    """``scoop_pairs`` for the pairs whose objectives have a batch key, ``safe_call`` for the rest."""
    out: list[Evaluation | None] = [None] * len(pairs)
    batched = [i for i, (o, _) in enumerate(pairs) if hasattr(o, "batch_key")]
    for i, ev in zip(batched, scoop_pairs([pairs[i] for i in batched], observe_workers)):
        out[i] = ev
    for i, (objective, theta) in enumerate(pairs):
        if out[i] is None:
            out[i] = safe_call(objective, theta)
    return out


def make_evaluator(executor: str = "local", address: str | None = None, workers: int | None = None) -> Evaluator:
    """The evaluator named ``executor`` (one of ``EXECUTORS``)."""
    if executor not in EXECUTORS:
        raise EvaluatorError(f"--executor {executor}: unknown; allowed: {', '.join(EXECUTORS)}")
    if address and executor != "ray":
        raise EvaluatorError(f"--address is for --executor ray, not {executor}")
    if executor == "serial":
        return SerialEvaluator()
    if executor == "local":
        return ProcessPoolEvaluator(workers)
    if executor == "ray":
        return RayEvaluator(address, workers)
    if executor == "lockstep":
        return LockstepEvaluator(workers)
    return BatchEvaluator()
