"""Particles through the sheet (``xsim.metrics.SheetCrossings``): paths on the ideal cone that go
over the rim, through the wall slowly or in one sample, or press into the sheet; then one real
ball driven through a Warp sheet, and the scoop's counts that include it."""

from __future__ import annotations

import numpy as np
import pytest

from xsim.metrics import SheetCrossings
from xsim.scene import cup_scene

R_BALL = 0.0075


@pytest.fixture(scope="module")
def cone():
    """(hand, sheet on the ideal cone of roll 60, hand frame)."""
    hand = cup_scene(60).hand_model()
    return hand, hand.cone.positions(hand.mesh)


def _wall_point(hand, s: float, azimuth: float, offset: float) -> np.ndarray:
    """A point ``offset`` (m) off the ideal cone's surface (positive: inside) at distance s from
    the apex along the generator at ``azimuth``."""
    a = hand.cone.half_angle
    on = s * np.array([np.sin(a) * np.cos(azimuth), np.sin(a) * np.sin(azimuth), np.cos(a)])
    inward = np.array([-np.cos(a) * np.cos(azimuth), -np.cos(a) * np.sin(azimuth), np.sin(a)])
    return on + offset * inward


def _run(hand, sheet, path) -> bool:
    c = SheetCrossings(hand, R_BALL)
    for p in path:
        c.update(sheet, np.atleast_2d(p))
    return bool(c.through[0])


def test_vertex_normals_point_into_the_cone_on_both_layers_of_the_overlap(cone):
    hand, x = cone
    n = SheetCrossings(hand, R_BALL).vertex_normals(x)
    rho = np.linalg.norm(x[:, :2], axis=1)
    body = hand.mesh.ring > 0
    radial = np.einsum("ij,ij->i", n[body, :2], x[body, :2] / rho[body, None])
    a = hand.cone.half_angle
    assert np.allclose(radial, -np.cos(a), atol=0.01) and np.allclose(n[body, 2], np.sin(a), atol=0.01)
    overlap = hand.mesh.psi > 2 * np.pi * hand.cone.sin_half_angle + 1e-6  # the second layer
    assert overlap.sum() > 10 and np.allclose(n[overlap & body, 2], np.sin(a), atol=0.01)


def test_a_ball_that_goes_over_the_rim_has_not_passed_through(cone):
    hand, x = cone
    L = hand.mesh.radius
    # resting inside at mid-wall, up the wall to the rim, round the rim edge, down the outside
    up = [_wall_point(hand, s, 0.5, R_BALL) for s in np.linspace(0.02, L, 30)]
    a = hand.cone.half_angle
    edge = _wall_point(hand, L, 0.5, 0.0)
    gen = np.array([np.sin(a) * np.cos(0.5), np.sin(a) * np.sin(0.5), np.cos(a)])
    inward = _wall_point(hand, L, 0.5, 1.0) - edge
    round_ = [edge + R_BALL * (np.cos(t) * inward + np.sin(t) * gen) for t in np.linspace(0, np.pi, 12)]
    down = [_wall_point(hand, s, 0.5, -R_BALL) for s in np.linspace(L, 0.02, 30)]
    assert not _run(hand, x, up + round_ + down)


def test_a_ball_that_passes_through_the_wall_slowly_is_counted(cone):
    hand, x = cone
    path = [_wall_point(hand, 0.03, 1.0, d) for d in np.linspace(R_BALL, -R_BALL, 40)]  # undecided mid-way
    assert _run(hand, x, path)


def test_a_ball_pressed_into_the_sheet_by_a_radius_keeps_its_side(cone):
    hand, x = cone
    path = [_wall_point(hand, 0.03, 2.0, d) for d in np.linspace(-R_BALL, 0.2 * R_BALL, 20)]
    path += path[::-1]
    assert not _run(hand, x, path)


def test_a_ball_through_the_sheet_between_two_samples_is_counted_by_the_swept_test(cone):
    hand, x = cone
    above = np.array([0.01, 0.0, hand.cone.depth + 0.03])  # over the opening: the rim zone
    below = np.array([0.01, 0.0, -0.03])  # under the apex, outside
    assert _run(hand, x, [above, below])
    beside = np.array([hand.cone.rim_diameter, 0.0, -0.03])  # fell past the rim, outside the cone
    assert not _run(hand, x, [above + [hand.cone.rim_diameter, 0, 0], beside])


def test_a_grain_falling_past_a_rim_dragged_down_has_not_passed_through():
    """A fast sweep through rice drags the rim of a shallow cone down (measured on Warp: rim
    vertices 2-5 mm above the apex plane at roll 20, against the cone's 16.4 mm depth) and grains
    fall past it outside, 10-13 mm beyond the edge. They cross the rim vertex's tangent plane
    there, far from the sheet: not a crossing."""
    hand = cup_scene(20).hand_model()
    x = hand.cone.positions(hand.mesh)
    rim = hand.mesh.ring == hand.mesh.n_rings
    x[rim, 2] -= 0.012
    r, azimuth = 0.003, 4.0  # a rice grain
    out = np.hypot(*x[rim][0, :2]) + 0.010  # 10 mm beyond the rim
    z_rim = float(x[rim, 2].mean())
    c = SheetCrossings(hand, r)
    sides = []
    for z in np.linspace(z_rim + 0.004, z_rim - 0.012, 30):
        p = np.array([[out * np.cos(azimuth), out * np.sin(azimuth), z]])
        sides.append(float(np.sign(c.sides(x, p)[0][0])))
        c.update(x, p)
    assert sides[0] > 0 > sides[-1]  # the tangent plane's sign flips on the way down
    assert not c.through[0]


def test_a_ball_resting_near_the_apex_of_a_dented_sheet_is_not_read_through_it():
    """Two successive samples of a real Warp scoop: the ball lies 12.4 mm from the dented sheet
    near the apex, inside, in both. The nearest vertex's tangent plane reads it +6.3 mm then
    -4.5 mm (a flip); the exact side (closest point of the mesh, its face's normal) does not."""
    import json
    from pathlib import Path

    doc = json.loads((Path(__file__).parent / "data" / "warp_sheet_near_apex.json").read_text())
    hand = cup_scene(20).hand_model()
    c = SheetCrossings(hand, doc["ball_radius_m"])
    readings = []
    for sample in doc["samples"]:
        sheet, ball = np.asarray(sample["sheet"]), np.asarray([sample["ball"]])
        assert sheet.shape == hand.mesh.vertices.shape
        readings.append(float(c.sides(sheet, ball)[0][0]))
        c.update(sheet, ball)
    assert readings[0] > c.margin and readings[1] < -c.margin  # the tangent plane's reading flips
    assert not c.through[0]


def test_a_ball_riding_a_dent_it_pushes_into_the_sheet_stays_inside(cone):
    hand, x = cone
    p = _wall_point(hand, 0.03, 1.0, R_BALL)
    out = _wall_point(hand, 0.03, 1.0, -1.0) - _wall_point(hand, 0.03, 1.0, 0.0)  # unit, outwards
    near = np.linalg.norm(x - p, axis=1) < 0.02
    c = SheetCrossings(hand, R_BALL)
    for depth in np.linspace(0.0, 0.012, 25):  # the sheet gives 12 mm under the ball and it follows
        dented = x + np.where(near[:, None], depth * out, 0.0)
        c.update(dented, (p + depth * out)[None])
    assert not c.through[0]
    c.update(x, (p + 0.012 * out)[None])  # the sheet springs back: the ball is left outside it
    assert c.through[0]


# --- a real ball through a real sheet --------------------------------------------------------------
@pytest.fixture(scope="module")
def warp():
    from xsim.backends.base import BackendUnavailable, get_backend

    try:
        return get_backend("warp")
    except BackendUnavailable as err:
        pytest.skip(str(err))


def test_a_fast_small_ball_tunnels_through_a_warp_sheet_and_is_counted(warp):
    """One 2 mm ball dropped from 1 m reaches the cone at 4.4 m/s; with one substep of 1 ms it
    moves 4.4 mm per solver step, four times the contact reach (radius + half thickness,
    1.1 mm), and passes the sheet between two contact checks. Coarse sheet, short roll:
    about 1 s of CPU."""
    from xsim.roll import run_cup

    scene = cup_scene(20).with_updates(**{
        "hand.sheet.rings": 2, "hand.sheet.rim_steps": 36, "balls.count": 1, "balls.diameter": 0.002,
        "balls.mass": 0.01, "balls.drop_height": 1.0, "stage_s": 0.02, "settle_s": 0.2, "hold_s": 0.6,
        "settings": {"warp": {"substeps": 1}}})
    sim = warp.build(scene)
    r = run_cup(sim)
    p = sim.world_to_hand(sim.particles())[0]
    rho = float(np.hypot(p[0], p[1]))
    # the engine's side: the ball ends far under the apex, within the cone's footprint
    assert r.stable and p[2] < -0.1 and rho < 0.8 * sim.hand.cone.rim_diameter / 2, p
    assert (r.through_sheet, r.kept, r.spilled) == (1, 0, 0)


def test_distance_to_the_sheet_is_the_nearest_face_s_among_all_faces(cone):
    """The rim zone's exact distance, read from the faces a point's nearest vertex bounds, equals
    the minimum over every face of the mesh (points around a dented cone, inside and out)."""
    import trimesh
    from scipy.spatial import cKDTree

    hand, x = cone
    rng = np.random.default_rng(3)
    x = x + rng.normal(0.0, 5e-4, x.shape)
    c = SheetCrossings(hand, R_BALL)
    pts = rng.uniform(x.min(axis=0) - 0.02, x.max(axis=0) + 0.02, (200, 3))
    got = c.distance(x, pts, cKDTree(x).query(pts)[0])
    tri = x[c.faces]
    every = np.array([np.linalg.norm(p - trimesh.triangles.closest_point(tri, np.repeat(p[None], len(tri), 0)),
                                     axis=1).min() for p in pts])
    np.testing.assert_allclose(got, every, rtol=0, atol=1e-12)
