"""The scooping rollout, backend-neutral (only the ``Simulation`` protocol), and its metrics.

Phases (simulated time; every number is a module constant or a ``ScoopConfig`` field):

1. **Roll and settle.** The hand rolls to its bucket at the roll pose (apex
   ``media.ROLL_CLEARANCE_M`` above the rim, over the container centre, opening up), by the shared
   staged schedule (``xsim.roll.roll_to_rest``: ``stage_s`` per stage, then ``settle_s``).
   The particles are released at the start of the roll, from a seeded loose pour above the
   floor, and settle in the container during the same time (the settling phase: 0.9 s at bucket
   20, 1.7 s at 60). The state after this phase is cached per (backend, scene without its
   trajectory, settings) with ``get_state``/``set_state`` inside the process, so repeated
   rollouts (an optimiser) pay for it once.
2. **Approach.** A straight line from the roll pose to the first waypoint's pose.
3. **Waypoints.** Piecewise-linear between waypoints at ``trajectory.speed`` (m/s), pitch
   interpolated linearly; a segment takes at least ``|d pitch| / max_pitch_rate``.
4. **Lift.** Straight up from the last waypoint until the apex is ``lift_clearance_m`` above
   the rim, levelling the hand (pitch -> 0) on the way; then ``hold_s`` so that anything
   falling lands before counting.

The hand pose is commanded every ``control_dt`` (5 ms) through ``set_hand_pose``.

Hand pose from a waypoint (the definition every backend shares):

* position: a waypoint is a point on the scooping path (the seed lies on the container's inner
  wall); the apex (the hand frame's origin, the rigid mount) is carried ``apex_offset_m``
  (20 mm) straight above it, so that the soft sheet, not the mount, meets the container;
* heading f: the horizontal unit vector from the first waypoint to the last (the travel
  direction, e1 of the trajectory's motion plane); n = f x up is the motion-plane normal;
* pitch p (rad, per waypoint): a rotation about n, right-handed (as ``ScoopTrajectory`` states
  its pitch axis). The hand axis (+z, out of the opening) is z_h = cos(p) up - sin(p) f:
  p = 0 is the cone upright (opening up), p > 0 tips the opening back (against the travel, the
  leading lip rises), p < 0 tips it forward (the leading lip dips). Hand x = up x f = -n (the
  seam side), hand y = z_h x x_h (= -f at p = 0). With this, ``trajectory.pitch_offset_deg``
  (alpha_20 - alpha_bucket) keeps the *trailing* generator at the 20-degree bucket's angle to
  the ground (90 - 70.8 = 19.2 deg) at zero band pitch, for every bucket.
* the 45-degree tool mount (``hand_models.mount.flange_to_hand``): the paper's pitch
  m(tilt; angle) is the end-effector's, so ``trajectory.build_trajectory`` gives the hand the
  band pitch plus ``trajectory.MOUNT_PITCH_DEG`` (-45: the opening tipped 45 deg towards the
  travel at zero flange pitch), and ``flange_pose`` (flange = hand * inverse(flange_to_hand))
  returns exactly the band pitch at the flange. Its tilt axis is the hand's x axis, i.e. the
  motion-plane normal, so the flange stays in the motion plane and pitch is one wrist rotation.
  A trajectory given explicitly (``TrajectorySpec``, e.g. the hand-set fixture) states the
  hand's pitch itself.

Metrics at the end (positions only, from the protocol):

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

import hashlib
import json
import os
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass, field, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from ..backends.base import Simulation, get_backend
from ..metrics import SheetCrossings, SpoonCrossings
from ..scene import Scene, SceneError, TrajectorySpec
from .trajectory import seed_trajectory

__all__ = [
    "ScoopWeights",
    "ScoopConfig",
    "ScoopResult",
    "hand_rotation",
    "heading",
    "flange_pose",
    "plan_motion",
    "run_scoop",
    "run_scoop_batch",
    "scoop",
    "loss_terms",
    "classify_particles",
    "scoop_verdict",
    "clear_roll_cache",
    "VERDICTS",
    "RESULT_KEYS",
    "COUNT_KEYS",
    "counts_in_grams",
]

COUNT_KEYS = ("scooped", "overflow", "remaining", "through_sheet")
RESULT_KEYS = ("scooped", "overflow", "remaining", "through_sheet", "scooped_g", "overflow_g", "remaining_g",
               "through_sheet_g", "collision", "unreached", "loss", "verdict", "n_particles", "wall_s", "settings")
VERDICTS = ("ok", "failed", "through the sheet")
UP = np.array([0.0, 0.0, 1.0])
# A sheet vertex farther than this from the container (its centre at rim height) during the motion:
# the scoop blew up. Not the roll's BLOWUP_DISPLACEMENT_M (xsim.roll: 0.2 m from a vertex's own
# start, with the hand still): the moving hand carries the sheet farther than that from its start.
SHEET_LOST_M = 1.0
# A particle may leave the container and roll on across the table (no rolling resistance in the
# engines): that is overflow, not a blow-up (measured: MuJoCo balls knocked out of bowl-small
# rolled 1 m in 1.2 s at table height). Only a particle this far away counts as a blow-up.
PARTICLE_LOST_M = 10.0


@dataclass(frozen=True)
class ScoopWeights:
    """Loss weights: loss = -w1 scooped/n + w2 (overflow + through_sheet)/n + w3 collision
    + lam unreached/n_wp."""

    w1: float = 1.0
    w2: float = 0.5
    w3: float = 0.5
    lam: float = 1.0


@dataclass(frozen=True)
class ScoopConfig:
    """The rollout's documented constants (SI units)."""

    control_dt: float = 0.005  # s between commanded hand poses
    apex_offset_m: float = 0.020  # apex carried this far above each waypoint
    max_pitch_rate: float = np.pi / 2  # rad/s
    lift_clearance_m: float = 0.060  # apex this far above the rim at the end of the lift
    hold_s: float = 0.3  # s at the lift pose before counting
    scooped_margin_m: float = 0.010  # scooped: centre above rim height + this
    collision_dist_m: float = 0.003
    spoon_clearance_m: float = 0.004  # rigid spoon held this far off the container (ASSUMPTION: 1 mm beyond
    # collision_dist_m, so that a spoon on its lifted path does not count as a collision)
    unreached_tol_m: float = 0.005
    weights: ScoopWeights = ScoopWeights()


@dataclass
class ScoopResult:
    backend: str
    container: str
    media: str | None
    scooped: int
    overflow: int
    remaining: int
    through_sheet: int
    scooped_g: float  # the counts as masses, grams (counts_in_grams)
    overflow_g: float
    remaining_g: float
    through_sheet_g: float
    collision: int
    unreached: int
    loss: float
    verdict: str  # one of VERDICTS
    n_particles: int
    n_waypoints: int
    wall_s: float
    cpu_s: float  # this process's CPU time: the wall time an unloaded core would take
    sim_s: float
    settings: dict
    roll_bucket_deg: float
    seed: int
    stable: bool
    failure: str | None
    roll_cached: bool
    phase_wall_s: dict
    detail: dict = field(default_factory=dict)
    deviations: list = field(default_factory=list)
    hand_model: str = "sheet"  # the scene's hand.model: the soft sheet or the rigid spoon

    def as_dict(self) -> dict:
        return asdict(self)


# --- hand pose ------------------------------------------------------------------------------
def heading(waypoints: np.ndarray) -> np.ndarray:
    """Travel direction f: horizontal unit vector from the first waypoint to the last."""
    w = np.asarray(waypoints, float)
    d = w[-1] - w[0]
    d[2] = 0.0
    norm = np.linalg.norm(d)
    if norm < 1e-9:
        raise SceneError("trajectory starts and ends at the same horizontal place: no travel direction")
    return d / norm


def hand_rotation(pitch_rad: float, f: np.ndarray) -> np.ndarray:
    """3x3 hand -> world rotation at pitch p about n = f x up (right-handed), see module doc."""
    f = np.asarray(f, float)
    z = np.cos(pitch_rad) * UP - np.sin(pitch_rad) * f
    x = np.cross(UP, f)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def flange_pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """4x4 world pose of the robot flange for hand pose (R, apex p): T_hand inv(flange_to_hand)."""
    from ..hand_models import flange_to_hand

    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T @ np.linalg.inv(flange_to_hand())


def _slerp(Ra: np.ndarray, Rb: np.ndarray, s: float) -> np.ndarray:
    return _slerp_many(Ra, Rb, np.array([s], float))[0]


def _slerp_many(Ra: np.ndarray, Rb: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(K, 3, 3): the rotations a fraction ``s`` (K,) of the way from Ra to Rb."""
    from scipy.spatial.transform import Rotation, Slerp

    return Slerp([0.0, 1.0], Rotation.from_matrix([Ra, Rb]))(s).as_matrix()


# --- the plan ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class Keyframe:
    t: float  # s from the start of the approach
    p: np.ndarray  # apex, world
    R: np.ndarray
    waypoint: int | None  # index of the waypoint this keyframe reaches (None: approach/lift)


def plan_motion(scene: Scene, start_R: np.ndarray, start_p: np.ndarray, config: ScoopConfig) -> list[Keyframe]:
    """Timed hand keyframes: roll pose -> waypoints -> lift (linear in between; see module doc)."""
    traj = scene.trajectory
    c = scene.container_model()
    w = np.asarray(traj.waypoints, float)
    f = heading(w)
    pitch = np.asarray(traj.pitch_rad, float)
    apex = w + config.apex_offset_m * UP
    rotations = [hand_rotation(pitch[i], f) for i in range(len(w))]
    if scene.hand.model == "spoon":
        apex = apex + spoon_lifts(scene, apex, rotations, config.spoon_clearance_m)[:, None] * UP
    poses = [(start_p, start_R, None, 0.0)]
    for i in range(len(w)):
        poses.append((apex[i], rotations[i], i, pitch[i]))
    lift = apex[-1].copy()
    lift[2] = max(lift[2], c.height + config.lift_clearance_m)
    poses.append((lift, hand_rotation(0.0, f), None, 0.0))
    frames = [Keyframe(0.0, np.asarray(start_p, float), np.asarray(start_R, float), None)]
    t = 0.0
    for (pa, Ra, _, _), (pb, Rb, wp, _) in zip(poses[:-1], poses[1:]):
        angle = np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1.0, 1.0))
        t += max(np.linalg.norm(pb - pa) / traj.speed, angle / config.max_pitch_rate, config.control_dt)
        frames.append(Keyframe(t, np.asarray(pb, float), Rb, wp))
    return frames


def spoon_lifts(scene: Scene, apex: np.ndarray, rotations: list[np.ndarray], clearance: float,
                resolution: float = 2.5e-4, samples: int = 8) -> np.ndarray:
    """Per waypoint, an upward shift (m) of the apex that keeps the scene's rigid spoon
    ``clearance`` from the container's solid (signed: a point inside the wall counts as
    negative) and from the table, in the waypoint's pose and along the straight segments to
    its neighbours (position linear, rotation slerp, as the motion interpolates them).

    The least lift each pose needs is found by bisection to ``resolution`` (every pose at once,
    between 0 and a lift that clears everything: the container's height plus the spoon's size)
    at ``samples`` poses per segment; a waypoint takes the most that any pose on its two
    segments needs, so the interpolated lift is never below what a sampled pose needs. 0 where
    every such pose is clear already."""
    from ..containers import get_container

    spoon = scene.spoon_model()
    mesh = get_container(scene.container).mesh()
    tree = _container_surface(scene.container)
    apex = np.asarray(apex, float)
    n = len(apex)
    s = np.linspace(0.0, 1.0, max(samples, 1) + 1)
    seg = [(i, t) for i in range(max(n - 1, 1)) for t in (s if n > 1 else [0.0])]
    poses_p = np.array([apex[i] + t * (apex[min(i + 1, n - 1)] - apex[i]) for i, t in seg])
    poses_R = [_slerp(rotations[i], rotations[min(i + 1, n - 1)], t) for i, t in seg]
    shell = np.stack([spoon.vertices @ np.asarray(R).T for R in poses_R])  # (m, V, 3) about the apex
    reach = clearance + spoon.thickness / 2  # only whether a point is nearer than this matters

    def clear(lift: np.ndarray) -> np.ndarray:
        x = (shell + (poses_p + lift[:, None] * UP)[:, None, :]).reshape(-1, 3)
        d, _ = tree.query(x, distance_upper_bound=2 * reach)
        margin = np.minimum(np.where(mesh.contains(x), -d, d), x[:, 2]) - spoon.thickness / 2
        return margin.reshape(len(poses_p), -1).min(axis=1) >= clearance

    lo = np.zeros(len(poses_p))
    hi = np.maximum(float(mesh.bounds[1, 2]) + spoon.rim_diameter + spoon.depth - poses_p[:, 2], resolution)
    ok0, okhi = clear(lo), clear(hi)
    if not okhi.all():
        i = seg[int(np.argmin(okhi))][0]
        raise SceneError(f"the rigid spoon cannot clear {scene.container} near waypoint {i} even "
                         f"{1e3 * hi.max():.0f} mm up")
    hi[ok0] = 0.0
    while (hi - lo).max() > resolution:
        mid = 0.5 * (lo + hi)
        ok = clear(mid)
        hi, lo = np.where(ok, mid, hi), np.where(ok, lo, mid)
    lifts = np.zeros(n)
    for (i, _), need in zip(seg, hi):  # a segment's need goes to both of its waypoints
        lifts[i] = max(lifts[i], need)
        lifts[min(i + 1, n - 1)] = max(lifts[min(i + 1, n - 1)], need)
    return lifts


def _poses_at(frames: list[Keyframe], ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The commanded poses at times ``ts``: (K, 3, 3) rotations and (K, 3) apex positions,
    slerp and linear between the keyframes around each time, the last keyframe after it. One
    two-keyframe slerp per segment, evaluated at all its times at once."""
    times = np.array([fr.t for fr in frames])
    k = np.searchsorted(times, ts, side="right")
    R = np.repeat(frames[-1].R[None], len(ts), axis=0)
    p = np.repeat(np.asarray(frames[-1].p, float)[None], len(ts), axis=0)
    for seg in np.unique(k[k < len(frames)]):
        a, b = frames[seg - 1], frames[seg]
        at = k == seg
        s = (ts[at] - a.t) / (b.t - a.t)
        R[at] = _slerp_many(a.R, b.R, s)
        p[at] = a.p + s[:, None] * (b.p - a.p)
    return R, p


# --- metrics ----------------------------------------------------------------------------------
class ContainerSurface:
    """The container's surface as an even, seeded sampling of its mesh (~0.85 mm apart, plus the
    vertices) in a KD-tree, with a coarse subset of it (one sample per ``coarse_m`` voxel) in a
    second tree: every sample lies within ``cover`` (about 5 mm) of a coarse point, so a point's
    coarse distance less ``cover`` bounds its distance to the samples from below, and the fine
    tree is searched only for points that could be the nearest, only as far as the nearest
    coarse point (branch and bound). A fine query of far points is slow where many samples are
    almost equally far (the hand above a bowl is almost equally far from its whole rim: about
    10 ms for the mount's 76 points); ``nearest`` with ``exact_within`` answers such points from
    the coarse tree."""

    def __init__(self, points: np.ndarray, coarse_m: float = 4e-3):
        from scipy.spatial import cKDTree

        self.points = np.asarray(points, float)
        self.fine = cKDTree(self.points)
        voxel = np.floor(self.points / coarse_m).astype(np.int64)
        _, first = np.unique(voxel, axis=0, return_index=True)
        self.coarse = cKDTree(self.points[np.sort(first)])
        self.cover = float(self.coarse.query(self.points)[0].max())

    def query(self, x: np.ndarray, distance_upper_bound: float = np.inf):
        """``cKDTree.query`` of the fine samples (k = 1)."""
        return self.fine.query(x, distance_upper_bound=distance_upper_bound)

    def nearest(self, x: np.ndarray, below: float = np.inf, exact_within: float = np.inf) -> float:
        """The smallest distance (m) from the points ``x`` (M, 3) to the samples where it is
        below ``below``; inf where every point is at least that far. Exact where it is below
        ``exact_within``; beyond, the distance to the coarse subset (at most ``cover`` more)."""
        d_coarse, _ = self.coarse.query(x, distance_upper_bound=below + self.cover)
        if d_coarse.min() - self.cover >= exact_within:  # inf too: nothing nearer than below
            return float(d_coarse.min()) if d_coarse.min() < below else np.inf
        # a coarse point is a sample: the nearest coarse distance bounds the answer from above,
        # and only points whose lower bound is under it can hold the answer
        limit = min(below, np.nextafter(d_coarse.min(), np.inf))
        candidates = d_coarse - self.cover < limit
        if not candidates.any():
            return np.inf
        d, _ = self.fine.query(x[candidates], distance_upper_bound=limit)  # strictly below limit, else inf
        return float(d.min())


@lru_cache(maxsize=16)
def _container_surface(name: str) -> ContainerSurface:
    """The container's sampled surface (``ContainerSurface``), built once per container."""
    import trimesh

    from ..containers import get_container

    mesh = get_container(name).mesh()
    points, _ = trimesh.sample.sample_surface_even(mesh, int(mesh.area / 0.7e-6), seed=0)
    return ContainerSurface(np.concatenate([points, mesh.vertices]))


# where the mount's clearance is measured exactly (to the sampled surface); beyond it the coarse
# distance stands in (ContainerSurface.nearest: at most about 5 mm over, never under)
MOUNT_CLEARANCE_EXACT_M = 0.020


def mount_clearance(sim: Simulation, below: float = np.inf) -> float:
    """Smallest distance (m) of the hand's rigid parts (``Simulation.mount_points``: the mount's
    vertices on the sheet, the whole of a rigid spoon) to container or table. ``below``: only a
    distance under it is wanted (a running minimum): where every part is at least that far from
    the container the result is the table's distance or inf, found without searching the
    container surface beyond it (a rigid spoon's thousands of points cost a full search each).
    The container's distance is exact below ``MOUNT_CLEARANCE_EXACT_M`` (so a collision, under
    ``ScoopConfig.collision_dist_m``, and a running minimum under it are exact) and at most the
    coarse sampling's ``cover`` (about 5 mm) over beyond it."""
    x = sim.mount_points()
    if not np.isfinite(x).all():
        return float("nan")
    d = _container_surface(sim.scene.container).nearest(x, below, exact_within=MOUNT_CLEARANCE_EXACT_M)
    return float(min(d, x[:, 2].min()))


def classify_particles(sim: Simulation, config: ScoopConfig = ScoopConfig(),
                       through: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Boolean masks (P,) scooped / remaining / overflow / through_sheet; exactly one is true per
    particle. ``through``: the particles that passed through the sheet during the run
    (``xsim.metrics.SheetCrossings``; none if not given); they are only that."""
    b = sim.scene.balls
    r = b.diameter / 2
    c = sim.scene.container_model()
    x = sim.particles()
    through = np.zeros(len(x), bool) if through is None else np.asarray(through, bool)
    finite = np.isfinite(x).all(axis=1)
    xs = np.where(finite[:, None], x, 0.0)
    opening = sim.scene.hand_opening()  # the sheet's ideal cone or the spoon: rim diameter and depth
    xh = sim.world_to_hand(xs)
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


def _loss(scooped: int, overflow: int, collision: int, unreached: int, n: int, n_wp: int, w: ScoopWeights,
          through_sheet: int = 0) -> float:
    return float(sum(loss_terms(scooped, overflow, collision, unreached, n, n_wp, w, through_sheet).values()))


# --- the rolled-hand cache --------------------------------------------------------------------
_ROLL_CACHE: "OrderedDict[str, tuple[Simulation, dict, dict]]" = OrderedDict()
_ROLL_CACHE_SIZE = 32  # an optimiser's population visits a few of the 21 roll buckets


def reserve_roll_cache(entries: int) -> None:
    """Keep at least ``entries`` rolled hands: N optimisations in lock-step visit N times the
    buckets of one, and a roll evicted is a roll redone (a cached Warp hand holds a few MB, a
    MuJoCo one about 18 MB)."""
    global _ROLL_CACHE_SIZE
    _ROLL_CACHE_SIZE = max(_ROLL_CACHE_SIZE, int(entries))


def clear_roll_cache() -> None:
    _ROLL_CACHE.clear()


def _cache_key(backend: str, scene: Scene, overrides: dict | None = None) -> str:
    key = backend + "|" + scene.model_copy(update={"trajectory": None}).model_dump_json()
    return key + ("|" + json.dumps(overrides, sort_keys=True) if overrides else "")


def _rolled(backend: str, scene: Scene, use_cache: bool, sim: Simulation | None = None,
            overrides: dict | None = None) -> tuple[Simulation, dict, bool, float]:
    """A simulation whose hand is rolled and whose particles have settled (phase 1); ``sim``:
    a fresh simulation of ``scene`` to do it in (else one is built with ``overrides``). Cached
    in memory (``_ROLL_CACHE``) and, where ``$XSIM_ROLL_CACHE`` names a folder, on disk."""
    from ..roll import roll_to_rest

    key = _cache_key(backend, scene, overrides)
    if use_cache and key in _ROLL_CACHE:
        sim, state, roll = _ROLL_CACHE[key]
        _ROLL_CACHE.move_to_end(key)
        start = time.perf_counter()
        sim.set_state(state)
        return sim, roll, True, time.perf_counter() - start
    start = time.perf_counter()
    can_snapshot = get_backend(backend).can("snapshot")
    disk = _disk_path(key) if use_cache and can_snapshot and sim is None else None
    if disk is not None and disk.exists():
        from ..io import read_state

        doc = read_state(disk)
        if doc.get("key") == key:
            sim = get_backend(backend).build(scene, **(overrides or {}))
            sim.set_state(doc["state"])
            _remember(key, sim, doc["state"], doc["roll"])
            return sim, doc["roll"], True, time.perf_counter() - start
    if sim is None:
        sim = get_backend(backend).build(scene, **(overrides or {}))
    sim.release_particles()
    if scene.hand.model == "spoon":
        roll = settle_rigid(sim)
    else:
        r = roll_to_rest(sim)
        roll = {k: getattr(r, k) for k in ("half_angle_deg", "rim_diameter_mm", "out_of_round_mm", "stable", "failure",
                                           "sim_s")}
        roll["ideal"] = sim.hand.cone.summary()
    if use_cache and can_snapshot:
        state = sim.get_state()
        _remember(key, sim, state, roll)
        if disk is not None:
            from ..io import write_state

            write_state(disk, {"key": key, "state": state, "roll": roll})
    return sim, roll, False, time.perf_counter() - start


def _remember(key: str, sim: Simulation, state: dict, roll: dict) -> None:
    _ROLL_CACHE[key] = (sim, state, roll)
    while len(_ROLL_CACHE) > _ROLL_CACHE_SIZE:
        _ROLL_CACHE.popitem(last=False)


# A folder for rolled hands that outlive the process (one .npz per roll, named for the scene, the
# overrides and xsim's own source: any code change starts afresh); unset: memory only.
ROLL_CACHE_ENV = "XSIM_ROLL_CACHE"


@lru_cache(maxsize=1)
def _code_fingerprint() -> str:
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _disk_path(key: str) -> Path | None:
    folder = os.environ.get(ROLL_CACHE_ENV)
    if not folder:
        return None
    return Path(folder) / f"roll-{hashlib.sha256((_code_fingerprint() + key).encode()).hexdigest()[:32]}.npz"


def settle_rigid(sim: Simulation) -> dict:
    """Phase 1 for a rigid hand (the spoon): nothing rolls; the particles settle for as long as
    the sheet's staged roll at this roll angle and its settle take (``stage_s`` per stage, then
    ``settle_s``), with the hand at its roll pose. Returns the roll record's keys: the spoon's
    rim diameter, no half-angle (None) and no out-of-round (0), ``ideal`` the spoon's summary."""
    from ..roll import is_stable

    scene = sim.scene
    n = max(1, int(round((sim.hand.schedule.steps * scene.stage_s + scene.settle_s) / sim.dt)))
    sim.step(n)
    stable, why = is_stable(sim.diagnostics())
    spoon = scene.spoon_model()
    return {"half_angle_deg": None, "rim_diameter_mm": 1e3 * spoon.rim_diameter, "out_of_round_mm": 0.0,
            "stable": stable, "failure": why, "sim_s": sim.time, "ideal": spoon.summary()}


# --- the rollout ------------------------------------------------------------------------------
def _check_scoop_scene(scene: Scene) -> None:
    if scene.trajectory is None or scene.container is None or scene.balls is None:
        raise SceneError("a scoop needs a scene with a container, particles and a trajectory")
    if scene.hand.model == "sheet" and not scene.hand.grip:
        raise SceneError("a scoop needs hand.grip = true (the mount holds the moving cone)")


class _Motion:
    """One world's phases 2-4: its timed poses, and what is measured at each control step.

    ``pose(k)`` is the hand pose commanded at control step k (1-based); ``observe(k, sim)``
    checks the state after that step (finite, no blow-up, mount clearance, waypoint arrivals);
    once ``done`` (the last control step observed or a failure), ``result`` counts and scores.
    The single rollout and the batched one share this, so a world in a batch is measured
    exactly as it is alone."""

    def __init__(self, scene: Scene, config: ScoopConfig, dt: float, roll: dict):
        self.scene, self.config, self.roll = scene, config, roll
        self.frames = plan_motion(scene, scene.hand_rotation(), np.asarray(scene.hand.position, float), config)
        self.n_wp = len(scene.trajectory.waypoints)
        self.chunk = max(1, int(round(config.control_dt / dt)))
        self.control_dt = self.chunk * dt
        self.t_end = self.frames[-1].t + config.hold_s
        self.arrivals = {fr.waypoint: fr for fr in self.frames if fr.waypoint is not None}
        self.arrival_steps = {int(round(fr.t / self.control_dt)): i for i, fr in self.arrivals.items()}
        self.n_control = int(np.ceil(self.t_end / self.control_dt))
        # every control step's commanded pose, planned once (k = 1 .. n_control)
        self._R, self._p = _poses_at(self.frames, np.arange(1, self.n_control + 1) * self.control_dt)
        self.reached = np.zeros(self.n_wp, bool)
        self.apex_error = np.full(self.n_wp, np.nan)
        self.min_clear, self.first_hit = np.inf, None
        self.failure = roll["failure"] if not roll["stable"] else None
        self.centre = np.array([0.0, 0.0, scene.container_model().height])
        self.steps_observed = 0
        r = scene.balls.diameter / 2
        self.crossings = (SpoonCrossings(scene.spoon_model(), r) if scene.hand.model == "spoon"
                          else SheetCrossings(scene.hand_model(), r))
        self.final: dict | None = None  # masks, particle positions, diagnostics at the end

    @property
    def done(self) -> bool:
        return self.final is not None

    def pose(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The pose commanded at control step k (1 .. n_control: a world is done at its last)."""
        return self._R[k - 1], self._p[k - 1]

    def observe(self, k: int, sim: Simulation, finish: bool = True) -> None:
        """Check and measure the state after control step k; ``finish``: count at once if this was
        the last step or a failure (else ``due`` says so and the caller calls ``finish``)."""
        self.steps_observed = k
        x, parts = sim.sheet_vertices(), sim.particles()
        if not (np.isfinite(x).all() and np.isfinite(parts).all()):
            self.failure = f"non-finite state at t = {k * self.control_dt:.3f} s of the motion"
        else:
            far = np.linalg.norm(x - self.centre, axis=1).max()
            lost = np.linalg.norm(parts - self.centre, axis=1).max() if len(parts) else 0.0
            if far > SHEET_LOST_M:
                self.failure = f"blow-up at t = {k * self.control_dt:.3f} s: a sheet vertex {far:.2f} m from the container"
            elif lost > PARTICLE_LOST_M:
                self.failure = f"blow-up at t = {k * self.control_dt:.3f} s: a particle {lost:.1f} m from the container"
        if self.failure is None:
            self.crossings.update(sim.sheet_in_hand_frame(), sim.world_to_hand(parts))
            # the running minimum bounds the search: a closer pose is found exactly, and so is a first
            # hit (before one, min_clear >= collision_dist_m)
            clear = mount_clearance(sim, below=self.min_clear)
            self.min_clear = min(self.min_clear, clear)
            if self.first_hit is None and clear < self.config.collision_dist_m:
                self.first_hit = k * self.control_dt
            i = self.arrival_steps.get(k)
            if i is not None:
                self.apex_error[i] = float(np.linalg.norm(sim.apex_position() - self.arrivals[i].p))
                self.reached[i] = self.apex_error[i] <= self.config.unreached_tol_m
        if finish and self.due:
            self.finish(sim)

    _OBSERVED = ("steps_observed", "failure", "crossings", "min_clear", "first_hit", "reached", "apex_error")

    def observed_state(self) -> dict:
        """What ``observe`` has measured so far (to move a world's measurement between processes)."""
        return {k: getattr(self, k) for k in self._OBSERVED}

    def adopt(self, state: dict) -> None:
        for k in self._OBSERVED:
            setattr(self, k, state[k])

    @property
    def due(self) -> bool:
        """Observed to its last control step or to a failure, and not yet counted."""
        return self.final is None and (self.failure is not None or self.steps_observed >= self.n_control)

    def finish(self, sim: Simulation) -> None:
        parts = sim.particles()
        self.final = {"masks": classify_particles(sim, self.config, self.crossings.through), "diag": sim.diagnostics(),
                      "particles_world": np.where(np.isfinite(parts), parts, np.nan).tolist()}

    def result(self, backend: str, media: str | None, sim: Simulation, *, wall_s: float, cpu_s: float,
               cached: bool, phase_wall_s: dict) -> ScoopResult:
        config, scene = self.config, self.scene
        counts = {k: int(v.sum()) for k, v in self.final["masks"].items()}
        n = scene.balls.count
        assert sum(counts.values()) == n
        collision = int(self.first_hit is not None)
        unreached = int(self.n_wp - self.reached.sum())
        diag = self.final["diag"]
        return ScoopResult(
            backend=backend, container=scene.container, media=media, **counts,
            **counts_in_grams(counts, scene.balls.mass), collision=collision,
            unreached=unreached,
            loss=_loss(counts["scooped"], counts["overflow"], collision, unreached, n, self.n_wp, config.weights,
                       counts["through_sheet"]),
            verdict=scoop_verdict(self.failure, counts["through_sheet"]),
            n_particles=n, n_waypoints=self.n_wp, wall_s=wall_s, cpu_s=cpu_s,
            sim_s=float(self.roll["sim_s"]) + self.steps_observed * self.control_dt,
            settings=dict(sim.settings), roll_bucket_deg=scene.hand.roll_deg, seed=scene.balls.seed,
            stable=self.failure is None, failure=self.failure, roll_cached=cached, phase_wall_s=phase_wall_s,
            detail={
                "roll": self.roll,
                "motion_s": self.t_end,
                "control_dt": self.control_dt,
                "min_mount_clearance_mm": 1e3 * self.min_clear if np.isfinite(self.min_clear) else None,
                **({"spoon_lift_mm": [1e3 * float(fr.p[2] - w[2]) - 1e3 * config.apex_offset_m
                                      for fr, w in zip((self.arrivals[i] for i in range(self.n_wp)),
                                                       scene.trajectory.waypoints)]}
                   if scene.hand.model == "spoon" else {}),
                "first_collision_s": self.first_hit,
                "apex_error_mm": [None if np.isnan(e) else 1e3 * e for e in self.apex_error],
                "particles_world": self.final["particles_world"],
                "max_penetration_mm": 1e3 * diag.max_penetration,
                "sheet_crossing_samples": self.crossings.samples,
                "warnings": diag.warnings,
                "config": asdict(config),
                "definitions": "see xsim/scoop.py module docstring",
            },
            deviations=[asdict(d) for d in sim.deviations],
            hand_model=scene.hand.model,
        )


def run_scoop(backend: str, scene: Scene, config: ScoopConfig = ScoopConfig(), use_cache: bool = True,
              media: str | None = None, sim: Simulation | None = None, observer=None) -> ScoopResult:
    """Roll, settle, follow the scene's trajectory, lift; count and score (see module doc).

    ``sim``: a simulation of ``scene`` on ``backend``, built and not yet stepped, to run in
    (the caller reads its diagnostics afterwards); the roll cache is then not used.
    ``observer(t, sim, last=False)``: called at the motion's start (t = 0) and after each control
    step (t in s of the motion; ``last`` at the final one), e.g. ``xsim.scoop.frames.FrameRecorder``."""
    _check_scoop_scene(scene)
    t_start, cpu_start = time.perf_counter(), time.process_time()
    sim, roll, cached, roll_wall = _rolled(backend, scene, use_cache and sim is None, sim)
    t_motion = time.perf_counter()
    motion = _Motion(scene, config, sim.dt, roll)
    if motion.failure is not None:
        motion.finish(sim)
    k = 0
    if observer is not None:
        observer(0.0, sim, last=motion.done)
    while not motion.done:
        k += 1
        sim.set_hand_pose(*motion.pose(k))
        sim.step(motion.chunk)
        motion.observe(k, sim)
        if observer is not None:
            observer(k * motion.control_dt, sim, last=motion.done)
    return motion.result(backend, media, sim, wall_s=time.perf_counter() - t_start,
                         cpu_s=time.process_time() - cpu_start, cached=cached,
                         phase_wall_s={"roll_and_settle": roll_wall, "motion": time.perf_counter() - t_motion})


def observe_worlds(k: int, motions: list["_Motion"], views: list[Simulation], live: list[int],
                   observers=None) -> None:
    """The ``live`` worlds' observation after control step k, then each world that is due
    counted, in order; with ``observers`` (``xsim.scoop.observers.ForkedObservers``) the
    observation runs in their processes (in this one once they are ``broken``). (Threads did not
    pay: with a thread per core on a 2-core machine the observation of 40 worlds took the same
    63-75 ms per control step as with one; it holds the GIL.)"""
    due = observers.step(k) if observers is not None else None
    if due is not None:
        count_due(due, motions, views)
        return
    for w in live:
        motions[w].observe(k, views[w], finish=False)
    for w in live:
        if motions[w].due:
            motions[w].finish(views[w])


def count_due(due: list[tuple[int, dict]], motions: list["_Motion"], views: list[Simulation]) -> None:
    """Count the worlds that forked observers returned as due, with what they measured."""
    for w, state in due:
        motions[w].adopt(state)
        motions[w].finish(views[w])


def forked_observers(batch, motions: list["_Motion"], views: list[Simulation], workers: int):
    """``ForkedObservers`` of the batch's worlds when ``workers`` > 1 and the batch can hand its
    views a host copy of the positions; else None (observe in this process)."""
    if workers < 2 or not hasattr(batch, "use_host_positions"):
        return None
    from .observers import ForkedObservers

    for c in {v.scene.container for v in views}:
        _container_surface(c)  # built once, before the fork, for every observer
    try:
        return ForkedObservers(batch, motions, views, workers)
    except (OSError, ValueError, RuntimeError) as err:  # e.g. no fork here: observe in this process
        import warnings

        warnings.warn(f"forked observers unavailable ({type(err).__name__}: {err}); observing in this process")
        return None


def _roll_to_disk(args) -> None:
    backend, scene, overrides = args
    _rolled(backend, scene, True, overrides=overrides)


def _roll_side_by_side(backend: str, scenes: list[Scene], overrides: dict, workers: int) -> set[str]:
    """Phase 1 of the scenes whose roll is in neither cache, in up to ``workers`` spawned
    processes, each writing its roll to the disk cache (only where ``$XSIM_ROLL_CACHE`` is set
    and phase 1 runs on the CPU); returns the keys rolled. One roll, or one worker: none (the
    batch rolls them itself, one after another)."""
    engine = get_backend(backend)
    if workers < 2 or not os.environ.get(ROLL_CACHE_ENV) or not engine.can("snapshot"):
        return set()
    todo = {}
    for sc in scenes:
        key = _cache_key(backend, sc, overrides)
        if key not in _ROLL_CACHE and key not in todo and not _disk_path(key).exists():
            if str(engine.settings_for(sc, **overrides).get("device", "cpu")) != "cpu":
                return set()  # a card's context per process: not for helpers
            todo[key] = sc
    if len(todo) < 2:
        return set()
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    try:
        with ProcessPoolExecutor(min(workers, len(todo)), mp_context=mp.get_context("spawn")) as pool:
            list(pool.map(_roll_to_disk, [(backend, sc, overrides) for sc in todo.values()]))
    except Exception as err:  # noqa: BLE001 - the batch rolls what is missing itself
        import warnings

        warnings.warn(f"rolls in helper processes failed ({type(err).__name__}: {err}); rolling here")
    return {key for key in todo if _disk_path(key).exists()}


def run_scoop_batch(backend: str, scenes: list[Scene], config: ScoopConfig = ScoopConfig(),
                    media: str | None = None, use_cache: bool = True, observe_workers: int = 1,
                    observe_ahead: bool = True, **overrides: Any) -> list[ScoopResult]:
    """``run_scoop`` for many scenes at once on a backend with the ``batch`` and ``snapshot``
    capabilities: one engine, one set of launches per step.

    Phase 1 is each scene's own single-world roll (cached per scene without its trajectory, as
    in ``run_scoop``; an optimiser's population shares a few roll buckets), with the backend's
    ``phase1_overrides`` (Warp's ``roll_device``), loaded into its world of one
    ``Backend.build(scenes)``. Phases 2-4 run in lock-step at the shared control
    step; a world is counted at its own last control step (``_Motion``), so every world is
    measured at the same moment as alone. A world that fails (non-finite, blow-up) is counted
    at the failure and then put back to its rolled state to idle there, finite.
    ``wall_s`` of each result is the batch's wall time divided by the number of worlds.
    Worlds differ from separate runs only by floating-point order (the same kernels; a test
    states the tolerance). ``observe_workers`` > 1: the per-step observation in that many forked
    processes (``xsim.scoop.observers``; at most one per world), with the same counts, and the
    engine's next control step meanwhile (``observe_ahead``; ``_lockstep_motions``)."""
    engine = get_backend(backend)
    engine.require("batch", "a batched scoop")
    engine.require("snapshot", "a batched scoop (it loads each world's rolled hand)")
    scenes = list(scenes)
    for sc in scenes:
        _check_scoop_scene(sc)
    t_start, cpu_start = time.perf_counter(), time.process_time()
    phase1 = engine.phase1_overrides(scenes[0])  # e.g. Warp's rolls on the CPU for a batch on CUDA
    fresh = _roll_side_by_side(backend, scenes, phase1, observe_workers) if use_cache else set()
    rolled = [_rolled(backend, sc, use_cache, overrides=phase1) for sc in scenes]
    unclaimed = set(fresh)
    for w, sc in enumerate(scenes):  # a roll made for this batch by a helper is no cached roll
        key = _cache_key(backend, sc, phase1)
        if key in unclaimed:
            rolled[w] = (*rolled[w][:2], False, rolled[w][3])
            unclaimed.discard(key)
    roll_wall = time.perf_counter() - t_start
    # the batch runs with the scenes' own settings (e.g. float32 for ball scenes, as alone)
    own = {k: engine.settings_for(scenes[0])[k] for k in phase1}
    settings = {**rolled[0][0].settings, **own, **overrides}
    for w, r in enumerate(rolled):
        if {**r[0].settings, **own, **overrides} != settings:
            raise SceneError(f"batched scoops must share numerical settings; scene {w} differs")
    batch = engine.build(scenes, **settings)
    snapshots: dict[int, dict] = {}  # one per rolled simulation: the worlds of one bucket share it
    for sim, *_ in rolled:
        if id(sim) not in snapshots:
            snapshots[id(sim)] = sim.get_state()
    states = {w: snapshots[id(r[0])] for w, r in enumerate(rolled)}
    batch.load_worlds(states)
    t_motion = time.perf_counter()
    views = [batch.world(w) for w in range(len(scenes))]
    for v, r in zip(views, rolled):
        v.deviations = list(r[0].deviations)
    motions = [_Motion(sc, config, batch.dt, r[1]) for sc, r in zip(scenes, rolled)]
    for m, v in zip(motions, views):
        if m.failure is not None:
            m.finish(v)
    observers = forked_observers(batch, motions, views, min(int(observe_workers), len(scenes)))
    try:
        if not all(m.done for m in motions):
            _lockstep_motions(batch, motions, views, states, observers, ahead=observe_ahead)
    finally:
        if observers is not None:
            observers.close()
    wall, cpu = time.perf_counter() - t_start, time.process_time() - cpu_start
    phases = {"roll_and_settle": roll_wall, "motion": time.perf_counter() - t_motion, "worlds": len(scenes)}
    return [m.result(backend, media, v, wall_s=wall / len(scenes), cpu_s=cpu / len(scenes), cached=r[2],
                     phase_wall_s=phases) for m, v, r in zip(motions, views, rolled)]


def _lockstep_motions(batch, motions: list["_Motion"], views: list[Simulation], states: dict, observers,
                      ahead: bool = True) -> None:
    """Phases 2-4 of a batch: control step k commanded to every live world, stepped, observed.

    With forked ``observers`` and ``ahead``, the engine runs step k + 1 while they measure step
    k (from their own copy of step k's positions), except at a step where a world is due by
    its plan (its last). A world found failed at step k is due then too: the batch goes back to
    its snapshot of step k (taken before step k + 1), counts the failed world there, and steps
    on from step k as the serial loop does, so every world is measured at the same state."""
    chunk = motions[0].chunk

    def command(k: int) -> list[int]:
        live = [w for w, m in enumerate(motions) if not m.done]
        poses = [motions[w].pose(k) for w in live]
        batch.set_hand_pose(np.array([R for R, _ in poses]), np.array([p for _, p in poses]), worlds=live)
        batch.step(chunk)
        return live

    k, live = 1, command(1)
    while True:
        if ahead and observers is not None and not observers.broken and all(motions[w].n_control > k for w in live):
            snapshot = batch.get_state()
            following: list[list[int]] = []
            due = observers.step(k, meanwhile=lambda: following.append(command(k + 1)))
            if due == [] and following:
                k, live = k + 1, following[0]
                continue
            batch.set_state(snapshot)  # a failure at step k, or observers gone: back to step k
            if due is None:
                observe_worlds(k, motions, views, live)
            else:
                count_due(due, motions, views)
        else:
            observe_worlds(k, motions, views, live, observers)
        for w in live:
            if motions[w].failure is not None:  # idle at its rolled state from now on
                batch.load_worlds({w: states[w]})
        if all(m.done for m in motions):
            return
        k, live = k + 1, command(k + 1)


def scoop(backend: str, container: str, media: str, trajectory: TrajectorySpec | None = None,
          roll_deg: float | None = None, seed: int = 0, config: ScoopConfig = ScoopConfig(),
          settings: dict | None = None, use_cache: bool = True, hand_model: str = "sheet",
          observer=None) -> ScoopResult:
    """One scoop: the seed trajectory (perception -> trajectory) unless ``trajectory`` is given;
    ``roll_deg`` defaults to the trajectory's bucket (the container's angle_initial).
    ``hand_model``: ``sheet`` (the SCU-Hand) or ``spoon`` (the rigid spoon of the cone's size)."""
    from ..containers import angle_initial_deg, get_container
    from ..hand_models import roll_bucket
    from ..containers import CONTAINERS
    from .media import scoop_scene

    if container not in CONTAINERS:
        raise SceneError(f"unknown container {container!r}; allowed: {', '.join(CONTAINERS)}")
    if trajectory is None:
        traj, trajectory = seed_trajectory(container)
        roll = traj.roll_bucket_deg if roll_deg is None else roll_deg
    else:
        dangle = trajectory.params[4] if trajectory.params and len(trajectory.params) == 5 else 0.0
        roll = roll_bucket(angle_initial_deg(get_container(container)), dangle) if roll_deg is None else roll_deg
    scene = scoop_scene(container, media, trajectory, seed=seed, roll_deg=roll, settings=settings,
                        hand_model=hand_model)
    return run_scoop(backend, scene, config, use_cache=use_cache, media=media, observer=observer)


def with_weights(config: ScoopConfig, **weights: float) -> ScoopConfig:
    return replace(config, weights=replace(config.weights, **weights))
