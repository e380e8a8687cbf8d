"""A rigid spoon: the second hand model, the rigid counterpart of the soft rolled cone.

Shape: a thin shell whose mid-surface is the paraboloid of revolution

    z(rho) = depth * (rho / a)^2,   0 <= rho <= a,   a = rim_diameter / 2,

in the hand frame (``xsim.hand_models.mount``: origin at the lowest point of the bowl, where the
cone's apex is; +z the axis, out of the opening). A paraboloid rather than a spherical cap: its
opening is its widest section at every depth-to-width ratio (a spherical cap deeper than its
radius, as the cone at roll 120 would need, narrows towards the opening), and its bottom is round
(radius of curvature a^2 / (2 depth) at the origin: 31 mm at roll 60).

Size: the opening diameter and the depth of the rolled cone at the scene's roll
(``IdealCone.rim_diameter``, ``IdealCone.depth``; the cone's own numbers are of its mid-surface
too), so "in the hand" (``xsim.scoop.scoring.classify_particles``) is one rule for both models:
both give ``rim_diameter`` and ``depth`` (``HandOpening``). It sits on the same mount: the
hand frame, moved by the same trajectory through the same 45-degree flange
(``flange_to_hand``).

Thickness ``SPOON_THICKNESS`` (1 mm: a thin steel or stiff plastic spoon; ASSUMPTION), half on
either side of the mid-surface, so the shell spans z = -t/2 at the bottom. Rigid: nothing
bends, no roll, no links.

Discretisation: ``rings`` rings equally spaced in rho and ``sectors`` azimuth steps. The mid-
surface mesh (``vertices``, ``faces``: a centre vertex and ring after ring) is what a backend
reports as the hand's surface; ``convex_pieces`` are the collision shapes for engines whose
meshes collide as convex hulls (MuJoCo): one piece per mesh cell, the hull of the cell's corners
offset +-t/2 along the surface normal (neighbouring cells share their corner points, so the
pieces close the shell without gaps; each hull also takes the cell's middle on the true
surface, +-t/2, so that it follows the curved shell there and not only its chords: the hulls'
faces lie within 0.2 t of the shell's, measured at rolls 20, 60, 120). The
footprint is the 32-gon inscribed in the opening circle (0.5 % short of it between the rim
vertices).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Protocol

import numpy as np

from .cone import IdealCone

__all__ = ["Spoon", "HandOpening", "spoon_for", "SPOON_THICKNESS", "SPOON_RINGS", "SPOON_SECTORS"]

SPOON_THICKNESS = 0.001  # m, ASSUMPTION (a thin rigid spoon)
SPOON_RINGS = 8
SPOON_SECTORS = 32


class HandOpening(Protocol):
    """What every hand model tells about its opening (m, hand frame): the diameter of the rim
    and its height above the origin (the apex or the bowl's lowest point)."""

    rim_diameter: float
    depth: float


@dataclass(frozen=True)
class Spoon:
    rim_diameter: float  # m, of the mid-surface at z = depth
    depth: float  # m, rim plane above the lowest point of the mid-surface (the origin)
    thickness: float = SPOON_THICKNESS  # m
    rings: int = SPOON_RINGS
    sectors: int = SPOON_SECTORS

    def __post_init__(self) -> None:
        if not (self.rim_diameter > 0 and self.depth > 0 and self.thickness > 0):
            raise ValueError("spoon: rim_diameter, depth and thickness must be positive")
        if self.rings < 1 or self.sectors < 3:
            raise ValueError("spoon: need at least 1 ring and 3 sectors")

    @property
    def radius(self) -> float:
        """a, the opening radius (m)."""
        return self.rim_diameter / 2

    @property
    def bottom_radius_of_curvature(self) -> float:
        return self.radius**2 / (2 * self.depth)

    def height(self, rho) -> np.ndarray:
        """z of the mid-surface at distance rho from the axis (m)."""
        return self.depth * (np.asarray(rho, float) / self.radius) ** 2

    def slope(self, rho) -> np.ndarray:
        """dz / drho of the mid-surface."""
        return 2 * self.depth * np.asarray(rho, float) / self.radius**2

    def normals(self, x: np.ndarray) -> np.ndarray:
        """(N, 3) unit normals of the mid-surface below the points ``x`` (hand frame), into the bowl."""
        x = np.asarray(x, float)
        rho = np.hypot(x[:, 0], x[:, 1])
        k = 2 * self.depth / self.radius**2  # z = k rho^2 / 2: grad (z - f) = (-k x, -k y, 1)
        n = np.stack([-k * x[:, 0], -k * x[:, 1], np.ones_like(rho)], axis=1)
        return n / np.linalg.norm(n, axis=1, keepdims=True)

    @cached_property
    def _grid(self) -> tuple[np.ndarray, np.ndarray]:
        rho = np.linspace(0.0, self.radius, self.rings + 1)[1:]
        phi = np.linspace(0.0, 2 * np.pi, self.sectors, endpoint=False)
        r, p = np.meshgrid(rho, phi, indexing="ij")  # (rings, sectors)
        ring_pts = np.stack([r * np.cos(p), r * np.sin(p), self.height(r)], axis=-1)
        return ring_pts, np.zeros(3)

    @cached_property
    def vertices(self) -> np.ndarray:
        """(1 + rings * sectors, 3) mid-surface vertices, hand frame: the origin, then ring by ring."""
        ring_pts, centre = self._grid
        return np.concatenate([centre[None], ring_pts.reshape(-1, 3)])

    @cached_property
    def rim(self) -> np.ndarray:
        """Indices of the rim vertices (the outermost ring)."""
        return 1 + (self.rings - 1) * self.sectors + np.arange(self.sectors)

    def _index(self, ring: int, sector: int) -> int:
        return 1 + ring * self.sectors + sector % self.sectors

    @cached_property
    def faces(self) -> np.ndarray:
        """(F, 3) triangles of the mid-surface, wound so their normals point into the bowl (+z)."""
        m = self.sectors
        out = [(0, self._index(0, j), self._index(0, j + 1)) for j in range(m)]
        for i in range(self.rings - 1):
            for j in range(m):
                a, b = self._index(i, j), self._index(i, j + 1)
                c, d = self._index(i + 1, j), self._index(i + 1, j + 1)
                out += [(a, c, d), (a, d, b)]
        return np.asarray(out, dtype=np.int64)

    def cells(self) -> list[np.ndarray]:
        """Mid-surface corner indices of each cell: the centre fan's triangles, then the quads."""
        m = self.sectors
        out = [np.array([0, self._index(0, j), self._index(0, j + 1)]) for j in range(m)]
        for i in range(self.rings - 1):
            out += [np.array([self._index(i, j), self._index(i, j + 1), self._index(i + 1, j + 1),
                              self._index(i + 1, j)]) for j in range(m)]
        return out

    def convex_pieces(self) -> list[np.ndarray]:
        """Point sets (K, 3), hand frame, whose convex hulls together make the shell (see module doc)."""
        x = self.vertices
        off = 0.5 * self.thickness * self.normals(x)
        out = []
        for c in self.cells():
            # the cell's middle on the true surface: the hull then bulges to the curved shell there
            rho = np.hypot(x[c, 0], x[c, 1])
            phi = np.unwrap(np.arctan2(x[c, 1], x[c, 0]))[rho > 0]
            r_mid, p_mid = 0.5 * (rho.min() + rho.max()), 0.5 * (phi.min() + phi.max())
            m = np.array([[r_mid * np.cos(p_mid), r_mid * np.sin(p_mid), float(self.height(r_mid))]])
            dm = 0.5 * self.thickness * self.normals(m)
            out.append(np.concatenate([x[c] - off[c], x[c] + off[c], m - dm, m + dm]))
        return out

    def summary(self) -> dict:
        """The spoon in the units the CLI and JSON use (millimetres)."""
        return {
            "model": "spoon",
            "shape": "paraboloid of revolution (mid-surface), rigid",
            "rim_diameter_mm": self.rim_diameter * 1e3,
            "depth_mm": self.depth * 1e3,
            "thickness_mm": self.thickness * 1e3,
            "bottom_radius_of_curvature_mm": self.bottom_radius_of_curvature * 1e3,
            "source": "opening and depth of the rolled cone at the scene's roll",
        }


def spoon_for(cone: IdealCone, thickness: float = SPOON_THICKNESS) -> Spoon:
    """The rigid spoon with the opening and depth of ``cone`` (the rolled sheet's ideal cone)."""
    return Spoon(rim_diameter=cone.rim_diameter, depth=cone.depth, thickness=thickness)
