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

import numpy as np

from ..scene import Scene, SceneError
from .clearance import container_surface
from .config import ScoopConfig

__all__ = ["UP", "heading", "hand_rotation", "hand_rotations", "flange_pose", "slerp", "slerp_many", "Keyframe", "plan_motion",
           "spoon_lifts", "poses_at", "poses_at_many", "commanded_mount_clearance"]

UP = np.array([0.0, 0.0, 1.0])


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
    return hand_rotations(np.array([pitch_rad], float), f)[0]


def hand_rotations(pitch_rad: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(K, 3, 3): ``hand_rotation`` at each of K pitches along one travel direction f."""
    f = np.asarray(f, float)
    pitch = np.asarray(pitch_rad, float)
    z = np.cos(pitch)[:, None] * UP - np.sin(pitch)[:, None] * f
    x = np.cross(UP, f)
    x /= np.linalg.norm(x)
    return np.stack([np.broadcast_to(x, z.shape), np.cross(z, x), z], axis=2)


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
    traj = scene.trajectory
    c = scene.container_model()
    w = np.asarray(traj.waypoints, float)
    f = heading(w)
    pitch = np.asarray(traj.pitch_rad, float)
    apex = w + config.apex_offset_m * UP
    rotations = list(hand_rotations(pitch, f))
    if scene.hand.model == "spoon":
        apex = apex + spoon_lifts(scene, apex, rotations, config.spoon_clearance_m)[:, None] * UP
    poses = [(start_p, start_R, None, 0.0)]
    for i in range(len(w)):
        poses.append((apex[i], rotations[i], i, pitch[i]))
    lift = apex[-1].copy()
    lift[2] = max(lift[2], c.height + config.lift_clearance_m)
    lift_pitch = 0.0 if config.lift_levels else float(pitch[-1])
    poses.append((lift, hand_rotation(lift_pitch, f), None, lift_pitch))
    P = np.stack([np.asarray(pose[0], float) for pose in poses])
    R = np.stack([np.asarray(pose[1], float) for pose in poses])
    # each segment's turn (the angle of Ra^T Rb) and length, all at once
    angle = np.arccos(np.clip((np.trace(np.matmul(R[:-1].transpose(0, 2, 1), R[1:]), axis1=1, axis2=2) - 1) / 2, -1.0, 1.0))
    by_length = np.linalg.norm(P[1:] - P[:-1], axis=1) / traj.speed
    by_turn = angle / config.max_pitch_rate
    frames = [Keyframe(0.0, P[0], np.asarray(start_R, float), None)]
    t = 0.0
    for i, (_, Rb, wp, _) in enumerate(poses[1:]):
        t += max(by_length[i], by_turn[i], config.control_dt)
        frames.append(Keyframe(t, P[i + 1], Rb, wp))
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
    return poses_at_many([frames], [ts])[0]


def poses_at_many(plans: list[list[Keyframe]], times: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """``poses_at`` for several plans at once (a batch's worlds): every segment's relative rotation
    and every time evaluated in one call each, with a two-keyframe slerp's arithmetic per segment,
    so each plan gets the numbers it would get alone at a fraction of the cost."""
    from scipy.spatial.transform import Rotation

    start = np.cumsum([0] + [len(f) for f in plans])
    key_t = np.array([fr.t for f in plans for fr in f])
    keys = Rotation.from_matrix(np.stack([fr.R for f in plans for fr in f]))
    key_p = np.stack([np.asarray(fr.p, float) for f in plans for fr in f])
    turns = (keys[:-1].inv() * keys[1:]).as_rotvec() if len(keys) > 1 else np.zeros((0, 3))  # pair (i, i + 1)
    out, segs, fracs, where = [], [], [], []
    for j, (frames, ts) in enumerate(zip(plans, times)):
        ts = np.asarray(ts, float)
        k = np.searchsorted(key_t[start[j]:start[j + 1]], ts, side="right")
        R = np.repeat(frames[-1].R[None], len(ts), axis=0)
        p = np.repeat(np.asarray(frames[-1].p, float)[None], len(ts), axis=0)
        at = (k < len(frames)) & (k > 0)  # between two of this plan's keyframes
        seg = start[j] + k[at] - 1
        s = (ts[at] - key_t[seg]) / (key_t[seg + 1] - key_t[seg])
        p[at] = key_p[seg] + s[:, None] * (key_p[seg + 1] - key_p[seg])
        out.append((R, p))
        segs.append(seg)
        fracs.append(s)
        where.append(at)
    seg, s = np.concatenate(segs), np.concatenate(fracs)
    if len(seg):
        Rs = (keys[seg] * Rotation.from_rotvec(turns[seg] * s[:, None])).as_matrix()
        split = np.cumsum([len(g) for g in segs])[:-1]
        for (R, _), at, part in zip(out, where, np.split(Rs, split)):
            R[at] = part
    return out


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
