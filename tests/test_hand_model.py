"""Claims about the abstract hand: geometry, material, energy, actuation, the ideal cone."""

import dataclasses

import numpy as np
import pytest
import trimesh

from xsim.hand_models import (
    BUCKETS_DEG,
    Hand,
    Material,
    build_sheet,
    dihedral_angles,
    discretise,
    ideal_cone,
    link_pairs,
    reference_energy,
    reference_energy_and_gradient,
    roll_bucket,
    roll_schedule,
)


@pytest.fixture(scope="module")
def mesh():
    return build_sheet()


@pytest.fixture(scope="module")
def params(mesh):
    return discretise(mesh, Material())


def test_sheet_has_72_rim_steps_and_the_papers_size(mesh):
    assert mesh.rim_steps == 72
    assert len(mesh.rim) == 73  # both slit edges are vertices
    np.testing.assert_allclose(np.linalg.norm(mesh.vertices[mesh.rim, :2], axis=1), 0.050)
    # A polygonal disc of 72 sides: area within 0.13 % of pi R^2.
    assert mesh.area == pytest.approx(np.pi * 0.05**2, rel=2e-3)


@pytest.mark.parametrize("preset, rings", [("coarse", 3), ("default", 4), ("fine", 6)])
def test_resolution_presets_set_the_ring_count(preset, rings):
    m = build_sheet(preset)
    assert m.n_rings == rings
    assert m.n_vertices == 1 + rings * 73


def test_notch_removes_rim_material_opposite_the_slit():
    full, notched = build_sheet(), build_sheet(notch_deg=40)
    assert notched.area < full.area
    psi = notched.psi[notched.rim]
    assert not np.any(np.abs(psi - np.pi) < np.deg2rad(15))


def test_obj_export_round_trips(tmp_path, mesh):
    path = mesh.export_obj(tmp_path / "sheet.obj")
    loaded = trimesh.load(path, process=False)
    np.testing.assert_allclose(loaded.vertices, mesh.vertices, atol=1e-9)
    np.testing.assert_array_equal(loaded.faces, mesh.faces)


def test_mass_matches_polypropylene_disc(params):
    # rho t = 905 * 0.2e-3 = 0.181 kg/m^2; a 100 mm disc ~ 1.42 g.
    assert params.total_mass == pytest.approx(0.181 * np.pi * 0.05**2, rel=2e-3)
    assert params.total_mass == pytest.approx(1.42e-3, abs=0.01e-3)


def test_stretch_springs_reproduce_plane_stress_equibiaxial_energy(mesh, params):
    eps = 1e-3
    x = mesh.vertices * (1 + eps)
    E, nu, t = 1.5e9, 0.4, mesh.thickness
    expected = E * t * eps**2 * mesh.area / (1 - nu)
    stretch_only = dataclasses.replace(params, k_bend=params.k_bend * 0)
    assert reference_energy(x, stretch_only) == pytest.approx(expected, rel=1e-6)


def test_flat_sheet_has_zero_dihedral_angles(mesh):
    np.testing.assert_allclose(dihedral_angles(mesh.vertices, mesh.hinges), 0.0, atol=1e-12)


def test_energy_gradient_matches_finite_differences(mesh, params):
    rng = np.random.default_rng(0)
    x = mesh.vertices + rng.normal(scale=1e-3, size=mesh.vertices.shape)
    _, grad = reference_energy_and_gradient(x, params)
    h = 1e-7
    for idx in rng.choice(mesh.n_vertices, 12, replace=False):
        for c in range(3):
            xp, xm = x.copy(), x.copy()
            xp[idx, c] += h
            xm[idx, c] -= h
            fd = (reference_energy(xp, params) - reference_energy(xm, params)) / (2 * h)
            assert grad[idx, c] == pytest.approx(fd, rel=1e-5, abs=1e-6 * np.abs(grad).max())


def test_developable_cone_at_roll_60():
    c = ideal_cone(np.deg2rad(60))
    assert np.rad2deg(c.half_angle) == pytest.approx(56.44, abs=0.005)
    assert c.rim_diameter * 1e3 == pytest.approx(83.33, abs=0.005)
    assert c.depth * 1e3 == pytest.approx(27.64, abs=0.005)


@pytest.mark.parametrize("roll", BUCKETS_DEG)
def test_ideal_cone_is_isometric_and_closes_every_link(roll, mesh):
    hand = Hand(mesh, Material(), np.deg2rad(roll))
    x = hand.cone.positions(mesh)
    # Distances from the apex are kept (rolling is isometric) ...
    np.testing.assert_allclose(np.linalg.norm(x, axis=1), np.linalg.norm(mesh.vertices, axis=1), atol=1e-12)
    # ... the rim sits on the developable cone's rim circle ...
    rim_r = np.linalg.norm(x[mesh.rim, :2], axis=1)
    np.testing.assert_allclose(2 * rim_r, hand.cone.rim_diameter, atol=1e-12)
    # ... and every link of the final stage joins two coincident points.
    pairs = hand.schedule.final_pairs
    gaps = np.linalg.norm(x[pairs[:, 0]] - x[pairs[:, 1]], axis=1)
    assert gaps.max() < 1e-12


def test_bending_energy_of_the_ideal_cone_matches_plate_theory():
    """1/2 sum k_b theta^2 over hinges off the apex fan vs 1/2 D int kappa^2 dA (kappa = cot a / s)."""
    for rings in (4, 10):
        m = build_sheet(rings)
        p = discretise(m, Material())
        cone = ideal_cone(np.deg2rad(60))
        theta = dihedral_angles(cone.positions(m), p.hinges)
        off_fan = m.ring[p.hinges[:, :2]].min(axis=1) >= 1
        discrete = 0.5 * np.sum((p.k_bend * theta**2)[off_fan])
        D = Material().bending_rigidity(m.thickness)
        plate = 0.5 * D * 2 * np.pi / np.tan(cone.half_angle) ** 2 * np.log(m.radius / (m.radius / rings))
        assert discrete == pytest.approx(plate, rel=0.05)


@pytest.mark.parametrize("roll", BUCKETS_DEG)
def test_link_pairs_of_each_bucket(roll, mesh):
    n = int(roll / 5)
    pairs = link_pairs(mesh, n)
    assert len(pairs) == mesh.n_rings * (n + 1)
    dpsi = mesh.psi[pairs[:, 1]] - mesh.psi[pairs[:, 0]]
    np.testing.assert_allclose(dpsi, 2 * np.pi - np.deg2rad(roll), atol=1e-12)
    assert np.all(mesh.ring[pairs[:, 0]] == mesh.ring[pairs[:, 1]])
    sched = roll_schedule(mesh, np.deg2rad(roll))
    assert sched.steps == n and sched.quantisation_deg == pytest.approx(0.0, abs=1e-9)


def test_off_grid_roll_is_rounded_to_the_mesh_grid_and_says_so(mesh):
    sched = roll_schedule(mesh, np.deg2rad(62))
    assert sched.steps == 12
    assert sched.quantisation_deg == pytest.approx(-2.0)


@pytest.mark.parametrize("roll", [19.9, 120.1])
def test_roll_outside_the_hands_range_is_refused(roll, mesh):
    with pytest.raises(ValueError, match="allowed 20 to 120"):
        roll_schedule(mesh, np.deg2rad(roll))


@pytest.mark.parametrize(
    "initial, delta, bucket",
    [(60, 0, 60), (60, 9.9, 60), (60, 10.1, 80), (10, 0, 20), (100, 40, 120), (35, -40, 20), (50, 0, 40), (70, 0, 60)],
)
def test_bucket_mapping_clamps_then_takes_the_nearest(initial, delta, bucket):
    assert roll_bucket(initial, delta) == bucket


def test_dihedral_hessian_of_one_hinge_matches_finite_differences():
    """d^2 theta / dx^2 (the closed form's Jacobian) against central differences of the analytic
    d theta / dx, on a hinge in general position (folded ~100 degrees)."""
    from xsim.hand_models.energy import (
        _dihedral_gradient,
        _dihedral_hessian,
        _frames,
        _gradient_parts,
    )

    rng = np.random.default_rng(3)
    x = rng.normal(size=(4, 3))
    hinge = np.array([[0, 1, 2, 3]])
    frames = _frames(x, hinge)
    exact = _dihedral_hessian(*frames, _gradient_parts(*frames)[1])[0]
    h = 1e-6
    fd = np.empty((12, 12))
    for k in range(12):
        d = np.zeros(12)
        d[k] = h
        fd[:, k] = (_dihedral_gradient((x.ravel() + d).reshape(4, 3), hinge)
                    - _dihedral_gradient((x.ravel() - d).reshape(4, 3), hinge)).ravel() / (2 * h)
    np.testing.assert_allclose(exact, fd, rtol=0, atol=1e-6 * np.abs(fd).max())
    np.testing.assert_allclose(exact, exact.T, atol=1e-12)


@pytest.mark.parametrize("term", ["stretch and bending", "bending alone"])
def test_reference_hessian_matches_finite_differences_of_the_gradient(term, mesh, params):
    """The sparse analytic Hessian equals central differences of the analytic gradient to 1e-6
    relative, on a loaded state (the roll-80 cone, 2 % stretched, 0.1 mm noise). Bending alone
    too: its entries are ~1e-7 of the springs' and would hide in the full matrix."""
    from xsim.hand_models.energy import reference_hessian

    p = params if term == "stretch and bending" else dataclasses.replace(params, k_stretch=0 * params.k_stretch)
    rng = np.random.default_rng(1)
    x = 1.02 * Hand(mesh, Material(), np.deg2rad(80)).cone.positions(mesh)
    x += rng.normal(scale=1e-4, size=x.shape)
    H = reference_hessian(x, p)
    n = 3 * mesh.n_vertices
    assert H.shape == (n, n) and H.nnz < 0.05 * n * n
    Hd = H.toarray()
    np.testing.assert_allclose(Hd, Hd.T, rtol=0, atol=1e-12 * np.abs(Hd).max())
    h = 1e-7
    for k in rng.choice(n, 40, replace=False):
        xp, xm = x.copy().ravel(), x.copy().ravel()
        xp[k] += h
        xm[k] -= h
        fd = (reference_energy_and_gradient(xp.reshape(-1, 3), p)[1]
              - reference_energy_and_gradient(xm.reshape(-1, 3), p)[1]).ravel() / (2 * h)
        np.testing.assert_allclose(Hd[:, k], fd, rtol=0, atol=1e-6 * np.abs(Hd).max())


def test_gradient_is_unchanged_by_the_vectorised_scatter(mesh, params):
    """The bincount scatter gives the same gradient as the per-element sum it replaced."""
    from xsim.hand_models.energy import _dihedral_gradient

    rng = np.random.default_rng(2)
    x = Hand(mesh, Material(), np.deg2rad(60)).cone.positions(mesh) + rng.normal(scale=1e-4, size=mesh.vertices.shape)
    _, grad = reference_energy_and_gradient(x, params)
    i, j = params.edges.T
    d = x[j] - x[i]
    length = np.linalg.norm(d, axis=1)
    f = (params.k_stretch * (length - params.rest_length) / length)[:, None] * d
    theta = dihedral_angles(x, params.hinges)
    bend = (theta - params.rest_angle + np.pi) % (2 * np.pi) - np.pi
    g = _dihedral_gradient(x, params.hinges) * (params.k_bend * bend)[:, None, None]
    ref = np.zeros_like(x)
    np.add.at(ref, j, f)
    np.add.at(ref, i, -f)
    for k in range(4):
        np.add.at(ref, params.hinges[:, k], g[:, k])
    np.testing.assert_allclose(grad, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
