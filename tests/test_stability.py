"""xsim stability: the hard-case suite's cases and verdicts. That each case stays stable on every
backend is a contract claim (tests/backends/test_contract.py, the quick cases in the default run);
here: every case is a valid scene, verdicts follow the numbers, an effect a backend cannot do is a
'refused' result, and the CLI writes its table (the full suite is `xsim stability`, documented in
reports/README.md)."""

from __future__ import annotations

import json

import pytest

from xsim.backends.base import get_backend, installed_backends
from xsim.cli import main
from xsim.studies.stability import CASES, LINK_GAP_TOL_MM, PENETRATION_TOL_MM, QUICK_CASES, cell_text, run_case, status_of

BACKENDS = installed_backends()


def test_the_suite_has_at_least_twelve_hard_cases_covering_the_issue():
    assert len(CASES) >= 12
    for name in ("roll_20", "roll_120", "soft_0.5GPa", "stiff_5GPa", "dt_4ms", "fast_roll", "heavy_balls",
                 "balls_20", "rice", "deep_container", "table_press", "zero_damping", "fast_rice_sweep",
                 "small_balls_drop"):
        assert name in CASES
    assert all(CASES[c].default_settings for c in QUICK_CASES)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", list(CASES))
def test_every_case_is_a_valid_scene_for_every_backend(case, backend):
    scene = CASES[case].build(60.0, 2, backend)
    assert scene.hand.sheet.rings == 2
    if not CASES[case].default_settings:  # a case marked * changes some backend's settings
        assert any(scene.settings.values())


def test_verdicts_follow_the_numbers():
    ok = {"stable": True, "non_finite": False, "max_link_gap_mm": 0.2, "max_penetration_mm": 0.5}
    assert status_of(ok) == "ok"
    assert status_of({**ok, "non_finite": True, "stable": False}) == "NaN"
    assert status_of({**ok, "stable": False}) == "blow-up"
    assert status_of({**ok, "max_link_gap_mm": LINK_GAP_TOL_MM + 0.1}) == "constraint violation"
    assert status_of({**ok, "max_penetration_mm": PENETRATION_TOL_MM + 0.1}) == "penetration"
    assert status_of({**ok, "sheet_penetration_mm": PENETRATION_TOL_MM + 0.1}) == "penetration"
    assert status_of({**ok, "through_sheet": 1}) == "penetration"
    assert status_of({**ok, "through_sheet": 0}) == "ok"
    assert status_of({**ok, "passed_through": 1}) == "penetration"  # a document from before the name


def test_an_effect_the_backend_cannot_do_is_refused_with_its_reason():
    lacking = [b for b in BACKENDS if "sheet_self_collision" not in get_backend(b).CAPABILITIES]
    if not lacking:
        pytest.skip("every installed backend does self-collision")
    cell = run_case(CASES["self_collision"], lacking[0], rings=2)
    assert cell["status"] == "refused" and "sheet_self_collision" in cell["reason"]


def test_a_failing_cell_keeps_its_numbers_in_the_table_text():
    cell = {"status": "constraint violation", "half_angle_deg": 50.2, "half_angle_err_deg": -6.2,
            "max_link_gap_mm": 7.5, "wall_s": 1.0, "settled": False}
    assert cell_text(cell) == "constraint violation, 50.2 deg (-6.2), gap 7.50 mm, unsettled, 1 s"


def test_stability_cli_writes_the_table_and_json(tmp_path, capsys):
    out = tmp_path / "s.json"
    b = "warp" if "warp" in BACKENDS else BACKENDS[0]
    main(["stability", "--backend", b, "--case", "roll_20", "--case", "self_collision", "--rings", "2",
          "--json", str(out)])
    doc = json.loads(out.read_text())
    assert doc["kind"] == "stability" and set(doc["cells"]) == {f"roll_20|{b}", f"self_collision|{b}"}
    assert "roll_20" in capsys.readouterr().out
    main(["stability", "--backend", b, "--case", "zero_damping", "--rings", "2", "--json", str(out)])
    again = json.loads(out.read_text())  # one more case adds to the file: the two cells stay as they were
    assert set(again["cells"]) == {f"roll_20|{b}", f"self_collision|{b}", f"zero_damping|{b}"}
    assert again["cells"][f"roll_20|{b}"] == doc["cells"][f"roll_20|{b}"]
    assert set(again["cases"]) == {"roll_20", "self_collision", "zero_damping"}
    with pytest.raises(SystemExit) as e:
        main(["stability", "--case", "nosuch", "--json", str(out)])
    assert e.value.code == 2


@pytest.mark.slow
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("case", [c for c in CASES if CASES[c].default_settings])
def test_every_default_settings_case_passes(case, backend):
    cell = run_case(CASES[case], backend, rings="coarse")
    assert cell["status"] in ("ok", "refused"), f"{cell['status']}: {cell.get('reason')} ({cell_text(cell)})"


def test_a_cell_that_runs_too_long_is_a_timeout_result():
    b = "mujoco" if "mujoco" in BACKENDS else BACKENDS[0]
    cell = run_case(CASES["roll_120"], b, rings=2, timeout_s=0.5)
    assert cell["status"] == "timeout" and "0.5 s" in cell["reason"]


def test_sheet_penetration_counts_the_container_material_not_the_outside_of_its_wall():
    import numpy as np

    from xsim.scene import roll_scene
    from xsim.studies.stability import _sheet_penetration

    scene = roll_scene(60.0).with_updates(**{"container": "square-small", "effects.container_contact": True})
    c = scene.container_model()
    z = 0.5 * c.height
    inner = float(c.inner_radius(c.level_frac(z), 0.0))

    class Placed:  # a "simulation" whose sheet is three given points on the +x side of the wall
        def __init__(self, *rho):
            self.points = np.array([[r, 0.0, z] for r in rho])

        def sheet_vertices(self):
            return self.points

    inside = _sheet_penetration(Placed(inner - 0.005, inner + 0.5 * c.wall_thickness), scene)
    assert inside == pytest.approx(0.5 * c.wall_thickness, abs=2e-4)  # halfway into the 2 mm wall
    outside = _sheet_penetration(Placed(inner - 0.005, inner + c.wall_thickness + 0.001), scene)
    assert outside == 0.0  # beyond the outer wall: hanging outside the box, not in its wall


@pytest.mark.skipif("mujoco" not in BACKENDS, reason="mujoco is not installed")
def test_mujoco_rolls_at_16x_its_step_with_the_iterations_the_case_declares():
    """dt_4ms on the default sheet: at the roll's 100 solver iterations MuJoCo's implicit solve of
    the flex stiffness runs out and the cone blows up (measured, MuJoCo 4.0.1); at the 200 the
    case declares it rolls the cone it rolls at 0.25 ms. About 5 s."""
    cell = run_case(CASES["dt_4ms"], "mujoco")
    assert cell["settings"]["iterations"] == 200 and cell["settings"]["dt"] == 0.004
    assert cell["status"] == "ok", cell.get("reason")
    assert abs(cell["half_angle_err_deg"]) < 0.5 and cell["max_link_gap_mm"] < LINK_GAP_TOL_MM


@pytest.mark.parametrize("backend", [pytest.param(b, marks=pytest.mark.slow) if b == "mujoco" else b
                                     for b in BACKENDS if b in ("mujoco", "warp")])  # MuJoCo's: 22 s
def test_a_rim_pressed_10_mm_into_the_table_stays_within_2_mm_of_it(backend):
    cell = run_case(CASES["table_press"], backend, rings=2)
    assert cell["status"] == "ok", cell.get("reason")
    assert cell["sheet_penetration_mm"] <= PENETRATION_TOL_MM
