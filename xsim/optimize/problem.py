"""What an optimisation optimises: the problem (scene, trajectory discretisation, held parameters,
bound overrides, objective), theta <-> the unit box CMA-ES searches, and the budget.

**Bounds.** See ``xsim.optimize.cmaes``: theta_i = lower_i + x_i (upper_i - lower_i) over the
paper's data-driven bounds; a half-open end is moved inside by ``OPEN_END_EPS`` of the width.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from .objectives import AnalyticObjective, ScoopObjective
from ..scoop.trajectory import THETA_NAMES, ParameterBounds, container_seed, parameter_bounds, trajectory_of

__all__ = ["OptimizeError", "Budget", "Problem", "OBJECTIVES", "OPEN_END_EPS"]

OPEN_END_EPS = 1e-9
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
        return container_seed(self.container, self.direction)[0]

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
