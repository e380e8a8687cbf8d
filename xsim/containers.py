"""The twelve containers the SCU-Hand scoops from, each defined once as a profile.

Every container is a shell standing on the table (underside at z = 0, centred on the z axis):

- a flat base slab of thickness ``base_thickness`` (the inner floor is at z = base_thickness),
- an inner wall whose horizontal section at level fraction s (0 at the floor, 1 at the rim top
  z = height) is the outline ``rho(s) * u(phi)`` in polar form about the z axis,
- an outer wall offset from the inner one by ``wall_thickness`` along the horizontal outline
  normal (a horizontal thickness), carried straight down to the table as a skirt,
- a flat rim top at z = height.

``rho(s)`` is the profile, ``u(phi)`` the unit outline (u(0) = 1 for circle and superellipse):

- bowl: revolved spherical profile, a sphere on the axis through the floor edge and the rim
  (centre above the rim, so the wall flares outwards everywhere and is seen from above);
- plate: revolved conical profile (shallow, straight flared wall);
- square: lofted superellipse outline (|x|^6 + |y|^6 = rho^6, a box with rounded corners),
  linear loft floor -> rim (a draft angle of about 8 deg);
- irregular: lofted lobed outline u = 1 + e2 cos 2 phi + e3 cos 3 phi (an egg-like oval, not
  symmetric about the y axis, so its ring centroids are off the z axis), linear loft.

Sizes are in ``_SPECS`` (millimetres, the only place they are written) and documented in
validation/containers.md. Azimuth phi is measured from +x (east) towards +y (north).
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np
import trimesh
from scipy.optimize import brentq

__all__ = [
    "KINDS",
    "SIZES",
    "COMPASS_DIRECTIONS",
    "COMPASS_AZIMUTH_RAD",
    "HAND_SHEET_RADIUS_M",
    "Container",
    "CONTAINERS",
    "get_container",
    "ContainerRegistry",
    "USER_CONTAINER_LOADERS",
    "user_container_loader",
    "roll_for_opening_deg",
    "angle_initial_deg",
    "containers_table",
]

KINDS = ("bowl", "plate", "square", "irregular")
SIZES = ("big", "medium", "small")

# N = +y, E = +x; azimuth from +x counter-clockwise (radians).
COMPASS_DIRECTIONS = ("N", "NE", "E", "SE", "S", "SW", "W", "NW")
COMPASS_AZIMUTH_RAD = np.deg2rad([90.0, 45.0, 0.0, -45.0, -90.0, -135.0, 180.0, 135.0])

HAND_SHEET_RADIUS_M = 0.050  # the paper: polypropylene sheet of initial diameter 100 mm

_SUPERELLIPSE_EXPONENT = 6.0
_LOBES = (0.12, 0.05)  # (e2, e3) of the irregular outline

# name: (kind, rim_scale_mm, floor_scale_mm, height_mm, wall_mm, base_mm)
# rim/floor scale: inner radius (bowl, plate), inner half-width (square), mean radius (irregular).
_SPECS: dict[str, tuple[str, float, float, float, float, float]] = {
    "bowl-big": ("bowl", 75.0, 30.0, 60.0, 3.0, 3.0),
    "bowl-medium": ("bowl", 56.0, 22.0, 45.0, 2.5, 2.5),
    "bowl-small": ("bowl", 36.0, 14.0, 30.0, 2.0, 2.0),
    "plate-big": ("plate", 75.0, 55.0, 22.0, 3.0, 3.0),
    "plate-medium": ("plate", 56.0, 40.0, 19.0, 2.5, 2.5),
    "plate-small": ("plate", 37.0, 25.0, 16.0, 2.0, 2.0),
    "square-big": ("square", 70.0, 62.0, 60.0, 3.0, 3.0),
    "square-medium": ("square", 52.5, 46.0, 50.0, 2.5, 2.5),
    "square-small": ("square", 35.0, 30.0, 40.0, 2.0, 2.0),
    "irregular-big": ("irregular", 67.0, 58.0, 55.0, 3.0, 3.0),
    "irregular-medium": ("irregular", 50.0, 43.0, 45.0, 2.5, 2.5),
    "irregular-small": ("irregular", 38.0, 33.0, 35.0, 2.0, 2.0),
}

_PROFILE_OF_KIND = {"bowl": "spherical", "plate": "conical", "square": "conical", "irregular": "conical"}
_OUTLINE_OF_KIND = {"bowl": "circle", "plate": "circle", "square": "superellipse", "irregular": "lobed"}


def polygon_area_centroid(xy: np.ndarray) -> tuple[float, np.ndarray]:
    """Signed area and area centroid of a closed polygon (k, 2) by the shoelace formula.

    Written out because neither numpy, scipy nor trimesh (without shapely) offers it for a plain
    vertex array; it is three lines.
    """
    x, y = xy[:, 0], xy[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = 0.5 * cross.sum()
    cx = ((x + xn) * cross).sum() / (6.0 * area)
    cy = ((y + yn) * cross).sum() / (6.0 * area)
    return float(area), np.array([cx, cy])


@dataclass(frozen=True)
class Container:
    """One container: a profile (revolved) or outline (lofted) with wall and base thickness. SI."""

    name: str
    kind: str
    size: str
    rim_scale: float  # rho(1): outline scale at the rim top, m
    floor_scale: float  # rho(0): outline scale at the inner floor, m
    height: float  # rim top above the table, m
    wall_thickness: float  # horizontal, m
    base_thickness: float  # inner floor above the table, m

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"container kind {self.kind!r}: allowed {', '.join(KINDS)}")
        if not 0 < self.floor_scale < self.rim_scale:
            raise ValueError(f"{self.name}: need 0 < floor_scale < rim_scale (walls flare out)")
        if not 0 < self.base_thickness < self.height:
            raise ValueError(f"{self.name}: need 0 < base_thickness < height")
        if self.profile == "spherical" and self._sphere[0] <= self.height:
            raise ValueError(f"{self.name}: bowl sphere centre below the rim (undercut wall)")

    # --- profile and outline -------------------------------------------------------------
    @property
    def profile(self) -> str:
        return _PROFILE_OF_KIND[self.kind]

    @property
    def outline(self) -> str:
        return _OUTLINE_OF_KIND[self.kind]

    @property
    def inner_depth(self) -> float:
        return self.height - self.base_thickness

    @cached_property
    def _sphere(self) -> tuple[float, float]:
        """(z_centre, radius) of the bowl sphere through (floor_scale, base) and (rim_scale, height)."""
        d = self.inner_depth
        zc = 0.5 * (self.height + self.base_thickness) + (self.rim_scale**2 - self.floor_scale**2) / (2 * d)
        return zc, float(np.hypot(self.rim_scale, zc - self.height))

    def level_height(self, level_frac) -> np.ndarray:
        """z (m) of level fraction s: 0 = inner floor, 1 = rim top."""
        return self.base_thickness + np.asarray(level_frac, dtype=float) * self.inner_depth

    def level_frac(self, z) -> np.ndarray:
        return (np.asarray(z, dtype=float) - self.base_thickness) / self.inner_depth

    def scale(self, level_frac) -> np.ndarray:
        """rho(s), the outline scale (m) at level fraction s."""
        s = np.asarray(level_frac, dtype=float)
        if self.profile == "spherical":
            zc, radius = self._sphere
            return np.sqrt(radius**2 - (zc - self.level_height(s)) ** 2)
        return self.floor_scale + (self.rim_scale - self.floor_scale) * s

    def outline_radius(self, azimuth) -> np.ndarray:
        """u(phi), the unit outline in polar form (dimensionless)."""
        phi = np.asarray(azimuth, dtype=float)
        if self.outline == "circle":
            return np.ones_like(phi)
        if self.outline == "superellipse":
            n = _SUPERELLIPSE_EXPONENT
            return (np.abs(np.cos(phi)) ** n + np.abs(np.sin(phi)) ** n) ** (-1.0 / n)
        e2, e3 = _LOBES
        return 1.0 + e2 * np.cos(2 * phi) + e3 * np.cos(3 * phi)

    def _outline_normal(self, azimuth) -> np.ndarray:
        """Outward unit normal (..., 2) of the horizontal outline at azimuth phi (same every level)."""
        phi = np.asarray(azimuth, dtype=float)
        h = 1e-6
        u = self.outline_radius(phi)
        du = (self.outline_radius(phi + h) - self.outline_radius(phi - h)) / (2 * h)
        tx = du * np.cos(phi) - u * np.sin(phi)
        ty = du * np.sin(phi) + u * np.cos(phi)
        norm = np.hypot(tx, ty)
        return np.stack([ty / norm, -tx / norm], axis=-1)

    def inner_radius(self, level_frac, azimuth) -> np.ndarray:
        """Distance (m) from the z axis to the inner wall at level fraction s, azimuth phi."""
        return self.scale(level_frac) * self.outline_radius(azimuth)

    def inner_surface_point(self, level_frac, azimuth) -> np.ndarray:
        """The true inner-wall point (..., 3) at level fraction s and azimuth phi (from the z axis)."""
        s, phi = np.broadcast_arrays(np.asarray(level_frac, float), np.asarray(azimuth, float))
        r = self.inner_radius(s, phi)
        return np.stack([r * np.cos(phi), r * np.sin(phi), self.level_height(s)], axis=-1)

    def inner_ring(self, level_frac: float, n: int = 2048) -> np.ndarray:
        """(n, 3) points of the inner wall's horizontal section at level fraction s (CCW)."""
        phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
        return self.inner_surface_point(np.full(n, float(level_frac)), phi)

    def ring_centroid(self, level_frac: float) -> np.ndarray:
        """(3,) area centroid of the inner section at level fraction s."""
        ring = self.inner_ring(level_frac)
        _, c = polygon_area_centroid(ring[:, :2])
        return np.array([c[0], c[1], float(self.level_height(level_frac))])

    def ray_to_wall(self, level_frac: float, origin_xy, azimuths) -> np.ndarray:
        """(k, 3) points where horizontal rays from ``origin_xy`` (inside the section) at the
        given azimuths meet the inner wall at level fraction s (root-found with brentq)."""
        rho = float(self.scale(level_frac))
        o = np.asarray(origin_xy, dtype=float)[:2]
        z = float(self.level_height(level_frac))
        t_max = 4.0 * rho * float(self.outline_radius(np.linspace(0, 2 * np.pi, 721)).max())
        out = []
        for az in np.atleast_1d(np.asarray(azimuths, dtype=float)):
            d = np.array([np.cos(az), np.sin(az)])

            def outside(t: float) -> float:
                p = o + t * d
                return float(np.hypot(p[0], p[1]) - rho * self.outline_radius(np.arctan2(p[1], p[0])))

            t = brentq(outside, 0.0, t_max, xtol=1e-12)
            out.append([o[0] + t * d[0], o[1] + t * d[1], z])
        return np.array(out)

    def inner_compass_points(self, level_frac: float) -> np.ndarray:
        """(8, 3) ground truth: where rays from the section's centroid in the compass directions
        (COMPASS_DIRECTIONS order) meet the inner wall at level fraction s."""
        return self.ray_to_wall(level_frac, self.ring_centroid(level_frac), COMPASS_AZIMUTH_RAD)

    # --- derived sizes -------------------------------------------------------------------
    @cached_property
    def opening_x(self) -> float:
        """Inner width (m) of the rim opening along x (bounding box of the rim section)."""
        ring = self.inner_ring(1.0)
        return float(np.ptp(ring[:, 0]))

    @cached_property
    def opening_y(self) -> float:
        ring = self.inner_ring(1.0)
        return float(np.ptp(ring[:, 1]))

    @cached_property
    def min_opening(self) -> float:
        """Narrowest inner width (m) of the rim opening through its centroid, over all directions."""
        c = self.ring_centroid(1.0)
        phi = np.linspace(0.0, np.pi, 181, endpoint=False)
        ahead = self.ray_to_wall(1.0, c, phi)
        behind = self.ray_to_wall(1.0, c, phi + np.pi)
        return float(np.linalg.norm(ahead - behind, axis=1).min())

    # --- solids --------------------------------------------------------------------------
    def _default_levels(self, purpose: str) -> int:
        if self.profile == "spherical":
            return 32 if purpose == "mesh" else 8
        return 1  # straight generators: one cell from floor to rim is exact

    def _azimuths(self, n: int) -> np.ndarray:
        """n azimuths equally spaced in a blend of arc length and tangent turning along the
        outline, so tight corners (the square's) get more cells and chords stay short."""
        dense = np.linspace(0.0, 2 * np.pi, 4097)
        xy = self.outline_radius(dense)[:, None] * np.stack([np.cos(dense), np.sin(dense)], -1)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        normal = self._outline_normal(dense)
        turn = np.abs(np.diff(np.unwrap(np.arctan2(normal[:, 1], normal[:, 0]))))
        turning = np.concatenate([[0.0], np.cumsum(turn)])
        measure = arc / arc[-1] + turning / turning[-1]
        return np.interp(np.linspace(0.0, measure[-1], n, endpoint=False), measure, dense)

    def _rings(self, n_azimuth: int, n_levels: int):
        """Inner (L, M, 3), outer (L, M, 3) wall rings and the outer ring on the table (M, 3)."""
        phi = self._azimuths(n_azimuth)
        s = np.linspace(0.0, 1.0, n_levels + 1)
        inner = self.inner_surface_point(s[:, None], phi[None, :])
        normal = self._outline_normal(phi)
        outer = inner.copy()
        outer[..., :2] += self.wall_thickness * normal[None, :, :]
        bottom = outer[0].copy()
        bottom[:, 2] = 0.0
        return inner, outer, bottom

    def section(self, n_levels: int | None = None) -> np.ndarray | None:
        """The wall's cross-section in the (radius, z) half-plane, a closed polygon (K, 2) counter-
        clockwise (the material on its left), whose revolution about the z axis is the solid ``mesh`` approximates (the same
        levels; the mesh's rings are its chords): the floor's centre, the inner wall from floor to
        rim top, the outer wall down, the outer ring on the table, the underside's centre. None for
        an outline that is not a circle (a lofted container is no solid of revolution)."""
        if self.outline != "circle":
            return None
        n_levels = self._default_levels("mesh") if n_levels is None else int(n_levels)
        s = np.linspace(0.0, 1.0, n_levels + 1)
        r_in = self.scale(s)
        z = self.level_height(s)
        inner = np.stack([r_in, z], 1)
        outer = np.stack([r_in + self.wall_thickness, z], 1)[::-1]
        walk = np.concatenate([[[0.0, self.base_thickness]], inner, outer, [[r_in[0] + self.wall_thickness, 0.0]],
                               [[0.0, 0.0]]])  # clockwise
        return walk[::-1].copy()

    def mesh(self, n_azimuth: int = 256, n_levels: int | None = None) -> trimesh.Trimesh:
        """The solid container as one closed, consistently wound triangle mesh (concave)."""
        n_levels = self._default_levels("mesh") if n_levels is None else int(n_levels)
        inner, outer, bottom = self._rings(n_azimuth, n_levels)
        m, big_l = n_azimuth, n_levels + 1
        vertices = np.concatenate(
            [inner.reshape(-1, 3), outer.reshape(-1, 3), bottom,
             [[0.0, 0.0, self.base_thickness], [0.0, 0.0, 0.0]]]
        )
        i_in = np.arange(big_l * m).reshape(big_l, m)
        i_out = big_l * m + i_in
        i_bot = 2 * big_l * m + np.arange(m)
        c_floor, c_under = 2 * big_l * m + m, 2 * big_l * m + m + 1

        def strip(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            a1, b1 = np.roll(a, -1), np.roll(b, -1)
            return np.concatenate([np.stack([a, a1, b1], 1), np.stack([a, b1, b], 1)])

        faces = [strip(i_in[j + 1], i_in[j]) for j in range(n_levels)]  # inner wall, faces the axis
        faces += [strip(i_out[j], i_out[j + 1]) for j in range(n_levels)]  # outer wall
        faces.append(strip(i_out[-1], i_in[-1]))  # rim top, faces up
        faces.append(strip(i_bot, i_out[0]))  # skirt
        ring = i_in[0]
        faces.append(np.stack([np.full(m, c_floor), ring, np.roll(ring, -1)], 1))  # floor, up
        faces.append(np.stack([np.full(m, c_under), np.roll(i_bot, -1), i_bot], 1))  # underside
        return trimesh.Trimesh(vertices, np.concatenate(faces), process=True)

    def convex_pieces(self, n_azimuth: int = 32, n_levels: int | None = None) -> list[trimesh.Trimesh]:
        """Convex pieces whose union is the container: the base slab plus wall cells.

        For MuJoCo, whose mesh geoms collide as their convex hull. Each wall cell is the hull of
        its 8 corners (4 on the inner wall, 4 on the outer); the base slab is one prism if the
        outline is convex, else one wedge prism per azimuth step.
        """
        n_levels = self._default_levels("pieces") if n_levels is None else int(n_levels)
        inner, outer, bottom = self._rings(n_azimuth, n_levels)
        pieces = []
        nxt = np.roll(np.arange(n_azimuth), -1)
        for j in range(n_levels):
            for i in range(n_azimuth):
                k = [i, nxt[i]]
                corners = np.concatenate([inner[j:j + 2, k].reshape(-1, 3), outer[j:j + 2, k].reshape(-1, 3)])
                pieces.append(trimesh.convex.convex_hull(corners))
        slab_top = outer[0]
        edge = np.roll(slab_top[:, :2], -1, axis=0) - slab_top[:, :2]
        turn = edge[:, 0] * np.roll(edge[:, 1], -1) - edge[:, 1] * np.roll(edge[:, 0], -1)
        if np.all(turn > 0):
            pieces.append(trimesh.convex.convex_hull(np.concatenate([slab_top, bottom])))
        else:
            for i in range(n_azimuth):
                k = [i, nxt[i]]
                wedge = np.concatenate([slab_top[k], bottom[k], [[0, 0, 0], [0, 0, self.base_thickness]]])
                pieces.append(trimesh.convex.convex_hull(wedge))
        return pieces

    def summary(self) -> dict:
        """The container in millimetres (for tables, the CLI and JSON)."""
        return {
            "name": self.name,
            "kind": self.kind,
            "size": self.size,
            "profile": self.profile,
            "outline": self.outline,
            "opening_x_mm": round(self.opening_x * 1e3, 1),
            "opening_y_mm": round(self.opening_y * 1e3, 1),
            "min_opening_mm": round(self.min_opening * 1e3, 1),
            "floor_scale_mm": round(self.floor_scale * 1e3, 1),
            "height_mm": round(self.height * 1e3, 1),
            "inner_depth_mm": round(self.inner_depth * 1e3, 1),
            "wall_thickness_mm": round(self.wall_thickness * 1e3, 1),
            "base_thickness_mm": round(self.base_thickness * 1e3, 1),
            "angle_initial_deg": round(angle_initial_deg(self), 1),
        }


def _build(name: str) -> Container:
    kind, rim, floor, height, wall, base = _SPECS[name]
    return Container(
        name=name, kind=kind, size=name.split("-", 1)[1],
        rim_scale=rim * 1e-3, floor_scale=floor * 1e-3, height=height * 1e-3,
        wall_thickness=wall * 1e-3, base_thickness=base * 1e-3,
    )


# A user's container is named by a spec, a file path with its settings (``xsim.user_container``):
# the file's suffix picks the loader ("module:function", imported on first use, as the backends are).
USER_CONTAINER_LOADERS = {
    ".stl": "xsim.user_container:load_mesh_container",
    ".obj": "xsim.user_container:load_mesh_container",
    ".ply": "xsim.user_container:load_mesh_container",
    ".png": "xsim.scoop.depth:load_depth_container",
    ".npy": "xsim.scoop.depth:load_depth_container",
}


def user_container_loader(name: str):
    """The loader of a user container's spec (a path ending in a known suffix, then its settings
    after ``?``), or None for anything else."""
    if not isinstance(name, str):
        return None
    path = name.rpartition("?")[0] if "?" in name else name
    target = USER_CONTAINER_LOADERS.get(Path(path).suffix.lower())
    if target is None:
        return None
    module, _, func = target.partition(":")
    return getattr(importlib.import_module(module), func)


@lru_cache(maxsize=32)
def _load_user_container(name: str):
    return user_container_loader(name)(name)


class ContainerRegistry(dict):
    """The built-in containers by name. A user container's spec is found too (``in``, ``[]``),
    loaded and checked once per process, without joining the listing: iterating gives the twelve."""

    def __contains__(self, name) -> bool:
        if dict.__contains__(self, name):
            return True
        if user_container_loader(name) is None:
            return False
        try:
            _load_user_container(name)
        except ValueError:
            return False
        return True

    def __missing__(self, name):
        if user_container_loader(name) is None:
            raise KeyError(name)
        return _load_user_container(name)  # its own one-line ValueError if it cannot be used


CONTAINERS: ContainerRegistry = ContainerRegistry({name: _build(name) for name in _SPECS})


def get_container(name: str) -> Container:
    """A built-in container by name, or a user container by its spec (a ValueError saying why not)."""
    try:
        return CONTAINERS[name]
    except KeyError:
        raise ValueError(f"unknown container {name!r}: allowed {', '.join(CONTAINERS)}, or a mesh file "
                         f"({', '.join(k for k in USER_CONTAINER_LOADERS if k not in ('.png', '.npy'))}) "
                         "with its units") from None


def roll_for_opening_deg(opening_m: float, sheet_radius_m: float = HAND_SHEET_RADIUS_M) -> float:
    """Roll (deg) whose cone rim diameter 2R(1 - roll/360) equals the opening, clamped to [20, 120].

    The largest cone that still fits: a smaller opening gives a larger roll (a smaller cone).
    Openings of 2R(1 - 20/360) = 94.4 mm or more give 20 deg; 66.7 mm or less give 120 deg.
    """
    roll = 360.0 * (1.0 - float(opening_m) / (2.0 * sheet_radius_m))
    return float(min(max(roll, 20.0), 120.0))


def angle_initial_deg(container: Container) -> float:
    """The paper's prior roll from the container size: ``roll_for_opening_deg`` of the narrowest
    rim width (the hand must pass the opening in every direction it may scoop along)."""
    return roll_for_opening_deg(container.min_opening)


def containers_table() -> list[dict]:
    """One row per container, in millimetres (the documented size table)."""
    return [c.summary() for c in CONTAINERS.values()]
