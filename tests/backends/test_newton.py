"""The Newton backend beyond the contract: its material mapping and its own settings."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("newton")

from dataclasses import replace  # noqa: E402

from xsim.backends.base import get_backend  # noqa: E402
from xsim.hand_models import reference_energy  # noqa: E402
from xsim.scene import SceneError, roll_scene  # noqa: E402


@pytest.fixture(scope="module")
def backend():
    return get_backend("newton")


@pytest.mark.parametrize("solver", ["vbd", "xpbd"])
def test_newtons_energy_on_a_loaded_cone_is_the_shared_reference_energy(backend, solver):
    """Newton's arrays (springs, bending edges, rest angles, stiffnesses) scored with Newton's own
    element formulas on the ideal cone, stretched and shaken so that every element carries load:
    the shared eq. (2) energy, term by term (float32 arrays: 1e-5 relative)."""
    sim = backend.build(roll_scene(60), solver=solver, membrane="springs")
    hand = sim.hand
    rng = np.random.default_rng(3)
    x = hand.cone.positions(hand.mesh) * 1.01 + rng.normal(0, 3e-4, (hand.mesh.n_vertices, 3))
    mine = sim.newton_elastic_energy(x)
    prm = hand.params
    bend = reference_energy(x, replace(prm, k_stretch=0 * prm.k_stretch))
    stretch = reference_energy(x, replace(prm, k_bend=0 * prm.k_bend))
    assert bend > 1e-4 and stretch > 1e-2  # both terms loaded
    assert mine["bending"] == pytest.approx(bend, rel=1e-5)
    assert mine["stretch"] == pytest.approx(stretch, rel=1e-5)


def test_the_ideal_cone_bends_as_much_in_newton_as_in_the_shared_model(backend):
    """The ideal cone at roll 60 (default build: VBD, triangle membrane): Newton's bending energy
    is the reference's bending term."""
    sim = backend.build(roll_scene(60))
    x = sim.hand.cone.positions(sim.hand.mesh)
    prm = sim.hand.params
    ref = reference_energy(x, replace(prm, k_stretch=0 * prm.k_stretch))
    assert ref > 1e-3
    assert sim.newton_elastic_energy(x)["bending"] == pytest.approx(ref, rel=1e-5)


def test_the_triangle_membrane_matches_the_shared_springs_in_equibiaxial_stretch(backend):
    """Both are built to give E t eps^2 A / (1 - nu) for a uniform equibiaxial stretch: Newton's
    neo-Hookean membrane from (mu, lambda) of plane stress against the shared k_s springs."""
    sim = backend.build(roll_scene(60))
    prm = sim.hand.params
    x = sim.hand.mesh.vertices * 1.001
    ref = reference_energy(x, replace(prm, k_bend=0 * prm.k_bend))
    assert sim.newton_elastic_energy(x)["membrane"] == pytest.approx(ref, rel=3e-3)


def test_the_apex_stays_at_the_hand_origin(backend):
    sim = backend.build(roll_scene(60).with_updates(stage_s=0.02))
    sim.set_roll_stage(1)
    sim.step(40)
    apex = sim.sheet_vertices()[sim.hand.mesh.apex]
    assert np.abs(apex - np.asarray(sim.scene.hand.position)).max() < 1e-7
    assert np.linalg.norm(sim.sheet_vertices() - sim._start, axis=1).max() > 1e-4  # the rest moved


@pytest.mark.parametrize("key, value, allowed", [
    ("solver", "rk4", "allowed vbd, xpbd"),
    ("membrane", "cloth", "allowed auto, triangles, springs"),
    ("device", "tpu", "allowed 'cpu', 'cuda' or 'cuda:N'"),
])
def test_a_bad_newton_setting_names_the_value_and_what_is_allowed(backend, key, value, allowed):
    with pytest.raises(SceneError) as err:
        backend.build(roll_scene(60).with_updates(settings={"newton": {key: value}}))
    text = str(err.value)
    assert f"'{key}'={value!r}" in text and allowed in text and "\n" not in text


def test_triangle_membrane_is_refused_with_xpbd(backend):
    with pytest.raises(SceneError, match="triangles.*vbd"):
        backend.build(roll_scene(60), solver="xpbd", membrane="triangles")


def test_the_triangle_membrane_is_named_as_a_deviation(backend):
    sim = backend.build(roll_scene(60), membrane="triangles")
    assert any(d.what == "membrane stiffness" for d in sim.deviations)
    energy = sim.newton_elastic_energy(sim.hand.mesh.vertices * 1.001)
    assert energy["stretch"] == 0.0 and energy["membrane"] > 0  # no stretch springs: the triangles carry it


def test_the_distance_to_triangles_is_the_nearest_closest_point():
    """The penetration diagnostics' point-triangle distance against trimesh's closest points."""
    import trimesh

    from xsim.backends.newton import _distance_to_triangles

    rng = np.random.default_rng(0)
    tri = rng.normal(0, 1e-2, (40, 3, 3))
    p = rng.normal(0, 2e-2, (25, 3))
    mine = _distance_to_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    pairs = trimesh.triangles.closest_point(np.repeat(tri, len(p), axis=0), np.tile(p, (len(tri), 1)))
    ref = np.linalg.norm(pairs - np.tile(p, (len(tri), 1)), axis=1).reshape(len(tri), len(p)).min(axis=0)
    assert np.allclose(mine, ref, atol=1e-12)


def test_a_scoop_scene_builds_its_container_table_and_balls_with_deviations_named(backend):
    from xsim.scoop.media import scoop_scene

    scene = scoop_scene("bowl-medium", "10-balls", None, roll_deg=60.0)
    sim = backend.build(scene)
    assert sim.contact_objects() == {"balls": 10, "table": 1, "container": 1, "self_collision": 0}
    named = {d.what for d in sim.deviations}
    assert {"balls", "container mesh", "contact law"} <= named
    assert np.allclose(sim.particles(), sim.ball_start_positions())  # held at the start
    assert sim.diagnostics().max_penetration == 0.0


@pytest.mark.parametrize("key, value, allowed", [
    ("ball_sheet_contact", "faces", "allowed vertices, surface"),
    ("container_azimuths", 4, "must be >= 8"),
    ("ball_subdivisions", 7, "allowed 0 to 4"),
])
def test_a_bad_contact_setting_names_the_value(backend, key, value, allowed):
    from xsim.scene import cup_scene

    with pytest.raises(SceneError) as err:
        backend.build(cup_scene().with_updates(settings={"newton": {key: value}}))
    text = str(err.value)
    assert f"'{key}'={value!r}" in text and allowed in text and "\n" not in text
