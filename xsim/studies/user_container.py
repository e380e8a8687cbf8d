"""A container that is none of the twelve, end to end: an elliptical bowl written as an STL in
millimetres, read back as the user's container, scooped with the seed trajectory on each backend
asked; and the same bowl seen by the virtual depth camera and read back from the frame.

``elliptical_bowl`` makes the bowl (a closed solid: inner wall, outer wall offset by the wall
thickness, flat rim top, base slab); ``user_container_study`` runs it and writes
``user-container.json`` (counts, wall times, the container's source) into a reports folder.
"""

from __future__ import annotations

import platform
import time
from pathlib import Path

import numpy as np
import trimesh

from ..user_container import walled_solid

__all__ = ["elliptical_bowl", "write_elliptical_bowl", "user_container_study", "summary_markdown"]


def elliptical_bowl(opening_x_mm: float = 130.0, opening_y_mm: float = 90.0, depth_mm: float = 45.0,
                    wall_mm: float = 3.0, base_mm: float = 3.0, floor_frac: float = 0.45,
                    n_azimuth: int = 128, n_levels: int = 24) -> trimesh.Trimesh:
    """A closed elliptical bowl in millimetres, standing on z = 0: the inner section at level
    t (0 floor, 1 rim) is the ellipse of semi-axes (opening/2) * rho(t), rho = f + (1 - f) t^0.6
    (the wall flares out everywhere and stands steepest at the rim); the outer wall is offset by
    ``wall_mm`` along the ellipse's normal and carried down to the table; the inner floor at
    ``base_mm``, the rim top at ``base_mm + depth_mm``."""
    a, b = opening_x_mm / 2, opening_y_mm / 2
    phi = np.linspace(0.0, 2 * np.pi, n_azimuth, endpoint=False)
    t = np.linspace(0.0, 1.0, n_levels + 1)
    rho = floor_frac + (1 - floor_frac) * t**0.6
    inner = np.stack([a * rho[:, None] * np.cos(phi), b * rho[:, None] * np.sin(phi),
                      np.broadcast_to(base_mm + depth_mm * t[:, None], (len(t), n_azimuth))], -1)
    normal = np.stack([np.cos(phi) / a, np.sin(phi) / b], -1)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    outer = inner.copy()
    outer[..., :2] += wall_mm * normal
    return walled_solid(inner, outer, 0.0, [0, 0, base_mm], [0, 0, 0])


def write_elliptical_bowl(path: str | Path, **sizes) -> Path:
    """``elliptical_bowl(**sizes)`` written (atomically) as a binary STL in millimetres."""
    from ..io import atomic_write_bytes

    return atomic_write_bytes(path, elliptical_bowl(**sizes).export(file_type="stl"))


def user_container_study(out: str | Path, backends: tuple[str, ...] = ("mujoco",), media: str = "10-balls",
                         seeds: tuple[int, ...] = (0,), depth: bool = False, depth_seeds: tuple[int, ...] | None = None,
                         resume: bool = True, coacd_seeds: tuple[int, ...] = ()) -> dict:
    """Write the 130 x 90 x 45 mm bowl into ``out``, load it as the user's container, scoop it with
    the seed trajectory on each backend and pour seed, and (``depth``) scoop the container rebuilt
    from its virtual depth frame on the first backend (pours ``depth_seeds``, default ``seeds``);
    ``out/user-container.json`` holds the counts, wall times and sources. ``resume``: rows already
    there for the same files (sha256), backend, media and seed are kept, not run again.
    ``coacd_seeds``: the mesh again on the first backend and first pour, with convex pieces from
    CoACD run with each of these seeds (how much the count owes to the decomposition)."""
    from ..containers import get_container
    from ..io import atomic_write_text, write_json
    from ..scoop.rollout import scoop, seed_trajectory
    from ..user_container import COACD_SETTINGS as uc_settings
    from ..user_container import convex_cached, mesh_spec, pieces_intrusion

    out = Path(out)
    stl = write_elliptical_bowl(out / "elliptical-bowl-130x90x45mm.stl")
    name = mesh_spec(stl, "mm")
    t0 = time.perf_counter()
    container = get_container(name)
    load_s = time.perf_counter() - t0
    cached = convex_cached(container.mesh())
    t0 = time.perf_counter()
    n_pieces = len(container.convex_pieces())
    pieces_s = time.perf_counter() - t0
    intrusion = pieces_intrusion(container)
    traj, spec = seed_trajectory(name)
    old_rows = []
    if resume and (out / "user-container.json").is_file():
        import json

        old_rows = [{"seed": 0, "media": media, **r}  # rows written before seeds were recorded: pour 0
                    for r in json.loads((out / "user-container.json").read_text()).get("rows", [])]
    rows: list[dict] = []
    doc = {"kind": "user-container", "container": container.summary(), "load_s": load_s,
           "convex_pieces": {"count": n_pieces, "wall_s": pieces_s, "cached": cached,
                             "deepest_into_cavity_mm": 1e3 * intrusion["deepest_m"],
                             "cavity_points_inside_a_piece": intrusion["inside_a_piece"],
                             "cavity_points": intrusion["cavity_points"],
                             "coacd_seed": uc_settings["seed"],
                             "note": "CoACD (xsim.user_container.COACD_SETTINGS); wall_s is the cache's read when cached"},
           "media": media, "trajectory": "the seed (perception of the mesh -> ring compass -> parabola)",
           "roll_bucket_deg": traj.roll_bucket_deg, "machine": platform.processor() or platform.machine(),
           "rows": rows}

    def save() -> None:
        write_json(out / "user-container.json", doc)
        atomic_write_text(out / "README.md", summary_markdown(doc, out))

    def run(backend: str, which: str, cname: str, sp, seed: int, use_cache: bool = True) -> None:
        source = get_container(cname).source
        for r in old_rows:
            if (r.get("container"), r.get("backend"), r.get("seed", 0), r.get("media", media)) == (which, backend, seed, media) \
                    and r.get("source", {}).get("sha256") == source["sha256"]:
                rows.append(r)
                return
        r = scoop(backend, cname, media, sp, seed=seed, roll_deg=traj.roll_bucket_deg if which == "mesh" else None,
                  use_cache=use_cache)
        rows.append({"container": which, "backend": backend, "media": media, "seed": seed, "scooped": r.scooped,
                     "overflow": r.overflow, "remaining": r.remaining, "through_sheet": r.through_sheet,
                     "collision": r.collision, "unreached": r.unreached, "loss": r.loss, "verdict": r.verdict,
                     "failure": r.failure, "wall_s": r.wall_s, "sim_s": r.sim_s, "n_particles": r.n_particles,
                     "roll_bucket_deg": r.roll_bucket_deg, "source": source})
        save()

    for backend in backends:
        for seed in seeds:
            run(backend, "mesh", name, spec, seed)
    from .. import user_container as uc

    for coacd_seed in coacd_seeds:  # a rolled hand kept in memory holds the other pieces: no roll cache
        saved = dict(uc.COACD_SETTINGS)
        uc.COACD_SETTINGS["seed"] = int(coacd_seed)
        try:
            run(backends[0], f"mesh, CoACD seed {coacd_seed}", name, spec, seeds[0], use_cache=False)
        finally:
            uc.COACD_SETTINGS.clear()
            uc.COACD_SETTINGS.update(saved)
    if depth:
        from ..scoop.depth import depth_spec, render_container_depth

        frame, camera = render_container_depth(name, out / "elliptical-bowl-depth.png")
        dname = depth_spec(frame, camera)
        dtraj, dspec = seed_trajectory(dname)
        doc["depth"] = {"frame": str(frame), "camera": str(camera), "container": get_container(dname).summary(),
                        "seed_waypoints_max_diff_mm": float(1e3 * np.abs(dtraj.waypoints - traj.waypoints).max())}
        for seed in seeds if depth_seeds is None else depth_seeds:
            run(backends[0], "depth", dname, dspec, seed)
    # rows of earlier runs on the same files, not asked for this time, stay
    current = {container.source["sha256"]} | ({get_container(dname).source["sha256"]} if depth else set())
    rows += [r for r in old_rows if r not in rows and r.get("source", {}).get("sha256") in current]
    save()
    return doc


def summary_markdown(doc: dict, out: str | Path | None = None) -> str:
    """The study's document as a short markdown page (every number from ``doc``, and from the
    ``xsim optimize`` runs in ``out/optimize-*/result.json`` where there are any)."""
    c = doc["container"]
    lines = [
        "# A container that is none of the twelve",
        "",
        "Written by `xsim user-container-study` (from `user-container.json` beside this file; rerun it to",
        "refresh). The bowl: an ellipse of 130 x 90 mm at the rim, 45 mm deep, 3 mm wall and base",
        "(`xsim.studies.user_container.elliptical_bowl`), written as an STL in mm and read back as the user's",
        f"container: opening {c['opening_x_mm']} x {c['opening_y_mm']} mm, inner depth {c['inner_depth_mm']} mm, "
        f"prior roll {c['angle_initial_deg']} deg (bucket {doc['roll_bucket_deg']:g}).",
        f"Loading and checking it took {doc['load_s']:.1f} s; its {doc['convex_pieces']['count']} convex pieces "
        f"(CoACD) {doc['convex_pieces']['wall_s']:.1f} s"
        f"{' (read from the cache)' if doc['convex_pieces']['cached'] else ' (computed)'}; they reach at most "
        f"{doc['convex_pieces']['deepest_into_cavity_mm']:.1f} mm into the cavity "
        f"({doc['convex_pieces']['cavity_points_inside_a_piece']} of {doc['convex_pieces']['cavity_points']} random "
        f"cavity points lie inside a piece, CoACD seed {doc['convex_pieces'].get('coacd_seed', 0)}). Machine: "
        f"{doc['machine']}, CPU, shared with other work: wall times vary with its load.",
        "",
        f"Seed trajectory, {doc['media']}, one row per backend and pour seed:",
        "",
        "| container | backend | pour seed | scooped | overflow | remaining | through sheet | collision | verdict | wall s |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: |",
    ]
    for r in doc["rows"]:
        lines.append(f"| {r['container']} | {r['backend']} | {r.get('seed', 0)} | {r['scooped']} | {r['overflow']} | {r['remaining']} | "
                     f"{r['through_sheet']} | {r['collision']} | {r['verdict']} | {r['wall_s']:.0f} |")
    if "depth" in doc:
        d = doc["depth"]
        lines += ["", "`depth`: the container rebuilt from the bowl's virtual depth frame "
                      f"(`{Path(d['frame']).name}`, camera `{Path(d['camera']).name}`): the inner wall lofted "
                      f"through the frame's iso-height contours, a {d['container']['wall_thickness_mm']} mm wall "
                      "assumed. Its seed trajectory differs from the mesh's by at most "
                      f"{d['seed_waypoints_max_diff_mm']:.2f} mm at a waypoint."]
    for result in sorted(Path(out).glob("optimize-*/result.json")) if out is not None else []:
        import json

        r = json.loads(result.read_text())
        seed, best, m = r["seed_evaluation"], r["best"], r["manifest"]
        lines += ["", f"`xsim optimize` on this bowl ({result.parent.name}/): {m['problem']['backend']}, "
                      f"{m['problem']['media']}, popsize {m['budget']['popsize']}, {r['generations_done']} generations, "
                      f"{r['evaluations']} rollouts in {r['wall_s']:.0f} s. Seed: {seed['scooped']}/{seed['n_particles']} "
                      f"scooped, collision {seed['collision']}, loss {seed['loss']:+.2f}; best (generation "
                      f"{r['best_generation']}): {best['scooped']}/{best['n_particles']} scooped, collision "
                      f"{best['collision']}, loss {best['loss']:+.2f}, roll {best['roll_bucket_deg']:g} deg."]
    return "\n".join(lines) + "\n"
