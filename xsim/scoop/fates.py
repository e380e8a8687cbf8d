"""Where each particle's fate was decided: the phase of the scoop in which its outcome last changed.

A particle's **outcome** at a control step is what the final count would call it if the scoop
ended there (``xsim.scoop.scoring.classify_positions``: ``scooped``, ``remaining`` (never picked
up, or put back: in the container), ``overflow`` (spilled: outside the container and not in the
lifted hand) or ``through_sheet``, once through always through). ``ParticleFates`` reads it at
the start of the motion (control step 0) and after every control step; a particle's fate was
**decided** at the last step at which its outcome changed (step 0 if it never did), and in the
phase that step belongs to. The outcome after the last step is the counted one, so the table
``phase_counts()`` ``{phase: {outcome: n}}`` sums, per outcome, to the result's counts.

The phases are the rollout's (``xsim.scoop.rollout``), by control step k at time k control_dt of
the motion: ``roll_and_settle`` (k = 0: the state the roll and settling left, unchanged through
the whole motion), ``approach`` (up to the arrival at the first waypoint), ``waypoints`` (up to
the arrival at the last one), ``lift`` (up to the lift pose) and ``hold`` (``hold_s`` there,
before counting). An arrival's step is the one at which ``unreached`` reads it.
"""

from __future__ import annotations

import numpy as np

from .config import COUNT_KEYS

__all__ = ["PHASES", "OUTCOMES", "ParticleFates", "phase_end_steps", "outcome_codes", "phase_at"]

PHASES = ("roll_and_settle", "approach", "waypoints", "lift", "hold")
OUTCOMES = COUNT_KEYS


def phase_end_steps(times: np.ndarray, control_dt: float, n_control: int) -> tuple[int, int, int, int]:
    """The last control step of ``approach``, ``waypoints``, ``lift`` and ``hold`` for the
    keyframe times (s) of ``xsim.scoop.pose.plan_motion`` (start, one per waypoint, the lift pose)."""
    arrivals = np.rint(np.asarray(times, float) / control_dt).astype(int)
    ends = (arrivals[1], arrivals[-2], arrivals[-1], int(n_control))
    return tuple(min(int(e), int(n_control)) for e in ends)


def phase_at(t: float, phase_ends_s: dict[str, float]) -> str:
    """The phase that time t (s of the motion) falls in, by a result's ``detail["phase_ends_s"]``."""
    if t <= 0.0:
        return PHASES[0]
    for phase in PHASES[1:]:
        if t <= phase_ends_s[phase] + 1e-9:
            return phase
    return PHASES[-1]


def outcome_codes(masks: dict[str, np.ndarray]) -> np.ndarray:
    """(P,) index into ``OUTCOMES`` of each particle, from the exclusive masks of a classification."""
    code = np.full(len(masks[OUTCOMES[0]]), -1)
    for i, name in enumerate(OUTCOMES):
        code[np.asarray(masks[name], bool)] = i
    assert (code >= 0).all(), "every particle has exactly one outcome"
    return code


class ParticleFates:
    """Per particle: its outcome now and the control step at which it last changed."""

    def __init__(self, phase_ends: tuple[int, ...], control_dt: float):
        if len(phase_ends) != len(PHASES) - 1 or list(phase_ends) != sorted(phase_ends):
            raise ValueError(f"phase ends {phase_ends!r}: expected {len(PHASES) - 1} non-decreasing control steps")
        self.phase_ends = tuple(int(e) for e in phase_ends)
        self.control_dt = float(control_dt)
        self.outcome: np.ndarray | None = None  # (P,) index into OUTCOMES
        self.decided_step: np.ndarray | None = None  # (P,) control step of the last change
        self.step = -1  # the last step read

    def phase_of_step(self, k: int) -> int:
        """Index into ``PHASES`` of control step k (0: before the motion)."""
        if k <= 0:
            return 0
        return 1 + int(np.searchsorted(self.phase_ends, k, side="left"))

    def update(self, k: int, outcome: np.ndarray) -> None:
        """The outcomes (indices into ``OUTCOMES``) read after control step k (0: the start)."""
        outcome = np.asarray(outcome, int)
        if k < self.step:
            raise ValueError(f"control step {k} read after step {self.step}")
        if self.outcome is None:
            self.outcome, self.decided_step = outcome.copy(), np.full(len(outcome), int(k))
        else:
            changed = outcome != self.outcome
            self.decided_step[changed] = int(k)
            self.outcome = outcome.copy()
        self.step = int(k)

    def phase_ends_s(self) -> dict[str, float]:
        """``{phase: s of the motion at its last control step}`` (``roll_and_settle``: 0)."""
        return dict(zip(PHASES, [0.0] + [k * self.control_dt for k in self.phase_ends]))

    def decided_phase(self) -> np.ndarray:
        """(P,) index into ``PHASES`` of each particle's deciding step."""
        return np.array([self.phase_of_step(int(k)) for k in self.decided_step], int)

    def phase_counts(self) -> dict[str, dict[str, int]]:
        """``{phase: {outcome: n}}`` over every phase and outcome (zeros included)."""
        table = np.zeros((len(PHASES), len(OUTCOMES)), int)
        if self.outcome is not None:
            np.add.at(table, (self.decided_phase(), self.outcome), 1)
        return {p: {o: int(table[i, j]) for j, o in enumerate(OUTCOMES)} for i, p in enumerate(PHASES)}

    def records(self) -> list[dict]:
        """Per particle (in the scene's order): its outcome, the phase that decided it, and when
        (``decided_s``: s of the motion at its deciding control step; 0 for ``roll_and_settle``)."""
        if self.outcome is None:
            return []
        return [{"outcome": OUTCOMES[o], "phase": PHASES[p], "decided_s": k * self.control_dt}
                for o, p, k in zip(self.outcome.tolist(), self.decided_phase().tolist(), self.decided_step.tolist())]
