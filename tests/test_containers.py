"""Claims about the twelve containers: names, sizes, solids, convex decomposition, roll prior."""

import numpy as np
import pytest

from xsim.containers import (
    CONTAINERS,
    KINDS,
    SIZES,
    angle_initial_deg,
    get_container,
    roll_for_opening_deg,
)
from xsim.hand_models.cone import ideal_cone

NAMES = list(CONTAINERS)


def test_there_are_twelve_containers_named_kind_size():
    assert sorted(NAMES) == sorted(f"{k}-{s}" for k in KINDS for s in SIZES)
    for name, c in CONTAINERS.items():
        assert name == c.name == f"{c.kind}-{c.size}"


def test_unknown_container_error_names_the_bad_name_and_the_allowed():
    with pytest.raises(ValueError) as err:
        get_container("bowl-huge")
    msg = str(err.value)
    assert "bowl-huge" in msg and "bowl-medium" in msg and "irregular-small" in msg
    assert "\n" not in msg


def test_openings_span_about_67_to_150_mm():
    narrowest = min(c.min_opening for c in CONTAINERS.values())
    widest = max(max(c.opening_x, c.opening_y) for c in CONTAINERS.values())
    assert 0.064 <= narrowest <= 0.070
    assert 0.145 <= widest <= 0.155


def test_every_opening_admits_the_hands_smallest_cone():
    smallest_rim = ideal_cone(np.deg2rad(120.0)).rim_diameter
    for c in CONTAINERS.values():
        assert c.min_opening >= smallest_rim, c.name


def test_sizes_shrink_from_big_to_small_within_each_kind():
    for kind in KINDS:
        widths = [get_container(f"{kind}-{s}").min_opening for s in SIZES]
        assert widths[0] > widths[1] > widths[2]


@pytest.mark.parametrize("name", NAMES)
def test_inner_surface_point_lies_on_the_mesh_inner_wall(name):
    c = CONTAINERS[name]
    mesh = c.mesh()
    s = np.array([0.1, 0.5, 0.9])
    phi = np.array([0.3, 2.0, -2.5])
    p = c.inner_surface_point(s, phi)
    _, dist, _ = mesh.nearest.on_surface(p)
    assert dist.max() < 0.1e-3


@pytest.mark.parametrize("name", NAMES)
def test_mesh_is_a_closed_solid_standing_on_the_table(name):
    c = CONTAINERS[name]
    mesh = c.mesh()
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert mesh.bounds[0, 2] == pytest.approx(0.0, abs=1e-12)
    assert mesh.bounds[1, 2] == pytest.approx(c.height, abs=1e-12)
    assert np.allclose(mesh.centroid[:2], 0.0, atol=2e-3)


def _inside_convex(piece, points):
    rel = points[:, None, :] - piece.triangles[None, :, 0, :]
    return np.all(np.einsum("pfk,fk->pf", rel, piece.face_normals) <= 1e-9, axis=1)


@pytest.mark.parametrize("name", NAMES)
def test_convex_pieces_are_convex_and_cover_the_container_up_to_a_sub_mm_skin(name):
    c = CONTAINERS[name]
    mesh = c.mesh()
    pieces = c.convex_pieces()
    assert all(p.is_convex for p in pieces)
    assert sum(p.volume for p in pieces) == pytest.approx(mesh.volume, rel=0.015)
    rng = np.random.default_rng(0)
    lo, hi = mesh.bounds
    pts = rng.uniform(lo, hi, size=(4000, 3))
    in_mesh = mesh.contains(pts)
    in_union = np.zeros(len(pts), bool)
    for p in pieces:
        in_union |= _inside_convex(p, pts)
    assert in_mesh.sum() > 150
    disagree = pts[in_mesh != in_union]
    if len(disagree):  # chords of the cells: only a skin along the surface may differ
        _, dist, _ = mesh.nearest.on_surface(disagree)
        assert dist.max() < 0.5e-3


def test_angle_initial_maps_the_cone_rim_onto_the_narrowest_opening():
    for c in CONTAINERS.values():
        roll = angle_initial_deg(c)
        assert 20.0 <= roll <= 120.0
        if 20.0 < roll < 120.0:
            assert ideal_cone(np.deg2rad(roll)).rim_diameter == pytest.approx(c.min_opening, rel=1e-9)


def test_smaller_opening_gives_larger_initial_roll():
    widths = np.linspace(0.05, 0.16, 50)
    rolls = [roll_for_opening_deg(w) for w in widths]
    assert np.all(np.diff(rolls) <= 0)
    assert rolls[0] == 120.0 and rolls[-1] == 20.0
