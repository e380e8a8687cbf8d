"""PyBullet backend: the shared hand in PyBullet's deformable world, its limits measured.

Each test is a claim about what PyBullet does with the SCU-Hand beyond the shared contract
(tests/backends); numbers are in the backend's module docstring. Slow tests (``-m slow``) sweep
every roll bucket without gravity.
"""

import numpy as np
import pytest

pytest.importorskip("pybullet")

from xsim.backends.base import get_backend  # noqa: E402
from xsim.hand_models import BUCKETS_DEG  # noqa: E402
from xsim.roll import roll_to_rest  # noqa: E402
from xsim.scene import roll_scene  # noqa: E402

PybulletBackend = get_backend("pybullet")

HALF_ANGLE_TOL_DEG = 2.0
RIM_TOL_MM = 3.0


def _check_cone(result, scene):
    cone = scene.hand_model().cone
    assert result.stable, result.failure
    assert abs(result.half_angle_deg - np.rad2deg(cone.half_angle)) < HALF_ANGLE_TOL_DEG
    assert abs(result.rim_diameter_mm - 1e3 * cone.rim_diameter) < RIM_TOL_MM
    assert result.settled, f"still moving at {result.half_angle_drift_deg_per_s:.2f} deg/s"


@pytest.fixture(scope="module")
def roll60_no_gravity():
    scene = roll_scene(60, gravity=False, grip=False)  # the apex-held column of the README's --hang table
    sim = PybulletBackend.build(scene)
    return scene, sim, roll_to_rest(sim)


def test_split_apex_keeps_the_shared_vertex_order():
    from xsim.backends.pybullet import split_apex_mesh

    mesh = roll_scene(60).hand_model().mesh
    nodes, faces, copies = split_apex_mesh(mesh.vertices, mesh.faces, mesh.apex)
    assert np.array_equal(nodes[: mesh.n_vertices], mesh.vertices)
    assert len(copies) == 72 and copies[0] == mesh.apex
    # every fan triangle has its own apex copy: no node is shared by more than one fan triangle
    fan = np.isin(faces, copies).any(axis=1)
    assert np.bincount(faces[fan][np.isin(faces[fan], copies)]).max() == 1


def test_roll_60_without_gravity_is_the_developable_cone(roll60_no_gravity):
    scene, _, result = roll60_no_gravity
    _check_cone(result, scene)
    assert result.max_link_gap_mm < 0.5


def test_stiffness_caps_are_listed_as_deviations(roll60_no_gravity):
    _, sim, result = roll60_no_gravity
    caps = {d["what"]: d for d in result.deviations}
    for what in ("spring stiffness (N/m)", "bending-spring stiffness (N/m)"):
        assert caps[what]["used"] < caps[what]["asked"]
    h = sim.settings["dt"] / sim.settings["substeps"]
    used = caps["spring stiffness (N/m)"]["used"] + caps["bending-spring stiffness (N/m)"]["used"]
    assert used * h**2 / sim.constants["m_node"] <= sim.settings["stability_ratio"] + 1e-12


@pytest.mark.slow  # a second full PyBullet roll (30 s); the collapse verdict is tested on documents (test_verdict.py)
def test_gravity_result_says_the_cone_did_not_hold():
    """PyBullet cannot carry a real PP cone under gravity; the result must say so, not hide it."""
    scene = roll_scene(60)  # gravity on, the default
    result = roll_to_rest(PybulletBackend.build(scene))
    named = [d for d in result.deviations if "gravity" in d["what"]]
    assert named and "collapse" in named[0]["why"]
    ideal = np.rad2deg(scene.hand_model().cone.half_angle)
    good = result.settled and abs(result.half_angle_deg - ideal) < HALF_ANGLE_TOL_DEG
    assert not good or named, "a good-looking gravity result must still carry its deviation"
    assert (not result.settled) or abs(result.half_angle_deg - ideal) > HALF_ANGLE_TOL_DEG


@pytest.mark.slow
@pytest.mark.parametrize("roll_deg", BUCKETS_DEG)
def test_every_bucket_without_gravity_is_the_developable_cone(roll_deg):
    scene = roll_scene(roll_deg, gravity=False, grip=False)
    _check_cone(roll_to_rest(PybulletBackend.build(scene)), scene)


