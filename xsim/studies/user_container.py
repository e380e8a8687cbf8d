"""A container that is none of the twelve, end to end: an elliptical bowl written as an STL in
millimetres, read back as the user's container, scooped with the seed trajectory on each backend
asked; and the same bowl seen by the virtual depth camera and read back from the frame.

``elliptical_bowl`` makes the bowl (a closed solid: inner wall, outer wall offset by the wall
thickness, flat rim top, base slab); ``user_container_study`` runs it and writes
``user-container.json`` (counts, wall times, the container's source) into a reports folder.
"""

from __future__ import annotations

import hashlib
import platform
import time
from pathlib import Path

import numpy as np
import trimesh

from ..user_container import walled_solid

__all__ = ["elliptical_bowl", "write_elliptical_bowl", "seed_clearance", "user_container_study", "summary_markdown"]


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


COMPARE_LEVELS = (0.0, 0.05, 0.1, 0.25, 0.5, 0.75, 1.0)  # level fractions of the mesh where the two walls are compared
COMPARE_AZIMUTHS = 64


def compare_containers(mesh_c, other) -> dict:
    """How a rebuilt container differs from the mesh (mm, deg): rim top, floor, depth, opening,
    and the inner wall's radius from the z axis at ``COMPARE_AZIMUTHS`` azimuths at the heights of
    the mesh's levels ``COMPARE_LEVELS`` (other minus mesh), and the wall's slope from vertical
    between consecutive levels."""
    phi = np.linspace(0.0, 2 * np.pi, COMPARE_AZIMUTHS, endpoint=False)
    z = mesh_c.level_height(np.array(COMPARE_LEVELS))
    r_mesh = np.stack([mesh_c.inner_radius(s, phi) for s in COMPARE_LEVELS])
    r_other = np.stack([other.inner_radius(float(other.level_frac(zk)), phi) for zk in z])
    dr = 1e3 * (r_other - r_mesh)
    slope = [np.degrees(np.arctan2(r[1:] - r[:-1], (z[1:] - z[:-1])[:, None])) for r in (r_mesh, r_other)]
    levels = []
    for k, s in enumerate(COMPARE_LEVELS):
        row = {"level": s, "z_mm": round(1e3 * float(z[k]), 2), "mesh_mean_radius_mm": round(float(1e3 * r_mesh[k].mean()), 2),
               "radius_mean_diff_mm": round(float(dr[k].mean()), 2), "radius_max_abs_diff_mm": round(float(np.abs(dr[k]).max()), 2)}
        if k:
            row.update({"mesh_slope_deg": round(float(slope[0][k - 1].mean()), 1),
                        "slope_mean_diff_deg": round(float((slope[1][k - 1] - slope[0][k - 1]).mean()), 1)})
        levels.append(row)
    def mm(v):
        return round(1e3 * float(v), 2)

    return {"rim_top_mm": [mm(mesh_c.height), mm(other.height)],
            "floor_mm": [mm(mesh_c.base_thickness), mm(other.base_thickness)],
            "inner_depth_mm": [mm(mesh_c.inner_depth), mm(other.inner_depth)],
            "opening_mm": [[mm(mesh_c.opening_x), mm(mesh_c.opening_y)], [mm(other.opening_x), mm(other.opening_y)]],
            "floor_scale_mm": [mm(mesh_c.floor_scale), mm(other.floor_scale)],
            "levels": levels,
            "note": "pairs are [mesh, rebuilt]; radii from the z axis at the mesh's level heights, diff = rebuilt - mesh; "
                    "slope: the wall's angle from vertical between a level and the one below it"}


def _pieces_fit(container, method: str, old: dict | None = None, wall_s: float | None = None,
                cached: bool | None = None) -> dict:
    """How ``method``'s pieces fit ``container`` (``pieces_intrusion``, mm); ``old``: an earlier
    study's figures, kept where they were measured on the same triangles with the same settings."""
    from .. import user_container as uc

    mesh = container.mesh()
    key = {"mesh_sha256": hashlib.sha256(np.ascontiguousarray(mesh.vertices).tobytes()
                                         + np.ascontiguousarray(mesh.faces, np.int64).tobytes()).hexdigest(),
           "method": method,
           "settings": dict(uc.COACD_SETTINGS) if method == "coacd" else dict(uc.SURFACE_PIECES)}
    timing = {"wall_s": wall_s, "cached": cached} if wall_s is not None else {}
    if old and all(old.get(k) == v for k, v in key.items()):
        return {**old, **timing}
    fit = uc.pieces_intrusion(container, uc.convex_pieces_of(mesh, method))
    return {**key, "count": fit["pieces"], **timing,
            "deepest_into_cavity_mm": 1e3 * fit["deepest_m"], "outside_solid_mm": 1e3 * fit["outside_m"],
            "surface_uncovered_mm": 1e3 * fit["uncovered_m"], "surface_spacing_mm": 1e3 * fit["surface_spacing_m"],
            "piece_points": fit["piece_points"], "surface_points": fit["surface_points"]}


def _pieces_label(row: dict) -> str:
    """The collision shapes a row was scooped with (rows written before they were recorded:
    MuJoCo's and PyBullet's were CoACD's pieces, seed 0 unless the row names another)."""
    if "pieces" in row:
        return row["pieces"]
    if row.get("backend") not in ("mujoco", "pybullet"):
        return "triangle mesh"
    c = row.get("container", "")
    return f"coacd seed {c.rsplit(' ', 1)[-1]}" if "CoACD seed" in c else "coacd seed 0"


def seed_clearance(name: str, traj) -> dict:
    """Where the mount comes nearest the container on the seed's planned motion
    (``commanded_mount_clearance``, before any engine), in mm, with the container's half-openings
    along x and y to read it against."""
    from ..containers import get_container
    from ..scoop.pose import commanded_mount_clearance
    from ..scoop.config import ScoopConfig
    from ..scoop.media import scoop_scene
    from ..scoop.trajectory import trajectory_spec

    c = get_container(name)
    scene = scoop_scene(name, "10-balls", trajectory_spec(traj), roll_deg=traj.roll_bucket_deg)
    m = commanded_mount_clearance(scene)
    below = m["below_collision_s"]
    return {"clearance_mm": round(1e3 * m["clearance_m"], 2), "t_s": m["t_s"], "segment": m["segment"],
            "fraction": round(m["fraction"], 2), "n_waypoints": len(traj.waypoints), "direction": traj.direction,
            "mount_vertex": m["mount_vertex"], "mount_point_mm": [round(1e3 * v, 1) + 0.0 for v in m["mount_point"]],
            "nearest_surface_mm": [round(1e3 * v, 1) + 0.0 for v in m["nearest_surface"]],
            "half_opening_mm": [round(500 * c.opening_x, 1), round(500 * c.opening_y, 1)],
            "roll_bucket_deg": traj.roll_bucket_deg, "collision_dist_mm": 1e3 * ScoopConfig().collision_dist_m,
            "below_collision_s": [below[0], below[-1]] if below else None,
            "table_clearance_mm": round(1e3 * m["table_clearance_m"], 1)}


def _clearance_key(which: str, direction: str) -> str:
    return which if direction == "N" else f"{which} along {direction}"


def _old_row(row: dict) -> dict:
    # rows written before seeds and directions were recorded: pour 0, along N
    row = {"seed": 0, "direction": "N", **row, "pieces": _pieces_label(row)}
    row["container"] = row["container"].split(",")[0]
    return row


def user_container_study(out: str | Path, backends: tuple[str, ...] = ("mujoco",), media: str = "10-balls",
                         seeds: tuple[int, ...] = (0,), depth: bool = False, depth_seeds: tuple[int, ...] | None = None,
                         resume: bool = True, coacd_seeds: tuple[int, ...] = (), fit_coacd: bool = False,
                         directions: tuple[str, ...] = ("N",)) -> dict:
    """Write the 130 x 90 x 45 mm bowl into ``out``, load it as the user's container, scoop it with
    the seed trajectory on each backend and pour seed, and (``depth``) scoop the container rebuilt
    from its virtual depth frame on the first backend (pours ``depth_seeds``, default ``seeds``);
    ``out/user-container.json`` holds the counts, wall times and sources, how the convex pieces fit
    each container, and how the rebuilt container's rim, floor and wall differ from the mesh's.
    ``directions``: the compass directions d* of the seed paths scooped (each backend, pour and
    container; the first one is the seed the depth frame's is compared with, and the one the
    CoACD rows use). ``resume``: rows already there for the same files (sha256), backend, pieces,
    media, direction and seed are kept, not run again. ``coacd_seeds``: the mesh again on the
    first backend and first pour, with CoACD's pieces from each of these seeds; ``fit_coacd``: also
    measure how CoACD's pieces (seed 0) fit each container."""
    from .. import user_container as uc
    from ..containers import CONTAINERS, get_container
    from ..io import atomic_write_text, write_json
    from ..scoop.rollout import scoop, seed_trajectory
    from ..scoop.trajectory import trajectory_of
    from ..user_container import convex_cached, mesh_spec

    out = Path(out)
    stl = write_elliptical_bowl(out / "elliptical-bowl-130x90x45mm.stl")
    name = mesh_spec(stl, "mm")
    t0 = time.perf_counter()
    container = get_container(name)
    load_s = time.perf_counter() - t0
    cached = convex_cached(container.mesh())
    t0 = time.perf_counter()
    container.convex_pieces()
    pieces_s = time.perf_counter() - t0
    seeds_by_direction = {d: seed_trajectory(name, direction=d) for d in directions}
    traj, spec = seeds_by_direction[directions[0]]
    old_rows, old_fits = [], {}
    if resume and (out / "user-container.json").is_file():
        import json

        old_doc = json.loads((out / "user-container.json").read_text())
        old_rows = [_old_row(r) for r in old_doc.get("rows", [])]
        old_fits = old_doc.get("convex_pieces", {})
    rows: list[dict] = []
    doc = {"kind": "user-container", "container": container.summary(), "load_s": load_s,
           "convex_pieces": {"method": uc.CONVEX_METHOD, "settings": dict(uc.SURFACE_PIECES),
                             "mesh": _pieces_fit(container, uc.CONVEX_METHOD, old_fits.get("mesh"), pieces_s, cached),
                             "note": "pieces_intrusion: points on the pieces' surfaces outside the solid (in the cavity: "
                                     "inside the rim's section, above the height map), points on the mesh outside every "
                                     "piece; wall_s is the cache's read when cached"},
           "media": media, "trajectory": "the seed (perception of the mesh -> ring compass -> parabola)",
           "roll_bucket_deg": traj.roll_bucket_deg, "machine": platform.processor() or platform.machine(),
           "command": " ".join(["xsim user-container-study", f"--out {out}", *(f"--backend {b}" for b in backends),
                                f"--media {media}", *(f"--seed {k}" for k in seeds),
                                *(f"--direction {d}" for d in directions), *(["--depth"] if depth else []),
                                *(f"--coacd-seed {k}" for k in coacd_seeds), *(["--fit-coacd"] if fit_coacd else [])]),
           "rows": rows}

    def save() -> None:
        write_json(out / "user-container.json", doc)
        atomic_write_text(out / "README.md", summary_markdown(doc, out))

    def run(backend: str, which: str, cname: str, sp, seed: int, pieces: str, direction: str,
            use_cache: bool = True) -> None:
        source = get_container(cname).source
        for r in old_rows:
            if (r["container"], r["backend"], r["seed"], r.get("media", media), r["pieces"], r["direction"]) == \
                    (which, backend, seed, media, pieces, direction) and r.get("source", {}).get("sha256") == source["sha256"]:
                rows.append(r)
                return
        r = scoop(backend, cname, media, sp, seed=seed, roll_deg=traj.roll_bucket_deg if which == "mesh" else None,
                  use_cache=use_cache)
        rows.append({"container": which, "backend": backend, "pieces": pieces, "media": media, "seed": seed,
                     "direction": direction,
                     "scooped": r.scooped, "overflow": r.overflow, "remaining": r.remaining,
                     "through_sheet": r.through_sheet, "collision": r.collision, "unreached": r.unreached,
                     "loss": r.loss, "verdict": r.verdict, "failure": r.failure, "wall_s": r.wall_s, "sim_s": r.sim_s,
                     "min_mount_clearance_mm": r.detail["min_mount_clearance_mm"],
                     "first_collision_s": r.detail["first_collision_s"],
                     "n_particles": r.n_particles, "roll_bucket_deg": r.roll_bucket_deg, "source": source})
        save()

    def own_pieces(backend: str) -> str:
        return _pieces_label({"backend": backend, "pieces": uc.CONVEX_METHOD}) if backend in ("mujoco", "pybullet") \
            else "triangle mesh"

    doc["seed_clearance"] = {_clearance_key("mesh", d): seed_clearance(name, t) for d, (t, _) in seeds_by_direction.items()}
    doc["seed_clearance_builtin"] = {c: seed_clearance(c, trajectory_of(c)) for c in list(CONTAINERS)}
    for backend in backends:
        for d, (_, sp) in seeds_by_direction.items():
            for seed in seeds:
                run(backend, "mesh", name, sp, seed, own_pieces(backend), d)

    def with_coacd(seed: int):
        saved = dict(uc.COACD_SETTINGS), uc.CONVEX_METHOD
        uc.COACD_SETTINGS["seed"], uc.CONVEX_METHOD = int(seed), "coacd"
        return saved

    def restore(saved) -> None:
        uc.COACD_SETTINGS.clear()
        uc.COACD_SETTINGS.update(saved[0])
        uc.CONVEX_METHOD = saved[1]

    for coacd_seed in coacd_seeds:  # a rolled hand kept in memory holds the other pieces: no roll cache
        saved = with_coacd(coacd_seed)
        try:
            run(backends[0], "mesh", name, spec, seeds[0], f"coacd seed {coacd_seed}", directions[0], use_cache=False)
        finally:
            restore(saved)
    if fit_coacd:
        doc["convex_pieces"]["coacd_mesh"] = _pieces_fit(container, "coacd", old_fits.get("coacd_mesh"))
    if depth:
        from ..scoop.depth import depth_spec, render_container_depth

        frame, camera = render_container_depth(name, out / "elliptical-bowl-depth.png")
        dname = depth_spec(frame, camera)
        dc = get_container(dname)
        depth_by_direction = {d: seed_trajectory(dname, direction=d) for d in directions}
        dtraj = depth_by_direction[directions[0]][0]
        doc["depth"] = {"frame": str(frame), "camera": str(camera), "container": dc.summary(),
                        "seed_waypoints_max_diff_mm": float(1e3 * np.abs(dtraj.waypoints - traj.waypoints).max()),
                        "against_mesh": compare_containers(container, dc)}
        doc["seed_clearance"].update({_clearance_key("depth", d): seed_clearance(dname, t)
                                      for d, (t, _) in depth_by_direction.items()})
        doc["convex_pieces"]["depth"] = _pieces_fit(dc, uc.CONVEX_METHOD, old_fits.get("depth"))
        if fit_coacd:
            doc["convex_pieces"]["coacd_depth"] = _pieces_fit(dc, "coacd", old_fits.get("coacd_depth"))
        for d, (_, dspec) in depth_by_direction.items():
            for seed in seeds if depth_seeds is None else depth_seeds:
                run(backends[0], "depth", dname, dspec, seed, own_pieces(backends[0]), d)
    # rows of earlier runs on the same files, not asked for this time, stay
    current = {container.source["sha256"]} | ({get_container(dname).source["sha256"]} if depth else set())
    rows += [r for r in old_rows if r not in rows and r.get("source", {}).get("sha256") in current]
    save()
    return doc


def _fit_sentence(fit: dict) -> str:
    return (f"{fit['count']} pieces reach at most {fit['deepest_into_cavity_mm']:.2f} mm into the cavity "
            f"({fit['outside_solid_mm']:.2f} mm outside the solid anywhere) and leave its surface uncovered by at most "
            f"{fit['surface_uncovered_mm']:.4f} mm ({fit['surface_points']} surface points, "
            f"{fit['surface_spacing_mm']:.1f} mm apart)")


def summary_markdown(doc: dict, out: str | Path | None = None) -> str:
    """The study's document as a short markdown page (every number from ``doc``, and from the
    ``xsim optimize`` runs in ``out/optimize-*/result.json`` where there are any)."""
    c = doc["container"]
    pieces = doc["convex_pieces"]
    settings = pieces.get("settings", {})
    lines = [
        "# A container that is none of the twelve",
        "",
        "Written by `xsim user-container-study` (from `user-container.json` beside this file; rerun it to",
        "refresh; rows already there are kept). The bowl: an ellipse of 130 x 90 mm at the rim, 45 mm deep, 3 mm wall and base",
        "(`xsim.studies.user_container.elliptical_bowl`), written as an STL in mm and read back as the user's",
        f"container: opening {c['opening_x_mm']} x {c['opening_y_mm']} mm, inner depth {c['inner_depth_mm']} mm, "
        f"prior roll {c['angle_initial_deg']} deg (bucket {doc['roll_bucket_deg']:g}).",
        f"Loading and checking it took {doc['load_s']:.1f} s; its convex pieces for MuJoCo ({pieces.get('method', 'coacd')}"
        + (f": the mesh's faces in patches flat within {1e3 * settings['tolerance_m']:g} mm, extruded into the solid"
           if pieces.get("method") == "surface" else "")
        + f") {pieces['mesh'].get('wall_s', 0):.1f} s{' (read from the cache)' if pieces['mesh'].get('cached') else ' (computed)'}"
        f": {_fit_sentence(pieces['mesh'])}.",
    ]
    if "depth" in pieces:
        lines.append(f"The rebuilt container's (`depth`): {_fit_sentence(pieces['depth'])}.")
    for key, what in (("coacd_mesh", "the mesh"), ("coacd_depth", "the rebuilt container")):
        if key in pieces:
            lines.append(f"CoACD's (seed 0) on {what}: {_fit_sentence(pieces[key])}.")
    lines += [
        f"Machine: {doc['machine']}, CPU, shared with other work: wall times vary with its load."
        + (f" Last run as `{doc['command']}`." if doc.get("command") else ""),
        "",
        f"Seed trajectory, {doc['media']}, one row per container, backend, collision shapes, seed path and pour seed "
        "(`surface`: the pieces above; `coacd seed N`: CoACD's; `triangle mesh`: the closed mesh itself; seed path: "
        "the compass direction d* it sweeps, N = +y along the 90 mm axis, E = +x along the 130 mm axis):",
        "",
        "| container | backend | shapes | seed path | pour seed | scooped | overflow | remaining | through sheet | collision | "
        "verdict | wall s |",
        "| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: |",
    ]
    rows = sorted(doc["rows"], key=lambda r: (r["container"] != "mesh", r["backend"], _pieces_label(r) != pieces.get("method"),
                                              _pieces_label(r), r.get("direction", "N") != "N", r.get("direction", "N"),
                                              r.get("seed", 0)))
    for r in rows:
        lines.append(f"| {r['container']} | {r['backend']} | {_pieces_label(r)} | {r.get('direction', 'N')} | "
                     f"{r.get('seed', 0)} | {r['scooped']} | {r['overflow']} | {r['remaining']} | {r['through_sheet']} | "
                     f"{r['collision']} | {r['verdict']} | {r['wall_s']:.0f} |")
    totals: dict[tuple, list[int]] = {}
    for r in rows:
        if _pieces_label(r) == pieces.get("method", "surface") or r["backend"] not in ("mujoco", "pybullet"):
            t = totals.setdefault((r["container"], r["backend"], r.get("direction", "N")), [0, 0, 0])
            t[0], t[1], t[2] = t[0] + r["scooped"], t[1] + r["n_particles"], t[2] + 1
    if totals:
        lines += ["", "Scooped over the pours, per container, backend (its own shapes) and seed path: " + "; ".join(
            f"{c} {b} {d}: {s}/{n} ({k} pour{'s' if k > 1 else ''})" for (c, b, d), (s, n, k) in totals.items()) + "."]
    own = {(r["container"], r["backend"], r.get("direction", "N"), r.get("seed", 0)): r["scooped"] for r in rows
           if _pieces_label(r) == pieces.get("method", "surface")}
    diffs = {}
    for (c, b, d, seed), n in sorted(own.items(), key=lambda kv: kv[0][3]):
        if c == "depth" and ("mesh", b, d, seed) in own:
            diffs.setdefault((b, d), []).append(f"{seed}: {n - own[('mesh', b, d, seed)]:+d}")
    if diffs:
        lines += ["", "The rebuilt container's count minus the mesh's, pour by pour (pour: difference): " + "; ".join(
            f"{b} {d}: {', '.join(v)}" for (b, d), v in diffs.items()) + "."]
        means = []
        for b, d in diffs:
            pours = sorted(seed for (c, b2, d2, seed) in own if c == "mesh" and (b2, d2) == (b, d)
                           and ("depth", b, d, seed) in own)
            mesh_n = np.array([own[("mesh", b, d, k)] for k in pours], float)
            depth_n = np.array([own[("depth", b, d, k)] for k in pours], float)
            means.append(f"{b} {d}: {mesh_n.mean():.2f} / {depth_n.mean():.2f} balls, difference {depth_n.mean() - mesh_n.mean():+.2f}; "
                         f"the mesh's own pours range over {mesh_n.max() - mesh_n.min():.0f} balls")
        lines += ["", "Mean over the same pours (mesh / rebuilt), with the spread of the mesh's own pours, which a "
                      "difference pour by pour cannot be told from (a scoop's count moves by a ball or two with where the "
                      "balls land): " + "; ".join(means) + "."]
    for which, sc in doc.get("seed_clearance", {}).items():
        seg = (f"between waypoints {sc['segment'][0]} and {sc['segment'][1]} (of 0 to {sc['n_waypoints'] - 1}, "
               f"{sc['fraction']:.2f} of the way)" if sc["segment"] else "off the waypoints (approach or lift)")
        if sc["clearance_mm"] <= 0:
            verdict = " It lies inside the container's solid there."
        elif sc["below_collision_s"]:
            verdict = (f" Under the {sc['collision_dist_mm']:g} mm collision distance from t = {sc['below_collision_s'][0]:.3f} "
                       f"to {sc['below_collision_s'][1]:.3f} s: a scoop that follows the plan reads collision 1, a near miss "
                       "(the mount stays outside the solid).")
        else:
            verdict = f" Never under the {sc['collision_dist_mm']:g} mm collision distance."
        lines += ["", f"Where the seed's mount comes nearest the {which.split(' along ')[0]} container on the seed path "
                      f"along {sc['direction']} (`seed_clearance`: the planned motion, the mount at the ideal cone of the "
                      f"roll, before any engine): {sc['clearance_mm']:.2f} mm at t = {sc['t_s']:.3f} s, {seg}; mount "
                      f"vertex {sc['mount_vertex']} at ({', '.join(map(str, sc['mount_point_mm']))}) mm, nearest surface "
                      f"point ({', '.join(map(str, sc['nearest_surface_mm']))}) mm (half-openings x "
                      f"{sc['half_opening_mm'][0]}, y {sc['half_opening_mm'][1]} mm)." + verdict]
    builtin = doc.get("seed_clearance_builtin")
    if builtin:
        lines += ["", "The same reading on the twelve built-in containers' seeds (roll: the seed's bucket; segment: the "
                      "waypoints the mount is between at its nearest; nearest surface point, mm):", "",
                  "| container | roll deg | nearest mm | segment | nearest surface point | under collision distance |",
                  "| --- | ---: | ---: | --- | --- | --- |"]
        for cname, sc in builtin.items():
            seg = f"{sc['segment'][0]}-{sc['segment'][1]}" if sc["segment"] else "-"
            lines.append(f"| {cname} | {sc['roll_bucket_deg']:g} | {sc['clearance_mm']:.2f} | {seg} | "
                         f"({', '.join(map(str, sc['nearest_surface_mm']))}) | {'yes' if sc['below_collision_s'] else 'no'} |")
    if "depth" in doc:
        d = doc["depth"]
        lines += ["", "`depth`: the container rebuilt from the bowl's virtual depth frame "
                      f"(`{Path(d['frame']).name}`, camera `{Path(d['camera']).name}`): the inner wall lofted "
                      f"through the frame's iso-height contours, a {d['container']['wall_thickness_mm']} mm wall "
                      "assumed. Its seed trajectory differs from the mesh's by at most "
                      f"{d['seed_waypoints_max_diff_mm']:.2f} mm at a waypoint."]
        g = d.get("against_mesh")
        if g:
            lines += ["", f"The rebuilt container against the mesh (mesh / rebuilt, mm): rim top {g['rim_top_mm'][0]} / "
                          f"{g['rim_top_mm'][1]}, floor {g['floor_mm'][0]} / {g['floor_mm'][1]}, opening "
                          f"{' x '.join(map(str, g['opening_mm'][0]))} / {' x '.join(map(str, g['opening_mm'][1]))}, "
                          f"mean radius just above the floor {g['floor_scale_mm'][0]} / {g['floor_scale_mm'][1]}. "
                          f"The inner wall's radius from the z axis at {COMPARE_AZIMUTHS} azimuths, at the heights of "
                          "the mesh's levels (diff: rebuilt minus mesh), and its slope from vertical below each level:",
                      "",
                      "| level | z mm | mesh radius mm | mean diff mm | max abs diff mm | mesh slope deg | slope diff deg |",
                      "| ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
            for lv in g["levels"]:
                lines.append(f"| {lv['level']:g} | {lv['z_mm']} | {lv['mesh_mean_radius_mm']} | {lv['radius_mean_diff_mm']} | "
                             f"{lv['radius_max_abs_diff_mm']} | {lv.get('mesh_slope_deg', '')} | {lv.get('slope_mean_diff_deg', '')} |")
    for result in sorted(Path(out).glob("optimize-*/result.json")) if out is not None else []:
        import json

        r = json.loads(result.read_text())
        seed, best, m = r["seed_evaluation"], r["best"], r["manifest"]
        engine_pieces = m["problem"]["backend"] in ("mujoco", "pybullet")
        shapes = (f" ({m['collision_pieces']} pieces)" if "collision_pieces" in m
                  else " (coacd seed 0 pieces, the only ones when it ran)" if engine_pieces else "")
        lines += ["", f"`xsim optimize` on this bowl ({result.parent.name}/): {m['problem']['backend']}{shapes}, "
                      f"{m['problem']['media']}, seed path along {m['problem'].get('direction', 'N')}, popsize "
                      f"{m['budget']['popsize']}, {r['generations_done']} generations, "
                      f"{r['evaluations']} rollouts in {r['wall_s']:.0f} s. Seed: {seed['scooped']}/{seed['n_particles']} "
                      f"scooped, collision {seed['collision']}, loss {seed['loss']:+.2f}; best (generation "
                      f"{r['best_generation']}): {best['scooped']}/{best['n_particles']} scooped, collision "
                      f"{best['collision']}, loss {best['loss']:+.2f}, roll {best['roll_bucket_deg']:g} deg."]
    return "\n".join(lines) + "\n"
