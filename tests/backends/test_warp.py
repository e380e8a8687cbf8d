"""Claims about the Warp backend's internals (the shared claims are the contract, tests/backends):
the abstract sheet's energy exactly, batch settings, snapshots per scene, free modes, the bowl."""

from pathlib import Path

import numpy as np
import pytest

wp = pytest.importorskip("warp")

from xsim.backends.warp import WarpBackend, elastic_energy_and_gradient  # noqa: E402
from xsim.backends.warp.kernels import face_is_clear, section_distance  # noqa: E402
from xsim.backends.warp.step import FACE_CHUNK, chunk_bound_at, chunk_is_clear  # noqa: E402
from xsim.hand_models import reference_energy_and_gradient  # noqa: E402
from xsim.scene import SceneError, parse_scene, roll_scene  # noqa: E402


# float32 compiles Warp's kernels a second time (about half a minute on a fresh machine, where the
# default run otherwise uses only float64): -m slow.
@pytest.mark.parametrize("dtype", [np.float64, pytest.param(np.float32, marks=pytest.mark.slow)])
def test_solver_energy_and_forces_equal_the_numpy_reference(dtype):
    hand = roll_scene(60).hand_model()
    rng = np.random.default_rng(1)
    # The ideal cone, stretched and shaken so that every spring and hinge carries load.
    x = hand.cone.positions(hand.mesh) * 1.01 + rng.normal(0, 3e-4, (hand.mesh.n_vertices, 3))
    e_ref, g_ref = reference_energy_and_gradient(x, hand.params)
    e, g = elastic_energy_and_gradient(x, hand.params, dtype=dtype)
    assert abs(e - e_ref) / abs(e_ref) < 1e-4
    assert np.linalg.norm(g - g_ref) / np.linalg.norm(g_ref) < 1e-4


def test_batched_worlds_must_share_numerical_settings():
    a = roll_scene(60)
    b = a.model_copy(update={"settings": {"warp": {"dt": 0.002}}})
    with pytest.raises(SceneError, match="dt"):
        WarpBackend.build_batch([a, b])


def test_a_restored_state_resumes_exactly_where_it_stopped():
    scene = roll_scene(60)
    sim = WarpBackend.build(scene)
    for k in (1, 2):
        sim.set_roll_stage(k)
        sim.step(40)
    state = sim.get_state()
    sim.step(30)
    straight_on = sim.sheet_vertices()
    sim.set_state(state)  # the same simulation, rewound
    assert sim.stage == 2 and sim.steps_taken == 80
    sim.step(30)
    assert np.array_equal(sim.sheet_vertices(), straight_on)
    fresh = WarpBackend.build(scene)  # a new simulation of the same scene
    fresh.set_state(state)
    fresh.step(30)
    assert np.array_equal(fresh.sheet_vertices(), straight_on)


def test_a_state_from_another_scene_is_refused():
    state = WarpBackend.build(roll_scene(60)).get_state()
    other = WarpBackend.build(roll_scene(60).with_updates(**{"hand.sheet.rings": "coarse"}))
    with pytest.raises(ValueError, match="particles"):
        other.set_state(state)


def test_the_hanging_cone_does_not_spin_about_its_axis():
    # Held by its apex alone, the cone's spin about the vertical is a free mode: no torque acts
    # on it, so it must stay at rest. XPBD's position updates add angular momentum at second
    # order (about 0.2 rad/s at the end of a roll-60 settle before the correction).
    sim = WarpBackend.build(roll_scene(60, grip=False))
    for k in range(1, sim.hand.schedule.steps + 1):
        sim.set_roll_stage(k)
        sim.step(100)
    m = sim.hand.params.mass
    x = sim.sheet_in_hand_frame()
    v = sim.engine.velocities()[: len(m)] @ sim._hand_R
    spin = np.sum(m * (x[:, 0] * v[:, 1] - x[:, 1] * v[:, 0])) / np.sum(m * (x[:, :2] ** 2).sum(1))
    assert abs(spin) < 0.01, spin


def _bowl_scene(count=1):
    return parse_scene({
        "name": "bowl", "container": "bowl-medium", "balls": {"count": count},
        "hand": {"sheet": {"rings": "coarse"}, "position": (0.0, 0.0, 0.3)},
        "effects": {"particles": True, "container_contact": True, "table": True, "friction": True},
    })


def _drop(sim, seconds=0.6):
    sim.release_particles()
    sim.step(int(round(seconds / sim.dt)))
    return sim.particles()


def test_a_ball_dropped_into_the_bowl_rests_on_its_inner_floor():
    scene = _bowl_scene()
    bowl = scene.container_model()
    sim = WarpBackend.build(scene)
    r = scene.balls.diameter / 2
    ball = _drop(sim)[0]
    assert abs(ball[2] - (bowl.base_thickness + r)) < 0.5e-3, ball
    level = float(bowl.level_frac(ball[2]))
    assert np.hypot(ball[0], ball[1]) < float(bowl.inner_radius(level, np.arctan2(ball[1], ball[0]))) - r + 1e-4
    assert np.linalg.norm(sim.engine.velocities()[sim._batch.model.ball_slice(0)]) < 1e-2
    assert sim.diagnostics().max_penetration < 0.5e-3


def test_a_ball_dropped_beside_the_bowl_lands_on_the_table():
    scene = _bowl_scene()
    sim = WarpBackend.build(scene)
    state = sim.get_state()
    i = sim._batch.model.ball_slice(0).start
    for key in ("x", "target", "target_prev"):
        state["engine"][key][i] = (0.09, 0.0, 0.05)  # 30 mm outside the 58.5 mm rim
    sim.set_state(state)
    ball = _drop(sim)[0]
    assert abs(ball[2] - scene.balls.diameter / 2) < 0.5e-3, ball
    assert np.hypot(ball[0], ball[1]) > 0.0585


def _fold_and_drop(self_collision: bool, steps: int, **settings) -> tuple[float, int, np.ndarray]:
    """A flat sheet folded in half 1 mm above itself, the folded half thrown at the other at 1 m/s:
    the least separation (m) of a folded vertex from the one beneath it after ``steps`` ms, how
    many of them ended beneath it (through the sheet), and the sheet's vertices."""
    scene = roll_scene(60.0, gravity=False, grip=False).with_updates(**{
        "effects.sheet_self_collision": self_collision, "hand.sheet.rings": 2, "hand.sheet.rim_steps": 24})
    sim = WarpBackend.build(scene, **settings)
    eng, sl = sim.engine, sim._batch.model.sheet_slice(sim._world)
    state = eng.get_state()
    x, v = np.asarray(state["x"], float), np.asarray(state["v"], float)
    flat = x[sl] - x[sl][sim.hand.mesh.apex]
    _, _, axes = np.linalg.svd(flat)
    u, n = axes[0], axes[2]  # an in-plane axis through the apex; the sheet's normal
    a = flat @ u
    top = a > 1e-9
    folded = x[sl].copy()
    folded[top] -= 2 * a[top, None] * u - 1e-3 * n
    vs = v[sl]
    vs[top] = -1.0 * n
    x[sl], v[sl] = folded, vs
    eng.set_state({**state, "x": x, "v": v, "target": x.copy(), "target_prev": x.copy()})
    below = np.flatnonzero(~top)
    far = np.flatnonzero(top & (np.abs(a) > 0.4 * np.abs(a).max()))
    under = [below[np.argmin(np.linalg.norm(folded[below] - (folded[i] - 1e-3 * n), axis=1))] for i in far]
    sim.step(steps)
    y = sim.sheet_vertices()
    sep = np.array([(y[i] - y[j]) @ n for i, j in zip(far, under)])
    return float(sep.min()), int((sep < 0).sum()), y


def test_sheet_self_collision_keeps_a_folded_sheet_a_thickness_above_itself():
    gap, through, _ = _fold_and_drop(False, 3)
    assert through > 0 and gap < -1e-3  # without the effect the folded half passes through the other
    for steps in (1, 3):
        gap, through, _ = _fold_and_drop(True, steps)
        assert through == 0 and gap >= 0.95 * 0.2e-3  # the sheet's 0.2 mm thickness


def test_a_batch_on_a_card_rolls_on_roll_device_and_a_bad_roll_device_is_refused():
    scene = roll_scene(60).with_updates(**{"settings.warp": {"device": "cuda", "roll_device": "cpu"}})
    assert WarpBackend.phase1_overrides(scene) == {"device": "cpu"}  # phase 1 on the CPU, the batch on the card
    same = roll_scene(60).with_updates(**{"settings.warp": {"roll_device": "cpu"}})
    assert WarpBackend.phase1_overrides(same) == {}  # already there
    assert WarpBackend.phase1_overrides(roll_scene(60)) == {}  # default: same as device
    with pytest.raises(SceneError, match="roll_device.*'gpu'"):
        WarpBackend.build(roll_scene(60), roll_device="gpu")


def _overloads() -> dict[str, set]:
    from xsim.backends.warp import kernels as K
    from xsim.backends.warp import step as S

    return {name: set(k.overloads) for module in (K, S) for name, k in vars(module).items()
            if getattr(k, "overloads", None) is not None}


# a handful of balls, and more than the hash grid of an earlier step took over from (64)
@pytest.mark.parametrize("count", [3, 70])
def test_a_solver_registers_every_overload_it_launches_before_its_first_step(count):
    # an overload added after the first launch changes the module's hash and recompiles it
    scene = _bowl_scene(count).with_updates(**{f"effects.{e}": True for e in (
        "particle_contact", "particle_sheet_contact", "sheet_self_collision")})
    sim = WarpBackend.build(scene)
    registered = _overloads()
    _drop(sim, seconds=0.05)
    sim.engine.container_penetration(), sim.engine.ball_penetration()
    assert _overloads() == registered
    for kernel in ("step_worlds", "container_penetration", "ball_penetration"):
        assert registered[kernel], kernel


def _warp(scene, **settings):
    return scene.model_copy(update={"settings": {"warp": settings}})


# States of the per-launch step (one launch per colour and contact family, its balls' contacts
# through a hash grid over 64 a world), which the one-launch step replaced: written on the CPU by
# the last tree that had both (git aff0b4f), where the two agreed bit for bit on each of them.
REFERENCE = np.load(Path(__file__).resolve().parents[1] / "data" / "warp_per_launch_reference.npz")
# The step is compiled for the host CPU (-march=native): where another CPU fuses other
# multiply-adds the last bits may differ; measured here: 0.0 on every state.
REFERENCE_TOL_M = 1e-12


def _near(a, b, tol=REFERENCE_TOL_M):
    return np.abs(np.asarray(a) - np.asarray(b)).max() <= tol


def test_the_step_reproduces_the_per_launch_steps_balls_sheet_bowl_table_and_links():
    # balls against the sheet, each other, the bowl and the table
    scene = _bowl_scene(3).with_updates(**{"effects.particle_contact": True, "effects.particle_sheet_contact": True})
    sim = WarpBackend.build(scene)
    start = sim.engine.positions()
    balls = _drop(sim, seconds=0.05)
    assert np.abs(sim.engine.positions() - start).max() > 1e-4  # the sheet and the balls moved
    assert _near(balls, REFERENCE["bowl3_balls"]) and _near(sim.engine.positions(), REFERENCE["bowl3_x"])
    assert _near(sim.engine.velocities(), REFERENCE["bowl3_v"], 1e-9)  # m/s: a 0.1 ms substep's rounding / h
    # the roll's staged links
    sim = WarpBackend.build(roll_scene(60).with_updates(**{"hand.sheet.rings": "coarse"}))
    start = sim.sheet_vertices()
    sim.set_roll_stage(1)
    sim.step(30)
    assert np.abs(sim.sheet_vertices() - start).max() > 1e-4  # the links pulled the sheet
    assert _near(sim.sheet_vertices(), REFERENCE["roll_x"]) and _near(sim.engine.velocities(), REFERENCE["roll_v"], 1e-9)


def test_the_step_reproduces_the_per_launch_steps_self_collision():
    gap, through, verts = _fold_and_drop(True, 3)
    assert through == 0 and _near(verts, REFERENCE["fold_x"])


def test_seventy_balls_meet_as_in_the_per_launch_steps_hash_grid_and_alike_in_a_batch_and_alone():
    # 0.25 s of 70 balls piling into the bowl (without their contacts they end up to 40 mm elsewhere)
    scene = _bowl_scene(70).with_updates(**{"effects.particle_contact": True, "effects.particle_sheet_contact": True})
    alone = WarpBackend.build(scene)
    balls = _drop(alone, seconds=0.25)
    assert _near(balls, REFERENCE["bowl70_balls"]) and _near(alone.engine.positions(), REFERENCE["bowl70_x"])
    # beside a world of 3 balls: the neighbour lists are per world, in index order (the hash grid's
    # order depended on absolute positions, so a batch summed otherwise than a separate run)
    batch = WarpBackend.build_batch([_bowl_scene(3).with_updates(**{"effects.particle_contact": True}), scene])
    batch.release_particles()
    batch.step(250)
    assert np.array_equal(batch.particles()[1], balls)


def test_balls_faster_than_the_lists_allow_for_still_meet_every_contact():
    # lists with room for 1e-4 m/s of travel (0.1 um a step): the piling balls leave it within a
    # step and their worlds list again, so the contacts are every pair's, as with room to spare
    scene = _bowl_scene(70).with_updates(**{"effects.particle_contact": True, "effects.particle_sheet_contact": True})
    sim = WarpBackend.build(_warp(scene, ball_speed_bound=1e-4))
    assert sim.engine.neighbour_reach < 1.001 * scene.balls.diameter
    balls = _drop(sim, seconds=0.25)
    assert _near(balls, REFERENCE["bowl70_balls"]) and _near(sim.engine.positions(), REFERENCE["bowl70_x"])


def _cooperative(scene, block, steps, **settings):
    """``steps`` steps of ``scene`` with ``block`` threads a world: Warp's cooperative CPU blocks
    (fibers that switch at every block barrier), the CPU's stand-in for a card's thread block."""
    sim = WarpBackend.build(_warp(scene, graph=False, **settings))
    sim.engine.block = block
    start = sim.engine.x.numpy().copy()
    if scene.effects.particles:
        sim.release_particles()
    else:
        sim.set_roll_stage(1)
    sim.step(steps)
    return sim.engine.x.numpy(), sim.engine.v.numpy(), start


# another build of the step module (for 64-thread CPU blocks): -m slow
@pytest.mark.slow
def test_a_block_of_64_threads_a_world_rolls_as_one_thread(monkeypatch):
    # with a barrier between phases that every thread reaches, a block of any size applies each
    # colour to the same positions: the one-thread roll bit for bit
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    roll = roll_scene(60).with_updates(**{"hand.sheet.rings": "coarse"})
    x1, v1, start = _cooperative(roll, 1, 5)
    assert np.abs(x1 - start).max() > 1e-4  # the links pulled the sheet
    x, v, _ = _cooperative(roll, 64, 5)
    assert np.array_equal(x, x1) and np.array_equal(v, v1)


@pytest.mark.slow
def test_a_block_of_64_threads_lists_a_worlds_balls_again_as_one_thread_does(monkeypatch):
    # 70 balls whose lists allow for 1e-4 m/s: a world lists again inside its steps, in a branch
    # every thread of the block takes alike; each ball sums its own ball-ball pushes, so 64 threads
    # give one thread's numbers bit for bit
    monkeypatch.setattr(wp.config, "enable_cpu_blocks", True)
    scene = _bowl_scene(70).with_updates(**{"effects.particle_contact": True})
    x1, v1, start = _cooperative(scene, 1, 60, ball_speed_bound=1e-4)
    assert np.abs(x1 - start).max() > 1e-3  # the balls fell
    x, v, _ = _cooperative(scene, 64, 60, ball_speed_bound=1e-4)
    assert np.array_equal(x, x1) and np.array_equal(v, v1)


def test_worlds_with_equal_hands_share_one_constraint_template_and_keep_their_own_order():
    from xsim.backends.warp.model import assemble

    a, b = roll_scene(60), roll_scene(60).with_updates(**{"hand.sheet.rings": "coarse"})
    m = assemble([a, b, a])
    t = m.edge_templates
    assert list(t.world_template) == [0, 1, 0]
    for w in range(3):
        # the world's own springs, in the colour-sorted list's order, from its template
        mine = m.edges[m.particle_world[m.edges[:, 0]] == w]
        k = t.world_template[w]
        c = t.n_colours + 1
        first, last = t.colour_start[k * c], t.colour_start[k * c + t.n_colours]
        assert np.array_equal(t.elements[first:last] + m.particle_start[w], mine)


@wp.kernel
def _chunk_bounds(x: wp.array(dtype=wp.vec3d), faces: wp.array(dtype=wp.vec3i), face_reach: wp.array(dtype=wp.float64),
                  n_faces: int, centre: wp.array(dtype=wp.vec3d), chunk_reach: wp.array(dtype=wp.float64)):
    chunk_bound_at(wp.tid(), 0, 0, n_faces, x, faces, face_reach, centre, chunk_reach)


@wp.kernel
def _chunk_claims(x: wp.array(dtype=wp.vec3d), faces: wp.array(dtype=wp.vec3i), face_reach: wp.array(dtype=wp.float64),
                  n_faces: int, balls: wp.array(dtype=wp.vec3d), reach: wp.float64, centre: wp.array(dtype=wp.vec3d),
                  chunk_reach: wp.array(dtype=wp.float64), out: wp.array(dtype=int)):
    b, c = wp.tid()
    kept = int(0)
    for f in range(c * FACE_CHUNK, wp.min((c + 1) * FACE_CHUNK, n_faces)):
        if not face_is_clear(balls[b], reach, x[faces[f][0]], face_reach[f]):
            kept += 1
    if chunk_is_clear(balls[b], reach, centre[c], chunk_reach[c]):
        wp.atomic_add(out, 0, 1)  # (ball, chunk) pairs the broad phase skips
        if kept > 0:
            wp.atomic_add(out, 1, 1)  # ... though a face's own test keeps it: a lost contact
    elif kept > 0:
        wp.atomic_add(out, 2, 1)  # pairs passed on where a face's own test keeps the ball


def test_the_ball_sheet_broad_phase_skips_only_chunks_whose_every_face_its_own_test_skips():
    # a crumpled sheet (rest mesh, each vertex moved up to 3 mm) and balls placed around its vertices at
    # about the distance where a face's own test flips, so that a bound a little too tight loses contacts
    sim = WarpBackend.build(_bowl_scene(1).with_updates(**{"effects.particle_sheet_contact": True}))
    m = sim.engine.model
    f0, n = int(m.face_start[0]), int(m.face_count[0])
    faces, reach_f = m.faces[f0:f0 + n], m.face_reach[f0:f0 + n]
    rng = np.random.default_rng(3)
    x = m.x0.copy()
    x[: m.n_sheet[0]] += rng.uniform(-3e-3, 3e-3, (m.n_sheet[0], 3))
    reach = float(m.ball_radius[0]) + float(sim.engine.half_thickness.numpy()[0])
    corners = faces[rng.integers(0, n, 4000), 0]
    direction = rng.normal(size=(4000, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    distance = reach + rng.uniform(0.0, 1.2, 4000) * reach_f.max()
    balls = x[corners] + distance[:, None] * direction
    n_chunks = (n + FACE_CHUNK - 1) // FACE_CHUNK
    d = "cpu"
    xa = wp.array(x, dtype=wp.vec3d, device=d)
    fa = wp.array(faces.astype(np.int32), dtype=wp.vec3i, device=d)
    ra = wp.array(reach_f.astype(np.float64), dtype=wp.float64, device=d)
    centre = wp.zeros(n_chunks, dtype=wp.vec3d, device=d)
    chunk_reach = wp.zeros(n_chunks, dtype=wp.float64, device=d)
    out = wp.zeros(3, dtype=int, device=d)
    wp.launch(_chunk_bounds, n_chunks, [xa, fa, ra, n, centre, chunk_reach], device=d)
    wp.launch(_chunk_claims, (len(balls), n_chunks),
              [xa, fa, ra, n, wp.array(balls, dtype=wp.vec3d, device=d), reach, centre, chunk_reach, out], device=d)
    skipped, lost, passed = out.numpy()
    assert lost == 0
    assert passed > 1000 and skipped > 0.25 * len(balls) * n_chunks  # the test meets contacts, and the bound culls


@wp.kernel
def _section_and_mesh(mesh: wp.uint64, section: wp.array(dtype=wp.vec2), n: int, pts: wp.array(dtype=wp.vec3),
                      out: wp.array(dtype=wp.vec2)):
    t = wp.tid()
    sd, normal = section_distance(section, 0, n, pts[t])
    q = wp.mesh_query_point_sign_normal(mesh, pts[t], 1.0)
    out[t] = wp.vec2(sd, q.sign * wp.length(pts[t] - wp.mesh_eval_position(mesh, q.face, q.u, q.v)))


@pytest.mark.parametrize("name", ["bowl-medium", "plate-big"])
def test_a_revolved_containers_section_gives_its_meshs_signed_distance_within_the_chords_sagitta(name):
    # the mesh is the section revolved through 256 chords: the two distances differ by at most the
    # chords' sagitta at the outermost radius, inside the wall and out, on every side of the wall
    from xsim.containers import get_container

    c = get_container(name)
    m, sec = c.mesh(), c.section().astype(np.float32)
    r_max = float(sec[:, 0].max())
    sagitta = r_max * (1.0 - np.cos(np.pi / 256))
    rng = np.random.default_rng(5)
    near = m.vertices[rng.integers(0, len(m.vertices), 20000)] + rng.normal(0.0, 4e-3, (20000, 3))
    mesh = wp.Mesh(points=wp.array(np.asarray(m.vertices, np.float32), dtype=wp.vec3),
                   indices=wp.array(np.asarray(m.faces, np.int32).ravel(), dtype=int))
    out = wp.zeros(len(near), dtype=wp.vec2)
    wp.launch(_section_and_mesh, len(near), [mesh.id, wp.array(sec, dtype=wp.vec2), len(sec),
                                             wp.array(near.astype(np.float32), dtype=wp.vec3), out])
    sd, md = out.numpy().T
    assert (sd < 0).sum() > 1000 and (sd > 0).sum() > 1000  # points inside the wall and outside
    tol = sagitta + 2e-6  # float32 rounding
    assert np.abs(np.abs(sd) - np.abs(md)).max() <= tol
    assert np.abs(sd - md).max() > 0.1 * sagitta  # the chords are there: the two are not one query
    # Where the signs differ, the mesh query's sign (from the nearest face's normal, unreliable
    # next to the wall's edges inside its material) is the wrong one: the ray test agrees with the section.
    off = np.abs(sd - md) > tol
    assert off.mean() < 0.005
    if off.any():
        assert np.array_equal(m.contains(near[off]), sd[off] < 0)
