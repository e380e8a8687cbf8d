"""Claims about the forked observers' hand-over (``xsim.scoop.observers``) that need no engine."""

from __future__ import annotations

import numpy as np
import pytest

from xsim.scoop.observers import ForkedObservers


class _Batch:
    def host_positions(self):
        return np.zeros((4, 3))

    def use_host_positions(self, x):
        pass


class _Plans:
    def poses(self, ts, rows):
        return np.broadcast_to(np.eye(3), (len(ts), 3, 3)).copy(), np.zeros((len(ts), 3))


class _Motion:
    done = False
    plans, row, control_dt = _Plans(), 0, 0.005

    def observe(self, k, view, finish=False):
        self.steps_observed = k

    due = False


class _View:
    _hand_R = _hand_p = None


def test_an_engine_error_while_the_observers_measure_is_the_engines_not_theirs():
    # the engine's next step runs between hand-over and answers; its RuntimeError (say a CUDA
    # launch failure) must come out as itself, not as observers lost before their first answer
    # (which would have the batch observe in-process and go on)
    obs = ForkedObservers(_Batch(), [_Motion(), _Motion()], [_View(), _View()], 2)
    try:
        def engine_fails():
            raise RuntimeError("the engine's launch failed")

        with pytest.raises(RuntimeError, match="the engine's launch failed"):
            obs.step(1, meanwhile=engine_fails)
        assert obs.broken is None
    finally:
        obs.close()


def test_observers_answer_each_step_and_the_meanwhile_runs_between():
    order = []
    obs = ForkedObservers(_Batch(), [_Motion(), _Motion()], [_View(), _View()], 2)
    try:
        for k in (1, 2):
            assert obs.step(k, meanwhile=lambda: order.append(k)) == []  # no world due
        assert order == [1, 2] and obs.broken is None
    finally:
        obs.close()
