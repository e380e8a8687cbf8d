"""Claims about the Warp backend: the abstract sheet, exactly, and many worlds at once."""

import numpy as np
import pytest

pytest.importorskip("warp")

from xsim.backends.base import get_backend  # noqa: E402
from xsim.backends.warp import WarpBackend, elastic_energy_and_gradient  # noqa: E402
from xsim.hand_models import BUCKETS_DEG, reference_energy_and_gradient  # noqa: E402
from xsim.rollout import roll_to_rest, run_cup  # noqa: E402
from xsim.scene import SceneError, cup_scene, roll_scene  # noqa: E402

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
    assert "particle_sheet_contact" in backend.CAPABILITIES
    assert "container_contact" not in backend.CAPABILITIES


def test_roll_60_half_angle_and_rim_match_the_developable_cone():
    sim = WarpBackend.build(roll_scene(60))
    r = roll_to_rest(sim)
    ok_angle, ok_rim, _, _ = _roll_ok(r, sim.hand.cone)
    assert r.stable and ok_angle and ok_rim, r
    assert r.max_link_gap_mm < 1.0


@pytest.mark.slow
@pytest.mark.parametrize("roll", BUCKETS_DEG)
def test_every_bucket_meets_the_foundation_tolerances(roll):
    sim = WarpBackend.build(roll_scene(roll))
    r = roll_to_rest(sim)
    assert all(_roll_ok(r, sim.hand.cone)), (r.half_angle_deg, r.rim_diameter_mm, r.out_of_round_mm,
                                             r.half_angle_drift_deg_per_s)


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


@pytest.mark.parametrize("case", list(HARD_CASES))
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
    r = run_cup(WarpBackend.build(cup_scene()))
    assert r.stable and r.kept == 10, r
