"""The SCU-Hand sheet: a slit disc triangulated in concentric rings.

The disc lies flat in the x-y plane of the sheet frame, centred on the origin. Polar angle psi
runs from 0 to 2*pi; the radial slit lies along psi = 0 = 2*pi, and its two edges are distinct
vertices (psi = 0 on one flap, psi = 2*pi on the other), so the sheet can roll: the roll angle is
the angular overlap of the two slit edges (see ``actuation``).

Every ring has a vertex at every rim step (72 steps of 5 degrees, as in the paper), so a vertex at
psi always has a partner at psi + 2*pi - phi on its own ring when phi is a multiple of the step.
Ring radii are uniform: ring k of n sits at r = R k / n. The centre (the cone's apex) is one vertex
shared by the fan of the first ring.

The paper's "section cut away" (an opening that makes a funnel when scooping) is the optional
``notch_deg``: rim triangles of the outer ring inside a sector centred opposite the slit
(psi = pi) are removed, with the rim vertices they alone used. Default 0 (no notch), which is the
sheet every validation number refers to.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np

__all__ = ["SheetMesh", "build_sheet", "RESOLUTIONS", "dihedral_angles", "SHEET_RADIUS", "SHEET_THICKNESS", "RIM_STEPS"]

SHEET_RADIUS = 0.050  # m, the SCU-Hand's 100 mm disc
SHEET_THICKNESS = 0.2e-3  # m, its polypropylene sheet
RIM_STEPS = 72  # vertices per ring: one every 5 degrees, the roll schedule's grid

# Presets trade accuracy for time: rings between the apex and the rim.
RESOLUTIONS: dict[str, int] = {"coarse": 3, "default": 4, "fine": 6}


@dataclass(frozen=True)
class SheetMesh:
    """A triangulated slit disc with its polar bookkeeping (SI units, sheet frame)."""

    vertices: np.ndarray  # (N, 3) rest positions, z = 0
    faces: np.ndarray  # (F, 3) int, counter-clockwise seen from +z
    ring: np.ndarray  # (N,) ring index, 0 for the apex, n_rings for the rim
    psi: np.ndarray  # (N,) polar angle in [0, 2 pi]; 0 for the apex
    radius: float
    thickness: float
    n_rings: int
    rim_steps: int
    notch_deg: float = 0.0
    _grid: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def step_rad(self) -> float:
        """Angular spacing of the vertices on every ring."""
        return 2 * np.pi / self.rim_steps

    @property
    def apex(self) -> int:
        return 0

    def vertex_at(self, ring: int, step: int) -> int | None:
        """Index of the vertex on ``ring`` at psi = step * step_rad (None if notched away)."""
        return self._grid.get((ring, step))

    @cached_property
    def rim(self) -> np.ndarray:
        """Rim vertex indices ordered by psi."""
        idx = np.flatnonzero(self.ring == self.n_rings)
        return idx[np.argsort(self.psi[idx])]

    @cached_property
    def trimesh(self) -> "trimesh.Trimesh":  # noqa: F821
        import trimesh  # on first use: importing it costs ~1 s that the command line need not pay

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @cached_property
    def edges(self) -> np.ndarray:
        """(E, 2) unique undirected edges."""
        return np.asarray(self.trimesh.edges_unique, dtype=np.int64)

    @cached_property
    def edge_counts(self) -> tuple[np.ndarray, np.ndarray]:
        """The unique undirected edges, each as (low, high) in lexicographic order, and how many
        faces each borders (1 on the free edge, 2 inside)."""
        f = self.faces
        edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
        return np.unique(edges, axis=0, return_counts=True)

    @cached_property
    def hinges(self) -> np.ndarray:
        """(H, 4) bending hinges (p, q, a, b): shared edge p-q, opposite vertices a and b.

        Ordered so that (p, q, a) is a face with its original winding and (q, p, b) the other;
        the dihedral angle of the flat rest sheet is then 0.
        """
        tm = self.trimesh
        pairs = np.asarray(tm.face_adjacency)
        shared = np.asarray(tm.face_adjacency_edges)
        out = np.empty((len(pairs), 4), dtype=np.int64)
        for h, ((f1, f2), (p, q)) in enumerate(zip(pairs, shared)):
            tri = list(self.faces[f1])
            i = tri.index(p)
            if tri[(i + 1) % 3] != q:  # make p->q follow face f1's winding
                p, q = q, p
                i = tri.index(p)
            a = tri[(i + 2) % 3]
            b = next(v for v in self.faces[f2] if v != p and v != q)
            out[h] = (p, q, a, b)
        return out

    @cached_property
    def face_areas(self) -> np.ndarray:
        return np.asarray(self.trimesh.area_faces)

    @property
    def area(self) -> float:
        return float(self.face_areas.sum())

    def export_obj(self, path: str | Path, vertices: np.ndarray | None = None, note: str = "") -> Path:
        """Write the sheet (or the sheet at ``vertices``) as Wavefront OBJ, vertex order kept;
        ``note`` (e.g. the frame) becomes a comment line of the header."""
        from xsim.io import atomic_write_text

        v = self.vertices if vertices is None else np.asarray(vertices)
        lines = [f"# xsim SCU-Hand sheet: {self.n_vertices} vertices, {len(self.faces)} faces, metres"]
        lines += [f"# {line}" for line in note.splitlines()]
        lines += [f"v {x:.9g} {y:.9g} {z:.9g}" for x, y, z in v]
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in self.faces]
        return atomic_write_text(path, "\n".join(lines) + "\n")

    def export_ply(self, path: str | Path, vertices: np.ndarray, values: dict[str, np.ndarray] | None = None,
                   note: str = "") -> Path:
        """Write the sheet at ``vertices`` (metres) as ASCII PLY, vertex order kept, with one
        float property per vertex for each entry of ``values`` (e.g. ``{"strain": ...}``)."""
        from xsim.io import atomic_write_text

        v = np.asarray(vertices, float)
        values = {k: np.asarray(a, float) for k, a in (values or {}).items()}
        for k, a in values.items():
            if a.shape != (len(v),) or not k.isidentifier():
                raise ValueError(f"PLY property {k!r}: need a name and one value per vertex ({len(v)})")
        lines = ["ply", "format ascii 1.0", "comment xsim SCU-Hand sheet, metres"]
        lines += [f"comment {line}" for line in note.splitlines()]
        lines += [f"element vertex {len(v)}", "property double x", "property double y", "property double z"]
        lines += [f"property double {k}" for k in values]
        lines += [f"element face {len(self.faces)}", "property list uchar int vertex_indices", "end_header"]
        columns = np.column_stack([v, *values.values()]) if values else v
        lines += [" ".join(f"{c:.9g}" for c in row) for row in columns]
        lines += [f"3 {a} {b} {c}" for a, b, c in self.faces]
        return atomic_write_text(path, "\n".join(lines) + "\n")


def build_sheet(
    rings: int | str = "default",
    radius: float = SHEET_RADIUS,
    thickness: float = SHEET_THICKNESS,
    rim_steps: int = RIM_STEPS,
    notch_deg: float = 0.0,
) -> SheetMesh:
    """Triangulate the slit disc: ``rings`` concentric rings of ``rim_steps`` + 1 vertices each.

    One mesh per distinct set of arguments is built and shared (a batch of worlds asks for the
    same sheet thousands of times); its arrays are read-only, so a caller that needs to change
    one copies it first."""
    if isinstance(rings, str):
        if rings not in RESOLUTIONS:
            raise ValueError(f"resolution {rings!r} is not one of {sorted(RESOLUTIONS)}")
        rings = RESOLUTIONS[rings]
    if rings < 1:
        raise ValueError(f"rings={rings}: need at least 1")
    if not 0 <= notch_deg < 180:
        raise ValueError(f"notch_deg={notch_deg}: allowed 0 <= notch_deg < 180")
    return _sheet(int(rings), float(radius), float(thickness), int(rim_steps), float(notch_deg))


@lru_cache(maxsize=64)
def _sheet(rings: int, radius: float, thickness: float, rim_steps: int, notch_deg: float) -> SheetMesh:

    verts = [(0.0, 0.0, 0.0)]
    ring_of = [0]
    psi_of = [0.0]
    grid: dict[tuple[int, int], int] = {}
    for k in range(1, rings + 1):
        r = radius * k / rings
        for s in range(rim_steps + 1):
            psi = 2 * np.pi * s / rim_steps
            grid[(k, s)] = len(verts)
            verts.append((r * np.cos(psi), r * np.sin(psi), 0.0))
            ring_of.append(k)
            psi_of.append(psi)

    faces = []
    for s in range(rim_steps):
        faces.append((0, grid[(1, s)], grid[(1, s + 1)]))
    for k in range(1, rings):
        for s in range(rim_steps):
            a, b = grid[(k, s)], grid[(k, s + 1)]
            c, d = grid[(k + 1, s)], grid[(k + 1, s + 1)]
            # Alternate the diagonal so the mesh has no global shear bias.
            if (s + k) % 2 == 0:
                faces += [(a, c, d), (a, d, b)]
            else:
                faces += [(a, c, b), (b, c, d)]
    faces = np.asarray(faces, dtype=np.int64)
    verts = np.asarray(verts, dtype=float)
    ring_of = np.asarray(ring_of)
    psi_of = np.asarray(psi_of)

    if notch_deg > 0:
        half = np.deg2rad(notch_deg) / 2
        centroid_psi = np.arctan2(*verts[faces].mean(axis=1)[:, [1, 0]].T) % (2 * np.pi)
        outer = ring_of[faces].max(axis=1) == rings
        cut = outer & (np.abs(centroid_psi - np.pi) < half)
        faces = faces[~cut]
        used = np.zeros(len(verts), bool)
        used[faces.ravel()] = True
        remap = -np.ones(len(verts), dtype=np.int64)
        remap[used] = np.arange(used.sum())
        faces = remap[faces]
        verts, ring_of, psi_of = verts[used], ring_of[used], psi_of[used]
        grid = {key: int(remap[v]) for key, v in grid.items() if used[v]}

    for a in (verts, faces, ring_of, psi_of):
        a.setflags(write=False)
    return SheetMesh(
        vertices=verts,
        faces=faces,
        ring=ring_of,
        psi=psi_of,
        radius=radius,
        thickness=thickness,
        n_rings=rings,
        rim_steps=rim_steps,
        notch_deg=notch_deg,
        _grid=grid,
    )


def _hinge_frames(x: np.ndarray, hinges: np.ndarray):
    p, q, a, b = (x[hinges[:, k]] for k in range(4))
    e = q - p
    n1 = np.cross(e, a - p)  # normal of face (p, q, a)
    n2 = np.cross(b - p, e)  # normal of face (q, p, b), same side when flat
    return p, q, a, b, e, n1, n2


def dihedral_angles(x: np.ndarray, hinges: np.ndarray) -> np.ndarray:
    """Signed dihedral angle of every hinge in radians (0 when flat), via atan2."""
    _, _, _, _, e, n1, n2 = _hinge_frames(np.asarray(x, float), hinges)
    e_hat = e / np.linalg.norm(e, axis=1, keepdims=True)
    sin = np.einsum("ij,ij->i", np.cross(n1, n2), e_hat)
    cos = np.einsum("ij,ij->i", n1, n2)
    return np.arctan2(sin, cos)
