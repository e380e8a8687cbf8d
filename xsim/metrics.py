"""Shape metrics of a rolled sheet: cone fit, rim circle, Chamfer distance. SI units, radians.

* Right circular cone fit: nonlinear least squares (scipy) over apex (3), axis (2 angles) and
  half-angle, minimising the distance of each vertex to the cone surface.
* Rim circle: plane by SVD, then a least-squares circle in that plane, on the unique rim points
  (the overlap holds part of the rim twice; a centroid would be biased toward the seam).
* Symmetric Chamfer distance between two point sets (scipy KD-tree): the mean of both directed
  mean nearest-neighbour distances.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from .hand_models import Hand

__all__ = ["ConeFit", "fit_cone", "RimFit", "fit_rim", "fit_sheet_cone", "cone_aligned", "chamfer", "unique_rim", "ShapeMetrics", "shape_metrics",
           "vertex_strain"]


@dataclass(frozen=True)
class ConeFit:
    apex: np.ndarray
    axis: np.ndarray  # unit, from the apex toward the opening
    half_angle: float
    rms: float  # m


def _axis_from_angles(theta: float, phi: float) -> np.ndarray:
    return np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])


def fit_cone(points: np.ndarray, apex0: np.ndarray | None = None, axis0: np.ndarray | None = None) -> ConeFit:
    """Least-squares right circular cone through ``points`` (N, 3)."""
    pts = np.asarray(points, float)
    centroid = pts.mean(axis=0)
    if axis0 is None:
        # The axis of a cone-like point cloud is its direction of least spread.
        _, _, vt = np.linalg.svd(pts - centroid, full_matrices=False)
        axis0 = vt[2]
    axis0 = np.asarray(axis0, float) / np.linalg.norm(axis0)
    if apex0 is None:
        apex0 = centroid - axis0 * np.ptp((pts - centroid) @ axis0)
    apex0 = np.asarray(apex0, float)
    if (centroid - apex0) @ axis0 < 0:
        axis0 = -axis0
    # Work in a frame where the initial axis is +z, so the angle parametrisation is regular.
    helper = np.array([1.0, 0, 0]) if abs(axis0[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = np.cross(axis0, helper)
    e1 /= np.linalg.norm(e1)
    B = np.stack([e1, np.cross(axis0, e1), axis0], axis=1)
    local = (pts - apex0) @ B
    scale = np.linalg.norm(local, axis=1).max()
    local = local / scale
    h = local[:, 2]
    r = np.linalg.norm(local[:, :2], axis=1)
    alpha0 = float(np.arctan2(np.median(r), max(np.median(h), 1e-9)))

    def residual(q):
        a = q[:3]
        ax = _axis_from_angles(q[3], q[4])
        v = local - a
        hh = v @ ax
        rr = np.linalg.norm(v - np.outer(hh, ax), axis=1)
        return rr * np.cos(q[5]) - hh * np.sin(q[5])

    sol = least_squares(residual, np.array([0, 0, 0, 0, 0, alpha0]), method="lm", x_scale="jac")
    q = sol.x
    axis = B @ _axis_from_angles(q[3], q[4])
    apex = apex0 + B @ (q[:3] * scale)
    half = float(q[5])
    if half < 0:  # the same cone with the axis flipped
        half, axis = -half, -axis
    if half > np.pi / 2:
        half, axis = np.pi - half, -axis
    rms = float(np.sqrt(np.mean(sol.fun**2)) * scale)
    return ConeFit(apex=apex, axis=axis / np.linalg.norm(axis), half_angle=half, rms=rms)


@dataclass(frozen=True)
class RimFit:
    centre: np.ndarray
    normal: np.ndarray
    radius: float
    out_of_round: float  # max minus min distance of rim points from the centre, m


def fit_rim(points: np.ndarray) -> RimFit:
    pts = np.asarray(points, float)
    c0 = pts.mean(axis=0)
    _, _, vt = np.linalg.svd(pts - c0, full_matrices=False)
    e1, e2, n = vt
    uv = np.stack([(pts - c0) @ e1, (pts - c0) @ e2], axis=1)

    def residual(q):
        return np.linalg.norm(uv - q[:2], axis=1) - q[2]

    q0 = np.array([0.0, 0.0, np.linalg.norm(uv, axis=1).mean()])
    q = least_squares(residual, q0, method="lm").x
    radii = np.linalg.norm(uv - q[:2], axis=1)
    centre = c0 + q[0] * e1 + q[1] * e2
    return RimFit(centre=centre, normal=n, radius=float(abs(q[2])), out_of_round=float(np.ptp(radii)))


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric Chamfer distance (m): mean of the two directed mean nearest distances."""
    da, _ = cKDTree(b).query(a)
    db, _ = cKDTree(a).query(b)
    return float(0.5 * (da.mean() + db.mean()))


def unique_rim(hand: Hand) -> np.ndarray:
    """Rim vertices counted once: polar angles in [0, 2 pi - realised overlap)."""
    rim = hand.mesh.rim
    limit = 2 * np.pi - hand.schedule.realised_roll_rad - 1e-9
    return rim[hand.mesh.psi[rim] < limit]


@dataclass(frozen=True)
class ShapeMetrics:
    half_angle_deg: float
    rim_diameter_mm: float
    depth_mm: float
    out_of_round_mm: float
    apex_offset_mm: float
    cone_rms_mm: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def fit_sheet_cone(hand: Hand, x: np.ndarray, rim: RimFit | None = None) -> ConeFit:
    """Cone fit of a sheet: every vertex but the apex (whose neighbourhood is not a smooth
    cone), seeded with the apex vertex and the axis from the apex to the rim circle's centre."""
    x = np.asarray(x, float)
    rim = rim or fit_rim(x[unique_rim(hand)])
    apex = x[hand.mesh.apex]
    axis0 = rim.centre - apex
    if np.linalg.norm(axis0) < 1e-9:  # a flat sheet: its normal
        axis0 = rim.normal
    body = np.arange(len(x)) != hand.mesh.apex
    return fit_cone(x[body], apex0=apex, axis0=axis0)


def cone_aligned(hand: Hand, x: np.ndarray) -> tuple[np.ndarray, float]:
    """The sheet moved rigidly into its own fitted cone's frame, and the axis tilt (degrees).

    Frame: apex at the origin, the fitted axis along +z, the seam (the rim vertex at psi = 0)
    at azimuth 0. A sheet held only by its apex may hang tilted or turned about the apex; in
    this frame two sheets are compared by shape alone. The tilt is the angle between the fitted
    axis and the frame's own +z (the hand axis when ``x`` is in the hand frame).
    """
    x = np.asarray(x, float)
    fit = fit_sheet_cone(hand, x)
    z = fit.axis
    seam = x[hand.mesh.vertex_at(hand.mesh.n_rings, 0)] - fit.apex
    e1 = seam - (seam @ z) * z
    e1 /= np.linalg.norm(e1)
    R = np.stack([e1, np.cross(z, e1), z])  # rows: the new axes
    tilt = float(np.rad2deg(np.arccos(np.clip(z[2], -1.0, 1.0))))
    return (x - fit.apex) @ R.T, tilt


def shape_metrics(hand: Hand, x: np.ndarray) -> ShapeMetrics:
    """Cone and rim metrics of sheet positions ``x`` (any frame), in degrees and millimetres."""
    x = np.asarray(x, float)
    rim = fit_rim(x[unique_rim(hand)])
    cone = fit_sheet_cone(hand, x, rim)
    apex = x[hand.mesh.apex]
    depth = abs((rim.centre - apex) @ rim.normal)
    offset_vec = apex - rim.centre
    offset = np.linalg.norm(offset_vec - (offset_vec @ rim.normal) * rim.normal)
    return ShapeMetrics(
        half_angle_deg=float(np.rad2deg(cone.half_angle)),
        rim_diameter_mm=2e3 * rim.radius,
        depth_mm=1e3 * depth,
        out_of_round_mm=1e3 * rim.out_of_round,
        apex_offset_mm=1e3 * float(offset),
        cone_rms_mm=1e3 * cone.rms,
    )


def vertex_strain(hand: Hand, x: np.ndarray) -> np.ndarray:
    """(N,) mean engineering strain (length / rest length - 1) of the edges at each vertex of the
    sheet at ``x``; negative where the sheet is compressed."""
    p = hand.params
    e = np.linalg.norm(x[p.edges[:, 1]] - x[p.edges[:, 0]], axis=1) / p.rest_length - 1
    total, count = np.zeros(len(x)), np.zeros(len(x))
    for side in (0, 1):
        np.add.at(total, p.edges[:, side], e)
        np.add.at(count, p.edges[:, side], 1)
    return total / np.maximum(count, 1)
