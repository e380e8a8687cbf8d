"""Evaluate a population of theta: the evaluators that run an objective over it (serial, process
pool, Ray, batch, lock-step), all behind one small interface.

    objective = ScoopObjective("mujoco", "bowl-medium", "10-balls")   # picklable, theta -> Evaluation
    with make_evaluator("local") as ev:                                # all cores, a process pool
        evaluations = ev.evaluate(objective, thetas)                   # in the order of thetas

The objectives, their ``Evaluation`` and the penalty of a failed rollout are
``xsim.optimize.objectives``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from typing import Any, Callable

from .objectives import Evaluation, Objective, penalised, penalty_loss, safe_call, scoop_pairs

__all__ = [
    "Evaluator",
    "SerialEvaluator",
    "ProcessPoolEvaluator",
    "RayEvaluator",
    "BatchEvaluator",
    "LockstepEvaluator",
    "EXECUTORS",
    "make_evaluator",
    "EvaluatorError",
]

EXECUTORS = ("local", "serial", "ray", "batch", "lockstep")


class EvaluatorError(ValueError):
    """An evaluator cannot be made as asked (one line for the user)."""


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
                    out[i] = penalised(ev, getattr(objective, "penalty", penalty_loss()))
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
        return [penalised(ev, pen) for ev in out]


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
