"""The hand's poses along a scoop, and the timed plan of them (``plan_motion``). The pose at a
waypoint (the definition every backend shares):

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
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..scene import Scene, SceneError
from .clearance import container_surface
from .config import ScoopConfig

__all__ = ["UP", "heading", "hand_rotation", "hand_rotations", "flange_pose", "slerp", "slerp_many", "Keyframe", "plan_motion",
           "plan_motions", "Plans", "commanded_poses", "spoon_lifts", "poses_at", "commanded_mount_clearance"]

UP = np.array([0.0, 0.0, 1.0])


def heading(waypoints: np.ndarray) -> np.ndarray:
    """Travel direction f: horizontal unit vector from the first waypoint to the last
    (waypoints (..., n, 3) of several motions: f (..., 3))."""
    w = np.asarray(waypoints, float)
    d = w[..., -1, :] - w[..., 0, :]
    d[..., 2] = 0.0
    norm = np.sqrt(_dot(d, d))
    if (norm < 1e-9).any():
        raise SceneError("trajectory starts and ends at the same horizontal place: no travel direction")
    return d / norm[..., None]


def hand_rotation(pitch_rad: float, f: np.ndarray) -> np.ndarray:
    """3x3 hand -> world rotation at pitch p about n = f x up (right-handed), see module doc."""
    return hand_rotations(np.array([pitch_rad], float), f)[0]


def hand_rotations(pitch_rad: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(..., K, 3, 3): ``hand_rotation`` at each of K pitches (..., K) along the travel
    direction f (..., 3) of each motion (f (3,) and pitch (K,): one motion)."""
    f = np.asarray(f, float)
    pitch = np.asarray(pitch_rad, float)
    z = np.cos(pitch)[..., None] * UP - np.sin(pitch)[..., None] * f[..., None, :]
    x = np.cross(UP, f)
    x /= np.sqrt(_dot(x, x))[..., None]
    x = x[..., None, :]
    return np.stack([np.broadcast_to(x, z.shape), np.cross(z, x), z], axis=-1)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(...,) the dot products of vectors a, b (..., 3), each as ``np.dot`` of two vectors
    (``np.linalg.norm`` of a vector is sqrt of it)."""
    return np.matmul(a[..., None, :], b[..., :, None])[..., 0, 0]


def flange_pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """4x4 world pose of the robot flange for hand pose (R, apex p): T_hand inv(flange_to_hand)."""
    from ..hand_models import flange_to_hand

    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T @ np.linalg.inv(flange_to_hand())


def slerp(Ra: np.ndarray, Rb: np.ndarray, s: float) -> np.ndarray:
    return slerp_many(Ra, Rb, np.array([s], float))[0]


def slerp_many(Ra: np.ndarray, Rb: np.ndarray, s: np.ndarray) -> np.ndarray:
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
    return plan_motions([scene], config, np.asarray(start_R, float)[None], np.asarray(start_p, float)[None]).frames(0)


def plan_motions(scenes: list[Scene], config: ScoopConfig, start_R: np.ndarray | None = None,
                 start_p: np.ndarray | None = None) -> "Plans":
    """``plan_motion`` of every scene, from (start_R[j], start_p[j]) (default: the scene's hand
    pose), the scenes with equally many waypoints planned together."""
    n = len(scenes)
    if start_R is None:
        by_axis: dict[tuple, np.ndarray] = {}  # a hand's rotation is its axis's
        for sc in scenes:
            if tuple(sc.hand.axis) not in by_axis:
                by_axis[tuple(sc.hand.axis)] = sc.hand_rotation()
        start_R = np.stack([by_axis[tuple(sc.hand.axis)] for sc in scenes]).reshape(n, 3, 3)
    if start_p is None:
        start_p = np.array([sc.hand.position for sc in scenes], float).reshape(n, 3)
    heights = {c: sc.container_model().height for c, sc in {sc.container: sc for sc in scenes}.items()}
    n_wp = np.array([len(sc.trajectory.waypoints) for sc in scenes], np.int64)
    start = np.concatenate([[0], np.cumsum(n_wp + 2)])
    t, p, R = np.empty(start[-1]), np.empty((start[-1], 3)), np.empty((start[-1], 3, 3))
    waypoint = np.full(start[-1], -1)
    for k in np.unique(n_wp):
        js = np.flatnonzero(n_wp == k)
        rows = (start[js][:, None] + np.arange(k + 2)).ravel()
        group = [scenes[j] for j in js]
        height = np.array([heights[sc.container] for sc in group])
        tj, pj, Rj = _plan(group, start_R[js], start_p[js], height, config)
        t[rows], p[rows], R[rows] = tj.ravel(), pj.reshape(-1, 3), Rj.reshape(-1, 3, 3)
        waypoint[rows] = np.tile(np.r_[-1, np.arange(k), -1], len(js))
    return Plans(t, p, R, waypoint, start)


def _plan(scenes: list[Scene], start_R: np.ndarray, start_p: np.ndarray, height: np.ndarray,
          config: ScoopConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t (J, n + 2), p (J, n + 2, 3), R (J, n + 2, 3, 3)) of J motions of n waypoints each."""
    w = np.array([sc.trajectory.waypoints for sc in scenes], float)
    pitch = np.array([sc.trajectory.pitch_rad for sc in scenes], float)
    speed = np.array([sc.trajectory.speed for sc in scenes], float)
    f = heading(w)
    apex = w + config.apex_offset_m * UP
    lift_pitch = np.zeros(len(w)) if config.lift_levels else pitch[:, -1]
    rotations = hand_rotations(np.concatenate([pitch, lift_pitch[:, None]], axis=1), f)  # the lift's last
    for j, sc in enumerate(scenes):
        if sc.hand.model == "spoon":
            apex[j] = apex[j] + spoon_lifts(sc, apex[j], list(rotations[j, :-1]), config.spoon_clearance_m)[:, None] * UP
    lift = apex[:, -1].copy()
    lift[:, 2] = np.maximum(lift[:, 2], height + config.lift_clearance_m)
    P = np.concatenate([start_p[:, None], apex, lift[:, None]], axis=1)
    R = np.concatenate([start_R[:, None], rotations], axis=1)
    # each segment's turn (the angle of Ra^T Rb) and length, all at once
    turn = np.trace(np.matmul(R[:, :-1].swapaxes(-1, -2), R[:, 1:]), axis1=-2, axis2=-1)
    angle = np.arccos(np.clip((turn - 1) / 2, -1.0, 1.0))
    by_length = np.linalg.norm(P[:, 1:] - P[:, :-1], axis=-1) / speed[:, None]
    by_turn = angle / config.max_pitch_rate
    t = np.cumsum(np.maximum(np.maximum(by_length, by_turn), config.control_dt), axis=1)
    return np.concatenate([np.zeros((len(w), 1)), t], axis=1), P, R


@dataclass(frozen=True)
class Plans:
    """The timed keyframes of several motions (``plan_motions``), laid end to end: motion j's
    are rows ``start[j]:start[j + 1]``; ``poses`` evaluates any of them at any time."""

    t: np.ndarray  # (K,) s from the motion's start
    p: np.ndarray  # (K, 3) apex, world
    R: np.ndarray  # (K, 3, 3)
    waypoint: np.ndarray  # (K,) the waypoint a keyframe reaches (-1: the start, the lift)
    start: np.ndarray  # (J + 1,)

    @classmethod
    def of(cls, plans: list[list[Keyframe]]) -> "Plans":
        frames = [fr for f in plans for fr in f]
        return cls(np.array([fr.t for fr in frames], float), np.stack([np.asarray(fr.p, float) for fr in frames]),
                   np.stack([np.asarray(fr.R, float) for fr in frames]),
                   np.array([-1 if fr.waypoint is None else fr.waypoint for fr in frames]),
                   np.concatenate([[0], np.cumsum([len(f) for f in plans])]))

    def rows(self, j: int) -> slice:
        return slice(int(self.start[j]), int(self.start[j + 1]))

    def frames(self, j: int) -> list[Keyframe]:
        r = self.rows(j)
        return [Keyframe(float(t), p, R, None if wp < 0 else int(wp))
                for t, p, R, wp in zip(self.t[r], self.p[r], self.R[r], self.waypoint[r])]

    @cached_property
    def _keys(self):
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(self.R)

    @cached_property
    def _turns(self) -> np.ndarray:
        keys = self._keys
        return (keys[:-1].inv() * keys[1:]).as_rotvec() if len(keys) > 1 else np.zeros((0, 3))  # pair (i, i + 1)

    @cached_property
    def _padded_t(self) -> np.ndarray:
        """(J, most keyframes) each motion's keyframe times, inf past its last."""
        count = np.diff(self.start)
        out = np.full((len(count), int(count.max(initial=0))), np.inf)
        out[np.repeat(np.arange(len(count)), count), np.arange(len(self.t)) - np.repeat(self.start[:-1], count)] = self.t
        return out

    def poses(self, ts: np.ndarray, motions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The poses commanded at time ts[i] of motion motions[i]: (I, 3, 3) rotations and (I, 3)
        apex positions, slerp and linear between the keyframes around the time (two keyframes'
        slerp, the numbers of each segment's own), the last keyframe after it."""
        from scipy.spatial.transform import Rotation

        ts, motions = np.asarray(ts, float), np.asarray(motions, np.int64)
        first, count = self.start[motions], self.start[motions + 1] - self.start[motions]
        k = (self._padded_t[motions] <= ts[:, None]).sum(axis=1)  # keyframes at or before the time
        R, p = self.R[first + count - 1], self.p[first + count - 1]
        at = (k < count) & (k > 0)  # between two of the motion's keyframes
        seg = first[at] + k[at] - 1
        s = (ts[at] - self.t[seg]) / (self.t[seg + 1] - self.t[seg])
        p[at] = self.p[seg] + s[:, None] * (self.p[seg + 1] - self.p[seg])
        if len(seg):
            R[at] = (self._keys[seg] * Rotation.from_rotvec(self._turns[seg] * s[:, None])).as_matrix()
        return R, p


def commanded_poses(motions: list, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The pose each motion (``xsim.scoop.rollout.WorldMotion``: its ``plans``, ``row`` and
    ``control_dt``) commands at control step k: (M, 3, 3) and (M, 3), the motions planned
    together found in one call."""
    R, p = np.empty((len(motions), 3, 3)), np.empty((len(motions), 3))
    groups: dict[int, list[int]] = {}
    for i, m in enumerate(motions):
        groups.setdefault(id(m.plans), []).append(i)
    for idx in groups.values():
        plans = motions[idx[0]].plans
        ts = np.fromiter((motions[i].control_dt for i in idx), float, len(idx)) * k
        R[idx], p[idx] = plans.poses(ts, np.fromiter((motions[i].row for i in idx), np.int64, len(idx)))
    return R, p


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
    tree = container_surface(scene.container)
    apex = np.asarray(apex, float)
    n = len(apex)
    s = np.linspace(0.0, 1.0, max(samples, 1) + 1)
    seg = [(i, t) for i in range(max(n - 1, 1)) for t in (s if n > 1 else [0.0])]
    poses_p = np.array([apex[i] + t * (apex[min(i + 1, n - 1)] - apex[i]) for i, t in seg])
    poses_R = [slerp(rotations[i], rotations[min(i + 1, n - 1)], t) for i, t in seg]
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


def poses_at(frames: list[Keyframe], ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The commanded poses at times ``ts``: (K, 3, 3) rotations and (K, 3) apex positions,
    slerp and linear between the keyframes around each time, the last keyframe after it."""
    return Plans.of([frames]).poses(ts, np.zeros(len(ts), np.int64))


def commanded_mount_clearance(scene, config=None) -> dict:
    """Where the hand's rigid parts come nearest the container on the scene's planned motion,
    before any engine runs: the mount's vertices (apex and grip) at the ideal cone of the roll,
    carried through the pose commanded at every control step (``plan_motion``, ``poses_at``: what
    a scoop commands), measured to the sampled surface (``container_surface``) and the table.
    The grip is held at those places, so a scoop's measured clearance follows this one closely.
    A sheet hand only (a rigid spoon is held off the container by ``spoon_lifts``).

    Returns SI values: ``clearance_m`` (negative where the point lies inside the container's
    solid), ``t_s`` (from the start of the motion), ``segment`` (waypoints (i, i + 1) the motion
    is between; None on the approach and the lift), ``fraction`` (of the way along it),
    ``mount_point`` and ``nearest_surface`` (world, m), ``mount_vertex`` (the sheet vertex),
    ``below_collision_s`` (the control-step times with the clearance under the config's
    ``collision_dist_m``: a scoop that follows the plan reads collision 1 if there are any) and
    ``table_clearance_m`` (the lowest mount point's height)."""
    from ..containers import get_container
    from ..hand_models.cone import ideal_cone

    config = ScoopConfig() if config is None else config
    if scene.hand.model != "sheet":
        raise ValueError(f"commanded mount clearance: a sheet hand only, not {scene.hand.model!r}")
    hand = scene.hand_model()
    local = ideal_cone(float(np.deg2rad(scene.hand.roll_deg)), hand.mesh.radius).positions(hand.mesh)
    vertices = hand.mount.vertices
    local = local[vertices]
    frames = plan_motion(scene, scene.hand_rotation(), np.asarray(scene.hand.position, float), config)
    n = int(np.ceil((frames[-1].t + config.hold_s) / config.control_dt))
    ts = np.arange(1, n + 1) * config.control_dt
    R, p = poses_at(frames, ts)
    x = np.einsum("kij,mj->kmi", R, local) + p[:, None, :]  # (steps, mount, 3)
    surface = container_surface(scene.container)
    d, j = surface.query(x.reshape(-1, 3))
    d = d.reshape(len(ts), -1)
    near = np.flatnonzero(d.reshape(-1) < config.collision_dist_m)
    if len(near):  # the sign only matters near the wall
        inside = get_container(scene.container).mesh().contains(x.reshape(-1, 3)[near])
        d.reshape(-1)[near[inside]] *= -1.0
    k, m = np.unravel_index(int(np.argmin(d)), d.shape)
    times = np.array([fr.t for fr in frames])
    seg = int(np.searchsorted(times, ts[k], side="right"))
    a, b = frames[seg - 1], frames[min(seg, len(frames) - 1)]
    segment = (a.waypoint, b.waypoint) if a.waypoint is not None and b.waypoint is not None else None
    return {"clearance_m": float(d[k, m]), "t_s": float(ts[k]), "segment": segment,
            "fraction": float((ts[k] - a.t) / (b.t - a.t)) if b.t > a.t else 1.0,
            "mount_point": x[k, m].tolist(), "nearest_surface": surface.points[j.reshape(d.shape)[k, m]].tolist(),
            "mount_vertex": int(vertices[m]),
            "below_collision_s": ts[(d < config.collision_dist_m).any(axis=1)].tolist(),
            "table_clearance_m": float(x[..., 2].min())}
