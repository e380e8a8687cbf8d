"""``xsim scoop``, ``xsim containers``, ``xsim trajectory-export``: the scooping commands.

Registered on the main CLI by ``register(app)``. Units at this edge: --params takes the paper's
theta = (k1 [1/m], k2 [1/m], a1 [m], b1 [m], dangle [deg]); tables print millimetres.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.markup import escape
from rich.console import Console
from rich.table import Table

from .container_option import Camera, ContainerUnits, Depth, Mask, container_name, container_source

__all__ = ["app", "register", "scoop", "containers", "trajectory_export", "parse_params"]

app = typer.Typer(add_completion=False)
console = Console()


def _user_error(msg: str) -> Exception:
    from .common import UserError

    return UserError(msg)


def parse_params(text: str | None):
    """theta from "k1,k2,a1,b1,dangle" (five finite numbers), None for no text."""
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 5:
        raise _user_error(f"--params {text}: need 5 comma-separated numbers k1,k2,a1,b1,dangle, got {len(parts)}")
    try:
        values = [float(p) for p in parts]
    except ValueError:
        raise _user_error(f"--params {text}: not numbers; need k1,k2,a1,b1,dangle") from None
    if not all(math.isfinite(v) for v in values):
        raise _user_error(f"--params {text}: values must be finite")
    return values


def _check(backend: str, container: str, media: str | None) -> None:
    from ..backends.base import REGISTRY
    from ..containers import CONTAINERS
    from ..scoop.media import MEDIA

    if backend not in REGISTRY:
        raise _user_error(f"--backend {backend}: unknown; registered: {', '.join(REGISTRY)}")
    if container not in CONTAINERS:
        raise _user_error(f"--container {container}: unknown; allowed: {', '.join(CONTAINERS)}")
    if media is not None and media not in MEDIA:
        raise _user_error(f"--media {media}: unknown; allowed: {', '.join(MEDIA)}")


def check_hand(hand: str) -> str:
    """``hand`` if it names a hand model (xsim.hand_models.HAND_MODELS), else a one-line user error."""
    from ..hand_models import HAND_MODELS

    if hand not in HAND_MODELS:
        raise _user_error(f"--hand {hand}: unknown hand model; allowed: {', '.join(HAND_MODELS)}")
    return hand


def _trajectory(container: str, params, direction: str, n_waypoints: int, speed: float | None):
    from ..scoop.trajectory import seed_trajectory

    try:
        return seed_trajectory(container, params, direction, n_waypoints, speed)
    except ValueError as err:  # e.g. a b1 whose curve never reaches the anchors, a bad direction
        raise _user_error(f"cannot build the trajectory for {container}: {err}") from None


@app.command()
def scoop(
    backend: Annotated[str, typer.Option(help="backend name")] = "mujoco",
    container: Annotated[str, typer.Option(help="container name (xsim containers) or a mesh file (.stl, .obj, "
                                                ".ply) with --container-units")] = "bowl-medium",
    container_units: ContainerUnits = None,
    depth: Depth = None,
    camera: Camera = None,
    mask: Mask = None,
    media: Annotated[str, typer.Option(help="10-balls, 20-balls or rice (rice-150, rice-600: the same 50 g in "
                                            "other grain counts)")] = "10-balls",
    params: Annotated[Optional[str], typer.Option(help="k1,k2,a1,b1,dangle (1/m, 1/m, m, m, deg); default: the seed")] = None,
    trajectory: Annotated[Optional[Path], typer.Option(help="trajectory JSON (a TrajectorySpec or a fixture) instead")] = None,
    direction: Annotated[str, typer.Option(help="compass direction d* of the seed path")] = "N",
    json_path: Annotated[Optional[Path], typer.Option("--json", help="write the result as JSON")] = None,
    seed: Annotated[int, typer.Option(help="seed of the particles' pour")] = 0,
    hand: Annotated[str, typer.Option(help="hand model: sheet (the soft SCU-Hand) or spoon (a rigid spoon of "
                                           "the rolled cone's opening and depth)")] = "sheet",
    frames: Annotated[Optional[Path], typer.Option(help="write side views of the motion (container section, hand, "
                                                        "particles) to this PNG")] = None,
    frames_every: Annotated[float, typer.Option(help="seconds of motion between two side views")] = 0.4,
    apex_offset_mm: Annotated[Optional[float], typer.Option(help="height of the hand's apex (the mount) above each "
                                                                 "waypoint, mm; default: the rollout's 20 mm")] = None,
) -> None:
    """Roll the hand, let the media settle, follow the scoop trajectory, lift; count and score."""
    from ..io import write_json
    from ..scoop.config import ScoopConfig
    from ..scoop.rollout import scoop as run

    from .common import check_output_file

    container = container_name(container, container_units, depth, camera, mask)
    _check(backend, container, media)
    check_hand(hand)
    if json_path is not None:
        check_output_file(json_path, "--json")
    recorder = None
    if frames is not None:
        from ..scoop.frames import FrameRecorder

        check_output_file(frames, "--frames")
        if not frames_every > 0:
            raise _user_error(f"--frames-every {frames_every:g}: expected a positive number of seconds")
        recorder = FrameRecorder(frames_every)
    theta = parse_params(params)
    config = ScoopConfig()
    if apex_offset_mm is not None:
        if not (math.isfinite(apex_offset_mm) and 0.0 <= apex_offset_mm <= 100.0):
            raise _user_error(f"--apex-offset-mm {apex_offset_mm:g}: expected 0 to 100 mm")
        config = dataclasses.replace(config, apex_offset_m=apex_offset_mm / 1e3)
    roll = None
    if trajectory is not None:
        if theta is not None:
            raise _user_error("--params and --trajectory exclude each other")
        spec, roll = _load_trajectory(trajectory)
    else:
        traj, spec = _trajectory(container, theta, direction, 21, None)
        roll = traj.roll_bucket_deg
    with console.status(f"scooping {container} with {media} on {backend}" + (" (rigid spoon)" if hand == "spoon" else "")):
        r = run(backend, container, media, spec, roll_deg=roll, seed=seed, hand_model=hand, observer=recorder,
                config=config)
    doc = r.as_dict()
    doc["container_source"] = container_source(container)
    what = "rigid spoon of the cone at" if hand == "spoon" else "roll"
    t = Table(title=f"{container}, {media}, {backend}, {what} {r.roll_bucket_deg:g} deg")
    for col in ("scooped", "overflow", "remaining", "through sheet", "collision", "unreached", "loss", "n", "verdict",
                "wall s", "sim s"):
        t.add_column(col, justify="left" if col == "verdict" else "right")
    t.add_row(str(r.scooped), str(r.overflow), str(r.remaining), str(r.through_sheet), str(r.collision),
              str(r.unreached), f"{r.loss:+.3f}", str(r.n_particles), r.verdict, f"{r.wall_s:.1f}", f"{r.sim_s:.2f}")
    t.add_row(*gram_cells(r), *[""] * 7)
    t.caption = grams_caption(r)
    console.print(t)
    for line in loss_explained(r):
        console.print(line, highlight=False, markup=False, soft_wrap=True)
    if r.failure:
        console.print(f"[red]failed:[/] {escape(r.failure)}")
    elif r.through_sheet:
        console.print(f"[red]flagged:[/] {r.through_sheet} of {r.n_particles} particle(s) passed through the sheet "
                      "(an engine failure: the counts are not to be trusted)")
    if json_path is not None:
        write_json(json_path, doc)
        console.print(f"wrote {json_path}")
    if recorder is not None:
        from ..io import atomic_write_bytes
        from ..scoop.frames import frames_png

        title = (f"{container}, {media}, {backend}, {hand} at roll {r.roll_bucket_deg:g} deg, pour {seed}: "
                 f"scooped {r.scooped}, spilled {r.overflow}, remaining {r.remaining} of {r.n_particles}")
        atomic_write_bytes(frames, frames_png(recorder, title, fates=r.particle_fates,
                                              phase_ends_s=r.detail["phase_ends_s"]))
        console.print(f"wrote {frames} ({len(recorder.frames)} side views)")


def gram_cells(r) -> list[str]:
    """The table's second row under scooped, overflow, remaining and through sheet: each count's
    mass in grams (``scooped_g`` etc. of the result), e.g. ``20.0``."""
    from ..scoop.config import COUNT_KEYS

    return [f"{getattr(r, f'{k}_g'):.1f}" for k in COUNT_KEYS]


def grams_caption(r) -> str:
    """One line under the table: the particle mass and the total the four masses sum to."""
    from ..scoop.config import COUNT_KEYS

    total = sum(getattr(r, f"{k}_g") for k in COUNT_KEYS)
    each = total / r.n_particles if r.n_particles else 0.0
    return (f"second row: grams (count x {each:.4g} g per particle); the four sum to {total:.2f} g "
            f"({r.n_particles} particles)")


def loss_explained(r) -> list[str]:
    """What the scoop table's columns mean, and the loss as its weighted terms (four, and a fifth
    where particles passed through the sheet)."""
    from ..scoop.config import ScoopConfig
    from ..scoop.scoring import loss_terms

    c = ScoopConfig()
    w = c.weights
    through = getattr(r, "through_sheet", 0)
    terms = loss_terms(r.scooped, r.overflow, r.collision, r.unreached, r.n_particles, r.n_waypoints, w, through)
    extra = (f" + {w.w2:g} x {through}/{r.n_particles} through the sheet ({terms['through_sheet']:+.3f})"
             if through else "")
    return [
        f"scooped: held in the cone above the rim; overflow: outside the container; remaining: still in it; "
        f"through sheet: passed through the sheet, not over the rim (an engine failure; flagged); "
        f"collision: the mount came within {1e3 * c.collision_dist_m:g} mm of the container or table; "
        f"unreached: waypoints the apex missed by more than {1e3 * c.unreached_tol_m:g} mm",
        f"loss {r.loss:+.3f} = -{w.w1:g} x {r.scooped}/{r.n_particles} scooped ({terms['scooped']:+.3f}) "
        f"+ {w.w2:g} x {r.overflow}/{r.n_particles} overflow ({terms['overflow']:+.3f}) "
        f"+ {w.w3:g} x {r.collision} collision ({terms['collision']:+.3f}) "
        f"+ {w.lam:g} x {r.unreached}/{r.n_waypoints} unreached ({terms['unreached']:+.3f}){extra}; "
        f"the best is {-w.w1:+g}: every particle scooped, nothing spilled, no collision, every waypoint reached",
    ]


def _load_trajectory(path: Path):
    """(TrajectorySpec, roll_deg or None) from a TrajectorySpec JSON or a fixture holding one."""
    from pydantic import ValidationError

    from ..scene import TrajectorySpec

    if not path.is_file():
        raise _user_error(f"--trajectory {path}: no such file")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise _user_error(f"--trajectory {path}: not valid JSON: {err}") from None
    data = doc.get("trajectory", doc) if isinstance(doc, dict) else doc
    try:
        return TrajectorySpec.model_validate(data), doc.get("roll_deg") if isinstance(doc, dict) else None
    except ValidationError as err:
        first = err.errors()[0]
        raise _user_error(f"--trajectory {path}: {'.'.join(map(str, first['loc']))}: {first['msg']}") from None


@app.command()
def containers(
    render_depth: Annotated[Optional[tuple[str, Path]], typer.Option(
        "--render-depth", metavar="NAME OUT", help="write the virtual depth camera's frame of container NAME (a "
                                                   "built-in, or a mesh file with --container-units) to OUT (.png "
                                                   "16-bit mm, or .npy float m) and its camera beside it "
                                                   "(OUT-stem.camera.json)")] = None,
    container_units: ContainerUnits = None,
    depth: Depth = None,
    camera: Camera = None,
    mask: Mask = None,
    write_mesh: Annotated[Optional[Path], typer.Option(
        "--write-mesh", help="with --depth: write the reconstructed container as an STL in mm")] = None,
) -> None:
    """The twelve containers with their sizes and prior roll, a user's container read from a depth frame, or a container's rendered depth frame.

    ``--depth`` reads a frame (with ``--camera``, optionally ``--mask``); ``--render-depth`` writes one."""
    from ..containers import containers_table

    if render_depth is not None:
        from ..scoop.depth import camera_file_for, render_container_depth
        from .common import check_output_file

        name, out = render_depth
        if out.suffix.lower() not in (".png", ".npy"):
            raise _user_error(f"--render-depth {name} {out}: suffix must be .png or .npy")
        check_output_file(out, "--render-depth")
        check_output_file(camera_file_for(out), "--render-depth")
        name = container_name(name, container_units, option="--render-depth")
        frame, cam = render_container_depth(name, out)
        console.print(f"wrote {frame} and {cam} (the camera: intrinsics and camera_to_world)")
        return
    if depth is not None or camera is not None or mask is not None:
        from ..containers import get_container

        if write_mesh is not None:
            from .common import check_output_file

            if write_mesh.suffix.lower() != ".stl":
                raise _user_error(f"--write-mesh {write_mesh}: suffix must be .stl")
            check_output_file(write_mesh, "--write-mesh")
        if depth is None:
            raise _user_error("--camera and --mask go with --depth FRAME")
        name = container_name("", container_units, depth, camera, mask)
        c = get_container(name)
        rows = [{**c.summary(), "name": depth.name}]
        caption = (f"reconstructed from the frame: the inner wall as seen, the {c.wall_thickness * 1e3:g} mm wall "
                   "thickness assumed")
        t = Table(title=f"container seen in {depth.name} (mm): rim ring-compass points")
        for col in ("direction", "x", "y", "z"):
            t.add_column(col, justify="right")
        from ..containers import COMPASS_DIRECTIONS

        for d, p in zip(COMPASS_DIRECTIONS, c.source["rim_compass_mm"]):
            t.add_row(d, *(f"{v:.1f}" for v in p))
        console.print(t)
        if write_mesh is not None:
            from ..io import atomic_write_bytes

            mesh = c.mesh()
            mesh.apply_scale(1e3)
            atomic_write_bytes(write_mesh, mesh.export(file_type="stl"))
            console.print(f"wrote {write_mesh} (mm; the wall thickness {c.wall_thickness * 1e3:g} mm is assumed)")
    else:
        rows = containers_table()
        caption = "sizes are xsim's assumptions: the paper gives no container dimensions (validation/containers.md)"
    t = Table(title="containers (mm)", caption=caption)
    cols = ("name", "opening_x_mm", "opening_y_mm", "min_opening_mm", "floor_scale_mm", "height_mm",
            "inner_depth_mm", "wall_thickness_mm", "base_thickness_mm", "angle_initial_deg")
    heads = ("name", "open x", "open y", "min open", "floor", "height", "depth", "wall", "base", "roll0 deg")
    for head in heads:
        t.add_column(head, justify="right", no_wrap=head == "name")
    for row in rows:
        t.add_row(*[str(row[c]) for c in cols])
    console.print(t)


@app.command("trajectory-export")
def trajectory_export(
    out: Annotated[Path, typer.Argument(help="output file: .json or .csv")],
    container: Annotated[str, typer.Option(help="container name or a mesh file with --container-units")] = "bowl-medium",
    container_units: ContainerUnits = None,
    depth: Depth = None,
    camera: Camera = None,
    mask: Mask = None,
    params: Annotated[Optional[str], typer.Option(help="k1,k2,a1,b1,dangle; default: the seed")] = None,
    direction: Annotated[str, typer.Option(help="compass direction d* of the seed path")] = "N",
    n_waypoints: Annotated[int, typer.Option(help="waypoints along the curve")] = 21,
) -> None:
    """Write the scoop trajectory for a robot controller: per waypoint the path point and the poses.

    The poses are the hand's (apex) and the flange's (the 45-degree mount), with the pitch and the roll
    bucket."""
    from ..io import atomic_write_text

    container = container_name(container, container_units, depth, camera, mask)
    _check("mujoco", container, None)
    if n_waypoints < 2:
        raise _user_error(f"--n-waypoints {n_waypoints}: need at least 2")
    suffix = out.suffix.lower()
    if suffix not in (".json", ".csv"):
        raise _user_error(f"{out}: suffix must be .json or .csv")
    from .common import check_output_file

    check_output_file(out, "")
    traj, spec = _trajectory(container, parse_params(params), direction, n_waypoints, None)
    rows = controller_rows(spec, traj.roll_bucket_deg)
    if suffix == ".json":
        doc = traj.to_dict()
        doc["speed_m_per_s"] = spec.speed
        doc["container"] = container_source(container)
        doc["controller"] = {
            "frames": "world: z up, table at z = 0; quaternions (w, x, y, z), hand -> world",
            "hand_pose": "apex of the cone (the hand frame's origin), carried apex_offset_m above each waypoint; "
                         "hand +z = cone axis out of the opening (xsim/scoop.py)",
            "flange_pose": "robot flange = hand pose * inverse(flange_to_hand) (tool mounted 45 deg, 150 mm)",
            "rows": rows,
        }
        atomic_write_text(out, json.dumps(doc, indent=2) + "\n")
    else:
        cols = list(rows[0])
        source = ", ".join(f"{k} {v}" for k, v in container_source(container).items())
        lines = [f"# {line}" for line in CSV_HEADER] + [f"# container: {source}", ",".join(cols)]
        lines += [",".join(_fmt(row[c]) for c in cols) for row in rows]
        atomic_write_text(out, "\n".join(lines) + "\n")
    console.print(f"wrote {out} ({len(rows)} waypoints, roll bucket {traj.roll_bucket_deg:g} deg)")


# Decimals per unit: 0.1 um in metres; 1e-9 rad and 1e-9 of a unit quaternion (a few nm at the flange).
DECIMALS = {"m": 7, "rad": 9, "q": 9}
CSV_HEADER = (
    "xsim scoop trajectory for a robot controller, one row per waypoint (lines starting with # are comments)",
    "frame: world, z up, table at z = 0, N = +y, E = +x; units in the column names (m, rad, deg);",
    f"positions rounded to {DECIMALS['m']} decimals of a metre, angles and quaternions to {DECIMALS['rad']}",
    "hand_q*: the hand (apex) orientation, hand -> world, (w, x, y, z); flange_*: the robot flange pose, "
    "the tool mounted 45 deg, 150 mm",
)


def _fmt(v) -> str:
    return f"{v:.9g}" if isinstance(v, float) else str(v)


def _rounded(name: str, value: float) -> float:
    """``value`` of column ``name`` rounded to its unit's decimals (no negative zero)."""
    unit = "q" if "_q" in name else name.rsplit("_", 1)[-1]
    return round(value, DECIMALS[unit]) + 0.0 if unit in DECIMALS else value


def controller_rows(spec, roll_bucket_deg: float) -> list[dict]:
    """One flat dict per waypoint: path point, apex and flange position and quaternion, pitch;
    rounded per unit (``DECIMALS``)."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from ..scoop.config import ScoopConfig
    from ..scoop.pose import flange_pose, hand_rotation, heading

    w = np.asarray(spec.waypoints, float)
    f = heading(w)
    offset = ScoopConfig().apex_offset_m
    rows = []
    for i, (p, pitch) in enumerate(zip(w, spec.pitch_rad)):
        R = hand_rotation(pitch, f)
        apex = p + np.array([0.0, 0.0, offset])
        T = flange_pose(R, apex)
        qh = Rotation.from_matrix(R).as_quat(scalar_first=True)
        qf = Rotation.from_matrix(T[:3, :3]).as_quat(scalar_first=True)
        row = {"index": i, "x_m": p[0], "y_m": p[1], "z_m": p[2], "pitch_rad": float(pitch)}
        row.update({f"apex_{k}_m": float(v) for k, v in zip("xyz", apex)})
        row.update({f"hand_q{k}": float(v) for k, v in zip("wxyz", qh)})
        row.update({f"flange_{k}_m": float(v) for k, v in zip("xyz", T[:3, 3])})
        row.update({f"flange_q{k}": float(v) for k, v in zip("wxyz", qf)})
        row["roll_bucket_deg"] = float(roll_bucket_deg)
        rows.append({k: _rounded(k, v) if isinstance(v, float) else v for k, v in row.items()})
    return rows


def register(main_app: typer.Typer) -> None:
    """Add this module's commands to the main ``xsim`` app."""
    main_app.registered_commands.extend(app.registered_commands)
