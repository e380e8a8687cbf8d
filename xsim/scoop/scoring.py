"""What a scoop counts and scores at the end (positions only, from the protocol):

* ``scooped``: particles held by the sheet (in the hand frame: between the apex plane minus one
  particle radius and the rim plane plus two radii, and within the rim radius plus one radius
  of the axis) whose centre is above the container's rim height plus ``scooped_margin_m``;
* ``remaining``: not scooped, inside the container: centre below rim height plus two radii and
  horizontally within the container's inner outline at the rim (plus one radius);
* ``overflow``: every other particle (on the table, on the rim, lost, non-finite);
* ``through_sheet``: particles that passed through the hand's sheet rather than over its rim,
  at some control step of phases 2-4 (``xsim.metrics.SheetCrossings``, sampled every control
  step in the hand frame: a particle's side of the sheet, read at its nearest sheet vertex,
  flips from inside to outside or back while it stays away from the rim, or its path between
  two samples crosses the sheet). An engine failure, not a scooping outcome: it takes
  precedence over the other three (a particle that tunnelled into the cone is not scooped), so
  scooped + remaining + overflow + through_sheet == n_particles by construction, and a scoop
  with any is flagged (``verdict``);
* ``collision`` (0/1): at some control step a vertex of the hand's rigid parts (the mount:
  apex and grip vertices, ``hand.mount.vertices``, measured positions) came within
  ``collision_dist_m`` (3 mm) of the container surface (distance to a dense even sampling of its
  mesh, about 0.85 mm apart, so within ~0.6 mm) or of the table plane (z = 0);
* ``unreached``: waypoints where, at the time the hand was commanded to be there, the measured
  apex vertex was more than ``unreached_tol_m`` (5 mm) from the commanded apex, plus every
  waypoint not reached because the run stopped (non-finite state or a blow-up);
* ``loss`` = -w1 scooped/n + w2 overflow/n + w3 collision + lam unreached/n_waypoints (the
  paper's eq. of the loss, with scooped and overflow as fractions of the particles and unreached
  as a fraction of the waypoints, so that one set of weights serves 10 balls and 300 grains).
  Defaults w1 = 1, w2 = 0.5, w3 = 0.5, lam = 1: a perfect scoop is -1, spilling everything
  costs +0.5, a collision as much as losing half of the particles. xsim adds
  + w2 through_sheet/n (zero in a sound run): a particle lost through the sheet costs what a
  spilled one does, so an optimiser never gains by an engine's tunnelling;
* ``verdict``: ``ok``; ``failed`` (the run stopped: non-finite, blow-up, an unstable roll);
  or ``through the sheet`` (any ``through_sheet``: the counts are not to be trusted).
* the **rigid spoon** (``hand.model = "spoon"``, ``xsim.hand_models.spoon``): the same phases,
  poses and metrics with these readings: nothing rolls in phase 1 (the particles settle for as
  long as the sheet's roll and settle at that roll take, ``settle_rigid``); "in the hand" reads
  the same opening (``Scene.hand_opening``: the spoon has the cone's rim diameter and depth);
  its rigid parts are the whole spoon (``collision``: any of it within ``collision_dist_m`` of
  container or table); ``through_sheet`` counts particles through its shell
  (``xsim.metrics.SpoonCrossings``, the sheet's rule on the spoon's exact surface). Its path
  is the same curve, **held off the container**: the sheet meets the wall and bends, a rigid
  spoon at the same pose would cut into it (measured on the seed paths: 1-5 mm into the floor
  and walls of 9 of the 12 containers, whatever the curve's height b1, since the pitched
  spoon's rim dips below its origin). So each waypoint's apex is raised (``spoon_lifts``) by
  the most that any pose on its two segments (8 sampled per segment, interpolated as the motion
  does) needs for the spoon to keep ``spoon_clearance_m`` from container and table, 0 where
  they are clear already; the lifted apex is the commanded one (``unreached`` is read against
  it) and the lifts are in ``detail``;
* ``scooped_g``, ``overflow_g``, ``remaining_g``, ``through_sheet_g``: the four counts as masses,
  in grams (the particle mass, ``balls.mass`` in kg, times the count, converted at this edge);
  they sum to the media's total mass (``n_particles`` x the particle mass) as the counts sum to
  ``n_particles``. For ``rice`` (300 grains of 1/6 g) these are the numbers to read.
"""

from __future__ import annotations

import numpy as np

from ..backends.base import Simulation
from .config import COUNT_KEYS, ScoopConfig, ScoopWeights

__all__ = ["classify_particles", "classify_positions", "counts_in_grams", "scoop_verdict", "loss_terms", "scoop_loss"]


def classify_particles(sim: Simulation, config: ScoopConfig = ScoopConfig(),
                       through: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Boolean masks (P,) scooped / remaining / overflow / through_sheet; exactly one is true per
    particle. ``through``: the particles that passed through the sheet during the run
    (``xsim.metrics.SheetCrossings``; none if not given); they are only that."""
    x = sim.particles()
    finite = np.isfinite(x).all(axis=1)
    xs = np.where(finite[:, None], x, 0.0)
    return classify_positions(sim.scene, x, sim.world_to_hand(xs), config, through)


def classify_positions(scene, x: np.ndarray, x_hand: np.ndarray, config: ScoopConfig = ScoopConfig(),
                       through: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """``classify_particles`` of particle centres ``x`` (P, 3, world; non-finite ones are
    overflow) and the same centres in the hand frame, ``x_hand`` (finite where ``x`` is)."""
    b = scene.balls
    r = b.diameter / 2
    c = scene.container_model()
    x = np.asarray(x, float)
    through = np.zeros(len(x), bool) if through is None else np.asarray(through, bool)
    finite = np.isfinite(x).all(axis=1)
    xs = np.where(finite[:, None], x, 0.0)
    opening = scene.hand_opening()  # the sheet's ideal cone or the spoon: rim diameter and depth
    xh = np.asarray(x_hand, float)
    rho_h = np.linalg.norm(xh[:, :2], axis=1)
    in_hand = (xh[:, 2] > -r) & (xh[:, 2] < opening.depth + 2 * r) & (rho_h < opening.rim_diameter / 2 + r)
    scooped = finite & ~through & in_hand & (xs[:, 2] > c.height + config.scooped_margin_m)
    phi = np.arctan2(xs[:, 1], xs[:, 0])
    rho = np.hypot(xs[:, 0], xs[:, 1])
    inside = (rho < c.inner_radius(1.0, phi) + r) & (xs[:, 2] < c.height + 2 * r) & (xs[:, 2] > -r)
    remaining = finite & ~through & ~scooped & inside
    return {"scooped": scooped, "remaining": remaining, "overflow": ~through & ~scooped & ~remaining,
            "through_sheet": through.copy()}


def counts_in_grams(counts: dict[str, int], particle_mass_kg: float) -> dict[str, float]:
    """``{"scooped_g": ..., ...}``: each of ``COUNT_KEYS`` in ``counts`` times the particle mass,
    in grams (the mass is in kg, SI; grams only at this edge, as the names say)."""
    return {f"{k}_g": 1e3 * float(particle_mass_kg) * int(counts[k]) for k in COUNT_KEYS}


def scoop_verdict(failure: str | None, through_sheet: int) -> str:
    """``failed`` if the run stopped, else ``through the sheet`` if any particle passed through
    the sheet, else ``ok`` (see the module doc)."""
    if failure is not None:
        return "failed"
    return "through the sheet" if through_sheet > 0 else "ok"


def loss_terms(scooped: int, overflow: int, collision: int, unreached: int, n: int, n_wp: int,
               w: ScoopWeights = ScoopWeights(), through_sheet: int = 0) -> dict[str, float]:
    """The loss's terms (they sum to the loss): -w1 scooped/n, w2 overflow/n, w3 collision,
    lam unreached/n_waypoints, and xsim's w2 through_sheet/n."""
    return {"scooped": -w.w1 * scooped / n, "overflow": w.w2 * overflow / n, "collision": w.w3 * collision,
            "unreached": w.lam * unreached / n_wp, "through_sheet": w.w2 * through_sheet / n}


def scoop_loss(scooped: int, overflow: int, collision: int, unreached: int, n: int, n_wp: int, w: ScoopWeights,
          through_sheet: int = 0) -> float:
    return float(sum(loss_terms(scooped, overflow, collision, unreached, n, n_wp, w, through_sheet).values()))
