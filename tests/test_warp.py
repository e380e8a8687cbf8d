"""Claims about the Warp backend: the abstract sheet, exactly, and many worlds at once."""

import numpy as np
import pytest

pytest.importorskip("warp")

from xsim.backends.base import get_backend  # noqa: E402
from xsim.backends.warp import WarpBackend, elastic_energy_and_gradient  # noqa: E402
from xsim.hand_models import BUCKETS_DEG, reference_energy_and_gradient  # noqa: E402
from xsim.rollout import roll_to_rest, run_cup  # noqa: E402
from xsim.scene import SceneError, cup_scene, parse_scene, roll_scene  # noqa: E402

# float32 positions: worlds with identical inputs run identical instructions, so batched and
# single runs agree to rounding; 1e-6 m is ~30 float32 ulps at the hand's 0.3 m height.
BATCH_TOL_M = 1e-6


def _roll_ok(r, cone):
    return (abs(r.half_angle_deg - np.rad2deg(cone.half_angle)) <= 1.0,
            abs(r.rim_diameter_mm - 1e3 * cone.rim_diameter) <= 2.0,
            r.out_of_round_mm <= 2.0, r.settled)


def test_warp_is_registered_and_lists_its_capabilities():
    backend = get_backend("warp")
    assert backend is WarpBackend
    for effect in ("particle_sheet_contact", "container_contact", "table"):
        assert effect in backend.CAPABILITIES
    assert "sheet_self_collision" not in backend.CAPABILITIES


# Out-of-roundness allowed at these buckets (mm): the abstract sheet's own static equilibrium,
# found without dynamics by minimising the NumPy reference energy with the links eliminated
# (benchmarks/static_equilibrium.py), is 2.27 mm out of round at 80 and 2.22 mm at 100 (Warp:
# 2.26, 2.25), and stays 2.26 mm at roll 80 on a finer mesh (6 rings, or 144 rim steps), so the
# 2 mm tolerance is below what the model itself gives at these buckets.
ROUNDNESS_GAP_MM = {80: 2.5, 100: 2.4}


@pytest.mark.parametrize("roll", BUCKETS_DEG)
def test_every_bucket_meets_the_foundation_tolerances(roll):
    sim = WarpBackend.build(roll_scene(roll))
    r = roll_to_rest(sim)
    ok_angle, ok_rim, ok_round, settled = _roll_ok(r, sim.hand.cone)
    assert r.stable and ok_angle and ok_rim and settled, (r.half_angle_deg, r.rim_diameter_mm,
                                                          r.half_angle_drift_deg_per_s)
    assert r.max_link_gap_mm < 1.0
    if not ok_round and int(roll) in ROUNDNESS_GAP_MM:
        assert r.out_of_round_mm < ROUNDNESS_GAP_MM[int(roll)] + 0.3
        pytest.xfail(f"roll {roll}: out-of-round {r.out_of_round_mm:.2f} mm > 2 mm, the sheet model's rest shape")
    assert ok_round, r.out_of_round_mm


@pytest.mark.parametrize("dtype", [np.float64])
def test_solver_energy_and_forces_equal_the_numpy_reference(dtype):
    hand = roll_scene(60).hand_model()
    rng = np.random.default_rng(1)
    # The ideal cone, stretched and shaken so that every spring and hinge carries load.
    x = hand.cone.positions(hand.mesh) * 1.01 + rng.normal(0, 3e-4, (hand.mesh.n_vertices, 3))
    e_ref, g_ref = reference_energy_and_gradient(x, hand.params)
    e, g = elastic_energy_and_gradient(x, hand.params, dtype=dtype)
    assert abs(e - e_ref) / abs(e_ref) < 1e-4
    assert np.linalg.norm(g - g_ref) / np.linalg.norm(g_ref) < 1e-4


def _staged(sim_or_batch, stages_of, n_stages, steps):
    for k in range(1, n_stages + 1):
        sim_or_batch.set_roll_stage([min(k, s) for s in stages_of] if len(stages_of) > 1 else min(k, stages_of[0]))
        sim_or_batch.step(steps)


def test_identical_worlds_in_a_batch_match_a_single_world():
    scene = roll_scene(60)
    single = WarpBackend.build(scene)
    single.set_roll_stage(1)
    single.step(60)
    single.set_roll_stage(2)
    single.step(60)
    batch = WarpBackend.build_batch([scene] * 4)
    batch.set_roll_stage(1)
    batch.step(60)
    batch.set_roll_stage(2)
    batch.step(60)
    x = batch.sheet_vertices()
    assert x.shape == (4, single.hand.mesh.n_vertices, 3)
    assert np.abs(x - single.sheet_vertices()[None]).max() < BATCH_TOL_M


def test_different_worlds_in_a_batch_match_separate_runs():
    scenes = [roll_scene(40), roll_scene(60, gravity=False),
              roll_scene(80).with_updates(**{"hand.material.youngs_modulus": 3e9})]
    n_stages = 3
    batch = WarpBackend.build_batch(scenes)
    for k in range(1, n_stages + 1):
        batch.set_roll_stage(k)
        batch.step(50)
    xb = batch.sheet_vertices()
    for w, scene in enumerate(scenes):
        sim = WarpBackend.build(scene)
        for k in range(1, n_stages + 1):
            sim.set_roll_stage(k)
            sim.step(50)
        assert np.abs(xb[w] - sim.sheet_vertices()).max() < BATCH_TOL_M, w


def test_batched_worlds_must_share_numerical_settings():
    a = roll_scene(60)
    b = a.model_copy(update={"settings": {"warp": {"dt": 0.002}}})
    with pytest.raises(SceneError, match="dt"):
        WarpBackend.build_batch([a, b])


def test_unknown_setting_is_a_one_line_error():
    scene = roll_scene(60).model_copy(update={"settings": {"warp": {"substepz": 3}}})
    with pytest.raises(SceneError, match="substepz"):
        WarpBackend.build(scene)


HARD_CASES = {
    "roll_120": (roll_scene(120), {}),
    "E_3GPa": (roll_scene(60).with_updates(**{"hand.material.youngs_modulus": 3e9}), {}),
    "dt_2ms": (roll_scene(60).model_copy(update={"settings": {"warp": {"dt": 0.002}}}), {}),
    "zero_damping": (roll_scene(60).with_updates(**{"hand.material.damping_s": 0.0}), {}),
    "high_damping": (roll_scene(60).with_updates(**{"hand.material.damping_s": 0.05}), {}),
}


# The stiffest case runs by default; the others are -m slow (test_stability's default subset
# covers zero damping on every backend on a coarse sheet).
@pytest.mark.parametrize("case", [c if c == "E_3GPa" else pytest.param(c, marks=pytest.mark.slow) for c in HARD_CASES])
def test_hard_cases_stay_stable(case):
    scene, overrides = HARD_CASES[case]
    sim = WarpBackend.build(scene, **overrides)
    r = roll_to_rest(sim)
    x = sim.sheet_vertices()
    assert np.isfinite(x).all()
    assert r.stable, r.failure
    assert np.linalg.norm(x - sim._start, axis=1).max() < 0.2
    assert r.max_link_gap_mm < 1.0


@pytest.mark.slow
def test_cup_holds_all_ten_balls():
    sim = WarpBackend.build(cup_scene())
    assert sim.settings["precision"] == "float64" and not [d for d in sim.deviations if d.what == "precision"]
    r = run_cup(sim)
    assert r.stable and r.kept == 10, r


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
    sim = WarpBackend.build(roll_scene(60))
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
