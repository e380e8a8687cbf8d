"""The static reference backend (``xsim.backends.static``): the sheet's energy minimum answers
``roll_to_rest`` like every other backend, refuses what it cannot do, and caches its minima.

Reference figures come from ``benchmarks/static_equilibrium.py`` (the same method before it moved
into the package), one core:

    OMP_NUM_THREADS=1 python benchmarks/static_equilibrium.py --rolls 80
    OMP_NUM_THREADS=1 python benchmarks/static_equilibrium.py --rolls 60 --rings 2 --rim-steps 24
    OMP_NUM_THREADS=1 python benchmarks/static_equilibrium.py --rolls 80 --no-gravity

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
from xsim.rollout import roll_to_rest
from xsim.scene import SceneError, cup_scene, roll_scene

CHEAP = {"lbfgs_maxiter": 20, "newton_polish": False}  # stops far from the minimum, in ~0.1 s


def tiny(roll: float):
    """The roll scene on a 2-ring, 24-step sheet (51 vertices): ~16 s a minimum instead of ~100 s."""
    return roll_scene(roll).with_updates(**{"hand.sheet.rings": 2, "hand.sheet.rim_steps": 24})


def _cache_env(mp: pytest.MonkeyPatch, root: Path) -> None:
    mp.setenv("XDG_CACHE_HOME", str(root))
    mp.delenv("XSIM_NO_CACHE", raising=False)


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
    --rim-steps 24``: 56.261 deg, 83.300 mm, 1.714 mm out of round; 16 s), stable and settled."""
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
    assert r2.wall_s < 0.1 * r1.wall_s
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
    """Roll 80 without gravity: rim 77.658 mm against the ideal cone's 77.778 mm (benchmark
    ``--rolls 80 --no-gravity``; ~40 s): within 0.5 mm, so the out-of-round is the sheet's own."""
    _cache_env(monkeypatch, tmp_path)
    scene = roll_scene(80, gravity=False)
    r = roll_to_rest(StaticBackend.build(scene))
    assert r.stable and r.settled
    assert r.rim_diameter_mm == pytest.approx(1e3 * scene.hand_model().cone.rim_diameter, abs=0.5)
    assert r.rim_diameter_mm == pytest.approx(77.658, abs=0.05)


@pytest.mark.slow
def test_roll_80_with_gravity_matches_the_benchmark(tmp_path, monkeypatch):
    """The README's figures at roll 80 with gravity: 50.80 deg, 77.66 mm, 2.27 mm out of round
    (benchmark ``--rolls 80``; ~95 s on one core, hence slow)."""
    _cache_env(monkeypatch, tmp_path)
    r = roll_to_rest(StaticBackend.build(roll_scene(80)))
    assert r.half_angle_deg == pytest.approx(50.80, abs=0.05)
    assert r.rim_diameter_mm == pytest.approx(77.66, abs=0.05)
    assert r.out_of_round_mm == pytest.approx(2.27, abs=0.05)
    assert r.stable and r.settled and not _cached(r)
