"""The container options every scooping command shares: a built-in name, the user's mesh file with
its units, or the user's depth frame with its camera file (and a mask).

``container_name`` turns them into the name the registry knows (``xsim.containers.CONTAINERS``:
a built-in name, or a user container's spec, checked here, before anything runs) or a one-line
user error.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from .common import UserError

__all__ = ["ContainerUnits", "Depth", "Camera", "Mask", "container_name", "container_source", "container_label"]

ContainerUnits = Annotated[Optional[str], typer.Option(
    "--container-units", help="unit of a --container mesh file's coordinates: mm or m (required with a file: "
                              "xsim does not guess)")]
Depth = Annotated[Optional[Path], typer.Option(
    "--depth", help="a depth frame of the container on the table instead of --container: 16-bit .png "
                    "(mm) or .npy (float m); needs --camera")]
Camera = Annotated[Optional[Path], typer.Option(
    "--camera", help="the depth frame's camera: JSON {fx, fy, cx, cy, width, height[, camera_to_world 4x4]}")]
Mask = Annotated[Optional[Path], typer.Option(
    "--mask", help="the container's pixels in the depth frame (.png or .npy, nonzero = container); default: "
                   "what stands above the fitted table plane")]


def container_name(container: str, units: str | None = None, depth: Path | None = None,
                   camera: Path | None = None, mask: Path | None = None, option: str = "--container") -> str:
    """The registry name of the container options, checked (the container loads), or a UserError."""
    from ..containers import CONTAINERS, get_container, user_container_loader
    from ..user_container import MESH_SUFFIXES, mesh_spec

    if depth is not None:
        if units is not None:
            raise UserError("--container-units applies to a --container mesh file, not to --depth (a depth frame "
                            "states its unit: 16-bit png in mm, float npy in m)")
        from ..scoop.depth import depth_spec

        try:
            name = depth_spec(depth, camera, mask)
            get_container(name)
        except ValueError as err:
            raise UserError(str(err)) from None
        return name
    if camera is not None or mask is not None:
        raise UserError("--camera and --mask go with --depth FRAME")
    if dict.__contains__(CONTAINERS, container):
        if units is not None:
            raise UserError(f"--container-units {units}: applies to a mesh file, not to the built-in {container}")
        return container
    if Path(container).suffix.lower() in MESH_SUFFIXES:
        if units is None:
            raise UserError(f"{option} {container}: give --container-units mm or m (the unit of the file's "
                            "coordinates; xsim does not guess)")
        try:
            name = mesh_spec(container, units)
            get_container(name)
        except ValueError as err:
            raise UserError(str(err)) from None
        return name
    if user_container_loader(container) is None:
        return container  # not a file: the command's own check names the built-in containers
    try:
        get_container(container)  # a spec written out in full (from a result)
    except ValueError as err:
        raise UserError(f"{option} {container}: {err}") from None
    return container


def container_source(name: str) -> dict:
    """Where the container came from, for a result or an exported trajectory."""
    from ..containers import CONTAINERS, get_container

    if dict.__contains__(CONTAINERS, name):
        return {"type": "built-in", "name": name, "sizes": "xsim's own (validation/containers.md)"}
    return dict(get_container(name).source)


def container_label(name: str) -> str:
    """A short name for file and folder names: a built-in name as is, a user container's file stem
    and the first 8 hex digits of its hash."""
    from ..containers import CONTAINERS

    if dict.__contains__(CONTAINERS, name):
        return name
    source = container_source(name)
    return f"{Path(source.get('file', 'user')).stem}-{source.get('sha256', '')[:8]}"
