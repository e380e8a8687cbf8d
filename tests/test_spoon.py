"""Claims about the rigid spoon, the second hand model: its geometry matches the rolled cone's
opening and depth, a spoon scene is built only with what its effects name (and refused with sheet
effects, or by a backend that cannot build it), its metrics read the same opening as the sheet's,
and the command line refuses a bad --hand in one line."""

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from xsim.hand_models import HAND_MODELS, ideal_cone, spoon_for
from xsim.metrics import SpoonCrossings
from xsim.scene import SceneError, parse_scene
from xsim.scoop.media import SPOON_SCOOP_EFFECTS, scoop_scene

SPEC = {"waypoints": [(0, 0.03, 0.03), (0, -0.03, 0.03)], "pitch_rad": [0, 0]}


@pytest.mark.parametrize("roll_deg", [20.0, 60.0, 120.0])
def test_spoon_has_the_rolled_cones_opening_and_depth_with_its_lowest_point_at_the_origin(roll_deg):
    cone = ideal_cone(np.deg2rad(roll_deg))
    spoon = spoon_for(cone)
    x = spoon.vertices
    rim = x[spoon.rim]
    assert np.allclose(np.hypot(rim[:, 0], rim[:, 1]), cone.rim_diameter / 2, rtol=1e-12)
    assert np.allclose(rim[:, 2], cone.depth, rtol=1e-12)
    assert np.allclose(x[0], 0.0) and x[:, 2].min() == 0.0  # the bowl's lowest point is the hand origin
    assert np.hypot(x[:, 0], x[:, 1]).max() == pytest.approx(cone.rim_diameter / 2)  # the opening is the widest
    assert x[:, 2].max() == pytest.approx(cone.depth)
    f = spoon.faces
    normals = np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])
    assert (normals[:, 2] > 0).all()  # wound into the bowl, like the sheet


def test_the_scenes_spoon_and_the_sheets_cone_are_one_opening():
    sheet = scoop_scene("bowl-medium", "10-balls", SPEC, roll_deg=60.0)
    spoon = scoop_scene("bowl-medium", "10-balls", SPEC, roll_deg=60.0, hand_model="spoon")
    a, b = sheet.hand_opening(), spoon.hand_opening()
    assert type(a).__name__ == "IdealCone" and type(b).__name__ == "Spoon"
    assert (a.rim_diameter, a.depth) == pytest.approx((b.rim_diameter, b.depth), rel=1e-12)
    assert a.rim_diameter == pytest.approx(sheet.hand_model().cone.rim_diameter)


def test_convex_pieces_cover_the_shell_and_are_as_thick_as_the_spoon():
    spoon = spoon_for(ideal_cone(np.deg2rad(60.0)))
    hulls = [ConvexHull(p) for p in spoon.convex_pieces()]
    rng = np.random.default_rng(0)
    rho = spoon.radius * np.sqrt(rng.uniform(0, 0.99, 400))  # inside the inscribed 32-gon
    phi = rng.uniform(0, 2 * np.pi, 400)
    mid = np.stack([rho * np.cos(phi), rho * np.sin(phi), spoon.height(rho)], axis=1)
    n = spoon.normals(mid)

    def covered(points):
        inside = np.zeros(len(points), bool)
        for h in hulls:
            inside |= (points @ h.equations[:, :3].T + h.equations[:, 3] <= 1e-9).all(axis=1)
        return inside

    t = spoon.thickness
    assert covered(mid).all()  # no gap in the shell
    # the hulls' faces follow the shell's to within 0.2 t (chords of the curved cells)
    assert covered(mid + 0.3 * t * n).all() and covered(mid - 0.3 * t * n).all()
    assert not covered(mid + t * n).any() and not covered(mid - t * n).any()  # thin: about t


def test_a_spoon_scene_with_sheet_effects_or_a_grip_is_refused_by_name():
    spoon = scoop_scene("bowl-medium", "10-balls", SPEC, hand_model="spoon")
    assert not set(spoon.effects.enabled()) & {"sheet_stretch", "sheet_bending", "sheet_damping", "roll_links"}
    assert spoon.hand.model == "spoon" and not spoon.hand.grip
    with pytest.raises(SceneError, match="hand.model = 'spoon' is rigid.*effects.sheet_bending, effects.roll_links"):
        spoon.with_updates(**{"effects.sheet_bending": True, "effects.roll_links": True})
    with pytest.raises(SceneError, match="hand.grip applies only to the sheet"):
        spoon.with_updates(**{"hand.grip": True})
    with pytest.raises(SceneError, match="sheet_stretch"):  # the effects' defaults are the sheet's
        parse_scene({"hand": {"model": "spoon"}})
    with pytest.raises(SceneError, match="hand.model"):
        parse_scene({"hand": {"model": "fork"}})
    assert set(SPOON_SCOOP_EFFECTS) == set(spoon.effects.enabled())


def test_a_backend_without_the_spoon_refuses_it_in_one_line_naming_who_can():
    from xsim.backends.base import get_backend

    from xsim.scene import SHEET_EFFECTS

    spoon = parse_scene({"hand": {"model": "spoon"}, "effects": {name: False for name in SHEET_EFFECTS}})
    static = get_backend("static")
    assert not static.can("spoon") and all(static.can(e) for e in spoon.effects.enabled())
    with pytest.raises(SceneError) as err:
        static.build(spoon)
    msg = str(err.value)
    assert "backend 'static' cannot build hand.model = 'spoon'" in msg and "mujoco" in msg and "\n" not in msg


def test_spoon_crossings_flag_a_ball_through_the_bottom_not_one_over_the_rim():
    spoon = spoon_for(ideal_cone(np.deg2rad(60.0)))
    r = 0.0075
    c = SpoonCrossings(spoon, r)
    a, d = spoon.radius, spoon.depth
    # ball 0 rests in the bowl and then drops through its bottom; ball 1 rolls out over the rim
    # and falls outside; ball 2 stays in the bowl
    path = [
        [[0, 0, 0.012], [0, a - 0.025, spoon.height(a - 0.025) + 0.010], [0, 0, 0.012]],
        [[0, 0, -0.012], [0, a - 0.02, spoon.height(a - 0.02) + 0.012], [0, 0, 0.013]],
        [[0, 0, -0.015], [0, a + 0.004, d + 0.010], [0, 0, 0.012]],
        [[0, 0, -0.020], [0, a + 0.012, d - 0.010], [0, 0, 0.012]],
        [[0, 0, -0.025], [0, a + 0.012, d - 0.030], [0, 0, 0.012]],
    ]
    for step in path:
        through = c.update(None, np.asarray(step, float))
    assert through.tolist() == [True, False, False]
    # the swept test: from above the opening straight to below the bottom in one sample
    s = SpoonCrossings(spoon, r)
    s.update(None, np.array([[0.0, 0.0, d + 0.02]]))
    assert s.update(None, np.array([[0.0, 0.0, -0.02]])).tolist() == [True]


def test_a_ball_in_the_raised_spoon_is_scooped_and_one_beside_it_is_not():
    from xsim.scoop.scoring import classify_particles

    scene = scoop_scene("bowl-medium", "10-balls", SPEC, roll_deg=60.0, hand_model="spoon")
    spoon = scene.spoon_model()
    p = np.array([0.0, 0.0, 0.15])
    pts = np.full((10, 3), [0.3, 0.0, 0.0075])  # on the table
    pts[0] = p + [0, 0, 0.0075 + spoon.thickness / 2]  # on the spoon's bottom
    pts[1] = p + [spoon.radius + 0.02, 0, spoon.depth]  # beside the spoon, above the container
    sim = SimpleNamespace(scene=scene, particles=lambda: pts, world_to_hand=lambda x: np.asarray(x) - p)
    m = classify_particles(sim)
    assert m["scooped"][0] and not m["scooped"][1] and m["overflow"][1]


# --- built on MuJoCo and Warp ---------------------------------------------------------------------
def _backend(name: str):
    pytest.importorskip(name)  # the engine's own package: mujoco, warp
    from xsim.backends.base import get_backend

    return get_backend(name)


def _mujoco():
    return _backend("mujoco")


def test_a_spoon_scene_gets_only_the_contact_objects_its_effects_name():
    b = _mujoco()
    assert b.can("spoon")
    scene = scoop_scene("bowl-medium", "10-balls", SPEC, roll_deg=60.0, hand_model="spoon")
    n_pieces = len(scene.spoon_model().convex_pieces())
    sim = b.build(scene)
    built = sim.contact_objects()
    assert built["balls"] == 10 and built["table"] == 1 and built["container"] >= 1
    assert built["spoon"] == n_pieces and built["self_collision"] == 0
    assert sim.model.nflex == 0 and sim.model.neq == 0  # no sheet, no links, no grip: nothing of the sheet
    no_hand_contact = b.build(scene.with_updates(**{"effects.particle_sheet_contact": False})).contact_objects()
    assert no_hand_contact == {**built, "spoon": 0}
    bare = b.build(scene.with_updates(**{"effects.table": False, "effects.container_contact": False,
                                         "container": None})).contact_objects()
    assert bare == {"balls": 10, "table": 0, "container": 0, "self_collision": 0, "spoon": n_pieces}


@pytest.mark.parametrize("backend", ["mujoco", "warp"])
def test_the_spoon_follows_the_hand_pose_rigidly_and_reports_its_surface(backend):
    from xsim.scoop.pose import hand_rotation

    scene = scoop_scene("bowl-medium", "10-balls", SPEC, roll_deg=60.0, hand_model="spoon")
    sim = _backend(backend).build(scene)
    R, p = hand_rotation(0.4, np.array([0.0, -1.0, 0.0])), np.array([0.01, 0.02, 0.12])
    sim.set_hand_pose(R, p)
    sim.step(2)
    spoon = scene.spoon_model()
    assert np.allclose(sim.sheet_vertices(), spoon.vertices @ R.T + p, atol=1e-9)
    assert np.allclose(sim.apex_position(), p, atol=1e-12)
    assert sim.mount_points().shape == spoon.vertices.shape  # all of it is rigid
    with pytest.raises(SceneError, match="roll links"):
        sim.set_roll_stage(1)


def test_warps_spoon_is_held_particles_with_faces_and_nothing_of_the_sheet():
    b = _backend("warp")
    assert b.can("spoon")
    scene = scoop_scene("bowl-medium", "10-balls", SPEC, roll_deg=60.0, hand_model="spoon")
    spoon = scene.spoon_model()
    sim = b.build(scene)
    m = sim._batch.model
    assert int(m.n_sheet[0]) == len(spoon.vertices) and (m.inv_mass[m.sheet_slice(0)] == 0).all()  # all held
    assert len(m.edges) == len(m.hinges) == len(m.links) == 0  # no springs, hinges or roll links
    assert sim.contact_objects() == {"balls": 10, "table": 1, "container": 1, "self_collision": 0,
                                     "spoon": len(spoon.faces)}
    sim.set_hand_pose(np.eye(3), np.array([0.0, 0.0, 0.2]))
    sim.step(1)  # the engine's own particles are where the hand puts them (not a pose-derived reading)
    assert np.allclose(sim.engine.positions()[m.sheet_slice(0)], spoon.vertices + [0.0, 0.0, 0.2], atol=1e-9)
    off = b.build(scene.with_updates(**{"effects.particle_sheet_contact": False})).contact_objects()
    assert off["spoon"] == 0


# --- the command line ---------------------------------------------------------------------------
def test_a_bad_hand_is_one_line_exit_2_naming_the_allowed_models():
    proc = subprocess.run([sys.executable, "-c", "from xsim.cli import main; main()", "scoop", "--hand", "fork"],
                          capture_output=True, text=True, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and len(lines) == 1, proc.stderr
    assert f"--hand fork: unknown hand model; allowed: {', '.join(HAND_MODELS)}" in lines[0]


def test_optimize_takes_the_spoon_into_its_objective_and_refuses_a_bad_hand():
    from xsim.optimize.problem import OptimizeError, Problem

    problem = Problem("mujoco", "bowl-medium", "10-balls", hand="spoon")
    scene, _ = problem.make_objective().scene(problem.seed_theta())
    assert scene.hand.model == "spoon" and "roll_links" not in scene.effects.enabled()
    assert problem.to_dict()["hand"] == "spoon"
    assert "hand" not in Problem("mujoco", "bowl-medium", "10-balls").to_dict()  # a sheet run's fingerprint as before
    with pytest.raises(OptimizeError, match="hand 'fork'"):
        Problem("mujoco", "bowl-medium", "10-balls", hand="fork")
    proc = subprocess.run([sys.executable, "-c", "from xsim.cli import main; main()", "optimize", "--hand", "fork"],
                          capture_output=True, text=True, timeout=120)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "--hand fork: unknown hand model; allowed: sheet, spoon" in lines[0]


def _seed_poses(container):
    from xsim.scoop.config import ScoopConfig
    from xsim.scoop.pose import UP, hand_rotation, heading
    from xsim.scoop.trajectory import seed_trajectory

    traj, spec = seed_trajectory(container)
    scene = scoop_scene(container, "10-balls", spec, roll_deg=traj.roll_bucket_deg, hand_model="spoon")
    w = np.asarray(traj.waypoints)
    rotations = [hand_rotation(p, heading(w)) for p in traj.pitch_rad[:len(w)]]
    return scene, w + ScoopConfig().apex_offset_m * UP, rotations


def _spoon_margins(scene, poses):
    """Signed distance (m) of the spoon's shell to container solid and table, per pose (R, p):
    to a surface sampling 3x finer than the rule's (about 0.3 mm apart), negative inside."""
    import trimesh
    from scipy.spatial import cKDTree

    from xsim.containers import get_container

    spoon = scene.spoon_model()
    mesh = get_container(scene.container).mesh()
    surface, _ = trimesh.sample.sample_surface_even(mesh, int(mesh.area / 0.08e-6), seed=1)
    x = np.concatenate([spoon.vertices @ R.T + p for R, p in poses])
    d, _ = cKDTree(surface).query(x, distance_upper_bound=0.02)
    d = np.where(mesh.contains(x), -np.minimum(d, 0.02), np.minimum(d, 0.02))
    return np.minimum(d, x[:, 2]).reshape(len(poses), -1).min(axis=1) - spoon.thickness / 2


@pytest.mark.parametrize("container", ["bowl-big", "plate-small"])
def test_the_spoon_is_held_off_the_container_along_its_whole_path(container):
    from xsim.scoop.pose import UP, slerp, spoon_lifts

    scene, apex, rotations = _seed_poses(container)
    clearance = 0.004
    lifts = spoon_lifts(scene, apex, rotations, clearance)
    lifted = apex + lifts[:, None] * UP
    # Between the waypoints, at fractions the rule does not sample, as the motion interpolates.
    between = [(slerp(rotations[i], rotations[i + 1], t), lifted[i] + t * (lifted[i + 1] - lifted[i]))
               for i in range(len(apex) - 1) for t in (1 / 16, 7 / 16, 13 / 16)]
    before = _spoon_margins(scene, list(zip(rotations, apex)))
    after = _spoon_margins(scene, list(zip(rotations, lifted)) + between)
    # Held clear: the rule reads a 0.85 mm surface sampling at 8 poses a segment. (With poses
    # sampled at the waypoints only, 2.2 mm were left here, between waypoints 12 and 13 of bowl-big.)
    assert after.min() >= clearance - 1e-3, after.min()
    if container == "bowl-big":
        assert before.min() < 0  # the sheet's path would put the rigid spoon into the bowl
        assert lifts.max() > 0.02
    else:  # a path the spoon already clears is not moved
        assert before.min() >= clearance and (lifts == 0).all()


def test_a_spoon_scoop_reports_its_lifts_and_reaches_the_lifted_waypoints():
    from xsim.scoop.rollout import scoop

    r = scoop("mujoco", "bowl-medium", "10-balls", hand_model="spoon")
    lifts = r.detail["spoon_lift_mm"]
    assert len(lifts) == r.n_waypoints and max(lifts) > 10 and min(lifts) >= -1e-9
    assert r.unreached == 0 and r.collision == 0 and r.through_sheet == 0
    assert r.scooped + r.overflow + r.remaining == r.n_particles


def test_the_clearance_bounded_by_a_running_minimum_is_exact_below_it():
    from xsim.containers import get_container
    from xsim.scoop.clearance import mount_clearance

    c = get_container("bowl-medium")
    rng = np.random.default_rng(3)
    phi = rng.uniform(0, 2 * np.pi, 2000)  # a spoon's worth of points around the rim, 2-30 mm above it
    rho = c.rim_scale * rng.uniform(0.7, 1.1, phi.size)
    pts = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), c.height + rng.uniform(0.002, 0.03, phi.size)])
    sim = SimpleNamespace(scene=SimpleNamespace(container="bowl-medium"), mount_points=lambda: pts)
    full = mount_clearance(sim)
    assert 0 < full < 0.03
    assert mount_clearance(sim, below=full * 1.01) == full  # a closer pose is found exactly
    assert mount_clearance(sim, below=full * 0.99) >= full * 0.99  # one no closer is not searched for
    assert mount_clearance(sim, below=np.inf) == full
