"""The paper's scoop trajectory: seed path, motion plane, piecewise parabola, waypoints, pitch.

Pipeline (Sec. "Scoop Trajectory Analysis" and "Generation of Initial Trajectories"):

1. seed path along a compass direction d*: top_d* -> ... -> bottom_d* -> floor centre ->
   bottom_opp -> ... -> top_opp (the paper's topN -> centre -> topS for d* = N), from the
   ring-compass skeleton;
2. motion plane (e1, e2, n) by SVD of the seed points about their mean p_bar: e1 the first
   principal axis, oriented from top_d* to top_opp; e2 the second, oriented up; n = e1 x e2;
3. the three anchors (top_d*, centre, top_opp) in (u, v), the parabola v = A u^2 + B u + C
   through them, its vertex form (k, a, b) (the paper's eq. for k, a, b);
4. the piecewise parabola v(u; k1, k2, a1, b1) = (k1+k2)/2 (u-a1)^2 + (k1-k2)/2 (u-a1)|u-a1| + b1,
   i.e. k1 on the exit side (u > a1, towards top_opp) and k2 on the entry side, C1 at a1;
5. x(u) = p_bar + u e1 + v(u) e2, trimmed to the anchors, resampled into n waypoints equally
   spaced in arc length (closed-form parabola arc length, inverted by Newton);
6. tilt per segment, pitch = m(tilt; roll bucket) by a piecewise-linear band mapping;
7. roll bucket = nearest of {20, ..., 120} deg to clamp(angle_initial + delta_angle, 20, 120).

theta = (k1, k2, a1, b1, dangle_deg): k1, k2 in 1/m, a1, b1 in m (motion-plane coordinates),
dangle in degrees (the paper's unit for roll).
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.optimize import newton

from ..hand_models.actuation import ROLL_MAX_DEG, ROLL_MIN_DEG, roll_bucket
from ..hand_models.cone import ideal_cone
from ..hand_models.mount import TOOL_TILT_DEG
from ..io import atomic_write_text
from ..scene import TrajectorySpec
from .perception import RingCompassSkeleton

__all__ = [
    "DELTA_B_M",
    "DELTA_ANGLE_MAX_DEG",
    "K1_FACTORS",
    "K2_FACTORS",
    "THETA_NAMES",
    "PITCH_BAND_TILT_DEG",
    "PITCH_BAND_PITCH_DEG",
    "SeedPath",
    "seed_path",
    "MotionPlane",
    "fit_motion_plane",
    "fit_parabola",
    "vertex_form",
    "standard_form",
    "piecewise_parabola",
    "piecewise_parabola_slope",
    "arc_length_from_vertex",
    "ScoopSeed",
    "fit_seed",
    "ParameterBounds",
    "parameter_bounds",
    "equal_arc_u",
    "tilt_deg",
    "pitch_offset_deg",
    "pitch_band_deg",
    "ScoopTrajectory",
    "build_trajectory",
    "DEFAULT_SPEED",
    "container_seed",
    "trajectory_of",
    "trajectory_spec",
    "seed_trajectory",
]

# The paper's data-driven bounds (eqs. k1_bound .. angle_bound).
K1_FACTORS = (2.0, 20.0)  # k1 in sign(k) (2|k|, 20|k|]
K2_FACTORS = (0.8, 1.2)  # k2 in sign(k) (0.8|k|, 1.2|k|]
DELTA_B_M = 0.01  # b1 in (b, b + 0.01]
DELTA_ANGLE_MAX_DEG = 40.0  # dangle in [-40, 40]
THETA_NAMES = ("k1", "k2", "a1", "b1", "dangle_deg")

# ASSUMPTION (the paper gives no table): the band mapping m(tilt; angle). Pitch follows the
# motion's tilt with a dead band around horizontal travel (|tilt| <= 10 deg: pitch 0, the sheet's
# lip scrapes the floor flat), half-gain up to 45 deg, and saturates at +-45 deg; each roll
# bucket adds pitch_offset_deg (below). Tilt: the motion's angle above horizontal, degrees.
PITCH_BAND_TILT_DEG = (-90.0, -45.0, -10.0, 10.0, 45.0, 90.0)
PITCH_BAND_PITCH_DEG = (-45.0, -30.0, 0.0, 0.0, 30.0, 45.0)

# The paper's m(tilt; angle) is the pitch of the *end-effector*, and the hand is "mounted at a
# 45 deg angle relative to the manipulator" (hand_models.TOOL_TILT_DEG). A trajectory's pitch_rad
# is the *hand's* pitch (xsim.scoop.rollout's pose definition, p < 0 tips the opening forward): at zero
# end-effector pitch the mount holds the opening tipped 45 deg towards the travel. Measured on
# MuJoCo, bowl-medium, 10 balls, the seed trajectory: 0/10 scooped without the mount's tilt,
# 7/10 with it (xsim.scoop.pose.flange_pose then gives back exactly the band's pitch at the flange).
MOUNT_PITCH_DEG = -TOOL_TILT_DEG


# --- seed path and plane ----------------------------------------------------------------------
@dataclass(frozen=True)
class SeedPath:
    """The piecewise-linear seed through the skeleton along ``direction`` and its opposite."""

    direction: str
    opposite: str
    points: np.ndarray  # (m, 3), top_d -> centre -> top_opp
    anchors: np.ndarray  # (3, 3): top_d, centre, top_opp


def seed_path(skeleton: RingCompassSkeleton, direction: str = "N") -> SeedPath:
    """Seed path: the profile of ``direction`` top -> bottom, the floor centre, the opposite's
    profile bottom -> top. Anchors: its two tops and the centre."""
    opp = skeleton.opposite(direction)
    down = skeleton.profile(direction)[::-1]
    up = skeleton.profile(opp)
    points = np.concatenate([down, skeleton.centre[None], up])
    return SeedPath(direction, opp, points, np.stack([down[0], skeleton.centre, up[-1]]))


@dataclass(frozen=True)
class MotionPlane:
    """Right-handed frame (e1, e2, normal) at ``origin`` (p_bar), world coordinates."""

    origin: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    normal: np.ndarray

    def to_uv(self, points: np.ndarray) -> np.ndarray:
        """(k, 2) local coordinates of world points (k, 3) projected onto the plane."""
        rel = np.asarray(points, dtype=float) - self.origin
        return np.stack([rel @ self.e1, rel @ self.e2], -1)

    def to_world(self, u, v) -> np.ndarray:
        """x(u) = p_bar + u e1 + v e2, shape (k, 3)."""
        u, v = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float))
        return self.origin + u[..., None] * self.e1 + v[..., None] * self.e2

    def to_dict(self) -> dict:
        return {k: getattr(self, k).tolist() for k in ("origin", "e1", "e2", "normal")}


def fit_motion_plane(points: np.ndarray, start: np.ndarray, end: np.ndarray) -> MotionPlane:
    """SVD (PCA) plane of ``points``: e1 from ``start`` towards ``end``, e2 up, n = e1 x e2."""
    points = np.asarray(points, dtype=float)
    origin = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - origin, full_matrices=False)
    e1, e2 = vt[0], vt[1]
    if e1 @ (np.asarray(end) - np.asarray(start)) < 0:
        e1 = -e1
    if e2[2] < 0:
        e2 = -e2
    return MotionPlane(origin, e1, e2, np.cross(e1, e2))


# --- parabolas --------------------------------------------------------------------------------
def fit_parabola(u: np.ndarray, v: np.ndarray) -> tuple[float, float, float]:
    """(A, B, C) of v = A u^2 + B u + C, least squares (exact through three points)."""
    a, b, c = np.polyfit(np.asarray(u, float), np.asarray(v, float), 2)
    return float(a), float(b), float(c)


def vertex_form(A: float, B: float, C: float) -> tuple[float, float, float]:
    """(k, a, b) with v = k (u - a)^2 + b: k = A, a = -B / 2A, b = C - A a^2."""
    if A == 0:
        raise ValueError("vertex form of a straight line (A = 0) does not exist")
    a = -B / (2.0 * A)
    return float(A), float(a), float(C - A * a * a)


def standard_form(k: float, a: float, b: float) -> tuple[float, float, float]:
    """(A, B, C) of k (u - a)^2 + b."""
    return float(k), float(-2.0 * k * a), float(k * a * a + b)


def piecewise_parabola(u, k1: float, k2: float, a1: float, b1: float) -> np.ndarray:
    """The paper's v(u; k1, k2, a1, b1): k1 for u > a1, k2 for u < a1, C1 at the vertex a1."""
    w = np.asarray(u, dtype=float) - a1
    return 0.5 * (k1 + k2) * w * w + 0.5 * (k1 - k2) * w * np.abs(w) + b1


def piecewise_parabola_slope(u, k1: float, k2: float, a1: float, b1: float) -> np.ndarray:
    """dv/du of ``piecewise_parabola``."""
    w = np.asarray(u, dtype=float) - a1
    return (k1 + k2) * w + (k1 - k2) * np.abs(w)


def _branch_k(w: np.ndarray, k1: float, k2: float) -> np.ndarray:
    return np.where(w >= 0, k1, k2)


def _arc(w: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Signed arc length from the vertex of v = c w^2 to w (closed form; c -> 0 gives w)."""
    t = 2.0 * c * w
    small = np.abs(c) < 1e-12
    c_safe = np.where(small, 1.0, c)
    exact = 0.5 * w * np.sqrt(1.0 + t * t) + np.arcsinh(t) / (4.0 * c_safe)
    return np.where(small, w, exact)


def arc_length_from_vertex(u, k1: float, k2: float, a1: float) -> np.ndarray:
    """Signed arc length (m) along the piecewise parabola from its vertex a1 to u."""
    w = np.asarray(u, dtype=float) - a1
    return _arc(w, _branch_k(w, k1, k2))


def equal_arc_u(u_start: float, u_end: float, k1: float, k2: float, a1: float, n: int) -> np.ndarray:
    """(n,) parameters u from u_start to u_end, equally spaced in arc length of the curve."""
    if n < 2:
        raise ValueError(f"need at least 2 waypoints, got {n}")
    s0, s1 = (float(s) for s in arc_length_from_vertex([u_start, u_end], k1, k2, a1))
    target = np.linspace(s0, s1, n)
    dense_u = np.linspace(u_start, u_end, 4097)
    dense_s = arc_length_from_vertex(dense_u, k1, k2, a1)
    w0 = np.interp(target, dense_s, dense_u) - a1
    c = np.where(target >= 0, k1, k2)
    w = newton(
        lambda w: _arc(w, c) - target, w0, fprime=lambda w: np.sqrt(1.0 + (2.0 * c * w) ** 2), tol=1e-15, maxiter=50
    )
    u = a1 + np.asarray(w)
    u[0], u[-1] = u_start, u_end
    return u


# --- the seed ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScoopSeed:
    """The single-parabola seed (k, a, b) in its motion plane, with the anchors' (u, v)."""

    path: SeedPath
    plane: MotionPlane
    k: float
    a: float
    b: float
    anchors_uv: np.ndarray  # (3, 2): top_d, centre, top_opp

    @property
    def u_start(self) -> float:
        return float(self.anchors_uv[0, 0])

    @property
    def v_start(self) -> float:
        return float(self.anchors_uv[0, 1])

    @property
    def u_end(self) -> float:
        return float(self.anchors_uv[2, 0])

    @property
    def v_end(self) -> float:
        return float(self.anchors_uv[2, 1])

    def theta(self, dangle_deg: float = 0.0) -> np.ndarray:
        """theta of the seed curve itself: (k, k, a, b, dangle). Note k1 = k and b1 = b sit just
        outside the paper's (open-ended) bounds for k1 and b1."""
        return np.array([self.k, self.k, self.a, self.b, float(dangle_deg)])


def fit_seed(skeleton: RingCompassSkeleton, direction: str = "N") -> ScoopSeed:
    """Seed path along ``direction``, its SVD motion plane and the anchor parabola (k, a, b)."""
    path = seed_path(skeleton, direction)
    plane = fit_motion_plane(path.points, path.anchors[0], path.anchors[2])
    uv = plane.to_uv(path.anchors)
    k, a, b = vertex_form(*fit_parabola(uv[:, 0], uv[:, 1]))
    return ScoopSeed(path, plane, k, a, b, uv)


# --- bounds -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class ParameterBounds:
    """Box bounds on theta = (k1, k2, a1, b1, dangle_deg), with open/closed ends as the paper."""

    lower: np.ndarray
    upper: np.ndarray
    lower_open: np.ndarray  # bool (5,)
    upper_open: np.ndarray  # bool (5,)
    names: tuple[str, ...] = THETA_NAMES

    def contains(self, theta) -> bool:
        t = np.asarray(theta, dtype=float)
        above = np.where(self.lower_open, t > self.lower, t >= self.lower)
        below = np.where(self.upper_open, t < self.upper, t <= self.upper)
        return bool(np.all(above & below))

    def to_dict(self) -> dict:
        return {
            n: {"lower": float(lo), "upper": float(hi), "lower_open": bool(lo_o), "upper_open": bool(hi_o)}
            for n, lo, hi, lo_o, hi_o in zip(self.names, self.lower, self.upper, self.lower_open, self.upper_open)
        }


def _signed_interval(k: float, lo_factor: float, hi_factor: float) -> tuple[float, float, bool, bool]:
    """sign(k) * (lo|k|, hi|k|] as (lower, upper, lower_open, upper_open)."""
    m = abs(k)
    if k > 0:
        return lo_factor * m, hi_factor * m, True, False
    return -hi_factor * m, -lo_factor * m, False, True


def parameter_bounds(seed: ScoopSeed, n_waypoints: int = 21) -> ParameterBounds:
    """The paper's data-driven bounds around the seed (k, a, b).

    a_lo, a_hi: u of the seed trajectory's waypoints just before and just after its centre
    waypoint (the waypoint nearest the centre anchor), with ``n_waypoints`` waypoints.
    """
    if seed.k == 0:
        raise ValueError("seed parabola is flat (k = 0): the paper's bounds are empty")
    k1 = _signed_interval(seed.k, *K1_FACTORS)
    k2 = _signed_interval(seed.k, *K2_FACTORS)
    u = equal_arc_u(seed.u_start, seed.u_end, seed.k, seed.k, seed.a, n_waypoints)
    centre = int(np.argmin(np.abs(u - seed.anchors_uv[1, 0])))
    a_lo, a_hi = u[max(centre - 1, 0)], u[min(centre + 1, len(u) - 1)]
    lower = np.array([k1[0], k2[0], a_lo, seed.b, -DELTA_ANGLE_MAX_DEG])
    upper = np.array([k1[1], k2[1], a_hi, seed.b + DELTA_B_M, DELTA_ANGLE_MAX_DEG])
    lower_open = np.array([k1[2], k2[2], False, True, False])
    upper_open = np.array([k1[3], k2[3], False, False, False])
    return ParameterBounds(lower, upper, lower_open, upper_open)


# --- orientation ------------------------------------------------------------------------------
def tilt_deg(waypoints: np.ndarray, plane: MotionPlane) -> np.ndarray:
    """(n-1,) tilt of each segment: its angle above horizontal (deg), travel along e1 positive."""
    seg = np.diff(np.asarray(waypoints, dtype=float), axis=0)
    ahead = plane.e1 - plane.e1[2] * np.array([0.0, 0.0, 1.0])
    ahead /= np.linalg.norm(ahead)
    return np.rad2deg(np.arctan2(seg[:, 2], seg @ ahead))


def pitch_offset_deg(roll_bucket_deg: float) -> float:
    """ASSUMPTION: the pitch that keeps the cone's generator at the 20-deg bucket's angle to the
    ground: half-angle(20 deg) - half-angle(bucket), from the developable-cone model."""
    ref = ideal_cone(np.deg2rad(ROLL_MIN_DEG)).half_angle
    return float(np.rad2deg(ref - ideal_cone(np.deg2rad(roll_bucket_deg)).half_angle))


def pitch_band_deg(tilt, roll_bucket_deg: float) -> np.ndarray:
    """m(tilt; angle): the (assumed) piecewise-linear band mapping, degrees -> degrees."""
    if not ROLL_MIN_DEG <= roll_bucket_deg <= ROLL_MAX_DEG:
        raise ValueError(f"roll bucket {roll_bucket_deg:g} deg: allowed {ROLL_MIN_DEG:g} to {ROLL_MAX_DEG:g}")
    base = np.interp(np.asarray(tilt, dtype=float), PITCH_BAND_TILT_DEG, PITCH_BAND_PITCH_DEG)
    return base + pitch_offset_deg(roll_bucket_deg)


# --- the trajectory ---------------------------------------------------------------------------
@dataclass(frozen=True)
class ScoopTrajectory:
    """Waypoints (world, m), pitch per waypoint (rad, about the plane normal), roll bucket (deg)."""

    waypoints: np.ndarray  # (n, 3)
    u: np.ndarray  # (n,) motion-plane parameter of each waypoint
    pitch_rad: np.ndarray  # (n,)
    tilt_deg: np.ndarray  # (n-1,) per segment
    roll_bucket_deg: float
    theta: np.ndarray  # (5,) k1, k2, a1, b1, dangle_deg
    angle_initial_deg: float
    direction: str
    plane: MotionPlane = field(repr=False)

    def to_dict(self) -> dict:
        return {
            "units": {"waypoints": "m", "pitch": "rad", "roll_bucket": "deg", "k": "1/m", "a1": "m", "b1": "m"},
            "frame": "world: z up, table at z = 0, N = +y, E = +x",
            "direction": self.direction,
            "roll_bucket_deg": self.roll_bucket_deg,
            "angle_initial_deg": self.angle_initial_deg,
            "theta": dict(zip(THETA_NAMES, map(float, self.theta))),
            "motion_plane": self.plane.to_dict(),
            "pitch_axis": "motion-plane normal (right-handed about it); the hand's pitch: the end-effector's "
                          "band pitch plus the 45-deg mount (MOUNT_PITCH_DEG)",
            "waypoints": self.waypoints.tolist(),
            "pitch_rad": self.pitch_rad.tolist(),
        }

    def to_json(self, path: str | Path) -> Path:
        return atomic_write_text(path, json.dumps(self.to_dict(), indent=2) + "\n")

    def to_csv(self, path: str | Path) -> Path:
        """One row per waypoint: index, x_m, y_m, z_m, pitch_rad, roll_bucket_deg."""
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(["index", "x_m", "y_m", "z_m", "pitch_rad", "roll_bucket_deg"])
        for i, (p, pitch) in enumerate(zip(self.waypoints, self.pitch_rad)):
            writer.writerow([i, *(f"{c:.9g}" for c in p), f"{pitch:.9g}", f"{self.roll_bucket_deg:g}"])
        return atomic_write_text(path, buf.getvalue())


def _trim(seed: ScoopSeed, k1: float, k2: float, a1: float, b1: float, trim: str) -> tuple[float, float]:
    if trim == "u":
        return seed.u_start, seed.u_end
    if trim == "height":
        rise_in, rise_out = (seed.v_start - b1) / k2, (seed.v_end - b1) / k1
        if rise_in <= 0 or rise_out <= 0:
            raise ValueError(f"curve with vertex height b1={b1:g} m never reaches the anchors' heights")
        return a1 - float(np.sqrt(rise_in)), a1 + float(np.sqrt(rise_out))
    raise ValueError(f"trim {trim!r}: allowed 'u', 'height'")


def build_trajectory(
    seed: ScoopSeed,
    theta=None,
    angle_initial_deg: float = 60.0,
    n_waypoints: int = 21,
    trim: str = "u",
) -> ScoopTrajectory:
    """The scoop trajectory of theta = (k1, k2, a1, b1, dangle_deg) (None: the seed itself).

    trim "u" (default): the curve runs from the start anchor's u to the end anchor's u; with the
    seed theta it starts and ends on the anchors. trim "height": from where it reaches the start
    anchor's height to where it reaches the end anchor's (the paper's "constraining the z").
    """
    theta = seed.theta() if theta is None else np.asarray(theta, dtype=float)
    if theta.shape != (5,):
        raise ValueError(f"theta must hold 5 values {THETA_NAMES}, got shape {theta.shape}")
    k1, k2, a1, b1, dangle = (float(t) for t in theta)
    u0, u1 = _trim(seed, k1, k2, a1, b1, trim)
    u = equal_arc_u(u0, u1, k1, k2, a1, n_waypoints)
    waypoints = seed.plane.to_world(u, piecewise_parabola(u, k1, k2, a1, b1))
    tilts = tilt_deg(waypoints, seed.plane)
    bucket = roll_bucket(angle_initial_deg, dangle)
    per_waypoint_tilt = np.append(tilts, tilts[-1])  # a waypoint takes the tilt of the segment leaving it
    pitch = np.deg2rad(pitch_band_deg(per_waypoint_tilt, bucket) + MOUNT_PITCH_DEG)
    return ScoopTrajectory(
        waypoints=waypoints, u=u, pitch_rad=pitch, tilt_deg=tilts, roll_bucket_deg=float(bucket),
        theta=theta.copy(), angle_initial_deg=float(angle_initial_deg), direction=seed.path.direction,
        plane=seed.plane,
    )


# --- a container's trajectory: perception -> seed -> trajectory -> the scene's TrajectorySpec ----
# ASSUMPTION (the paper gives no speed): 0.1 m/s along the path.
DEFAULT_SPEED = 0.10


@lru_cache(maxsize=32)
def container_seed(container: str, direction: str = "N") -> tuple[ScoopSeed, float]:
    """(ScoopSeed, angle_initial_deg) of a container: perception and the seed fit once per process."""
    from ..containers import angle_initial_deg, get_container
    from .perception import perceive_container

    c = get_container(container)
    return fit_seed(perceive_container(c), direction), angle_initial_deg(c)


def trajectory_of(container: str, theta=None, direction: str = "N", n_waypoints: int = 21) -> "ScoopTrajectory":
    """The paper's trajectory for ``theta`` (None: the seed itself) in ``container``."""
    seed, angle0 = container_seed(container, direction)
    return build_trajectory(seed, theta, angle0, n_waypoints)


def trajectory_spec(traj: "ScoopTrajectory", speed: float | None = None) -> TrajectorySpec:
    """The scene's ``TrajectorySpec`` of ``traj`` at ``speed`` (m/s; None: ``DEFAULT_SPEED``)."""
    return TrajectorySpec(
        waypoints=[tuple(map(float, p)) for p in traj.waypoints],
        pitch_rad=[float(p) for p in traj.pitch_rad],
        speed=DEFAULT_SPEED if speed is None else float(speed),
        params=[float(v) for v in traj.theta],
    )


def seed_trajectory(container: str, theta=None, direction: str = "N", n_waypoints: int = 21,
                    speed: float | None = None) -> tuple["ScoopTrajectory", TrajectorySpec]:
    """Perception -> seed -> the paper's trajectory for ``theta`` (None: the seed itself), and its
    ``TrajectorySpec``: (ScoopTrajectory, TrajectorySpec)."""
    traj = trajectory_of(container, theta, direction, n_waypoints)
    return traj, trajectory_spec(traj, speed)
