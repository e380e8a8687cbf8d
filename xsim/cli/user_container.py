"""``xsim user-container-study``: a container none of the twelve, end to end (a report folder)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.table import Table

from .common import _backends, check_output_dir, console

__all__ = ["user_container_study_cmd", "register"]


def user_container_study_cmd(
    out: Annotated[Path, typer.Option(help="report folder")] = Path("reports/user-container"),
    backend: Annotated[Optional[list[str]], typer.Option(help="backend (repeatable); default mujoco")] = None,
    media: Annotated[str, typer.Option(help="media name")] = "10-balls",
    seed: Annotated[Optional[list[int]], typer.Option(help="seed of the particles' pour (repeatable); default 0")] = None,
    coacd_seed: Annotated[Optional[list[int]], typer.Option(help="also scoop the mesh (first backend, first pour) "
                                                                 "with convex pieces from this CoACD seed (repeatable)")] = None,
    fit_coacd: Annotated[bool, typer.Option("--fit-coacd/--no-fit-coacd", help="also measure how CoACD's pieces "
                                                                               "(seed 0) fit each container")] = False,
    depth: Annotated[bool, typer.Option("--depth/--no-depth", help="also scoop the container reconstructed from "
                                                                   "the bowl's virtual depth frame (first backend)")] = False,
    direction: Annotated[Optional[list[str]], typer.Option(help="compass direction d* of the seed path (repeatable: "
                                                                "N, NE, E, SE, S, SW, W, NW); default N")] = None,
) -> None:
    """Scoop a 130 x 90 x 45 mm elliptical bowl, written as an STL and read back as a user's container, with the seed trajectory.

    Counts and wall times go to OUT/user-container.json (rows already there for the same files are kept)."""
    from ..scoop.media import MEDIA
    from ..scoop.perception import COMPASS_DIRECTIONS
    from ..studies.user_container import _pieces_label, user_container_study
    from .common import UserError

    names = _backends(backend or ["mujoco"])
    if media not in MEDIA:
        raise UserError(f"--media {media}: unknown; allowed: {', '.join(MEDIA)}")
    for d in direction or []:
        if d not in COMPASS_DIRECTIONS:
            raise UserError(f"--direction {d}: unknown; allowed: {', '.join(COMPASS_DIRECTIONS)}")
    check_output_dir(out, "--out")
    doc = user_container_study(out, tuple(names), media, tuple(seed or [0]), depth, coacd_seeds=tuple(coacd_seed or ()),
                               fit_coacd=fit_coacd, directions=tuple(dict.fromkeys(direction or ["N"])))
    t = Table(title=f"user container {doc['container']['opening_x_mm']} x {doc['container']['opening_y_mm']} mm, "
                    f"{media}, seed trajectory, roll {doc['roll_bucket_deg']:g} deg")
    for col in ("container", "backend", "shapes", "path", "seed", "scooped", "overflow", "remaining", "through sheet", "collision", "verdict",
                "wall s"):
        t.add_column(col)
    for r in doc["rows"]:
        t.add_row(r["container"], r["backend"], _pieces_label(r), r.get("direction", "N"), str(r.get("seed", 0)), str(r["scooped"]), str(r["overflow"]), str(r["remaining"]),
                  str(r["through_sheet"]), str(r["collision"]), r["verdict"], f"{r['wall_s']:.1f}")
    console.print(t)
    console.print(f"wrote {out / 'user-container.json'}")


def register(main_app: typer.Typer) -> None:
    main_app.command("user-container-study")(user_container_study_cmd)
