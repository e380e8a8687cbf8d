"""PyBullet in the scooping scene: the container as the shared convex pieces (or, as a setting,
one static concave mesh), balls that settle in it, friction per pair, and a state snapshot that
is refused (with the reason) rather than faked.

A full scoop on PyBullet is a slow test: ~400 s on the shared 2-core machine with the convex
pieces; with the concave mesh it did not finish in 15 min (the backend's module docstring).
"""

import numpy as np
import pytest

pytest.importorskip("pybullet")

from xsim.backends.base import get_backend  # noqa: E402
from xsim.scoop.media import scoop_scene  # noqa: E402
from xsim.scoop.rollout import run_scoop  # noqa: E402

PybulletBackend = get_backend("pybullet")
SHORT_PATH = {"waypoints": [(0.0, 0.03, 0.05), (0.0, -0.03, 0.05)], "pitch_rad": [0.0, 0.0]}


def _scene(container="bowl-medium", media="10-balls", trajectory=SHORT_PATH):
    return scoop_scene(container, media, trajectory)


def test_scoop_scene_builds_balls_table_and_the_container_and_nothing_else():
    scene = _scene()
    pieces = len(scene.container_model().convex_pieces())
    sim = PybulletBackend.build(scene)
    assert sim.collision_shape_count() == scene.balls.count + 1 + pieces  # balls, table, container pieces
    shape = [d for d in sim.deviations if d.what == "container collision shape"]
    assert len(shape) == 1 and f"{pieces} convex pieces" in shape[0].used  # reported, not hidden
    concave = PybulletBackend.build(scene.with_updates(settings={"pybullet": {"container_shape": "concave"}}))
    assert concave.collision_shape_count() == scene.balls.count + 2
    assert not [d for d in concave.deviations if d.what == "container collision shape"]
    no_box = scene.with_updates(**{"effects.container_contact": False, "container": None})
    assert PybulletBackend.build(no_box).collision_shape_count() == scene.balls.count + 1


def test_every_pair_gets_the_scene_friction():
    import pybullet as pb

    scene = _scene()
    sim = PybulletBackend.build(scene)
    mu = scene.balls.friction
    for body in (sim._balls[0], sim.table, *sim.container):
        root = pb.getDynamicsInfo(body, -1, physicsClientId=sim._client)[1]
        assert root * root == pytest.approx(mu)


def test_balls_settle_inside_the_bowl_without_passing_through():
    # The hand is raised out of reach: the unrolled sheet sags under gravity, and PyBullet's
    # sheet-vs-container contact near the bowl is slow (module docstring).
    scene = _scene().with_updates(**{"hand.position": (0.0, 0.0, 0.5)})
    sim = PybulletBackend.build(scene)
    sim.release_particles()
    sim.step(int(round(0.4 / sim.dt)))
    x = sim.particles()
    c = scene.container_model()
    r = scene.balls.diameter / 2
    assert np.isfinite(x).all()
    assert (x[:, 2] > c.base_thickness + r - 2e-3).all(), "a ball sank through the floor"
    assert (x[:, 2] < c.height).all(), "a ball left the bowl"
    rho = np.hypot(x[:, 0], x[:, 1])
    assert (rho < c.inner_radius(1.0, np.arctan2(x[:, 1], x[:, 0]))).all()
    assert sim.diagnostics().max_penetration < 2e-3


def test_state_snapshot_is_refused_with_its_reason():
    sim = PybulletBackend.build(_scene())
    with pytest.raises(NotImplementedError, match="velocities"):
        sim.get_state()
    with pytest.raises(NotImplementedError, match="velocities"):
        sim.set_state({})


@pytest.mark.slow
def test_a_scoop_counts_every_ball_and_repeats():
    """Conservation and determinism on CPU (uncached: the snapshot is refused)."""
    from xsim.scoop.trajectory import seed_trajectory

    _, spec = seed_trajectory("bowl-medium")
    scene = scoop_scene("bowl-medium", "10-balls", spec)
    a = run_scoop("pybullet", scene)
    b = run_scoop("pybullet", scene)
    for r in (a, b):
        assert r.scooped + r.overflow + r.remaining + r.through_sheet == r.n_particles
        assert not r.roll_cached
    assert (a.scooped, a.overflow, a.remaining) == (b.scooped, b.overflow, b.remaining)
