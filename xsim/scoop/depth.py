"""A container from one depth frame: perceived as the built-in ones are, and rebuilt as a solid
for simulation.

frame (+ camera intrinsics and pose, + an optional mask) -> ``xsim.scoop.perception.perceive``:
table plane by RANSAC, the container standing above it (or the mask), height field, iso-height
contours, ring compass -> the container's surface, reconstructed from what the camera saw:

- the inner wall lofted through ``LOFT_LEVELS`` iso-height contours between the floor and the
  rim (each resampled at ``LOFT_AZIMUTHS`` azimuths about the lowest contour's centroid, by polar
  interpolation: the sections must be star-shaped about it, as a bowl's are), carried up to the
  rim top;
- the lowest contour closed as the floor, at the floor height the camera saw;
- ASSUMED (the camera sees neither): an outer wall offset from the inner one by
  ``wall_mm`` (default ``DEFAULT_WALL_MM``) along the section's horizontal normal, carried
  straight down to the table, and a base slab filling the floor down to the table.

The reconstruction is then an ordinary user container (``xsim.user_container.MeshContainer``),
checked and placed on the table as a mesh file is; its spec names the frame, the camera file and
the mask with their sha256 (``depth_spec``).

``render_container_depth`` writes a frame of any container (built-in or the user's) as the
virtual depth camera sees it, with its camera file beside it, for a user to compare with their
own camera's and for the tests.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from urllib.parse import quote, urlencode

import numpy as np
import trimesh

__all__ = ["DEFAULT_WALL_MM", "LOFT_LEVELS", "LOFT_AZIMUTHS", "camera_file_for", "depth_spec",
           "render_container_depth", "perceive_frame", "reconstruct", "load_depth_container"]

DEFAULT_WALL_MM = 3.0  # ASSUMED wall thickness of a container seen only from above (the built-ins: 2-3 mm)
LOFT_LEVELS = 24  # iso-height contours the inner wall is lofted through
LOFT_AZIMUTHS = 128  # points per contour
LOFT_RANGE = (0.02, 0.98)  # the lowest and highest contour, as fractions of the observed depth
DEPTH_SUFFIXES = (".png", ".npy")


def camera_file_for(frame: str | Path) -> Path:
    """The camera file written beside a rendered frame: ``NAME.camera.json`` for ``NAME.png``."""
    frame = Path(frame)
    return frame.with_name(frame.stem + ".camera.json")


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def depth_spec(frame: str | Path, camera: str | Path | None, mask: str | Path | None = None,
               wall_mm: float = DEFAULT_WALL_MM) -> str:
    """The spec of a container seen in a depth frame: absolute paths and sha256 of the frame, the
    camera file and the mask, and the assumed wall thickness."""
    from ..user_container import ContainerError

    frame = Path(frame)
    if frame.suffix.lower() not in DEPTH_SUFFIXES:
        raise ContainerError(f"depth frame {frame}: type {frame.suffix or '(none)'!r}; allowed "
                             ".png (16-bit, mm), .npy (float m or integer mm)")
    if not frame.is_file():
        raise ContainerError(f"depth frame {frame}: no such file")
    if camera is None:
        raise ContainerError(f"depth frame {frame}: needs --camera CAMERA.json, the intrinsics (fx, fy, cx, cy, "
                             "width, height in pixels) and optionally the pose camera_to_world (4x4)")
    params = {"camera": str(Path(camera).resolve())}
    for what, p in (("camera", Path(camera)), ("mask", None if mask is None else Path(mask))):
        if p is not None and not p.is_file():
            raise ContainerError(f"{what} file {p}: no such file")
    if mask is not None:
        params["mask"] = str(Path(mask).resolve())
    if not (np.isfinite(wall_mm) and 0.5 <= wall_mm <= 20.0):
        raise ContainerError(f"wall thickness {wall_mm:g} mm: allowed 0.5 to 20 mm")
    params["wall_mm"] = f"{wall_mm:g}"
    params["sha256"] = _sha(frame)
    params["camera_sha256"] = _sha(Path(camera))
    if mask is not None:
        params["mask_sha256"] = _sha(Path(mask))
    return f"{quote(str(frame.resolve()))}?{urlencode(params)}"


def render_container_depth(name: str, out: str | Path, pixel_size_m: float = 0.5e-3) -> tuple[Path, Path]:
    """The virtual depth camera's frame of container ``name`` on the table (``camera_over``:
    straight down, 0.30 m above the rim), written to ``out`` (.png 16-bit mm, or .npy float m),
    and its camera (intrinsics and pose) to ``camera_file_for(out)``. Returns both paths."""
    from ..containers import get_container
    from .perception import camera_over, render_depth, save_depth, save_intrinsics, table_mesh

    c = get_container(name)
    camera = camera_over(c, pixel_size_m)
    depth = render_depth([c.mesh(), table_mesh()], camera)
    out = save_depth(out, depth)
    return out, save_intrinsics(camera_file_for(out), camera)


def _load_camera(path: Path):
    from ..user_container import ContainerError
    from .perception import load_intrinsics

    try:
        return load_intrinsics(path)
    except (ValueError, TypeError, KeyError) as err:  # JSONDecodeError is a ValueError
        raise ContainerError(f"camera file {path.name}: {err}" if path.name not in str(err) else str(err)) from None


def perceive_frame(depth: np.ndarray, camera, mask: np.ndarray | None = None, levels: int = LOFT_LEVELS):
    """(RingCompassSkeleton, contours, camera used, table height): ``perceive`` of the frame and
    ``levels`` iso-height contours (k, 3) of the inner wall from ``LOFT_RANGE``, world frame."""
    from .perception import Camera, container_mask, height_field, iso_contour, perceive, table_plane

    skeleton = perceive(depth, camera, mask)
    intr = camera.intrinsics if isinstance(camera, Camera) else camera
    if mask is None:
        mask = container_mask(depth, intr)
    plane = table_plane(depth, intr, exclude=mask)
    cam = camera if isinstance(camera, Camera) else Camera(intr, plane.frame())
    hf = height_field(depth, cam, mask, plane)
    fracs = np.linspace(*LOFT_RANGE, levels)
    heights = skeleton.floor_height + fracs * (skeleton.rim_height - skeleton.floor_height)
    rings = [iso_contour(hf, h) for h in heights]
    # the table's height in this world: where the camera's ray through the principal point meets it
    ray = cam.rotation @ np.array([0.0, 0.0, 1.0])
    depth_at = -plane.offset / float(plane.normal @ np.array([0.0, 0.0, 1.0]))
    table_z = float((cam.origin + depth_at * ray)[2])
    return skeleton, rings, cam, table_z


def _ring_normals(xy: np.ndarray) -> np.ndarray:
    """Outward unit normals (M, 2) of a closed counter-clockwise ring (M, 2), by central differences."""
    t = np.roll(xy, -1, axis=0) - np.roll(xy, 1, axis=0)
    n = np.stack([t[:, 1], -t[:, 0]], -1)
    return n / np.linalg.norm(n, axis=1, keepdims=True)


def reconstruct(rings: list[np.ndarray], floor_z: float, rim_z: float, wall_m: float,
                table_z: float = 0.0, n_azimuth: int = LOFT_AZIMUTHS) -> trimesh.Trimesh:
    """The closed solid lofted through the inner-wall contours ``rings`` (bottom -> top, each
    (k, 3) at one height), floor at ``floor_z``, rim top at ``rim_z``, an outer wall ``wall_m``
    outside the inner one down to the table at ``table_z``."""
    from ..containers import polygon_area_centroid
    from ..user_container import polar_radius, walled_solid

    centre = polygon_area_centroid(np.asarray(rings[0], float)[:, :2])[1]
    phi = np.linspace(0.0, 2 * np.pi, n_azimuth, endpoint=False)
    u = np.stack([np.cos(phi), np.sin(phi)], -1)
    levels = []
    for ring in rings:
        r = polar_radius(np.asarray(ring, float)[:, :2], centre, phi)
        levels.append(np.c_[centre + r[:, None] * u, np.full(n_azimuth, float(ring[0, 2]))])
    levels.insert(0, np.c_[levels[0][:, :2], np.full(n_azimuth, floor_z)])  # the floor's edge
    levels.append(np.c_[levels[-1][:, :2], np.full(n_azimuth, rim_z)])  # up to the rim top
    inner = np.stack(levels)
    outer = inner.copy()
    for j in range(len(inner)):
        outer[j, :, :2] += wall_m * _ring_normals(inner[j, :, :2])
    mesh = walled_solid(inner, outer, table_z, [centre[0], centre[1], floor_z], [centre[0], centre[1], table_z])
    trimesh.repair.fix_normals(mesh)
    return mesh


def load_depth_container(spec: str):
    """The checked, placed container reconstructed from a depth frame's spec (``depth_spec``)."""
    from ..user_container import ContainerError, MeshContainer, parse_spec
    from .perception import load_depth, load_mask

    frame, params = parse_spec(spec)
    if not frame.is_file():
        raise ContainerError(f"depth frame {frame}: no such file")
    if "camera" not in params:
        raise ContainerError(f"depth frame {frame.name}: needs a camera file (intrinsics and pose)")
    camera_path = Path(params["camera"])
    for what, path, key in (("depth frame", frame, "sha256"), ("camera file", camera_path, "camera_sha256"),
                            ("mask", Path(params["mask"]) if "mask" in params else None, "mask_sha256")):
        if path is None:
            continue
        if not path.is_file():
            raise ContainerError(f"{what} {path}: no such file")
        if params.get(key) and _sha(path) != params[key]:
            raise ContainerError(f"{what} {path} has changed: its sha256 is no longer {params[key][:12]}... "
                                 "(name it again to use it as it is now)")
    try:
        depth = load_depth(frame)
    except (ValueError, OSError) as err:
        raise ContainerError(f"depth frame {frame.name}: {err}") from None
    camera = _load_camera(camera_path)
    mask = None
    if "mask" in params:
        try:
            mask = load_mask(params["mask"])
        except (ValueError, OSError) as err:
            raise ContainerError(f"mask {Path(params['mask']).name}: {err}") from None
    wall_m = float(params.get("wall_mm", DEFAULT_WALL_MM)) * 1e-3
    try:
        skeleton, rings, cam, table_z = perceive_frame(depth, camera, mask)
    except ValueError as err:
        raise ContainerError(f"depth frame {frame.name}: {err}") from None
    mesh = reconstruct(rings, skeleton.floor_height, skeleton.rim_height, wall_m, table_z)
    lo, hi = mesh.bounds
    shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    mesh.apply_translation(shift)
    source = {"type": "depth", "file": str(frame), "sha256": params.get("sha256") or _sha(frame),
              "camera": str(camera_path), "camera_sha256": params.get("camera_sha256") or _sha(camera_path),
              **({"mask": params["mask"], "mask_sha256": params.get("mask_sha256")} if "mask" in params else {}),
              "units": "16-bit png: mm; npy: float m or integer mm",
              "wall_thickness_mm": wall_m * 1e3, "wall_thickness": "assumed (the camera sees only the inner wall)",
              "placed": f"translated by ({', '.join(f'{1e3 * v:.2f}' for v in shift)}) mm from the camera's world "
                        "(underside on the table, centred on the z axis)",
              "rim_compass_mm": np.round(1e3 * (skeleton.points[-1] + shift), 2).tolist()}
    return MeshContainer(spec, mesh, source, wall_thickness=wall_m)
