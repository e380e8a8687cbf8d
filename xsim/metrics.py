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
import trimesh

from .hand_models import Hand

__all__ = ["ConeFit", "fit_cone", "RimFit", "fit_rim", "fit_sheet_cone", "cone_aligned", "chamfer", "unique_rim", "ShapeMetrics", "shape_metrics", "SheetCrossings",
           "SpoonCrossings", "vertex_strain"]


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


# --- particles through the sheet ------------------------------------------------------------------
def _segment_hits(p0: np.ndarray, p1: np.ndarray, tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the segments p0 -> p1 (K, 3) cross the triangles ``tri`` (F, 3, 3), either face
    (Moller-Trumbore): the (K, F) hit mask and the (K, F) fraction t along each segment."""
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]  # (F, 3)
    d = (p1 - p0)[:, None, :]  # (K, 1, 3)
    pvec = np.cross(d, e2[None])  # (K, F, 3)
    det = np.einsum("fi,kfi->kf", e1, pvec)
    ok = np.abs(det) > 1e-18
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p0[:, None, :] - tri[None, :, 0]
    u = np.einsum("kfi,kfi->kf", s, pvec) * inv
    q = np.cross(s, e1[None])
    v = np.einsum("kfi,kfi->kf", np.broadcast_to(d, q.shape), q) * inv
    t = np.einsum("fi,kfi->kf", e2, q) * inv
    return ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t >= 0) & (t <= 1), t


def _distance_to_segments(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) distance of each point to the nearest of the segments a -> b (E, 3)."""
    ab = b - a
    w = points[:, None, :] - a[None]
    s = np.clip(np.einsum("pei,ei->pe", w, ab) / np.maximum(np.einsum("ei,ei->e", ab, ab), 1e-300), 0.0, 1.0)
    return np.linalg.norm(w - s[..., None] * ab[None], axis=2).min(axis=1)


class _Crossings:
    """The state machine ``SheetCrossings`` and ``SpoonCrossings`` share: per particle the last
    decisive side (+1 inside, -1 outside, 0 none: rim zone or not yet), the position at its last
    sample that was not undecided (the anchor of the swept test) and ``through``, the particles
    that crossed at some sample so far. A subclass reads the surface: ``_sample`` gives each
    particle's signed distance, whether it is in the rim zone and whether it lies over the
    surface; ``_swept`` tells which chords from an anchor to a decisive sample cross the surface
    away from its rim; ``_usable`` whether a sample's surface can be read at all."""

    def __init__(self, particle_radius: float):
        self.radius = float(particle_radius)
        self.margin = 0.5 * self.radius
        self.side: np.ndarray | None = None  # +1 inside, -1 outside, 0 none (rim zone or not yet)
        self.anchor: np.ndarray | None = None  # position at the last sample that was not undecided
        self.through: np.ndarray | None = None
        self.samples = 0

    def _usable(self, surface) -> bool:
        return True

    def _sample(self, surface, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(signed distance s, in the rim zone, over the surface), each (P,), of ``points``."""
        raise NotImplementedError

    def _swept(self, surface, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(K,) whether each chord a -> b (K, 3) crosses the surface farther than 2 r from the rim."""
        raise NotImplementedError

    def _confirm(self, surface, points: np.ndarray, side: np.ndarray) -> np.ndarray:
        """(K,) the side (+1, -1; 0: on the surface) of ``points`` whose reading flipped, read
        exactly; ``side`` is the reading. A surface read exactly already returns it."""
        return side

    def update(self, surface, points: np.ndarray) -> np.ndarray:
        """Take one sample (hand frame); returns ``through``. Non-finite particles (and the whole
        sample where the surface cannot be read) are skipped: their state stays as it was."""
        points = np.asarray(points, float)
        n = len(points)
        if self.through is None:
            self.side, self.through = np.zeros(n, np.int8), np.zeros(n, bool)
            self.anchor = np.full((n, 3), np.nan)
        if n == 0 or not self._usable(surface):
            return self.through
        ok = np.isfinite(points).all(axis=1)
        p = np.where(ok[:, None], points, 0.0)
        s, rim_zone, over = self._sample(surface, p)
        decisive = ok & ~rim_zone & over & (np.abs(s) > self.margin)
        now = np.where(decisive, np.sign(s), 0).astype(np.int8)
        known = decisive | (ok & rim_zone)
        flipped = decisive & (self.side != 0) & (now != self.side)
        if flipped.any():  # a flip is confirmed by the exact reading, which then stands
            idx = np.flatnonzero(flipped)
            exact = self._confirm(surface, p[idx], now[idx]).astype(np.int8)
            now[idx] = np.where(exact == 0, self.side[idx], exact)
            flipped[idx] = now[idx] != self.side[idx]
        swept = decisive & (self.side == 0) & np.isfinite(self.anchor).all(axis=1)
        if swept.any():
            idx = np.flatnonzero(swept)
            swept[idx] = self._swept(surface, self.anchor[idx], p[idx])
        self.through |= flipped | swept
        self.side = np.where(decisive, now, np.where(known, 0, self.side)).astype(np.int8)
        self.anchor = np.where(known[:, None], p, self.anchor)
        self.samples += 1
        return self.through


class SheetCrossings(_Crossings):
    """Which particles passed through the sheet rather than over its rim, sampled over a run.

    Call ``update(sheet, points)`` at every sample (hand frame: the sheet's vertices in mesh
    order, the particle centres); ``through`` is the (P,) mask of particles that crossed the
    sheet at some sample so far (once through, always through: a particle that tunnels and
    comes back is an engine failure all the same).

    The rule, per sample, in the hand frame (so the hand's own motion cancels), r the particle
    radius:

    * the **side** of a particle is read at its nearest sheet vertex v (of coincident ones, the
      lowest-numbered: ``nearest_vertex``): the signed distance
      s = (p - x_v) . n_v, with n_v the area-weighted vertex normal oriented into the cone
      (the flat sheet's +z, which rolling keeps on the side the opening faces). The two
      layers of the rolled overlap are separate vertices of one consistently oriented surface,
      so both layers tell the same side;
    * the **rim zone**: the particle is nearer the sheet's free edge (the rim polyline and a
      notch's edges; the slit edges of the overlap do not count) than its distance to the sheet
      plus r, i.e. its nearest sheet point is on or near that edge (within ~1.7 r of it along
      the sheet when touching it; the distance is |s| over the sheet, the exact distance to the
      mesh (``distance``) wherever the particle may be beyond the edge:
      a particle falling past a rim that the media dragged down crosses that rim vertex's
      tangent plane without coming near the sheet), or it is above the rim plane (the higher
      of the ideal cone's depth and the median
      height of the rim vertices: a ball that hits the sheet hard drags the rim down with it
      for a moment). A particle in the rim zone may be going over the rim: its side is
      forgotten there. This does not depend on the mesh's resolution;
    * a side is **decisive** out of the rim zone when |s| > r / 2 (a particle pressed into the
      sheet by less than 1.5 r keeps its side) and the particle lies over the sheet near v (its
      offset from v along the tangent plane at most the longest edge at v: off a fold or an
      edge of a badly deformed sheet the tangent plane tells nothing); otherwise the particle is
      undecided and keeps the last decisive side it had;
    * a particle **crosses** when its decisive side flips (inside <-> outside) without a
      sample in the rim zone in between, the flip confirmed by the exact side (the sign of
      (p - c) . n_f, c the mesh's closest point, n_f its face's normal: ``closest``, trimesh's
      rule with its ties settled), which then stands: near the apex, where the vertex normals turn fast, the
      nearest vertex's tangent plane misreads a ball resting on the sheet a radius away; or
      when, its last sample that was not undecided being
      in the rim zone, the straight segment from there to this decisive sample crosses the sheet
      farther than 2 r from the free edge: a particle fast enough to pass from above the opening
      through the sheet between two samples (the swept test). Any crossing counts, not an odd
      number: where the overlap's two layers lie on each other a chord crosses both. The cone's
      inside is convex, so a chord between two places in it does not cross the sheet; a chord
      from near the rim to outside that cuts the sheet within 2 r of the edge may be a particle
      going over the rim between two samples, and is not counted.

    Robust to the moving hand (hand frame), to the double-layered overlap (one oriented
    surface), to a sheet dented by contact (the actual vertices, not a fitted cone) and to a
    particle resting on or pressed into the sheet (the margin). Missed: a particle that passes
    through the sheet within ~2 r of the rim, and one that ends inside the sheet (|s| < r / 2).
    """

    def __init__(self, hand: Hand, particle_radius: float):
        super().__init__(particle_radius)
        mesh = hand.mesh
        self.faces = np.asarray(mesh.faces)
        uniq, count = mesh.edge_counts
        free = uniq[count == 1]
        slit = (np.isclose(mesh.psi, 0.0) | np.isclose(mesh.psi, 2 * np.pi)) & (mesh.ring < mesh.n_rings)
        self.edge = free[~(slit[free[:, 0]] | slit[free[:, 1]])]  # (E, 2): the rim and a notch's edges
        self.edges = uniq
        self.rim = np.flatnonzero(mesh.ring == mesh.n_rings)
        self.depth = hand.cone.depth

    def vertex_normals(self, x: np.ndarray) -> np.ndarray:
        """(N, 3) unit vertex normals of the sheet at ``x``, pointing into the cone."""
        f = self.faces
        fn = np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])  # twice the area, along the normal
        n = np.zeros_like(x)
        for k in range(3):
            np.add.at(n, f[:, k], fn)
        return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)

    def edge_distance(self, sheet: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(P,) distance of ``points`` to the sheet's free edge (rim, notch)."""
        return _distance_to_segments(points, sheet[self.edge[:, 0]], sheet[self.edge[:, 1]])

    @staticmethod
    def nearest_vertex(sheet: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(P,) each point's nearest sheet vertex; of vertices at exactly the same distance (the
        overlap's two layers coincide where their links hold them together) the lowest-numbered,
        so that the reading does not hang on a k-d tree's order (up to 4 such vertices)."""
        k = min(4, len(sheet))
        d, v = cKDTree(sheet).query(points, k=k)
        d, v = d.reshape(len(points), k), v.reshape(len(points), k)
        return np.where(d == d[:, :1], v, np.iinfo(v.dtype).max).min(axis=1)

    def sides(self, sheet: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(signed distance s, in the rim zone, over the sheet), each (P,), of ``points``."""
        v = self.nearest_vertex(sheet, points)
        d = points - sheet[v]
        n = self.vertex_normals(sheet)[v]
        s = np.einsum("ij,ij->i", d, n)
        length = np.linalg.norm(sheet[self.edges[:, 1]] - sheet[self.edges[:, 0]], axis=1)
        longest = np.zeros(len(sheet))
        for k in range(2):
            np.maximum.at(longest, self.edges[:, k], length)
        over = np.linalg.norm(d - s[:, None] * n, axis=1) <= longest[v]
        above = points[:, 2] > max(self.depth, float(np.median(sheet[self.rim, 2])))
        edge = self.edge_distance(sheet, points)
        rim = above | (edge < np.abs(s) + self.radius)
        # |s| is the distance to the sheet over its interior; beyond the free edge the sheet is
        # farther than that (its nearest point is on the edge) and the tangent plane's sign says
        # nothing. The exact distance decides wherever it can: it is at most |p - x_v|.
        check = ~rim & (edge < np.sqrt(s * s + longest[v] ** 2) + self.radius)
        if check.any():
            dist = self.distance(sheet, points[check], bound=np.linalg.norm(d[check], axis=1))
            rim[check] = edge[check] < dist + self.radius
        return s, rim, over

    def distance(self, sheet: np.ndarray, points: np.ndarray, bound: np.ndarray) -> np.ndarray:
        """(P,) the exact distance of ``points`` to the sheet mesh, given ``bound`` (P,), an upper
        bound of it (the distance to a vertex). Only faces whose bounding box reaches within
        ``bound`` of a point can hold its closest point; each such pair goes through
        ``trimesh.triangles.closest_point`` and the nearest counts. (``trimesh.proximity.closest_point``
        builds an R-tree of the moving mesh at every call, and takes two candidates whose squared
        distances differ by less than 1e-8 m^2 as one point: at the sheet's millimetres it returned
        distances up to 5 um off the nearest face's, measured against every face.)"""
        tri = sheet[self.faces]
        lo, hi = tri.min(axis=1), tri.max(axis=1)
        r = bound[:, None, None] + 1e-9  # 1 nm of slack for rounding at a box face
        pi, fi = np.nonzero(((lo[None] <= points[:, None] + r) & (hi[None] >= points[:, None] - r)).all(axis=2))
        v = points[pi] - trimesh.triangles.closest_point(tri[fi], points[pi])
        d2 = np.full(len(points), np.inf)
        np.minimum.at(d2, pi, np.einsum("ij,ij->i", v, v))
        return np.sqrt(d2)

    def closest(self, sheet: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The mesh's closest point to each of ``points``, its distance and its face's unit
        normal (oriented as the vertex normals, into the cone), by ``trimesh.proximity.closest_point``'s
        rule made independent of its R-tree's order: of the faces whose boxes meet the cube about
        the point of half-width its distance to the nearest vertex plus ``trimesh.tol.merge``
        (``nearby_faces``), the nearest; where others come within ``tol.merge`` of it in squared
        distance (and it is farther than that), the one along whose normal the point lies most
        ((p - c) . n_f / |p - c|; trimesh weighs only the two first in its order), ties to the
        lowest face index (where several faces share the closest point, a vertex or an edge)."""
        merge = trimesh.tol.merge
        tri = sheet[self.faces]
        e = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals = e / np.maximum(np.linalg.norm(e, axis=1, keepdims=True), 1e-300)
        lo, hi = tri.min(axis=1), tri.max(axis=1)
        reach = cKDTree(sheet).query(points)[0][:, None, None] + merge
        pi, fi = np.nonzero(((lo[None] <= points[:, None] + reach) & (hi[None] >= points[:, None] - reach)).all(axis=2))
        near = trimesh.triangles.closest_point(tri[fi], points[pi])
        vec = points[pi] - near
        d2 = np.einsum("ij,ij->i", vec, vec)
        out_c, out_d, out_n = np.zeros_like(points), np.zeros(len(points)), np.zeros_like(points)
        for i in range(len(points)):
            rows = np.flatnonzero(pi == i)  # faces in ascending order
            best = d2[rows].min()
            if best > merge:
                tied = rows[d2[rows] - best < merge]
                align = np.einsum("ij,ij->i", normals[fi[tied]], vec[tied]) / np.sqrt(d2[tied])
                pick = tied[int(np.argmax(align))]
            else:
                pick = rows[int(np.argmax(d2[rows] == best))]
            out_c[i], out_d[i], out_n[i] = near[pick], np.sqrt(d2[pick]), normals[fi[pick]]
        return out_c, out_d, out_n

    def update(self, sheet: np.ndarray, points: np.ndarray) -> np.ndarray:
        """Take one sample (hand frame); returns ``through``. Non-finite particles (or a
        non-finite sheet) are skipped: their state stays as it was."""
        return super().update(np.asarray(sheet, float), points)

    def _usable(self, sheet: np.ndarray) -> bool:
        return bool(np.isfinite(sheet).all())

    _sample = sides

    def _confirm(self, sheet: np.ndarray, points: np.ndarray, side: np.ndarray) -> np.ndarray:
        closest, _, normal = self.closest(sheet, points)  # the sign of (p - c) . n_f
        return np.sign(np.einsum("ij,ij->i", points - closest, normal))

    def _swept(self, sheet: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        hit, t = _segment_hits(a, b, sheet[self.faces])
        k, _ = np.nonzero(hit)
        where = a[k] + t[hit][:, None] * (b[k] - a[k])
        far = self.edge_distance(sheet, where) > 2 * self.radius if len(k) else np.zeros(0, bool)
        return np.bincount(k[far], minlength=len(a)) > 0


class SpoonCrossings(_Crossings):
    """``SheetCrossings`` for the rigid spoon (``xsim.hand_models.spoon``): which particles passed
    through the spoon's shell rather than over its rim; the same interface (``update(surface,
    points)`` in the hand frame, ``through``, ``samples``) and the same rule, read off the
    spoon's exact surface instead of a deformed mesh (the spoon does not deform, so ``surface``
    is not used).

    In the hand frame, with z = f(rho) the mid-surface and r the particle radius:

    * the **side** is the sign of s = (z - f(rho)) / sqrt(1 + f'(rho)^2), the distance to the
      surface to first order along its normal (positive in the bowl);
    * the **rim zone**: above the rim plane (z > depth), beside the spoon (rho > a, no surface
      below or above), or nearer the rim circle than |s| + r. The side is forgotten there;
    * **decisive** out of the rim zone when |s| > r / 2; otherwise the last decisive side holds;
    * a particle **crosses** when its decisive side flips without a rim-zone sample in between,
      or when the chord from its last rim-zone sample (within the opening, rho < a) to a
      decisive sample crosses the surface farther than 2 r from the rim (the swept test; the
      crossing is found by bisection along the chord, which stays over the disc rho < a).

    Missed, as for the sheet: a particle through the shell within ~2 r of the rim, one that
    ends inside the shell (|s| < r / 2), and one whose chord from beside the spoon (rho > a)
    passes under the rim.
    """

    def __init__(self, spoon, particle_radius: float):
        super().__init__(particle_radius)
        self.spoon = spoon

    def _gap(self, p: np.ndarray) -> np.ndarray:
        """z - f(rho) of points ``p`` (P, 3)."""
        return p[:, 2] - self.spoon.height(np.hypot(p[:, 0], p[:, 1]))

    def sides(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(signed distance s, in the rim zone), each (P,), of ``points`` (hand frame)."""
        sp = self.spoon
        rho = np.hypot(points[:, 0], points[:, 1])
        s = self._gap(points) / np.sqrt(1.0 + sp.slope(np.minimum(rho, sp.radius)) ** 2)
        to_rim = np.hypot(rho - sp.radius, points[:, 2] - sp.depth)
        return s, (points[:, 2] > sp.depth) | (rho > sp.radius) | (to_rim < np.abs(s) + self.radius)

    def _sample(self, surface, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s, rim_zone = self.sides(points)
        return s, rim_zone, np.ones(len(points), bool)  # no 'over' test: beside the disc is the rim zone

    def _swept(self, surface, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        inside_disc = (np.hypot(a[:, 0], a[:, 1]) < self.spoon.radius) & (np.hypot(b[:, 0], b[:, 1]) < self.spoon.radius)
        ga, gb = self._gap(a), self._gap(b)
        cross = inside_disc & (np.sign(ga) != np.sign(gb))
        lo, hi = np.zeros(len(a)), np.ones(len(a))
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            gm = self._gap(a + mid[:, None] * (b - a))
            same = np.sign(gm) == np.sign(ga)
            lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
        hit = a + (0.5 * (lo + hi))[:, None] * (b - a)
        far = np.hypot(np.hypot(hit[:, 0], hit[:, 1]) - self.spoon.radius, hit[:, 2] - self.spoon.depth) > 2 * self.radius
        return cross & far
