"""The static reference backend (``xsim.backends.static``): the sheet's energy minimum answers
``roll_to_rest`` like every other backend, refuses what it cannot do, and caches its minima.

Reference figures come from ``benchmarks/static_equilibrium.py`` (the same method before it moved
into the package), one core:

    OMP_NUM_THREADS=1 python benchmarks/static_equilibrium.py --rolls 80
    OMP_NUM_THREADS=1 python benchmarks/static_equilibrium.py --rolls 60 --rings 2 --rim-steps 24
    OMP_NUM_THREADS=1 python benchmarks/static_equilibrium.py --rolls 80 --no-gravity

Those figures were measured with the earlier solver (L-BFGS-B + a finite-difference Newton polish,
~100 s a roll); the current one (Newton with the exact sparse Hessian, ~1 s a roll) reaches the
same minima (``test_default_sheet_rolls_match_the_reference_table``).

Every test points the cache at its own temporary folder (XDG_CACHE_HOME), so no test reads a
minimum another run left behind.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from xsim.backends.base import get_backend
from xsim.backends.static import StaticBackend
from xsim.roll import roll_to_rest
from xsim.scene import SceneError, cup_scene, roll_scene

CHEAP = {"lbfgs_maxiter": 20, "newton_polish": False}  # stops far from the minimum, in ~0.1 s


def tiny(roll: float):
    """The roll scene held by the apex on a 2-ring, 24-step sheet (51 vertices): a cheaper minimum
    (~0.3 s)."""
    return roll_scene(roll, grip=False).with_updates(**{"hand.sheet.rings": 2, "hand.sheet.rim_steps": 24})


def _cache_env(mp: pytest.MonkeyPatch, root: Path) -> None:
    mp.setenv("XDG_CACHE_HOME", str(root))
    mp.delenv("XSIM_NO_CACHE", raising=False)


def _no_minimise(*args, **kwargs):
    raise AssertionError("minimise called although the minimum is cached")


def _cached(result) -> bool:
    return any(w.startswith("cached static minimum ") for w in result.diagnostics["warnings"])


@pytest.fixture(scope="module")
def tiny60(tmp_path_factory):
    """One cold build + roll of the tiny sheet at roll 60, its cache in a fresh folder."""
    root = tmp_path_factory.mktemp("xdg")
    with pytest.MonkeyPatch.context() as mp:
        _cache_env(mp, root)
        sim = StaticBackend.build(tiny(60))
        result = roll_to_rest(sim)
    return root, sim, result


def test_registered_and_versioned():
    assert get_backend("static") is StaticBackend
    assert StaticBackend.version().startswith("scipy ")


def test_tiny_roll_matches_the_benchmark(tiny60):
    """Roll 60 on the tiny sheet gives the benchmark's figures (``--rolls 60 --rings 2
    --rim-steps 24``: 56.261 deg, 83.300 mm, 1.714 mm out of round), stable and settled."""
    _, _, r = tiny60
    assert r.half_angle_deg == pytest.approx(56.261, abs=0.005)
    assert r.rim_diameter_mm == pytest.approx(83.300, abs=0.005)
    assert r.out_of_round_mm == pytest.approx(1.714, abs=0.005)
    assert r.stable and r.settled and r.failure is None
    assert r.max_link_gap_mm == 0.0  # links are eliminated, not penalised
    st = r.diagnostics["static"]
    assert st["converged"] and st["strict_minimum"] and st["max_force_N"] <= st["gtol_N"]
    assert st["cache"]["hit"] is False and not _cached(r)


def test_second_roll_uses_the_cache_and_another_roll_misses(tiny60, monkeypatch):
    root, sim1, r1 = tiny60
    _cache_env(monkeypatch, root)
    sim2 = StaticBackend.build(tiny(60))
    r2 = roll_to_rest(sim2)
    assert _cached(r2) and r2.diagnostics["static"]["cache"]["hit"] is True
    assert np.array_equal(sim2.sheet_vertices(), sim1.sheet_vertices())  # bit for bit
    assert r2.stable and r2.settled and r2.half_angle_deg == r1.half_angle_deg
    assert r2.wall_s < r1.wall_s
    # The cache hit does not minimise at all (a solve takes ~0.3 s now, so no time ratio shows it).
    monkeypatch.setattr("xsim.backends.static.minimise", _no_minimise)
    r2b = roll_to_rest(StaticBackend.build(tiny(60)))
    assert _cached(r2b) and r2b.half_angle_deg == r1.half_angle_deg
    monkeypatch.undo()
    _cache_env(monkeypatch, root)
    path = Path(r2.diagnostics["static"]["cache"]["path"])
    assert path.parent == root / "xsim" / "static" and path.suffix == ".json"
    assert json.loads(path.read_text())["key"] == path.stem  # plain JSON, named by the key

    r3 = roll_to_rest(StaticBackend.build(tiny(45)))
    assert not _cached(r3) and r3.diagnostics["static"]["cache"]["hit"] is False
    assert r3.stable and r3.settled
    assert len(list((root / "xsim" / "static").glob("*.json"))) == 2


def test_cache_can_be_switched_off(tmp_path, monkeypatch):
    _cache_env(monkeypatch, tmp_path)
    first = roll_to_rest(StaticBackend.build(tiny(60), **CHEAP))
    assert not _cached(first)
    assert _cached(roll_to_rest(StaticBackend.build(tiny(60), **CHEAP)))
    off = roll_to_rest(StaticBackend.build(tiny(60), cache=False, **CHEAP))
    assert not _cached(off) and off.diagnostics["static"]["cache"]["disabled"] == "cache=false"
    monkeypatch.setenv("XSIM_NO_CACHE", "1")
    env_off = roll_to_rest(StaticBackend.build(tiny(60), **CHEAP))
    assert not _cached(env_off) and env_off.diagnostics["static"]["cache"]["disabled"] == "XSIM_NO_CACHE"


def test_not_converged_is_neither_settled_nor_a_shape(tmp_path, monkeypatch):
    """A minimiser stopped early reports "not converged", no shape (NaN) and settled False."""
    _cache_env(monkeypatch, tmp_path)
    sim = StaticBackend.build(tiny(60), **CHEAP)
    r = roll_to_rest(sim)
    assert not r.settled and not r.stable
    assert np.isnan(r.half_angle_deg)
    assert r.diagnostics["warnings"][0].startswith("not converged: ")
    assert not any(w.startswith("instability") for w in r.diagnostics["warnings"])
    assert r.diagnostics["static"]["converged"] is False
    assert np.isfinite(sim.last_iterate()).all()


def test_scene_with_particles_is_refused():
    with pytest.raises(SceneError, match=r"backend 'static' cannot simulate effect\(s\) particles"):
        StaticBackend.build(cup_scene(60))


def test_hand_motion_is_refused():
    moving = tiny(60).with_updates(trajectory={"waypoints": [(0, 0, 0.3), (0.1, 0, 0.3)], "pitch_rad": [0, 0]})
    with pytest.raises(SceneError, match="hand_motion"):
        StaticBackend.build(moving)
    with pytest.raises(SceneError, match="hand_motion"):
        StaticBackend.build(tiny(60).with_updates(**{"effects.hand_motion": True}))
    sim = StaticBackend.build(tiny(60))
    R, p = sim._hand_R.copy(), sim._hand_p.copy()
    with pytest.raises(SceneError, match="hand_motion"):
        sim.set_hand_pose(np.eye(3), np.zeros(3))
    assert np.array_equal(sim._hand_R, R) and np.array_equal(sim._hand_p, p)  # the pose is kept


def test_without_gravity_the_rim_is_the_developable_cones(tmp_path, monkeypatch):
    """Roll 80 without gravity, held by the apex: rim 77.658 mm against the ideal cone's 77.778 mm (benchmark
    ``--rolls 80 --no-gravity``; ~1 s): within 0.5 mm, so the out-of-round is the sheet's own.
    Three null modes (rotations about the apex): the gauge fixes three coordinates."""
    _cache_env(monkeypatch, tmp_path)
    scene = roll_scene(80, gravity=False, grip=False)
    r = roll_to_rest(StaticBackend.build(scene))
    assert r.stable and r.settled
    assert r.rim_diameter_mm == pytest.approx(1e3 * scene.hand_model().cone.rim_diameter, abs=0.5)
    assert r.rim_diameter_mm == pytest.approx(77.658, abs=0.05)


@pytest.mark.slow
def test_roll_80_with_gravity_matches_the_benchmark(tmp_path, monkeypatch):
    """The README's figures at roll 80 with gravity, held by the apex (``--hang``): 50.80 deg,
    77.66 mm, 2.27 mm out of round (benchmark ``--rolls 80``; ~95 s on one core with the earlier
    solver, hence slow; ~1 s now)."""
    _cache_env(monkeypatch, tmp_path)
    r = roll_to_rest(StaticBackend.build(roll_scene(80, grip=False)))
    assert r.half_angle_deg == pytest.approx(50.80, abs=0.05)
    assert r.rim_diameter_mm == pytest.approx(77.66, abs=0.05)
    assert r.out_of_round_mm == pytest.approx(2.27, abs=0.05)
    assert r.stable and r.settled and not _cached(r)


# ---- the solver: exact sparse Hessian, Newton, the strict-minimum check ------------------------
# Figures of the earlier solver (L-BFGS-B 5000 iterations + trust-exact/Newton with a
# finite-difference Hessian, 80-160 s a roll), default sheet, gravity on, held by the apex alone.
REFERENCE = {20: (70.782, 94.443, 0.226), 60: (56.202, 83.253, 1.698), 80: (50.800, 77.656, 2.273),
             100: (46.097, 72.125, 2.222), 120: (41.782, 66.638, 1.418)}


@pytest.mark.parametrize("roll", sorted(REFERENCE))
def test_default_sheet_rolls_match_the_reference_table(roll, monkeypatch):
    """The earlier solver's minima to 0.005 deg / 0.005 mm (the figures are rounded to 1e-3; the
    shapes agree to ~1e-14 m up to a spin about the vertical, a null mode), cold, in seconds."""
    monkeypatch.setenv("XSIM_NO_CACHE", "1")
    r = roll_to_rest(StaticBackend.build(roll_scene(roll, grip=False)))
    half, rim, oor = REFERENCE[roll]
    assert r.half_angle_deg == pytest.approx(half, abs=0.005)
    assert r.rim_diameter_mm == pytest.approx(rim, abs=0.005)
    assert r.out_of_round_mm == pytest.approx(oor, abs=0.005)
    st = r.diagnostics["static"]
    assert r.stable and r.settled and st["converged"] and st["strict_minimum"]
    assert st["lbfgs_iterations"] == 0 and st["newton_message"] == "converged"
    assert 0 < st["lam_min_N_per_m"] < 0.01 and st["null_modes"] == 1
    assert st["solve_wall_s"] < 30  # ~1 s; the earlier solver took 80-160 s


def _problem(roll: float, gravity: bool = True, noise: float = 1e-4):
    from xsim.backends.static import reduced_sheet, start_positions

    scene = roll_scene(roll, gravity=gravity, grip=False)
    hand = scene.hand_model()
    red = reduced_sheet(scene, hand)
    x0 = start_positions(hand, hand.schedule.steps)
    red.set_held(x0)
    z0 = red.reduce(x0)
    z = z0 + np.random.default_rng(0).normal(scale=noise, size=z0.shape)
    return red, z0, z


def test_reduced_hessian_is_the_finite_difference_hessian_of_the_gradient():
    """P^T H P (links merged, apex held, gravity) equals the colouring-compressed central
    differences of the reduced analytic gradient (the Hessian the earlier solver used), 1e-6."""
    red, _, z = _problem(80)
    H = red.hessian(z)
    assert H.shape == (len(z), len(z))
    fd = red.fd_hessian(z, 1e-8)
    np.testing.assert_allclose(H.toarray(), fd, rtol=0, atol=1e-6 * np.abs(fd).max())


@pytest.mark.parametrize("gravity", [True, False])
def test_gauge_basis_is_an_orthonormal_slice_transverse_to_the_rotations(gravity):
    from xsim.hand_models.equilibrium import gauge_basis, rotation_modes

    red, z0, _ = _problem(60, gravity)
    T = gauge_basis(red, z0).toarray()
    Q = rotation_modes(red, z0)
    k = 1 if gravity else 3
    assert Q.shape[1] == k and T.shape == (len(z0), len(z0) - k)
    np.testing.assert_allclose(T.T @ T, np.eye(T.shape[1]), atol=1e-12)
    # Transverse: together with the rotation modes, T spans everything.
    assert np.linalg.matrix_rank(np.hstack([T, Q]), tol=1e-8) == len(z0)


def test_strict_minimum_check_equals_the_dense_eigenvalues():
    """``hessian_spectrum`` (sparse shift-invert ARPACK) gives the smallest and largest eigenvalue
    of B^T H B (B: dense basis of the complement of the rotations) at the minimum, and at the
    start cone, where that Hessian is indefinite (the dense fallback), a negative smallest."""
    from xsim.backends.static import force_scale
    from xsim.hand_models.equilibrium import hessian_spectrum, minimise, null_basis

    red, z0, _ = _problem(60, noise=0.0)
    x0 = red.full(z0)
    res = minimise(red, x0, 1e-10 * force_scale(red, x0))
    assert res.converged and res.strict_minimum
    for z, positive in ((red.reduce(res.x), True), (z0, False)):
        B = null_basis(red, z)
        dense = np.linalg.eigvalsh(B.T @ (red.hessian(z) @ B))
        lam_min, lam_max = hessian_spectrum(red, z)
        assert (lam_min > 0) == positive
        assert lam_min == pytest.approx(dense.min(), rel=1e-6, abs=1e-9 * dense.max())
        assert lam_max == pytest.approx(dense.max(), rel=1e-6)


def test_a_saddle_is_reported_as_an_instability(tmp_path, monkeypatch):
    """A converged point that is not a strict minimum: roll_to_rest calls it unstable and the
    warning says so (the strict-minimum check is live, not a formality)."""
    from xsim.backends import static

    _cache_env(monkeypatch, tmp_path)
    real = static.minimise

    def saddle(*args, **kwargs):
        out = real(*args, **kwargs)
        out.lam_min = -1e-3
        return out

    monkeypatch.setattr(static, "minimise", saddle)
    r = roll_to_rest(StaticBackend.build(tiny(60), cache=False))
    assert not r.stable and r.diagnostics["warnings"][0].startswith("instability: ")
