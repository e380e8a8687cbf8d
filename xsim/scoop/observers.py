"""The batched scoop's per-step observation in forked processes.

``run_scoop_batch`` observes every world after every control step on the host (state read,
sheet-crossing count, mount clearance: ``WorldMotion.observe``), about 1.3 ms a world on one core;
at a hundred worlds and more that is several times the card's step (reports/gpu-h200-scoop-batch).
``ForkedObservers`` splits the worlds among ``workers`` processes forked after the batch is
built: each holds its worlds' ``WorldMotion`` and view, reads the positions from a buffer the parent
fills once per step, and returns a world's measured state when it is due (its last control step
or a failure). The parent then counts it as before (``WorldMotion.finish``, which may read the engine).
The children run the same code on the same numbers, so the counts are those of the serial path.

Children never touch the engine: a view reads positions from the host copy installed in it
(``WarpBatchSimulation.use_host_positions``) and its hand pose is set from the motion's own plan,
as the parent sets it. Fork is POSIX-only and unsafe with a multithreaded BLAS already running in
the parent; set OMP_NUM_THREADS=1 (the GPU scripts do).
"""

from __future__ import annotations

import mmap
import multiprocessing as mp
import signal

import numpy as np

from .pose import commanded_poses

__all__ = ["ForkedObservers"]

READY_TIMEOUT_S = 120.0  # a forked observer's start (it only maps the positions' buffer)


def _child(conn, owned, motions, views, buffer, shape, install) -> None:
    # an interrupt or ``timeout``'s SIGTERM to the process group is the parent's to handle: it
    # ends the batch and then its observers (a child gone first would read as a failed batch)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    install(np.frombuffer(buffer, dtype=np.float64).reshape(shape))
    conn.send("ready")
    sent = set()
    while True:
        k = conn.recv()
        if k is None:
            return
        due = []
        live = [w for w in owned if not motions[w].done and w not in sent]
        R, p = commanded_poses([motions[w] for w in live], k)
        for i, w in enumerate(live):
            m = motions[w]
            views[w]._hand_R, views[w]._hand_p = R[i], p[i]
            m.observe(k, views[w], finish=False)
            if m.due:
                due.append((w, m.observed_state()))
                sent.add(w)
        conn.send(due)


class ForkedObservers:
    """``workers`` forked observers of a batch's worlds (see the module doc); ``step(k)`` after
    the engine's control step k returns ``[(world, state), ...]`` of the worlds now due.

    An observer that dies before the first step's answer (a fork the platform or a driver
    does not survive) costs nothing: the parent's own motions are still unobserved, so
    ``step`` closes the rest, sets ``broken`` to the reason and returns None, and the caller
    observes in its own process from that step on. A death after that is an error."""

    broken: str | None = None

    def __init__(self, batch, motions, views, workers: int):
        x = batch.host_positions()
        self.shape, self.batch = x.shape, batch
        self.buffer = mmap.mmap(-1, max(1, x.nbytes))
        self.x = np.frombuffer(self.buffer, dtype=np.float64).reshape(self.shape)
        ctx = mp.get_context("fork")
        live = [w for w, m in enumerate(motions) if not m.done]
        self.conns, self.procs = [], []
        for i in range(workers):
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=_child, args=(child, live[i::workers], motions, views, self.buffer,
                                                    self.shape, batch.use_host_positions), daemon=True)
            proc.start()
            child.close()
            self.conns.append(parent)
            self.procs.append(proc)
        self.answered = False
        try:
            self.ready = [c.poll(READY_TIMEOUT_S) and self._recv(c, p) == "ready" for c, p in zip(self.conns, self.procs)]
        except RuntimeError:
            self.close()
            raise

    @staticmethod
    def _recv(conn, proc):
        try:
            return conn.recv()
        except EOFError:
            proc.join(timeout=5)
            raise RuntimeError(f"an observer process died (exit code {proc.exitcode})") from None

    def step(self, k: int, meanwhile=None) -> list[tuple[int, dict]] | None:
        """Hand the observers control step k's positions and collect their answers;
        ``meanwhile()`` runs in between, while they measure (e.g. the engine's next step: the
        buffer they read is this step's copy, which nothing overwrites before the answers).
        The engine's own errors (reading the positions, ``meanwhile``) are not the observers'
        and pass through as they are."""
        if self.broken:
            return None
        x = self.batch.host_positions()
        try:
            if not all(self.ready):
                raise RuntimeError(f"{self.ready.count(False)} observer processes did not start")
            self.x[...] = x
            for c in self.conns:
                c.send(k)
        except (RuntimeError, BrokenPipeError, OSError) as err:
            return self._lost(err)
        if meanwhile is not None:
            meanwhile()
        try:
            out = []
            for c, proc in zip(self.conns, self.procs):
                out += self._recv(c, proc)
        except (RuntimeError, BrokenPipeError, OSError) as err:
            return self._lost(err)
        self.answered = True
        return out

    def _lost(self, err: Exception) -> None:
        """Observers gone: before their first answer, None (the caller observes from now on);
        after it, an error (the parent's motions no longer know what they measured)."""
        if self.answered:
            raise RuntimeError(f"{err} after the first control step's answer") from None
        import warnings

        self.broken = str(err)
        self.close()
        warnings.warn(f"forked observers failed before their first answer ({err}); observing in this process")
        return None

    def close(self) -> None:
        for c in self.conns:
            try:
                c.send(None)
            except (BrokenPipeError, OSError):
                pass
        for proc in self.procs:
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()
        for c in self.conns:
            c.close()
