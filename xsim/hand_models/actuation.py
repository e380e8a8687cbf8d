"""Roll actuation: roll angle -> vertex-pair links, switched on in stages.

The roll angle phi is the angular overlap of the two slit edges. On every ring the vertex at polar
angle psi in [0, phi] is linked (a zero-length constraint) to the vertex at psi + 360 deg - phi.
Links exist only between mesh vertices, so the overlap is realised on the mesh's angular grid
(5 deg for 72 rim steps): a roll between grid steps is rounded to the nearest step and the
difference is reported by ``RollSchedule.quantisation_deg``.

Staging (the paper: "the activation of these constraints is scheduled in stages"): stage n
(n = 1 .. N) holds the links of overlap n grid steps; entering stage n switches the links of stage
n - 1 off and those of stage n on, so each stage closes only one grid step of gap. Switching the
final links on at once from a flat disc leaves an oblique, elliptical cone (backend-facts.md).

Buckets are the paper's six discrete roll angles, reached by clamping angle_initial + delta to
[20, 120] deg and taking the nearest bucket.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import SheetMesh

__all__ = [
    "ROLL_MIN_DEG",
    "ROLL_MAX_DEG",
    "BUCKETS_DEG",
    "roll_bucket",
    "link_pairs",
    "RollSchedule",
    "roll_schedule",
    "precone_positions",
    "PRECONE_SLOPE",
]

ROLL_MIN_DEG = 20.0
ROLL_MAX_DEG = 120.0
BUCKETS_DEG = (20.0, 40.0, 60.0, 80.0, 100.0, 120.0)


PRECONE_SLOPE = 0.05  # initial lift z / s of the flat sheet (1:20): the out-of-plane seed of the roll


def roll_bucket(angle_initial_deg: float, delta_deg: float = 0.0) -> float:
    """The paper's mapping: clamp angle_initial + delta to [20, 120], then the nearest bucket."""
    a = min(max(angle_initial_deg + delta_deg, ROLL_MIN_DEG), ROLL_MAX_DEG)
    return min(BUCKETS_DEG, key=lambda b: (abs(b - a), b))


def link_pairs(mesh: SheetMesh, overlap_steps: int) -> np.ndarray:
    """(L, 2) vertex pairs linked at an overlap of ``overlap_steps`` grid steps, every ring."""
    n = int(overlap_steps)
    if not 0 <= n < mesh.rim_steps:
        raise ValueError(f"overlap of {n} steps outside [0, {mesh.rim_steps})")
    pairs = []
    for k in range(1, mesh.n_rings + 1):
        for s in range(n + 1):
            i = mesh.vertex_at(k, s)
            j = mesh.vertex_at(k, s + mesh.rim_steps - n)
            if i is not None and j is not None and i != j:
                pairs.append((i, j))
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


@dataclass(frozen=True)
class RollSchedule:
    """The staged links that roll the sheet to ``roll_rad`` (realised as ``steps`` grid steps)."""

    roll_rad: float
    step_rad: float
    stages: tuple[np.ndarray, ...]  # stage n-1 holds link_pairs(mesh, n)

    @property
    def steps(self) -> int:
        return len(self.stages)

    @property
    def realised_roll_rad(self) -> float:
        return self.steps * self.step_rad

    @property
    def quantisation_deg(self) -> float:
        return float(np.rad2deg(self.realised_roll_rad - self.roll_rad))

    @property
    def final_pairs(self) -> np.ndarray:
        return self.stages[-1]

    def all_pairs(self) -> np.ndarray:
        """Every pair used by any stage, each once (stage order), for backends that prebuild."""
        return np.concatenate(self.stages)


def roll_schedule(mesh: SheetMesh, roll_rad: float) -> RollSchedule:
    roll_deg = float(np.rad2deg(roll_rad))
    if not ROLL_MIN_DEG - 1e-9 <= roll_deg <= ROLL_MAX_DEG + 1e-9:
        raise ValueError(f"roll {roll_deg:g} deg: allowed {ROLL_MIN_DEG:g} to {ROLL_MAX_DEG:g} deg")
    steps = max(1, int(round(roll_rad / mesh.step_rad)))
    stages = tuple(link_pairs(mesh, n) for n in range(1, steps + 1))
    return RollSchedule(float(roll_rad), mesh.step_rad, stages)


def precone_positions(mesh: SheetMesh, slope: float = PRECONE_SLOPE) -> np.ndarray:
    """The flat disc lifted into a shallow cone (z = slope * s, 1:20 by default), hand frame.

    An exactly flat sheet has no out-of-plane direction to roll into: links closing on it only
    stretch it in-plane. The shallow pre-cone picks the side the cone opens to (+z).
    """
    x = mesh.vertices.copy()
    x[:, 2] = slope * np.linalg.norm(x[:, :2], axis=1)
    return x
