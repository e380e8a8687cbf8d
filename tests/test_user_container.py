"""The user's own container from a mesh file: read, checked, placed, and seen by every command as a
built-in container is; bad files refused in one line."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from xsim.cli.main import main
from xsim.containers import CONTAINERS, angle_initial_deg, get_container
from xsim.studies.user_container import elliptical_bowl, write_elliptical_bowl
from xsim.user_container import cone_rim_range_m, mesh_spec


def cli(capsys, *argv) -> tuple[int, str, str]:
    """(exit code, stdout, stderr) of ``xsim argv`` run in this process."""
    try:
        main(list(argv))
        code = 0
    except SystemExit as exit_:
        code = int(exit_.code or 0)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def bowl_stl(tmp_path_factory):
    return write_elliptical_bowl(tmp_path_factory.mktemp("bowl") / "bowl.stl")


def test_mesh_bowl_reads_back_its_opening_depth_and_floor(bowl_stl):
    c = get_container(mesh_spec(bowl_stl, "mm"))
    # the inner rim's ellipse is 130 x 90 mm at the rim top; its section is taken 0.5 mm below it
    assert c.opening_x * 1e3 == pytest.approx(130.0, abs=1.0)
    assert c.opening_y * 1e3 == pytest.approx(90.0, abs=1.0)
    assert c.min_opening == pytest.approx(c.opening_y, abs=1e-3)
    assert c.height * 1e3 == pytest.approx(48.0, abs=1e-6)
    assert c.base_thickness * 1e3 == pytest.approx(3.0, abs=0.1)
    # placed as the built-ins stand: underside on the table, centred on the z axis
    lo, hi = c.mesh().bounds
    assert lo[2] == pytest.approx(0.0, abs=1e-9) and np.allclose(lo[:2] + hi[:2], 0.0, atol=1e-9)
    # the prior roll is the largest cone through the 90 mm opening
    assert angle_initial_deg(c) == pytest.approx(360 * (1 - c.min_opening / 0.1), abs=1e-9)


def test_user_container_is_in_the_registry_without_joining_its_listing(bowl_stl):
    name = mesh_spec(bowl_stl, "mm")
    assert name in CONTAINERS and CONTAINERS[name].source["units"] == "mm"
    assert list(CONTAINERS) == list(dict.fromkeys(CONTAINERS))[:12] and len(CONTAINERS) == 12
    assert "nosuch.stl?units=mm" not in CONTAINERS


def test_spec_names_the_file_hash_and_a_changed_file_is_refused(tmp_path):
    path = write_elliptical_bowl(tmp_path / "b.stl")
    name = mesh_spec(path, "mm")
    assert "units=mm" in name and "sha256=" in name
    write_elliptical_bowl(path, depth_mm=40.0)
    with pytest.raises(ValueError, match="has changed"):
        get_container(name)


def test_mesh_container_pours_and_builds_a_scoop_scene(bowl_stl):
    from xsim.placement import container_starts
    from xsim.scoop.media import scoop_scene
    from xsim.scoop.rollout import seed_trajectory

    name = mesh_spec(bowl_stl, "mm")
    traj, spec = seed_trajectory(name)
    scene = scoop_scene(name, "10-balls", spec, roll_deg=traj.roll_bucket_deg)
    starts = container_starts(scene)
    mesh = scene.container_model().mesh()
    assert len(starts) == 10 and not mesh.contains(starts).any()
    # the seed runs rim to rim through the floor centre along N-S (the 90 mm axis)
    assert traj.waypoints[0, 1] * 1e3 == pytest.approx(45.0, abs=2.0)
    assert traj.waypoints[-1, 1] * 1e3 == pytest.approx(-45.0, abs=2.0)
    assert traj.waypoints[:, 2].min() * 1e3 == pytest.approx(3.0, abs=0.5)


def test_scene_file_names_a_mesh_relative_to_itself_with_its_units(tmp_path, bowl_stl):
    from xsim.scene import SceneError, load_scene

    (tmp_path / "bowl.stl").write_bytes(bowl_stl.read_bytes())
    body = ('[effects]\ncontainer_contact = true\n')
    (tmp_path / "s.toml").write_text(f'container = "bowl.stl"\ncontainer_units = "mm"\n{body}')
    scene = load_scene(tmp_path / "s.toml")
    assert scene.container_model().source["file"] == str((tmp_path / "bowl.stl").resolve())
    (tmp_path / "t.toml").write_text(f'container = "bowl.stl"\n{body}')
    with pytest.raises(SceneError, match="container_units"):
        load_scene(tmp_path / "t.toml")


def test_trajectory_export_names_the_containers_source(tmp_path, capsys, bowl_stl):
    code, _, err = cli(capsys, "trajectory-export", str(tmp_path / "t.json"), "--container", str(bowl_stl),
                       "--container-units", "mm")
    assert code == 0, err
    doc = json.loads((tmp_path / "t.json").read_text())
    assert doc["container"]["sha256"] == mesh_spec(bowl_stl, "mm").rsplit("sha256=", 1)[1]
    assert doc["container"]["units"] == "mm" and doc["container"]["file"] == str(bowl_stl.resolve())
    code, _, err = cli(capsys, "trajectory-export", str(tmp_path / "t.csv"), "--container", str(bowl_stl),
                       "--container-units", "mm")
    assert code == 0, err
    assert any(line.startswith("# container: type mesh") and "units mm" in line
               for line in (tmp_path / "t.csv").read_text().splitlines())


# --- bad input: one line, exit 2, nothing written -----------------------------------------------
def _box(path):
    trimesh.creation.box(extents=(100.0, 100.0, 50.0)).export(path)


def _narrow(path):
    write_elliptical_bowl(path, opening_x_mm=60.0, opening_y_mm=50.0, depth_mm=30.0)


def _tube(path):
    trimesh.creation.annulus(r_min=45.0, r_max=50.0, height=40.0).export(path)


def _upside_down(path):
    m = elliptical_bowl()
    m.apply_transform(trimesh.transformations.rotation_matrix(np.pi, [1, 0, 0]))
    m.export(path)


def _not_a_mesh(path):
    path.write_text("a shopping list, not a mesh\n")


def _open_surface(path):
    m = elliptical_bowl()
    m.update_faces(np.arange(len(m.faces)) != 0)  # one triangle missing: not closed
    m.export(path)


@pytest.mark.parametrize("make, units, message", [
    (_not_a_mesh, "mm", "holds no triangles (not a .stl mesh)"),
    (_box, "mm", "no opening facing up"),
    (_upside_down, "mm", "no opening facing up"),
    (_tube, "mm", "no floor"),
    (_open_surface, "mm", "not a closed solid"),
    (_narrow, "mm", "too narrow for the hand: its narrowest opening is 49.7 mm (59.7 x 49.7 mm), the hand's cone "
                    "rim spans 66.7 mm (roll 120 deg) to 94.4 mm (roll 20 deg)"),
    (write_elliptical_bowl, "m", "136 x 96 x 48 m with units m: larger than 1 m; is the file in mm?"),
])
def test_bad_container_file_is_one_line_exit_2_and_nothing_written(tmp_path, capsys, make, units, message):
    path = tmp_path / "c.stl"
    make(path)
    out = tmp_path / "t.json"
    code, _, err = cli(capsys, "trajectory-export", str(out), "--container", str(path), "--container-units", units)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and message in lines[0], err
    assert "Traceback" not in err and not out.exists()


@pytest.mark.parametrize("argv, message", [
    (["--container", "{stl}"], "give --container-units mm or m"),
    (["--container", "bowl-medium", "--container-units", "mm"], "applies to a mesh file, not to the built-in"),
    (["--container", "{stl}", "--container-units", "inch"], "container units 'inch': allowed mm, m"),
    (["--container", "nosuch.stl", "--container-units", "mm"], "nosuch.stl: no such file"),
])
def test_bad_container_options_are_one_line_exit_2(tmp_path, capsys, bowl_stl, argv, message):
    argv = [a.format(stl=bowl_stl) for a in argv]
    code, _, err = cli(capsys, "trajectory-export", str(tmp_path / "t.json"), *argv)
    assert code == 2 and len(err.strip().splitlines()) == 1 and message in err, err
    assert not (tmp_path / "t.json").exists()


def test_cone_rim_range_is_the_developable_cones_at_the_roll_limits():
    lo, hi = cone_rim_range_m()
    assert (lo * 1e3, hi * 1e3) == pytest.approx((66.67, 94.44), abs=0.01)


# --- convex pieces --------------------------------------------------------------------------------
def _check_pieces_fit(c, n: int) -> dict:
    """The pieces' fit to the container's mesh, checked against the bound their settings give."""
    from xsim.scoop.media import MEDIA
    from xsim.user_container import SURFACE_PIECES, pieces_intrusion

    fit = pieces_intrusion(c, n=n)
    # a patch's vertices lie within the tolerance of its plane and its outline is convex within
    # it: the piece stands off the faces by at most about twice that
    bound = 2.5 * SURFACE_PIECES["tolerance_m"]
    assert fit["deepest_m"] < bound, fit
    # every sampled point of the surface lies inside a piece (to rounding), the samples far closer
    # together than a ball: no ball passes between the pieces
    ball = MEDIA["10-balls"]["diameter"]
    assert fit["uncovered_m"] < 1e-9 and fit["surface_spacing_m"] < ball / 4, fit
    return fit


def test_surface_pieces_follow_the_mesh_and_cover_it(tmp_path):
    path = write_elliptical_bowl(tmp_path / "coarse.stl", n_azimuth=48, n_levels=8)
    c = get_container(mesh_spec(path, "mm"))
    pieces = c.convex_pieces()
    assert all(p.is_watertight and p.volume > 0 for p in pieces)
    assert len(pieces) < len(c.mesh().faces) / 2  # near-flat neighbours share a piece
    _check_pieces_fit(c, 6000)


# --- a container from a depth frame -------------------------------------------------------------
@pytest.fixture(scope="module")
def bowl_frame(tmp_path_factory, bowl_stl):
    from xsim.scoop.depth import render_container_depth

    return render_container_depth(mesh_spec(bowl_stl, "mm"), tmp_path_factory.mktemp("frame") / "bowl.png")


def test_render_depth_writes_the_frame_and_its_camera_beside_it(tmp_path, capsys):
    from xsim.scoop.perception import load_depth, load_intrinsics

    code, _, err = cli(capsys, "containers", "--render-depth", "bowl-small", str(tmp_path / "f.png"))
    assert code == 0, err
    camera = load_intrinsics(tmp_path / "f.camera.json")
    depth = load_depth(tmp_path / "f.png")
    assert depth.shape == (camera.intrinsics.height, camera.intrinsics.width)
    # straight down from 0.30 m above the 30 mm rim: the table reads 330 mm, the floor 328
    assert np.nanmax(depth) == pytest.approx(0.330, abs=1e-3) and np.nanmin(depth) == pytest.approx(0.300, abs=1e-3)


def test_depth_frame_reads_back_the_meshs_rim_and_seed(bowl_stl, bowl_frame):
    from xsim.scoop.depth import depth_spec
    from xsim.scoop.perception import perceive_files
    from xsim.scoop.rollout import seed_trajectory
    from xsim.scoop.trajectory import build_trajectory, fit_seed

    mesh_name = mesh_spec(bowl_stl, "mm")
    mesh_c = get_container(mesh_name)
    frame, camera = bowl_frame
    skeleton = perceive_files(frame, camera)
    # the frame's top ring-compass points against the mesh's section at the same height
    top = skeleton.points[-1]
    truth = mesh_c.inner_compass_points(float(mesh_c.level_frac(top[0, 2])))
    assert np.linalg.norm(top - truth, axis=1).max() < 2e-3
    # and against the rim itself (its section just below the rim top), horizontally
    rim = mesh_c.inner_compass_points(1.0)
    assert np.linalg.norm(top[:, :2] - rim[:, :2], axis=1).max() < 2e-3
    mesh_traj, _ = seed_trajectory(mesh_name)
    from_frame = build_trajectory(fit_seed(skeleton), None, angle_initial_deg(mesh_c))
    assert np.linalg.norm(from_frame.waypoints - mesh_traj.waypoints, axis=1).max() < 3e-3
    # the container rebuilt from the frame: closed, the same opening and depth, the same seed
    depth_name = depth_spec(frame, camera)
    c = get_container(depth_name)
    assert c.mesh().is_watertight and c.source["type"] == "depth" and c.source["wall_thickness_mm"] == 3.0
    assert (c.opening_x, c.opening_y, c.inner_depth) == pytest.approx(
        (mesh_c.opening_x, mesh_c.opening_y, mesh_c.inner_depth), abs=1.5e-3)
    depth_traj, _ = seed_trajectory(depth_name)
    assert depth_traj.roll_bucket_deg == mesh_traj.roll_bucket_deg
    assert np.linalg.norm(depth_traj.waypoints - mesh_traj.waypoints, axis=1).max() < 3e-3


@pytest.mark.slow
def test_depth_frames_rebuild_has_pieces_that_follow_its_surface(bowl_frame):
    from xsim.scoop.depth import depth_spec

    _check_pieces_fit(get_container(depth_spec(*bowl_frame)), 20000)


def _table_only(tmp_path):
    from xsim.scoop.perception import camera_looking_down, render_depth, save_depth, save_intrinsics, table_mesh

    camera = camera_looking_down((0.0, 0.0), 0.3, 0.1, 1e-3)
    frame = save_depth(tmp_path / "table.png", render_depth([table_mesh()], camera))
    return frame, save_intrinsics(tmp_path / "table.camera.json", camera)


def test_bad_depth_input_is_one_line_exit_2_and_nothing_written(tmp_path, capsys, bowl_frame):
    frame, camera = bowl_frame
    out = tmp_path / "t.json"
    table, table_camera = _table_only(tmp_path)
    (tmp_path / "bad.camera.json").write_text('{"fx": 500, "fy": 500}')
    cases = [
        (["--depth", str(frame)], "needs --camera CAMERA.json"),
        (["--depth", str(table), "--camera", str(table_camera)], "no container in the depth image"),
        (["--depth", str(frame), "--camera", str(tmp_path / "bad.camera.json")], "lack cx, cy, width, height"),
        (["--camera", str(camera)], "--camera and --mask go with --depth FRAME"),
        (["--depth", str(frame), "--camera", str(camera), "--container-units", "mm"], "applies to a --container mesh"),
    ]
    for argv, message in cases:
        code, _, err = cli(capsys, "trajectory-export", str(out), *argv)
        lines = err.strip().splitlines()
        assert code == 2 and len(lines) == 1 and message in lines[0], (argv, err)
        assert not out.exists()


def test_depth_export_names_the_frame_and_camera(tmp_path, capsys, bowl_frame):
    frame, camera = bowl_frame
    code, _, err = cli(capsys, "trajectory-export", str(tmp_path / "t.json"), "--depth", str(frame),
                       "--camera", str(camera))
    assert code == 0, err
    source = json.loads((tmp_path / "t.json").read_text())["container"]
    assert source["type"] == "depth" and source["file"] == str(frame.resolve())
    assert source["camera"] == str(camera.resolve()) and len(source["camera_sha256"]) == 64


def test_select_reads_scoops_on_the_users_container_and_names_it():
    from xsim.studies.select import select_backend

    from test_select import validate_doc  # the synthetic validate document of the select tests

    source = {"type": "mesh", "file": "/data/my-bowl.stl", "sha256": "ab" * 32, "units": "mm"}
    scoop = {"backend": "mujoco", "container": "/data/my-bowl.stl?units=mm&sha256=" + "ab" * 32, "media": "10-balls",
             "scooped": 7, "overflow": 3, "remaining": 0, "through_sheet": 0, "n_particles": 10, "verdict": "ok",
             "wall_s": 60.0, "container_source": source}
    doc = select_backend([validate_doc(), scoop], task="scoop")
    assert doc["containers"] == [source]
    mujoco = next(r for r in doc["ranking"] if r["backend"] == "mujoco")
    assert any(r.startswith("scoop on my-bowl.stl (mesh, sha256 abababab): 7/10 scooped") for r in mujoco["reasons"])
    assert mujoco["numbers"]["scoops"][0]["container_source"] == source


def test_mesh_containers_inner_radius_is_the_bowls_ellipse(bowl_stl):
    c = get_container(mesh_spec(bowl_stl, "mm"))
    phi = np.linspace(0.0, 2 * np.pi, 13)
    r = c.inner_radius(1.0, phi)
    a, b = c.opening_x / 2, c.opening_y / 2
    ellipse = a * b / np.hypot(b * np.cos(phi), a * np.sin(phi))
    assert np.abs(r - ellipse).max() < 0.5e-3


def test_the_seeds_collision_is_the_mount_passing_the_far_rim_of_the_axis_it_sweeps(bowl_stl):
    """The seed follows the rim it perceives, not a circle: along N it sweeps the 90 mm axis, and
    the mount's nearest approach is on the way out, over the rim's inner edge at that axis's far
    end, outside the solid; along E (the 130 mm axis) the mount keeps more room."""
    from xsim.scoop.pose import commanded_mount_clearance
    from xsim.scoop.config import ScoopConfig
    from xsim.scoop.media import scoop_scene
    from xsim.scoop.trajectory import trajectory_of, trajectory_spec

    name = mesh_spec(bowl_stl, "mm")
    c = get_container(name)
    near = {}
    for direction in ("N", "E"):
        traj = trajectory_of(name, direction=direction)
        near[direction] = commanded_mount_clearance(
            scoop_scene(name, "10-balls", trajectory_spec(traj), roll_deg=traj.roll_bucket_deg))
    n = near["N"]
    x, y, z = n["nearest_surface"]
    assert 0 < n["clearance_m"] and n["segment"][0] >= len(traj.waypoints) // 2, n
    assert abs(x) < 1e-3 and abs(y + c.opening_y / 2) < 1e-3 and abs(z - c.height) < 1e-3, n
    assert near["E"]["clearance_m"] > n["clearance_m"] + 1e-3 and near["E"]["clearance_m"] >= ScoopConfig().collision_dist_m


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    from xsim.studies.user_container import user_container_study

    return user_container_study(tmp_path_factory.mktemp("study"), ("mujoco",), depth=True, directions=("N", "E"))


@pytest.mark.slow
@pytest.mark.xfail(reason="measured with the surface pieces: the seed along N (the 90 mm axis) scoops 0, 1, 0, 0 balls over "
                          "pours 0-3 (4, 1, 3 on 0-2 with CoACD's pieces, which reach 3.3 mm into the cavity; Warp's "
                          "triangle mesh 0, 0, 6, 5); its collision 1 is the mount passing 2.7 mm from the far rim on "
                          "the way out, not contact. Along E (the 130 mm axis) it scoops 7, 5, 7, 5 "
                          "(reports/user-container)", strict=False)
def test_elliptical_bowl_scoops_on_mujoco_with_the_seed_trajectory(study):
    mesh = next(r for r in study["rows"] if r["container"] == "mesh")
    assert mesh["verdict"] == "ok" and mesh["scooped"] >= 1, mesh


@pytest.mark.slow
def test_elliptical_bowl_scoops_on_mujoco_with_the_seed_along_its_long_axis(study):
    mesh = next(r for r in study["rows"] if r["container"] == "mesh" and r["direction"] == "E")
    assert mesh["verdict"] == "ok" and mesh["scooped"] >= 1 and mesh["collision"] == 0, mesh


@pytest.mark.slow
def test_the_scoops_mount_clearance_is_the_planned_one(study):
    """The grip is held at the ideal cone, so the mount's clearance measured in the scoop is the one
    its plan predicts (``seed_clearance``), on the mesh and on the container rebuilt from the frame."""
    for which in ("mesh", "depth"):
        for direction, key in (("N", which), ("E", f"{which} along E")):
            row = next(r for r in study["rows"] if r["container"] == which and r["direction"] == direction)
            assert row["min_mount_clearance_mm"] == pytest.approx(study["seed_clearance"][key]["clearance_mm"], abs=0.5)


@pytest.mark.slow
def test_depth_frames_rebuild_scoops_within_one_ball_of_the_mesh_on_mujoco(study):
    mesh, depth = (next(r for r in study["rows"] if r["container"] == k) for k in ("mesh", "depth"))
    assert depth["verdict"] == "ok" and abs(depth["scooped"] - mesh["scooped"]) <= 1, (mesh, depth)
    assert study["depth"]["seed_waypoints_max_diff_mm"] < 3.0


@pytest.mark.slow
@pytest.mark.parametrize("backend, shapes", [("mujoco", "pieces"), ("pybullet", "pieces"), ("warp", "mesh")])
def test_every_backend_builds_the_users_container_from_its_mesh(bowl_stl, backend, shapes):
    from xsim.backends.base import BackendUnavailable, get_backend
    from xsim.scoop.media import scoop_scene
    from xsim.scoop.rollout import seed_trajectory

    try:
        engine = get_backend(backend)
    except BackendUnavailable as err:
        pytest.skip(str(err))
    name = mesh_spec(bowl_stl, "mm")
    traj, spec = seed_trajectory(name)
    c = get_container(name)
    sim = engine.build(scoop_scene(name, "10-balls", spec, roll_deg=traj.roll_bucket_deg))
    expected = len(c.convex_pieces()) if shapes == "pieces" else 1
    assert sim.contact_objects()["container"] == expected


def test_depth_with_a_mask_rebuilds_the_bowl_and_writes_it_as_an_stl(tmp_path, capsys, bowl_stl, bowl_frame):
    from PIL import Image

    from xsim.scoop.perception import load_depth

    frame, camera = bowl_frame
    depth = load_depth(frame)
    mask = np.isfinite(depth) & (depth < np.nanmax(depth) - 1.5e-3)  # nearer than the table: the bowl
    Image.fromarray((mask * 255).astype(np.uint8)).save(tmp_path / "mask.png")
    out = tmp_path / "rebuilt.stl"
    code, stdout, err = cli(capsys, "containers", "--depth", str(frame), "--camera", str(camera),
                            "--mask", str(tmp_path / "mask.png"), "--write-mesh", str(out))
    assert code == 0, err
    assert "3 mm wall thickness" in " ".join(stdout.split())
    rebuilt = get_container(mesh_spec(out, "mm"))
    original = get_container(mesh_spec(bowl_stl, "mm"))
    assert (rebuilt.opening_x, rebuilt.opening_y, rebuilt.inner_depth) == pytest.approx(
        (original.opening_x, original.opening_y, original.inner_depth), abs=1.5e-3)


def test_an_optimisations_manifest_names_a_user_containers_collision_pieces(bowl_stl):
    # which convex pieces stand in for a user's mesh is part of the problem on MuJoCo and PyBullet
    from xsim.optimize.problem import Budget, Problem
    from xsim.optimize.run_folder import manifest_of
    from xsim.user_container import CONVEX_METHOD

    spec = f"{bowl_stl}?units=mm"
    budget = Budget(popsize=2, generations=1)
    assert manifest_of(Problem("mujoco", spec, "10-balls"), budget, True)["collision_pieces"] == CONVEX_METHOD
    assert "collision_pieces" not in manifest_of(Problem("warp", spec, "10-balls"), budget, True)
    assert "collision_pieces" not in manifest_of(Problem("mujoco", "bowl-medium", "10-balls"), budget, True)
