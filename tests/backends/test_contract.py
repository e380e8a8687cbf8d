"""The backend contract: every claim here runs on every registered backend from one body.

Adding a backend to ``xsim.backends.base.REGISTRY`` adds its rows to this file's report; a
backend that is not installed here is skipped row by row. What a backend cannot do is data it
declares: a missing effect or feature (``CAPABILITIES``) skips the claims that need it, a measured
limit (``KNOWN_LIMITS``: claim -> why, with its number) turns a failed claim into an xfail that
prints the measured value, and ``SLOW_CLAIMS`` moves a claim that is too slow on two CPU cores to
``-m slow``. Each row names its device: ``cpu``, and ``cuda`` too where the backend has the ``cuda``
capability and a card is here, so the same claims run on a card. ``python -m pytest tests/backends
--collect-only -q`` lists the rows per backend and device.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from xsim.backends.base import Batch, BackendUnavailable, get_backend, registered_backends
from xsim.hand_models import BUCKETS_DEG
from xsim.roll import roll_to_rest, run_cup
from xsim.scene import EFFECTS, SceneError, cup_scene, roll_scene
from xsim.studies.stability import CASES, QUICK_CASES, cell_text, run_case

BACKENDS = registered_backends()
HALF_ANGLE_TOL_DEG = 1.0  # against the developable cone
RIM_TOL_MM = 2.0
LINK_GAP_TOL_MM = 1.0
PENETRATION_TOL_MM = 2.0
BATCH_TOL_M = 1e-6  # worlds in a batch against separate runs: floating-point order only


def engine(name: str):
    try:
        return get_backend(name)
    except BackendUnavailable as err:
        pytest.skip(str(err))


# Bucket of the default run (the rest are -m slow): the main job's 60. A MuJoCo roll costs ~45 /
# 100 / 175 s of CPU at 20 / 60 / 120 on one core; roll 20 is also a quick hard case below.
DEFAULT_BUCKETS = (60.0,)


# The claims of this file: what a backend may name in KNOWN_LIMITS (a limit may name one
# parameter: "roll_bucket[120]") or in SLOW_CLAIMS. tests/backends/test_registry.py holds the
# backends' declarations against this list.
CLAIMS = frozenset({"roll_bucket", "settled", "model_gap", "hang", "hard_case", "cup", "built_objects", "balls_wait",
                    "refuses_effects", "bad_settings", "same_seed", "snapshot", "batch", "export", "material_fields"})


@functools.cache
def cuda_cards() -> int:
    """CUDA cards here, as Warp (every backend with the ``cuda`` capability runs on it) counts them."""
    try:
        import warp
    except ImportError:
        return 0
    return warp.get_cuda_device_count()


def devices(b) -> list[str]:
    """Where a backend's rows run: the CPU, and ``cuda`` too where it can (``cuda`` capability) and
    a card is here."""
    return ["cpu", "cuda"] if b.can("cuda") and cuda_cards() > 0 else ["cpu"]


def on(device: str) -> dict:
    """The build overrides of a row's device: none on the CPU (every backend's default)."""
    return {} if device == "cpu" else {"device": device}


def rows(claim: str, params=(None,), default_params=None):
    """One row per (backend, device, param): the device axis is ``devices``; ``-m slow`` where the
    backend lists the claim as slow, or for a param outside ``default_params`` (when given)."""
    assert claim in CLAIMS, claim
    out = []
    for name in BACKENDS:
        try:
            b = get_backend(name)
            slow, where = claim in b.SLOW_CLAIMS, devices(b)
        except BackendUnavailable:
            slow, where = False, ["cpu"]
        for device in where:
            for p in params:
                values = (name, device) if p is None else (name, device, p)
                slow_p = slow or (default_params is not None and p not in default_params)
                out.append(pytest.param(*values, marks=[pytest.mark.slow] if slow_p else [],
                                        id="-".join(map(str, values))))
    return out


def needs(b, *capabilities: str) -> None:
    missing = [c for c in capabilities if not b.can(c)]
    if missing:
        pytest.skip(f"{b.name} lacks {', '.join(missing)} (CAPABILITIES)")


def claim(b, name: str, ok: bool, measured: str, key: str | None = None) -> None:
    """Assert ``ok``; a failure that the backend declares in KNOWN_LIMITS is an xfail."""
    assert name in CLAIMS, name
    if ok:
        return
    for k in (key, name):
        if k and k in b.KNOWN_LIMITS:
            pytest.xfail(f"{b.name} {k}: {measured} (known limit: {b.KNOWN_LIMITS[k]})")
    pytest.fail(f"{b.name} {name}: {measured}")


# ---- the roll ---------------------------------------------------------------------------------
def rolled(backend: str, roll: float, grip: bool = True, device: str = "cpu"):
    """(result, ideal cone) of the roll scene at ``roll`` (held by the mount, or with ``grip=False``
    by the apex alone) on ``device``: rolled once per test session, however the arguments are spelled."""
    return _rolled(backend, float(roll), bool(grip), device)


@functools.cache
def _rolled(backend: str, roll: float, grip: bool, device: str):
    sim = get_backend(backend).build(roll_scene(roll, grip=grip), **on(device))
    return roll_to_rest(sim), sim.hand.cone.summary()


def model(roll: float, grip: bool = True):
    """The shared model's own answer at ``roll`` (the backend with the ``exact`` capability, on the CPU)."""
    for name in BACKENDS:
        try:
            if get_backend(name).can("exact"):
                return rolled(name, roll, grip)[0]
        except BackendUnavailable:
            continue
    pytest.skip("no backend with the exact capability is installed")


@pytest.mark.parametrize("backend, device, roll", rows("roll_bucket", BUCKETS_DEG, DEFAULT_BUCKETS))
def test_the_roll_reaches_the_developable_cone_at_every_bucket(backend, device, roll):
    b = engine(backend)
    r, ideal = rolled(backend, roll, device=device)
    assert r.stable, r.failure
    claim(b, "roll_bucket", abs(r.half_angle_deg - ideal["half_angle_deg"]) <= HALF_ANGLE_TOL_DEG
          and abs(r.rim_diameter_mm - ideal["rim_diameter_mm"]) <= RIM_TOL_MM,
          f"half-angle {r.half_angle_deg:.2f} deg (ideal {ideal['half_angle_deg']:.2f}), rim {r.rim_diameter_mm:.2f} mm "
          f"(ideal {ideal['rim_diameter_mm']:.2f}) at roll {roll:g}", f"roll_bucket[{roll:g}]")
    claim(b, "roll_bucket", r.max_link_gap_mm < LINK_GAP_TOL_MM, f"link gap {r.max_link_gap_mm:.2f} mm",
          f"roll_bucket[{roll:g}]")
    # last: at rest (half-angle drift and the axis' turn rate below 1 deg/s over the last 0.2 s)
    claim(b, "settled", r.settled, f"not settled at roll {roll:g}: half-angle drift "
          f"{r.half_angle_drift_deg_per_s:+.2f} deg/s, axis turning {r.axis_turn_deg_per_s:.2f} deg/s "
          f"(tilt {r.axis_tilt_deg:.1f} deg)", f"settled[{roll:g}]")


# The shared model's static minimum: what every backend claims to simulate. Per backend, the
# gaps allowed on half-angle (deg), rim (mm), out-of-round (mm) and tilt (deg).
MODEL_TOL = {"warp": (0.3, 0.3, 0.3, 2.0)}
MODEL_TOL_DEFAULT = (0.5, 0.5, 0.5, 2.0)


def _model_gaps(backend: str, roll: float, grip: bool, device: str):
    m = model(roll, grip)
    r, _ = rolled(backend, roll, grip, device)
    assert r.stable, r.failure
    gaps = (r.half_angle_deg - m.half_angle_deg, r.rim_diameter_mm - m.rim_diameter_mm,
            r.out_of_round_mm - m.out_of_round_mm, r.axis_tilt_deg - m.axis_tilt_deg)
    text = (f"roll {roll:g}{'' if grip else ' held by the apex'}: half-angle {gaps[0]:+.2f} deg, rim "
            f"{gaps[1]:+.2f} mm, out-of-round {gaps[2]:+.2f} mm, tilt {gaps[3]:+.1f} deg from the model "
            f"({m.half_angle_deg:.2f} deg, {m.rim_diameter_mm:.2f} mm, {m.out_of_round_mm:.2f} mm, tilt "
            f"{m.axis_tilt_deg:.1f} deg)")
    d_angle, d_rim, d_round, d_tilt = MODEL_TOL.get(backend, MODEL_TOL_DEFAULT)
    within = abs(gaps[0]) <= d_angle and abs(gaps[1]) <= d_rim and abs(gaps[2]) <= d_round
    return r, gaps, text, within, d_tilt


@pytest.mark.parametrize("backend, device, roll", rows("model_gap", BUCKETS_DEG, DEFAULT_BUCKETS))
def test_the_roll_matches_the_models_static_minimum(backend, device, roll):
    b = engine(backend)
    if b.can("exact"):
        pytest.skip(f"{backend} is the model")
    r, gaps, text, within, d_tilt = _model_gaps(backend, roll, grip=True, device=device)
    claim(b, "model_gap", within, text, f"model_gap[{roll:g}]")
    assert abs(gaps[3]) <= d_tilt, text  # the mount sets the axis


@pytest.mark.parametrize("backend, device, roll", rows("hang", BUCKETS_DEG, DEFAULT_BUCKETS))
def test_held_by_the_apex_alone_the_sheet_matches_the_model_and_hangs_at_its_tilt(backend, device, roll):
    """The diagnosis scene (``--hang``): the whole shape, and the tilt at which the overlap's extra
    mass hangs the cone, are the sheet's own; a cone at another tilt than the model's must not call
    itself settled."""
    b = engine(backend)
    if b.can("exact"):
        pytest.skip(f"{backend} is the model")
    r, gaps, text, within, d_tilt = _model_gaps(backend, roll, grip=False, device=device)
    assert abs(gaps[3]) <= d_tilt or not r.settled, text
    claim(b, "hang", within, text, f"hang[{roll:g}]")


# ---- hard cases (the cases of xsim.studies.stability: one list) --------------------------------
def _case_rows():
    quick = [(c, True) for c in QUICK_CASES]
    rest = [(c, False) for c in CASES if c not in QUICK_CASES]
    out = []
    for name in BACKENDS:
        try:
            slow = "hard_case" in get_backend(name).SLOW_CLAIMS
        except BackendUnavailable:
            slow = False
        for case, is_quick in quick + rest:
            marks = [] if is_quick and not slow else [pytest.mark.slow]
            out.append(pytest.param(name, case, marks=marks, id=f"{name}-{case}"))
    return out


@pytest.mark.parametrize("backend, case", _case_rows())
def test_hard_cases_stay_stable_or_are_refused_by_name(backend, case):
    """Quick cases at roll 20 on a 2-ring sheet of 36 rim steps (a 10-degree grid: roll 20 lies on
    it; default run); the rest at roll 60, coarse (slow). On the CPU only: ``run_case`` builds the
    cases' scenes with each backend's default settings."""
    b = engine(backend)
    quick = case in QUICK_CASES
    cell = run_case(CASES[case], backend, roll_deg=20.0 if quick else 60.0, rings=2 if quick else "coarse",
                    rim_steps=36 if quick else None)
    lacking = [e for e in CASES[case].build(60.0, 2, backend).effects.enabled() if not b.can(e)]
    if lacking:
        assert cell["status"] == "refused" and lacking[0] in cell["reason"], cell
        return
    claim(b, "hard_case", cell["status"] == "ok", f"{case}: {cell['status']}: {cell.get('reason')} ({cell_text(cell)})",
          f"hard_case[{case}]")


# ---- the cup test -----------------------------------------------------------------------------
@pytest.mark.parametrize("backend, device", rows("cup"))
def test_the_cup_holds_ten_balls_without_one_passing_through(backend, device):
    b = engine(backend)
    needs(b, *cup_scene().effects.enabled())
    r = run_cup(b.build(cup_scene(), **on(device)))
    assert r.stable
    assert r.kept + r.through_sheet + r.spilled == r.n_balls == 10
    claim(b, "cup", r.kept == 10 and r.through_sheet == 0 and r.max_penetration_mm <= PENETRATION_TOL_MM,
          f"kept {r.kept}, through {r.through_sheet}, spilled {r.spilled}, penetration {r.max_penetration_mm:.2f} mm")


# ---- only the effects a scene names ------------------------------------------------------------
@pytest.mark.parametrize("backend, device", rows("built_objects"))
def test_a_scene_gets_only_the_contact_objects_its_effects_name(backend, device):
    b = engine(backend)
    none = {"balls": 0, "table": 0, "container": 0, "self_collision": 0}
    assert b.build(roll_scene(60), **on(device)).contact_objects() == none
    if b.can("container_contact"):
        boxed = roll_scene(60).with_updates(**{"container": "bowl-medium", "effects.container_contact": True})
        built = b.build(boxed, **on(device)).contact_objects()
        assert built["container"] >= 1 and built["balls"] == 0 and built["table"] == 0
    if all(b.can(e) for e in cup_scene().effects.enabled()):
        cup = cup_scene()
        assert b.build(cup, **on(device)).contact_objects() == {**none, "balls": cup.balls.count}
        if b.can("table"):
            table = b.build(cup.with_updates(**{"effects.table": True}), **on(device)).contact_objects()
            assert table == {**none, "balls": cup.balls.count, "table": 1}


@pytest.mark.parametrize("backend, device", rows("balls_wait"))
def test_balls_stay_at_their_shared_start_until_released(backend, device):
    b = engine(backend)
    needs(b, *cup_scene().effects.enabled())
    from xsim.placement import ball_starts

    sim = b.build(cup_scene(), **on(device))
    start = ball_starts(sim.scene, sim.hand)
    assert np.allclose(sim.particles(), start, atol=1e-9)
    sim.step(50)
    assert np.allclose(sim.particles(), start, atol=1e-6), "balls moved before release_particles"
    sim.release_particles()
    sim.step(50)
    assert np.abs(sim.particles() - start).max() > 1e-4, "released balls did not fall"


@pytest.mark.parametrize("backend, device", rows("refuses_effects"))
def test_an_effect_the_backend_cannot_do_is_refused_by_name(backend, device):
    b = engine(backend)
    for effect in (e for e in EFFECTS if not b.can(e)):
        try:  # an effect the roll scene cannot carry alone (rolling_resistance needs balls) is skipped
            scene = roll_scene(60).with_updates(**{f"effects.{effect}": True})
        except SceneError:
            continue
        with pytest.raises(SceneError, match=rf"backend '{b.name}' cannot simulate effect\(s\) {effect}"):
            b.build(scene, **on(device))
        return
    pytest.skip(f"{backend} can do every effect a roll scene can ask for alone")


# ---- the shared material: used, or named as a deviation ----------------------------------------
MATERIAL_FIELDS = {
    "youngs_modulus": ("hand.material.youngs_modulus", 2.0),
    "poisson": ("hand.material.poisson", 0.5),
    "density": ("hand.material.density", 2.0),
    "damping_s": ("hand.material.damping_s", 5.0),
    "mass_damping_per_s": ("hand.material.mass_damping_per_s", 5.0),
    "thickness": ("hand.sheet.thickness", 1.5),
}


@pytest.mark.parametrize("backend, device, field", rows("material_fields", list(MATERIAL_FIELDS)))
def test_every_material_field_changes_the_run_or_is_named_as_a_deviation(backend, device, field):
    """Changing a field of the shared material must change what the backend does (its sheet
    after 30 steps of the final roll stage), unless the backend names the field in a Deviation."""
    b = engine(backend)
    path, factor = MATERIAL_FIELDS[field]
    base = roll_scene(60)
    value = base.model_dump()
    for key in path.split("."):
        value = value[key]
    runs = []
    for scene in (base, base.with_updates(**{path: value * factor})):
        sim = b.build(scene, **on(device))
        sim.set_roll_stage(sim.hand.schedule.steps)
        sim.step(30)
        runs.append(sim)
    moved = float(np.abs(runs[0].sheet_vertices() - runs[1].sheet_vertices()).max())
    named = [d for d in runs[1].deviations if field in f"{d.what} {d.asked}"]
    assert moved > 1e-9 or named, f"{backend} ignores {field} (x{factor}: sheet moved {moved:.2g} m) without a Deviation"


# ---- settings ---------------------------------------------------------------------------------
@pytest.mark.parametrize("backend, device", rows("bad_settings"))
def test_a_bad_setting_is_a_one_line_error_naming_it(backend, device):
    b = engine(backend)
    with pytest.raises(SceneError, match=f"unknown {backend} setting 'nosuch'; allowed: .*dt") as err:
        b.build(roll_scene(60).with_updates(settings={backend: {"nosuch": 1}}), **on(device))
    assert "\n" not in str(err.value)
    with pytest.raises(SceneError, match="'dt'") as err:
        b.build(roll_scene(60).with_updates(settings={backend: {"dt": "fast"}}), **on(device))
    assert "\n" not in str(err.value)


# ---- determinism, snapshots, batches ----------------------------------------------------------
def _short_scene(b):
    """The cup scene where the backend can do it (balls, sheet and contacts), else the roll."""
    scene = cup_scene() if all(b.can(e) for e in cup_scene().effects.enabled()) else roll_scene(60)
    return scene.with_updates(stage_s=0.02)


def _advance(sim, steps: int) -> None:
    sim.set_roll_stage(1)
    sim.step(steps)
    if sim.scene.effects.particles:
        sim.release_particles()
    sim.step(steps)


def _state(sim) -> np.ndarray:
    return np.concatenate([sim.sheet_vertices(), sim.particles()])


@pytest.mark.parametrize("backend, device", rows("same_seed"))
def test_the_same_scene_gives_the_same_positions_twice(backend, device):
    b = engine(backend)
    scene = _short_scene(b)
    runs = []
    for _ in range(2):
        sim = b.build(scene, **on(device))
        _advance(sim, 40)
        runs.append(_state(sim))
    assert np.isfinite(runs[0]).all()
    assert np.array_equal(runs[0], runs[1]), float(np.abs(runs[0] - runs[1]).max())


@pytest.mark.parametrize("backend, device", rows("snapshot"))
def test_a_snapshot_resumes_exactly_or_is_refused_by_name(backend, device):
    b = engine(backend)
    sim = b.build(_short_scene(b), **on(device))
    if not b.can("snapshot"):
        with pytest.raises((NotImplementedError, SceneError), match=backend):
            sim.get_state()
        return
    sim.set_roll_stage(1)
    sim.step(20)
    state = sim.get_state()
    _advance(sim, 20)
    first = _state(sim)
    sim.set_state(state)
    _advance(sim, 20)
    assert np.array_equal(first, _state(sim))
    fresh = b.build(sim.scene, **on(device))  # a new simulation of the same scene takes the snapshot too
    fresh.set_state(state)
    _advance(fresh, 20)
    assert np.array_equal(first, _state(fresh))


@pytest.mark.parametrize("backend, device", rows("batch"))
def test_a_batch_of_worlds_matches_separate_runs(backend, device):
    b = engine(backend)
    scenes = [roll_scene(60).with_updates(stage_s=0.02), roll_scene(80).with_updates(stage_s=0.02)]
    batch = b.build(scenes, **on(device))
    assert isinstance(batch, Batch) and batch.n_worlds == 2
    batch.set_roll_stage([1, 2])
    batch.step(30)
    for w, (scene, stage) in enumerate(zip(scenes, (1, 2))):
        alone = b.build(scene, **on(device))
        alone.set_roll_stage(stage)
        alone.step(30)
        gap = np.abs(batch.world(w).sheet_vertices() - alone.sheet_vertices()).max()
        assert gap <= BATCH_TOL_M, f"world {w}: {gap:.3g} m from its separate run"


@pytest.mark.parametrize("backend, device", rows("export"))
def test_export_writes_the_engine_model_or_is_refused_by_name(backend, device):
    b = engine(backend)
    sim = b.build(roll_scene(60), **on(device))
    if not b.can("export"):
        with pytest.raises(SceneError, match=backend):
            sim.export_model()
        return
    text, suffix = sim.export_model()
    assert suffix.startswith(".") and len(text) > 1000
