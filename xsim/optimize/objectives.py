"""The objectives an optimisation evaluates, theta -> ``Evaluation`` (the scoop rollout, a cheap
stand-in; a problem's objective at a fidelity level, ``objective_at``), the penalty of a failed
rollout, and a population of scoops in one engine call (``scoop_batch``, ``scoop_pairs``). The
evaluators that run them over a population are ``xsim.optimize.evaluators``.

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
import time
import traceback
import warnings
import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Protocol

import numpy as np

from .fidelity import ANALYTIC_COST, ANALYTIC_SHIFT, FAITHFUL, FidelityError, apply_updates, level_updates

__all__ = [
    "Evaluation",
    "Objective",
    "loss_floor",
    "penalty_loss",
    "safe_call",
    "raised_evaluation",
    "penalised",
    "ScoopObjective",
    "AnalyticObjective",
    "objective_at",
    "scoop_batch",
    "scoop_pairs",
    "RolloutsRaised",
    "RAISED",
    "raise_uncounted",
]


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


def raised_evaluation(theta, err: BaseException, where: str = "", wall_s: float = 0.0) -> "Evaluation":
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


def penalised(ev: Evaluation, penalty: float) -> Evaluation:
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
        ev = raised_evaluation(theta, err, where, time.perf_counter() - start)
    return penalised(ev, getattr(objective, "penalty", penalty_loss()))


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
            out[i] = penalised(raised_evaluation(theta, err), objective.penalty)
    for key, members in groups.items():
        results = scoop_batch(key.backend, [sc for _, sc in members], key._config(), media=key.media,
                              observe_workers=observe_workers)
        for (i, _), r in zip(members, results):
            objective, theta = pairs[i]
            ev = objective._evaluation(theta, r) if not isinstance(r, Exception) else raised_evaluation(theta, r)
            out[i] = penalised(ev, objective.penalty)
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
