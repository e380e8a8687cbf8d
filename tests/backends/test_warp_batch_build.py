"""A Warp batch of unlike worlds is built as each of its worlds alone, bit for bit: the model's
arrays (``assemble``), a loaded state, the views, the commanded grip targets and the scoop
motions' poses at every control step."""

import numpy as np
import pytest

pytest.importorskip("warp")

from xsim.backends.warp import WarpBackend  # noqa: E402
from xsim.backends.warp.model import assemble  # noqa: E402
from xsim.scene import parse_scene, roll_scene  # noqa: E402
from xsim.scoop.config import ScoopConfig  # noqa: E402
from xsim.scoop.media import scoop_scene  # noqa: E402
from xsim.scoop.pose import commanded_poses  # noqa: E402
from xsim.scoop.rollout import WorldMotion  # noqa: E402
from xsim.scoop.trajectory import seed_trajectory  # noqa: E402


def _scoops():
    """Scoop scenes of three containers (as ``benchmarks/bench_warp_scoop.py:scenes_for`` makes
    them), more balls and another pour, a coarser hand, the rigid spoon, other effects."""
    out = []
    for c in ("bowl-medium", "plate-small", "square-big"):
        traj, spec = seed_trajectory(c)
        out.append(scoop_scene(c, "10-balls", spec, seed=0, roll_deg=traj.roll_bucket_deg))
    traj, spec = seed_trajectory("bowl-medium")
    bucket = traj.roll_bucket_deg
    out += [
        scoop_scene("bowl-medium", "20-balls", spec, seed=1, roll_deg=bucket),
        scoop_scene("bowl-medium", "10-balls", spec, roll_deg=bucket).with_updates(
            **{"hand.sheet.rings": 2, "hand.sheet.rim_steps": 24}),
        scoop_scene("bowl-small", "10-balls", seed_trajectory("bowl-small")[1], roll_deg=bucket, hand_model="spoon"),
        scoop_scene("bowl-medium", "10-balls", spec, seed=3, roll_deg=bucket).with_updates(
            **{"effects.sheet_self_collision": True, "effects.particle_contact": False}),
    ]
    # worlds alike and unlike in turn: equal scenes apart, unlike neighbours
    return [out[i] for i in (0, 3, 1, 0, 4, 5, 2, 6, 0, 3)]


def _others():
    """Worlds no scoop has: no container nor balls; balls above a tilted cone; no roll links."""
    cone = parse_scene({"name": "cone", "balls": {"count": 7},
                        "hand": {"sheet": {"rings": "coarse"}, "position": (0.01, -0.02, 0.3), "axis": (0.2, 0.1, 1.0)},
                        "effects": {"particles": True, "particle_contact": True, "table": True}})
    return [roll_scene(60), cone, roll_scene(40, grip=False).with_updates(**{"effects.roll_links": False}), cone]


PARTICLE = ("x0", "inv_mass", "free_inv_mass", "contact_radius", "particle_friction")
WORLD = ("n_sheet", "n_balls", "gravity", "mass_damping_per_s", "face_count", "self_face_count",
         "sheet_half_thickness", "hand_R", "hand_p")


def _colours(starts):
    return np.repeat(np.arange(len(starts) - 1), np.diff(starts))


def test_every_world_of_a_mixed_batch_holds_the_arrays_it_has_alone():
    scenes = _scoops() + _others()
    m = assemble(scenes)
    assert len({id(h) for h in m.hands}) < len(scenes)  # equal hands are shared
    for w, scene in enumerate(scenes):
        a = assemble([scene])
        s, n = int(m.particle_start[w]), int(m.n_sheet[w] + m.n_balls[w])
        for name in PARTICLE:
            assert np.array_equal(getattr(m, name)[s:s + n], getattr(a, name)), (w, name)
        for name in WORLD:
            assert np.array_equal(getattr(m, name)[w], getattr(a, name)[0]), (w, name)
        for fam in ("edge", "hinge"):
            el = getattr(m, f"{fam}s")
            mine = m.particle_world[el[:, 0]] == w if len(el) else np.zeros(0, bool)
            assert np.array_equal(el[mine] - s, getattr(a, f"{fam}s")), (w, fam)
            for v in ("rest", "k", "damping_s"):
                assert np.array_equal(getattr(m, f"{fam}_{v}")[mine], getattr(a, f"{fam}_{v}")), (w, fam, v)
            assert np.array_equal(_colours(getattr(m, f"{fam}_colour_start"))[mine],
                                  _colours(getattr(a, f"{fam}_colour_start"))), (w, fam)
        links = m.link_world == w
        assert np.array_equal(m.links[links] - s, a.links) and np.array_equal(m.link_stage[links], a.link_stage)
        f0, nf = int(m.face_start[w]), len(a.faces)
        assert np.array_equal(m.faces[f0:f0 + nf] - s, a.faces) and np.array_equal(m.face_reach[f0:f0 + nf], a.face_reach)
        ps = m.partner_start[s:s + n + 1]
        assert np.array_equal(ps - ps[0], a.partner_start) and np.array_equal(m.partners[ps[0]:ps[-1]] - s, a.partners)
        assert np.array_equal(m.self_particles[(m.self_particles >= s) & (m.self_particles < s + n)] - s, a.self_particles)
        balls = m.ball_world == w
        assert np.array_equal(m.ball_particle[balls] - s, a.ball_particle)
        assert np.array_equal(m.ball_radius[balls], a.ball_radius) and np.array_equal(m.ball_friction[balls], a.ball_friction)
        assert m.effects[w] == a.effects[0] and m.containers[w] == a.containers[0]
        for fam in ("edge_templates", "hinge_templates"):  # the solver's own copy of the springs and hinges
            t, ta = getattr(m, fam), getattr(a, fam)
            c = t.n_colours + 1
            k = int(t.world_template[w])
            rows = slice(t.colour_start[k * c], t.colour_start[k * c + t.n_colours])
            assert np.array_equal(t.elements[rows], ta.elements), (w, fam)
            assert all(np.array_equal(v[rows], va) for v, va in zip(t.values, ta.values)), (w, fam)


def _perturbed(sim, rng):
    """A snapshot of the one-world ``sim`` made to differ from a fresh world's everywhere it can
    (the grip held at stage 1's places)."""
    state = sim.get_state()
    eng = {k: np.array(v, copy=True) for k, v in state["engine"].items()}
    for key in ("x", "v", "target", "target_prev"):
        eng[key] = eng[key] + rng.normal(0, 1e-3, eng[key].shape)
    eng["inv_mass"] = eng["inv_mass"] * 1.5
    eng["link_active"][: len(eng["link_active"]) // 2] = 1
    eng["link_gap"] = rng.uniform(0, 1e-3, eng["link_gap"].shape)
    eng["stage"] = eng["stage"] + 1
    grip = {0: g + 1e-4 for g in state["grip_local"].values()} or {0: sim.grip_targets(1) + 1e-4}
    return {**state, "engine": eng, "hand_R": state["hand_R"] @ np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1.0]]),
            "hand_p": state["hand_p"] + 0.01, "grip_local": grip,
            "ramps": [{"index": np.array([2, 3]), "start": np.zeros((2, 3)), "goal": np.ones((2, 3)), "total": 4,
                       "done": 1}]}


def test_a_mixed_batch_loads_views_and_commands_each_world_as_it_does_alone():
    scenes = _scoops()
    rng = np.random.default_rng(0)
    alone, built, states = {}, {}, {}
    for sc in scenes:  # one snapshot per distinct scene, shared by the worlds of that scene
        if id(sc) not in states:
            alone[id(sc)] = WarpBackend.build(sc)
            built[id(sc)] = alone[id(sc)].get_state()
            states[id(sc)] = _perturbed(alone[id(sc)], rng)
    batch = WarpBackend.build_batch(scenes)
    loaded = [w for w in range(len(scenes)) if w != 2]  # one world keeps what the batch built for it
    batch.load_worlds({w: states[id(scenes[w])] for w in loaded})
    full = batch.get_state()
    m = batch.model
    for w, sc in enumerate(scenes):
        s, n = int(m.particle_start[w]), int(m.n_sheet[w] + m.n_balls[w])
        links = m.link_world == w
        one = alone[id(sc)]
        want = (states if w in loaded else built)[id(sc)]
        for key in ("x", "v", "target", "target_prev", "inv_mass"):
            assert np.array_equal(full["engine"][key][s:s + n], want["engine"][key]), (w, key)
        for key in ("link_active", "link_gap"):
            assert np.array_equal(full["engine"][key][links], want["engine"][key]), (w, key)
        assert full["engine"]["stage"][w] == want["engine"]["stage"][0]
        assert np.array_equal(full["hand_R"][w], want["hand_R"][0]) and np.array_equal(full["hand_p"][w], want["hand_p"][0])
        assert np.array_equal(full["grip_local"][w], want["grip_local"][0]) if w in loaded else w not in full["grip_local"]
        view = batch.world(w)
        assert np.array_equal(view._hand_R, want["hand_R"][0]) and np.array_equal(view._hand_p, want["hand_p"][0])
        # the spoon's start is the spoon at the view's pose when made; the sheet's, at the scene's
        start = (one.spoon.vertices @ want["hand_R"][0].T + want["hand_p"][0]) if sc.hand.model == "spoon" else one._start
        assert np.array_equal(view._start, start), w
        assert view.deviations == one.deviations and view.hand.mesh.n_vertices == one.hand.mesh.n_vertices
    assert sorted(r["index"].min() for r in full["ramps"]) == sorted(int(m.particle_start[w]) + 2 for w in loaded)
    # a pose for every world: each world's targets as alone from the same state
    R = np.stack([np.eye(3)] * len(scenes))
    p = rng.normal(0, 0.01, (len(scenes), 3)) + m.hand_p
    batch.set_hand_pose(R, p)
    for w, sc in enumerate(scenes):
        one = alone[id(sc)]
        one.set_state((states if w in loaded else built)[id(sc)])
        one.set_hand_pose(R[w], p[w])
        s, n = int(m.particle_start[w]), int(m.n_sheet[w] + m.n_balls[w])
        assert np.array_equal(batch.engine.target_host[s:s + n], one.engine.target_host), w


def test_a_batchs_motions_command_every_world_the_poses_it_has_alone():
    scenes = _scoops()
    config = ScoopConfig()
    roll = {"failure": None, "stable": True, "sim_s": 1.0}
    motions = WorldMotion.many(scenes, config, 1e-3, [roll] * len(scenes))
    alone = [WorldMotion(sc, config, 1e-3, roll) for sc in scenes]
    assert len({id(m.plans) for m in motions}) == 1
    for m, a in zip(motions, alone):
        assert (m.n_control, m.arrival_steps, m.fates.phase_ends) == (a.n_control, a.arrival_steps, a.fates.phase_ends)
        assert np.array_equal(m.arrival_p, a.arrival_p) and m.t_end == a.t_end
        assert m.crossings is not a.crossings and m.crossings.through is None
    for k in range(1, max(m.n_control for m in motions) + 3):  # past the last step too
        R, p = commanded_poses(motions, k)
        for w, a in enumerate(alone):
            Ra, pa = a.pose(k)
            assert np.array_equal(R[w], Ra) and np.array_equal(p[w], pa), (w, k)
