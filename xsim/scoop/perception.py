"""Perceive a container from a depth image: the paper's ring-compass skeleton.

depth image -> table plane (RANSAC + least squares) -> container mask (the connected component
standing above the table, or a mask from a file, e.g. FastSAM's) -> height field in world
coordinates -> iso-height contours (base, walls, rim) -> 8 compass points per ring about the
ring's centroid -> 8 vertical profiles.

Frames. The camera uses OpenCV axes (x right, y down, z forward); ``depth`` is the camera-frame
z of the hit point in metres (not the range along the ray), NaN where nothing was hit. Pixel
centres sit at integer (col, row). World: z up, the table at z = 0 in the virtual scenes,
N = +y, E = +x. Without a camera pose (depth from a file) the world is the table frame: z =
height above the fitted table plane, x along the camera's x axis projected onto the table.

What a camera above the opening sees: the flat rim top (the highest heights), the inner wall
(it flares outwards, or at worst stands vertical, so it faces the camera) and the floor (the
lowest heights). The outer wall and the skirt face away from it, so the mask's outline is the
rim's outer edge. An iso-height strictly between floor and rim therefore lies on the inner wall
only: its contour is the inner wall's section at that height, which is what the hand scoops
along. The rim top itself is a plateau whose iso-line is degenerate, so the "top" ring is taken
just below it (95 % of the observed depth by default) and "bottom" just above the floor (5 %).

Contours come from contourpy (matplotlib's contour engine; skimage is not installed) on the
height image in pixel space; each sub-pixel contour vertex is then mapped to the world exactly,
by intersecting its camera ray with the plane z = level.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import contourpy
import numpy as np
import trimesh
from scipy import ndimage

from ..containers import COMPASS_AZIMUTH_RAD, COMPASS_DIRECTIONS, Container, polygon_area_centroid
from ..io import atomic_write_bytes, atomic_write_text

__all__ = [
    "DEFAULT_LEVEL_FRACS",
    "Intrinsics",
    "Camera",
    "camera_looking_down",
    "camera_over",
    "table_mesh",
    "render_depth",
    "fit_plane",
    "TablePlane",
    "table_plane",
    "container_mask",
    "HeightField",
    "height_field",
    "iso_contour",
    "RingCompassSkeleton",
    "perceive",
    "perceive_container",
    "perceive_files",
    "load_depth",
    "save_depth",
    "load_mask",
    "load_intrinsics",
    "save_intrinsics",
]

DEFAULT_LEVEL_FRACS = (0.05, 0.35, 0.65, 0.95)  # bottom, mid1, mid2, top (of the observed depth)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; image ``width`` x ``height``."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def pixel_rays(self) -> np.ndarray:
        """(height, width, 3) camera-frame ray directions through pixel centres, scaled to z = 1."""
        col, row = np.meshgrid(np.arange(self.width, dtype=float), np.arange(self.height, dtype=float))
        return np.stack([(col - self.cx) / self.fx, (row - self.cy) / self.fy, np.ones_like(col)], -1)

    def rays_at(self, col_row: np.ndarray) -> np.ndarray:
        """(k, 3) camera-frame rays (z = 1) through sub-pixel positions (k, 2) = (col, row)."""
        col_row = np.asarray(col_row, dtype=float)
        return np.stack(
            [(col_row[:, 0] - self.cx) / self.fx, (col_row[:, 1] - self.cy) / self.fy, np.ones(len(col_row))], -1
        )

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}


@dataclass(frozen=True)
class Camera:
    """Intrinsics plus the camera-to-world pose (4, 4); camera axes as OpenCV."""

    intrinsics: Intrinsics
    camera_to_world: np.ndarray = field(repr=False)

    @property
    def rotation(self) -> np.ndarray:
        return self.camera_to_world[:3, :3]

    @property
    def origin(self) -> np.ndarray:
        return self.camera_to_world[:3, 3]


def camera_looking_down(
    centre_xy: Sequence[float], height_m: float, extent_m: float, pixel_size_m: float
) -> Camera:
    """A camera at height ``height_m`` above ``centre_xy`` looking straight down (image up = N).

    The image covers ``extent_m`` x ``extent_m`` of the table (z = 0) with ``pixel_size_m``
    pixels there (finer on anything closer).
    """
    n = int(np.ceil(extent_m / pixel_size_m / 2.0)) * 2
    f = height_m / pixel_size_m
    intr = Intrinsics(fx=f, fy=f, cx=(n - 1) / 2.0, cy=(n - 1) / 2.0, width=n, height=n)
    pose = np.eye(4)
    pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # camera x = E, camera y = S, camera z = down
    pose[:3, 3] = [centre_xy[0], centre_xy[1], height_m]
    return Camera(intr, pose)


def camera_over(
    container: Container, pixel_size_m: float = 0.5e-3, standoff_m: float = 0.30, margin: float = 1.4
) -> Camera:
    """A camera ``standoff_m`` above the rim of ``container``, seeing it with a table margin."""
    bounds = container.mesh(n_azimuth=64).bounds
    extent = margin * float(np.max(bounds[1, :2] - bounds[0, :2]))
    return camera_looking_down((0.0, 0.0), container.height + standoff_m, extent, pixel_size_m)


def table_mesh(half_size_m: float = 1.0) -> trimesh.Trimesh:
    """The table: a square of side 2 * half_size_m in the plane z = 0, facing up."""
    h = half_size_m
    vertices = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
    return trimesh.Trimesh(vertices, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def render_depth(meshes: Sequence[trimesh.Trimesh], camera: Camera) -> np.ndarray:
    """Ray-cast a depth image (m, camera-frame z) of ``meshes``; NaN where no ray hits.

    trimesh picks its ray engine: Embree (package ``embreex``) if installed, which this needs to
    be fast; the pure-numpy fallback needs ``rtree`` and takes about a minute per 100k rays.
    """
    intr = camera.intrinsics
    depth = np.full(intr.height * intr.width, np.nan)
    if len(meshes) == 0:
        return depth.reshape(intr.height, intr.width)
    scene = trimesh.util.concatenate(list(meshes))
    rays_cam = intr.pixel_rays().reshape(-1, 3)
    dirs = rays_cam @ camera.rotation.T
    unit = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    origins = np.broadcast_to(camera.origin, unit.shape)
    locations, ray_index, _ = scene.ray.intersects_location(origins, unit, multiple_hits=False)
    if len(ray_index):
        # camera-frame z of the hit: the ray parameter along dirs (whose camera z is 1)
        t = np.einsum("ij,ij->i", locations - camera.origin, dirs[ray_index]) / np.einsum(
            "ij,ij->i", dirs[ray_index], dirs[ray_index]
        )
        depth[ray_index] = t
    return depth.reshape(intr.height, intr.width)


def fit_plane(
    points: np.ndarray, threshold_m: float = 1.0e-3, iterations: int = 64, max_sample: int = 4000, seed: int = 0
) -> tuple[np.ndarray, float, np.ndarray]:
    """The dominant plane of ``points`` (k, 3): RANSAC, then least squares on its inliers.

    Returns (unit normal, offset, inlier mask) with normal . p + offset = 0 on the plane. RANSAC
    is written out (vectorised, a few lines) because neither numpy nor scipy has one and
    scikit-learn is not installed; the refit is a total-least-squares plane by SVD.
    """
    points = np.asarray(points, dtype=float)
    if len(points) < 3:
        raise ValueError(f"plane fit needs at least 3 points, got {len(points)}")
    rng = np.random.default_rng(seed)
    sample = points[rng.choice(len(points), min(len(points), max_sample), replace=False)]
    tri = sample[rng.integers(0, len(sample), (iterations, 3))]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(normals, axis=1)
    keep = norm > 1e-12
    if not keep.any():
        raise ValueError("plane fit: all sampled points are collinear")
    normals = normals[keep] / norm[keep, None]
    offsets = -np.einsum("ij,ij->i", normals, tri[keep, 0])
    votes = (np.abs(sample @ normals.T + offsets) < threshold_m).sum(axis=0)
    best = int(np.argmax(votes))
    inliers = np.abs(points @ normals[best] + offsets[best]) < threshold_m
    centre = points[inliers].mean(axis=0)
    normal = np.linalg.svd(points[inliers] - centre, full_matrices=False)[2][-1]
    offset = -float(normal @ centre)
    inliers = np.abs(points @ normal + offset) < threshold_m
    return normal, offset, inliers


@dataclass(frozen=True)
class TablePlane:
    """The table plane in the camera frame: normal . p + offset = 0, normal towards the camera."""

    normal: np.ndarray
    offset: float

    def height(self, points_cam: np.ndarray) -> np.ndarray:
        """Signed height (m) of camera-frame points above the table (positive towards the camera)."""
        return points_cam @ self.normal + self.offset

    def frame(self) -> np.ndarray:
        """A camera-to-world pose (4, 4) whose world is the table frame (z = height above it)."""
        z = self.normal
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        rot_world_from_cam = np.stack([x, y, z])  # rows: world axes in camera coordinates
        pose = np.eye(4)
        pose[:3, :3] = rot_world_from_cam
        pose[:3, 3] = [0.0, 0.0, self.offset]  # the camera stands above the world origin
        return pose


def _camera_points(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    return intr.pixel_rays() * depth[..., None]


def table_plane(depth: np.ndarray, intr: Intrinsics, exclude: np.ndarray | None = None) -> TablePlane:
    """Fit the table (the dominant plane of the depth points, optionally outside ``exclude``)."""
    depth = np.asarray(depth, dtype=float)
    finite = np.isfinite(depth)
    if exclude is not None:
        finite &= ~exclude
    if not finite.any():
        raise ValueError("empty scene: no depth readings (no ray hit anything)")
    pts = _camera_points(depth, intr)[finite]
    normal, offset, _ = fit_plane(pts)
    if offset < 0:  # orient the normal towards the camera (the camera origin has height offset)
        normal, offset = -normal, -offset
    return TablePlane(normal, offset)


def container_mask(
    depth: np.ndarray, intr: Intrinsics, min_height_m: float = 2.0e-3, min_pixels: int = 50
) -> np.ndarray:
    """Mask of the container: the largest connected region more than ``min_height_m`` above the
    fitted table plane, holes filled (the floor may be lower than the threshold)."""
    depth = np.asarray(depth, dtype=float)
    if depth.shape != (intr.height, intr.width):
        raise ValueError(f"depth image {depth.shape} does not match intrinsics {(intr.height, intr.width)}")
    plane = table_plane(depth, intr)
    with np.errstate(invalid="ignore"):
        above = plane.height(_camera_points(depth, intr)) > min_height_m
    labels, n = ndimage.label(above, structure=np.ones((3, 3)))
    if n == 0:
        raise ValueError(f"no container in the depth image: nothing stands {min_height_m * 1e3:g} mm above the table")
    sizes = np.bincount(labels.ravel())[1:]
    biggest = int(np.argmax(sizes)) + 1
    if sizes[biggest - 1] < min_pixels:
        raise ValueError(
            f"no container in the depth image: the largest region above the table has "
            f"{sizes[biggest - 1]} pixels (< {min_pixels})"
        )
    return ndimage.binary_fill_holes(labels == biggest)


@dataclass(frozen=True)
class HeightField:
    """World points (H, W, 3) of the container's pixels (NaN elsewhere) and their validity."""

    points: np.ndarray
    valid: np.ndarray
    camera: Camera

    @property
    def z(self) -> np.ndarray:
        return self.points[..., 2]


# A depth camera drops pixels, and a ray cast exactly through a mesh edge can slip through to the
# table (it did, along the square container's diagonal, with numpy 2.5): a pixel that reads
# nothing or the table, inside the container's mask and enclosed by readings of the container, in
# a gap of at most this many pixels, takes the reading of its nearest container pixel. One such
# pixel on an iso-height line would leave the ring open.
HOLE_MAX_PX = 16


def height_field(
    depth: np.ndarray, camera: Camera, mask: np.ndarray, plane: TablePlane | None = None, min_height_m: float = 0.5e-3
) -> HeightField:
    """World coordinates of the masked pixels; pixels that see the table are invalid, except the
    small enclosed gaps (``HOLE_MAX_PX``), which take their nearest valid pixel's point."""
    intr = camera.intrinsics
    depth = np.asarray(depth, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != depth.shape:
        raise ValueError(f"mask {mask.shape} does not match depth {depth.shape}")
    if plane is None:
        plane = table_plane(depth, intr, exclude=mask)
    pts_cam = _camera_points(depth, intr)
    with np.errstate(invalid="ignore"):
        valid = mask & np.isfinite(depth) & (plane.height(pts_cam) > min_height_m)
    if valid.sum() < 50:
        raise ValueError(f"no container in the depth image: the mask holds {int(valid.sum())} pixels above the table")
    pts = pts_cam @ camera.rotation.T + camera.origin
    gaps = mask & ndimage.binary_fill_holes(valid) & ~valid
    if gaps.any():
        labels, n = ndimage.label(gaps)
        small = np.flatnonzero(np.bincount(labels.ravel(), minlength=n + 1)[1:] <= HOLE_MAX_PX) + 1
        fill = np.isin(labels, small)
        if fill.any():
            _, (iy, ix) = ndimage.distance_transform_edt(~valid, return_indices=True)
            pts[fill] = pts[iy[fill], ix[fill]]
            valid = valid | fill
    pts[~valid] = np.nan
    return HeightField(pts, valid, camera)


def iso_contour(hf: HeightField, level_z: float) -> np.ndarray:
    """(k, 3) world points of the closed iso-height contour at ``level_z`` enclosing the most area.

    contourpy gives sub-pixel (col, row) vertices on the height image (a masked array, so the
    mask's outline draws no line); each is mapped to the world on its camera ray at z = level.
    """
    z = np.ma.masked_invalid(hf.z)
    lines = contourpy.contour_generator(z=z, line_type="Separate", corner_mask=True).lines(level_z)
    cam = hf.camera
    best, best_area = None, 0.0
    for line in lines:
        if len(line) < 8 or not np.allclose(line[0], line[-1]):
            continue
        dirs = cam.intrinsics.rays_at(line[:-1]) @ cam.rotation.T
        t = (level_z - cam.origin[2]) / dirs[:, 2]
        world = cam.origin + t[:, None] * dirs
        area = abs(polygon_area_centroid(world[:, :2])[0])
        if area > best_area:
            best, best_area = world, area
    if best is None:
        raise ValueError(f"no closed contour at height {level_z * 1e3:.1f} mm (container partly out of view?)")
    return best


def _compass_on_ring(ring: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centroid (3,) and the 8 compass points (8, 3) of a closed ring, by polar interpolation."""
    _, c = polygon_area_centroid(ring[:, :2])
    rel = ring[:, :2] - c
    angle = np.arctan2(rel[:, 1], rel[:, 0])
    radius = np.hypot(rel[:, 0], rel[:, 1])
    order = np.argsort(angle)
    r = np.interp(COMPASS_AZIMUTH_RAD, angle[order], radius[order], period=2 * np.pi)
    z = float(ring[0, 2])
    pts = np.stack([c[0] + r * np.cos(COMPASS_AZIMUTH_RAD), c[1] + r * np.sin(COMPASS_AZIMUTH_RAD), np.full(8, z)], -1)
    return np.array([c[0], c[1], z]), pts


def _level_names(n: int) -> tuple[str, ...]:
    if n < 2:
        raise ValueError(f"need at least 2 levels (bottom and top), got {n}")
    return ("bottom",) + tuple(f"mid{i}" for i in range(1, n - 1)) + ("top",)


@dataclass(frozen=True)
class RingCompassSkeleton:
    """The paper's ring-compass skeleton: points[r, d] on the inner wall, world frame, m.

    Rings r run bottom -> top (``level_names``); directions d follow ``directions`` (N = +y,
    E = +x). ``centre`` is the floor centre: the bottom ring's centroid at the floor height.
    """

    points: np.ndarray  # (R, 8, 3)
    level_heights: np.ndarray  # (R,) z of each ring, m
    level_names: tuple[str, ...]
    ring_centroids: np.ndarray  # (R, 3)
    centre: np.ndarray  # (3,)
    floor_height: float
    rim_height: float
    directions: tuple[str, ...] = COMPASS_DIRECTIONS

    def direction_index(self, direction: str) -> int:
        try:
            return self.directions.index(direction)
        except ValueError:
            raise ValueError(f"unknown compass direction {direction!r}: allowed {', '.join(self.directions)}") from None

    def opposite(self, direction: str) -> str:
        return self.directions[(self.direction_index(direction) + len(self.directions) // 2) % len(self.directions)]

    def profile(self, direction: str) -> np.ndarray:
        """(R, 3) vertical profile along ``direction``, bottom -> top."""
        return self.points[:, self.direction_index(direction)]

    def profiles(self) -> dict[str, np.ndarray]:
        return {d: self.points[:, i] for i, d in enumerate(self.directions)}

    def top_min_width(self) -> float:
        """Narrowest width (m) of the top ring across its four compass diameters."""
        top = self.points[-1]
        half = len(self.directions) // 2
        return float(np.linalg.norm(top[:half] - top[half:], axis=1).min())

    def to_dict(self) -> dict:
        return {
            "units": "m",
            "directions": list(self.directions),
            "level_names": list(self.level_names),
            "level_heights": self.level_heights.tolist(),
            "points": self.points.tolist(),
            "centre": self.centre.tolist(),
        }


def perceive(
    depth: np.ndarray,
    camera: Camera | Intrinsics,
    mask: np.ndarray | None = None,
    level_fracs: Sequence[float] = DEFAULT_LEVEL_FRACS,
) -> RingCompassSkeleton:
    """The ring-compass skeleton of the container in ``depth``.

    ``camera`` is a posed Camera, or bare Intrinsics (then the world is the table frame).
    ``mask`` (e.g. from FastSAM) replaces the depth-based segmentation when given.
    """
    depth = np.asarray(depth, dtype=float)
    intr = camera.intrinsics if isinstance(camera, Camera) else camera
    if depth.shape != (intr.height, intr.width):
        raise ValueError(f"depth image {depth.shape} does not match intrinsics {(intr.height, intr.width)}")
    if not np.isfinite(depth).any():
        raise ValueError("empty scene: no depth readings (no ray hit anything)")
    if mask is None:
        mask = container_mask(depth, intr)
    mask = np.asarray(mask, dtype=bool)
    plane = table_plane(depth, intr, exclude=mask)
    if not isinstance(camera, Camera):
        camera = Camera(intr, plane.frame())
    hf = height_field(depth, camera, mask, plane)
    z = hf.z[hf.valid]
    floor, rim = (float(v) for v in np.percentile(z, [0.5, 99.5]))
    fracs = np.asarray(level_fracs, dtype=float)
    if not (np.all(np.diff(fracs) > 0) and 0 < fracs[0] and fracs[-1] < 1):
        raise ValueError(f"level fractions {tuple(fracs)}: must increase strictly inside (0, 1)")
    heights = floor + fracs * (rim - floor)
    centroids, points = zip(*(_compass_on_ring(iso_contour(hf, h)) for h in heights))
    centroids = np.array(centroids)
    centre = np.array([centroids[0, 0], centroids[0, 1], floor])
    return RingCompassSkeleton(
        points=np.array(points), level_heights=heights, level_names=_level_names(len(fracs)),
        ring_centroids=centroids, centre=centre, floor_height=floor, rim_height=rim,
    )


def perceive_container(
    container: Container, pixel_size_m: float = 0.5e-3, level_fracs: Sequence[float] = DEFAULT_LEVEL_FRACS
) -> RingCompassSkeleton:
    """Render ``container`` on the table with ``camera_over`` and perceive it (virtual RGB-D)."""
    camera = camera_over(container, pixel_size_m)
    depth = render_depth([container.mesh(), table_mesh()], camera)
    return perceive(depth, camera, level_fracs=level_fracs)


# --- files ------------------------------------------------------------------------------------
def load_depth(path: str | Path) -> np.ndarray:
    """Depth (m) from .npy (float: metres; integer: millimetres) or 16-bit .png (millimetres).

    Zero or non-finite readings become NaN (no return).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npy":
        raw = np.load(path, allow_pickle=False)
        depth = raw.astype(float) * (1e-3 if np.issubdtype(raw.dtype, np.integer) else 1.0)
    elif suffix == ".png":
        from PIL import Image

        with Image.open(path) as im:
            raw = np.asarray(im)
        if raw.ndim != 2 or not np.issubdtype(raw.dtype, np.integer):
            raise ValueError(f"{path}: depth png must be single-channel 16-bit (mm), got {raw.dtype} {raw.shape}")
        depth = raw.astype(float) * 1e-3
    else:
        raise ValueError(f"{path}: depth file type {suffix!r}: allowed .npy, .png")
    if depth.ndim != 2:
        raise ValueError(f"{path}: depth must be a 2-D image, got shape {depth.shape}")
    depth[~np.isfinite(depth) | (depth <= 0)] = np.nan
    return depth


def save_depth(path: str | Path, depth: np.ndarray) -> Path:
    """Write depth (m) as .npy (float metres) or 16-bit .png (millimetres, 0 = no reading)."""
    path = Path(path)
    depth = np.asarray(depth, dtype=float)
    buf = io.BytesIO()
    if path.suffix.lower() == ".npy":
        np.save(buf, depth)
    elif path.suffix.lower() == ".png":
        from PIL import Image

        mm = np.where(np.isfinite(depth), np.round(depth * 1e3), 0)
        if mm.max() > 65535:
            raise ValueError(f"depth {mm.max():g} mm does not fit a 16-bit png")
        Image.fromarray(mm.astype(np.uint16)).save(buf, format="PNG")
    else:
        raise ValueError(f"{path}: depth file type {path.suffix!r}: allowed .npy, .png")
    return atomic_write_bytes(path, buf.getvalue())


def load_mask(path: str | Path) -> np.ndarray:
    """Container mask from .npy or .png: nonzero = container."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        raw = np.load(path, allow_pickle=False)
    elif path.suffix.lower() == ".png":
        from PIL import Image

        with Image.open(path) as im:
            raw = np.asarray(im.convert("L"))
    else:
        raise ValueError(f"{path}: mask file type {path.suffix!r}: allowed .npy, .png")
    return np.asarray(raw) != 0


def load_intrinsics(path: str | Path) -> Camera | Intrinsics:
    """Intrinsics JSON {fx, fy, cx, cy, width, height[, camera_to_world: 4x4]} -> Camera or Intrinsics."""
    data = json.loads(Path(path).read_text())
    missing = [k for k in ("fx", "fy", "cx", "cy", "width", "height") if k not in data]
    if missing:
        raise ValueError(f"{path}: intrinsics lack {', '.join(missing)}")
    intr = Intrinsics(
        float(data["fx"]), float(data["fy"]), float(data["cx"]), float(data["cy"]), int(data["width"]), int(data["height"])
    )
    if "camera_to_world" in data:
        pose = np.asarray(data["camera_to_world"], dtype=float)
        if pose.shape != (4, 4):
            raise ValueError(f"{path}: camera_to_world must be 4x4, got {pose.shape}")
        return Camera(intr, pose)
    return intr


def save_intrinsics(path: str | Path, camera: Camera | Intrinsics) -> Path:
    intr = camera.intrinsics if isinstance(camera, Camera) else camera
    data = intr.to_dict()
    if isinstance(camera, Camera):
        data["camera_to_world"] = camera.camera_to_world.tolist()
    return atomic_write_text(path, json.dumps(data, indent=2) + "\n")


def perceive_files(
    depth_path: str | Path,
    intrinsics_path: str | Path,
    mask_path: str | Path | None = None,
    level_fracs: Sequence[float] = DEFAULT_LEVEL_FRACS,
) -> RingCompassSkeleton:
    """``perceive`` on a depth image, intrinsics (+ pose) JSON and optional mask from files."""
    mask = None if mask_path is None else load_mask(mask_path)
    return perceive(load_depth(depth_path), load_intrinsics(intrinsics_path), mask, level_fracs)
